"""Sign-in sessions and CSRF tokens, held server-side.

The browser holds only a random session id in an ``HttpOnly; SameSite=Strict`` cookie (``Secure``
under TLS). Every state-changing request must carry the session's CSRF token (header
``X-CSRF-Token`` or form field ``csrf``) and, when the browser sends one, an ``Origin`` equal to
the console's own. The sign-in form is protected the same way with a pre-session cookie.
"""

from __future__ import annotations

import hmac
import secrets
import time
from dataclasses import dataclass, field

from calsvc.console.users import Role

COOKIE = "calsvc_session"
PRE_COOKIE = "calsvc_signin"
IDLE = 8 * 3600.0  # a shift
MAX_SESSIONS = 10000


@dataclass
class Session:
    user: str
    role: Role
    csrf: str = field(default_factory=lambda: secrets.token_urlsafe(32))
    seen: float = field(default_factory=time.monotonic)


class Sessions:
    def __init__(self, idle: float = IDLE) -> None:
        self.idle = idle
        self._by_id: dict[str, Session] = {}

    def create(self, user: str, role: Role) -> tuple[str, Session]:
        self._expire()
        if len(self._by_id) >= MAX_SESSIONS:  # the oldest go first
            for sid in sorted(self._by_id, key=lambda s: self._by_id[s].seen)[: MAX_SESSIONS // 10]:
                del self._by_id[sid]
        sid = secrets.token_urlsafe(32)
        self._by_id[sid] = session = Session(user, role)
        return sid, session

    def get(self, sid: str | None) -> Session | None:
        if not sid:
            return None
        session = self._by_id.get(sid)
        if session is None:
            return None
        now = time.monotonic()
        if now - session.seen > self.idle:
            del self._by_id[sid]
            return None
        session.seen = now
        return session

    def end(self, sid: str | None) -> None:
        if sid:
            self._by_id.pop(sid, None)

    def end_user(self, user: str) -> None:
        for sid in [s for s, v in self._by_id.items() if v.user == user]:
            del self._by_id[sid]

    def _expire(self) -> None:
        now = time.monotonic()
        for sid in [s for s, v in self._by_id.items() if now - v.seen > self.idle]:
            del self._by_id[sid]


def same_token(expected: str, given: str | None) -> bool:
    return bool(given) and hmac.compare_digest(expected.encode(), (given or "").encode())
