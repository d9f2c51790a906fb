"""``calsvc emulate kuka``: a KukaVarProxy server on a simulated KR C4 running calsvc_mover.

Fault knobs (attributes, changeable while running): ``drop_rate`` (a request gets no reply),
``corrupt_rate`` (a reply's framing is damaged: id, mode, lengths or tail marker, never the
ok/fail byte, so the damage is detectable), ``reset_rate`` (the connection is reset instead of
answering), ``silent`` (no replies at all), ``delay`` (seconds before each reply); and
:meth:`KukaEmulator.reset_connections` drops every open connection at once.
"""

from __future__ import annotations

from typing import ClassVar

from calsvc_protocols.errors import ProtocolError
from calsvc_protocols.kuka import ReadRequest, Reply, Request, RequestDecoder, encode_reply

from calsvc.sim.world import World
from calsvc.transport import Connection, FaultKnobs, TcpServer
from calsvc_kuka.controller import VirtualController

# Reply bytes whose damage a client can always detect: id (0-1), length (2-3), mode (4),
# value length (5-6), and the tail's u16 (len-3, len-2). The ok byte (len-1) is left alone.
_DAMAGEABLE_HEAD = (0, 1, 2, 3, 4, 5, 6)


class KukaEmulator(FaultKnobs):
    name: ClassVar[str] = "kuka"
    default_cell: ClassVar[str] = "kr240"

    def __init__(
        self,
        world: World,
        host: str = "127.0.0.1",
        port: int = 7000,
        *,
        drop_rate: float = 0.0,
        corrupt_rate: float = 0.0,
        reset_rate: float = 0.0,
        silent: bool = False,
        delay: float = 0.0,
        seed: int = 0,
        flange_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0),
        mover: bool = True,
        max_clients: int = 10,
    ) -> None:
        self.world = world
        self.init_faults(corrupt_rate=corrupt_rate, drop_rate=drop_rate, silent=silent, delay=delay, seed=seed)
        self.reset_rate = reset_rate
        self.controller = VirtualController(world, flange_rpy=flange_rpy, mover=mover)
        self.requests = 0
        self.server = TcpServer(self._serve, host, port, name="kuka", backlog=max_clients)

    @property
    def host(self) -> str:
        return self.server.host

    @property
    def port(self) -> int:
        return self.server.port

    # --- lifecycle ----------------------------------------------------------------------------
    def start(self) -> str:
        self.server.bind()
        self.controller.start()
        return self.server.start()

    def stop(self) -> None:
        self.server.stop()
        self.controller.stop()

    def reset_connections(self) -> None:
        """Reset every open client connection (RST), like a proxy restart."""
        self.server.reset_connections()

    # --- serving ------------------------------------------------------------------------------
    def _serve(self, conn: Connection) -> None:
        decoder = RequestDecoder()
        try:
            while data := conn.recv():
                for request in decoder.feed(data):
                    if not self._answer(conn, request):
                        return
        except ProtocolError:
            return  # a client sending garbage loses its connection, like the real proxy

    def _answer(self, conn: Connection, request: Request) -> bool:
        self.requests += 1
        if self.lost():
            return True
        if self.reset_rate and self.rng.random() < self.reset_rate:
            conn.abort()
            return False
        return conn.send(self.damaged(encode_reply(self.handle(request))))

    def handle(self, request: Request) -> Reply:
        """The reply KukaVarProxy would give (no faults applied)."""
        if isinstance(request, ReadRequest):
            value = self.controller.read(request.name)
            return Reply(request.msg_id, 0, value or "", value is not None)
        written = self.controller.write(request.name, request.value)
        return Reply(request.msg_id, 1, request.value, written is not None)

    def corrupt(self, frame: bytes) -> bytes:
        out = bytearray(frame)
        index = self.rng.choice(_DAMAGEABLE_HEAD + (len(out) - 3, len(out) - 2))
        out[index] ^= self.rng.randrange(1, 256)
        return bytes(out)

