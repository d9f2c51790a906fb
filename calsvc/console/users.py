"""The console's users file: one ``name role hash`` per line, passwords hashed with argon2id.

Lines starting with ``#`` and blank lines are ignored. Roles: ``operator`` (may start, pause,
resume and abort campaigns) and ``viewer`` (sees everything, controls nothing). Everyone signed in
may press the e-stop. A bad line is reported as ``FILE:LINE: ...``.
"""

from __future__ import annotations

import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

Role = Literal["operator", "viewer"]
ROLES: tuple[Role, ...] = ("operator", "viewer")
NAME = re.compile(r"^[A-Za-z0-9_.@-]{1,64}$")
MIN_PASSWORD = 8


class UsersFileError(ValueError):
    """A users file that cannot be read or has a bad line: one line naming the file (and line)."""


@dataclass(frozen=True)
class User:
    name: str
    role: Role
    hash: str


def hash_password(password: str) -> str:
    from argon2 import PasswordHasher

    return PasswordHasher().hash(password)


def verify_password(user: User | None, password: str) -> bool:
    """True when ``password`` is the user's; a missing user costs a hash too (no timing oracle)."""
    from argon2 import PasswordHasher
    from argon2.exceptions import InvalidHashError, VerificationError

    hasher = PasswordHasher()
    target = user.hash if user is not None else _DUMMY.get()
    try:
        ok = hasher.verify(target, password)
    except (VerificationError, InvalidHashError):
        return False
    return bool(ok) and user is not None


class _Dummy:
    """A hash of a random password, made once, verified against when the name is unknown."""

    def __init__(self) -> None:
        self._hash: str | None = None

    def get(self) -> str:
        if self._hash is None:
            self._hash = hash_password(os.urandom(16).hex())
        return self._hash


_DUMMY = _Dummy()


def load_users(path: Path) -> dict[str, User]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UsersFileError(f"{path}: no such users file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UsersFileError(f"{path}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    users: dict[str, User] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 3:
            raise UsersFileError(f"{path}:{lineno}: expected 'name role hash' (3 fields), got {len(parts)}")
        name, role, hashed = parts
        if not NAME.match(name):
            raise UsersFileError(f"{path}:{lineno}: user name {name!r}: letters, digits and . _ @ - only")
        if role not in ROLES:
            raise UsersFileError(f"{path}:{lineno}: role {role!r}: must be operator or viewer")
        if not hashed.startswith("$argon2"):
            raise UsersFileError(f"{path}:{lineno}: the password field is not an argon2 hash "
                                 "(add users with `calsvc console adduser`)")
        if name in users:
            raise UsersFileError(f"{path}:{lineno}: user {name!r} appears twice")
        users[name] = User(name, role, hashed)
    if not users:
        raise UsersFileError(f"{path}: no users (add one with `calsvc console adduser --users {path} NAME "
                             "--role operator`)")
    return users


def add_user(path: Path, name: str, role: str, password: str) -> bool:
    """Add or replace ``name`` in the users file (created 0600); True when it replaced an existing user."""
    if not NAME.match(name):
        raise UsersFileError(f"user name {name!r}: 1-64 letters, digits and . _ @ - only")
    if role not in ROLES:
        raise UsersFileError(f"role {role!r}: must be operator or viewer")
    if len(password) < MIN_PASSWORD:
        raise UsersFileError(f"the password must have at least {MIN_PASSWORD} characters")
    lines: list[str] = []
    replaced = False
    if path.exists():
        if _has_users(path):
            load_users(path)  # never append to a file with a bad line
        for line in path.read_text(encoding="utf-8").splitlines():
            fields = line.split()
            if fields and not line.lstrip().startswith("#") and fields[0] == name:
                replaced = True
                continue
            lines.append(line)
    else:
        lines.append("# calsvc console users: name role argon2-hash (edit with `calsvc console adduser`)")
    lines.append(f"{name} {role} {hash_password(password)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write("\n".join(lines) + "\n")
        os.chmod(tmp, 0o600)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return replaced


def _has_users(path: Path) -> bool:
    return any(line.strip() and not line.lstrip().startswith("#") for line in path.read_text().splitlines())
