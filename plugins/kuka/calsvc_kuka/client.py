"""A KukaVarProxy client: one request, one reply, with timeouts, retries and typed errors.

Built on ``calsvc.transport.RequestClient``: after any failure (timeout, undecodable bytes, a
reset) the connection is dropped and reopened for the next attempt — KukaVarProxy frames carry no
resynchronisation marker, and a fresh connection also guarantees that a late reply to an abandoned
request is never taken for the answer to a new one. Replies whose id or mode do not match the
request are never accepted.
"""

from __future__ import annotations

from collections.abc import Callable

from calsvc_protocols.errors import ProtocolError as CodecError
from calsvc_protocols.kuka import READ, WRITE, Reply, ReplyDecoder, encode_read, encode_write

from calsvc.errors import DeviceFault
from calsvc.transport import LinkClosed, RequestClient, Transport


class VarProxyClient:
    def __init__(self, connect: Callable[[], Transport], *, timeout: float, retries: int, retry_delay: float = 0.0,
                 first_msg_id: int = 1) -> None:
        self._msg_id = first_msg_id & 0xFFFF
        self.link: RequestClient[Reply] = RequestClient(connect, ReplyDecoder, timeout=timeout, retries=retries,
                                                        retry_delay=retry_delay, name="KukaVarProxy")

    def open(self) -> None:
        try:
            self.link.open()
        except LinkClosed as exc:
            raise DeviceFault(str(exc)) from exc

    def close(self) -> None:
        self.link.close()

    def read(self, name: str) -> str:
        return self._exchange(lambda i: encode_read(i, name), READ, name).value

    def write(self, name: str, value: str) -> str:
        return self._exchange(lambda i: encode_write(i, name, value), WRITE, name).value

    def _exchange(self, make: Callable[[int], bytes], mode: int, name: str) -> Reply:
        verb = "read" if mode == READ else "write"
        sent = [0]

        def request() -> bytes:
            sent[0], self._msg_id = self._msg_id, (self._msg_id + 1) & 0xFFFF
            return make(sent[0])

        def accept(reply: Reply) -> bool:
            if reply.msg_id != sent[0]:
                return False  # stale: not the answer to this request
            if reply.mode != mode:
                raise CodecError(f"reply mode {reply.mode} does not echo request mode {mode}")
            return True

        try:
            reply = self.link.request(request, accept, what=f"{verb} {name}")
        except LinkClosed as exc:
            raise DeviceFault(f"KukaVarProxy connection failed during {verb} {name}: {exc}") from exc
        if not reply.ok:
            raise DeviceFault(f"KukaVarProxy reports failure to {verb} {name} (value {reply.value!r})")
        return reply
