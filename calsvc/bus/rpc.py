"""Request/reply over zenoh queryables, JSON bodies validated with pydantic.

Server side, :func:`serve` declares a queryable whose handler takes a validated request model and
returns a reply model; malformed JSON, an invalid request or a handler failure become an error
reply (:class:`~calsvc.bus.messages.ErrorReply`) naming the problem, and the queryable stays up.
Client side, :func:`call` sends a request and returns the typed reply or raises :class:`RpcError`.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from calsvc.bus.messages import ErrorCode, ErrorReply

log = logging.getLogger("calsvc.bus")
Req = TypeVar("Req", bound=BaseModel)
Rep = TypeVar("Rep", bound=BaseModel)


class RequestError(Exception):
    """Raised by a handler to refuse a request: becomes an error reply with ``code``."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(message)
        self.code: ErrorCode = code


class RpcError(Exception):
    def __init__(self, key: str, code: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key, self.code, self.message = key, code, message


def _validation_message(exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"]) or "request"
    more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
    return f"{loc}: {str(err['msg']).removeprefix('Value error, ')}{more}"


MAX_PAYLOAD = 32 * 2**20
"""Largest request body (a 100,000-pose joints plan is about 10 MB of JSON)."""


def parse_request(payload: bytes, model: type[Req]) -> Req:
    """The request model of a payload (empty: all defaults); RequestError on bad input.

    Validation is strict (pydantic strict mode on the JSON): ``true`` is not a joint value, ``"10"``
    is not a count, ``"0"`` is not a seed. Whatever the body (nested 1000 deep, huge numbers, NaN, a
    NUL byte), the answer is an error naming the field, never an exception."""
    if len(payload) > MAX_PAYLOAD:
        raise RequestError("bad_request", f"the payload is {len(payload)} bytes (at most {MAX_PAYLOAD})")
    try:
        text = payload.decode("utf-8", errors="strict") if payload else ""
    except UnicodeDecodeError:
        raise RequestError("bad_request", "the payload is not UTF-8 text") from None
    if not text.strip():
        text = "{}"
    try:
        return model.model_validate_json(text, strict=True)
    except ValidationError as exc:
        first = exc.errors()[0]
        if first["type"] == "json_invalid":
            why = str(first["msg"]).removeprefix("Invalid JSON: ")
            if why.startswith("recursion limit exceeded"):
                raise RequestError("bad_request", f"the payload is nested too deep for a request ({why})") from None
            raise RequestError("bad_request", f"the payload is not JSON: {why}") from None
        if first["type"] == "model_type" and not first["loc"]:
            raise RequestError("bad_request", "the payload must be a JSON object") from None
        raise RequestError("invalid", _validation_message(exc)) from None


def parse_reason(payload: bytes, default: str, limit: int = 200) -> str:
    """An e-stop's reason, if its payload is a JSON object with a string ``reason``; ``default`` whatever
    else it holds (an e-stop is never refused for its payload)."""
    try:
        data = json.loads(payload.decode("utf-8")) if payload and len(payload) <= 65536 else None
    except (UnicodeDecodeError, ValueError, RecursionError):
        return default
    reason = data.get("reason") if isinstance(data, dict) else None
    if isinstance(reason, str) and reason.strip():
        clean = "".join(ch if ch.isprintable() else " " for ch in reason.strip())
        return clean[:limit]
    return default


def serve(session: Any, key: str, model: type[Req], handler: Callable[[Req], BaseModel],
          pool: ThreadPoolExecutor | None = None) -> Any:
    """Declare a queryable on ``key``; with ``pool``, handlers run there (for slow requests)."""

    def answer(query: Any) -> None:
        try:
            request = parse_request(_payload(query), model)
            reply = handler(request)
            query.reply(key, reply.model_dump_json(), encoding="application/json")
        except RequestError as exc:
            query.reply_err(ErrorReply(code=exc.code, error=str(exc)).model_dump_json())
        except Exception as exc:  # the daemon stays up whatever a handler does
            log.exception("handler for %s failed", key)
            query.reply_err(ErrorReply(code="failed", error=f"{type(exc).__name__}: {exc}").model_dump_json())
        finally:
            query.drop()

    if pool is None:
        return session.declare_queryable(key, answer)
    return session.declare_queryable(key, lambda q: pool.submit(answer, q))


def serve_raw(session: Any, key: str, handler: Callable[[bytes], BaseModel]) -> Any:
    """Declare a queryable whose handler takes the payload bytes as they came (the e-stop: served
    whatever it carries, in zenoh's own thread, before any queued request)."""

    def answer(query: Any) -> None:
        try:
            reply = handler(_payload(query))
            query.reply(key, reply.model_dump_json(), encoding="application/json")
        except RequestError as exc:
            query.reply_err(ErrorReply(code=exc.code, error=str(exc)).model_dump_json())
        except Exception as exc:
            log.exception("handler for %s failed", key)
            query.reply_err(ErrorReply(code="failed", error=f"{type(exc).__name__}: {exc}").model_dump_json())
        finally:
            query.drop()

    return session.declare_queryable(key, answer)


def _payload(query: Any) -> bytes:
    try:
        return bytes(query.payload.to_bytes()) if query.payload is not None else b""
    except Exception:
        return b""


def call_raw(session: Any, key: str, payload: bytes | str, timeout: float = 5.0) -> dict[str, Any]:
    """Send a raw payload; the decoded JSON reply, RpcError on an error reply or no reply."""
    for reply in session.get(key, payload=payload, timeout=timeout):
        if reply.ok is not None:
            body: dict[str, Any] = json.loads(reply.ok.payload.to_bytes())
            return body
        raw = reply.err.payload.to_bytes()
        try:
            err = ErrorReply.model_validate_json(raw)
        except ValidationError:
            err = ErrorReply(code="failed", error=raw.decode(errors="replace"))
        raise RpcError(key, err.code, err.error)
    raise RpcError(key, "no_reply", f"no reply within {timeout:g} s (is the daemon running and the cell name right?)")


def call(session: Any, key: str, request: BaseModel | None, reply_model: type[Rep], timeout: float = 5.0) -> Rep:
    payload = request.model_dump_json() if request is not None else "{}"
    return reply_model.model_validate(call_raw(session, key, payload, timeout))
