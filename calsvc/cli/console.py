"""``calsvc console``: the operator console in the browser, and ``calsvc console adduser``."""

from __future__ import annotations

import argparse
import getpass
import logging
import sys
from pathlib import Path

from calsvc.cli.main import UsageError


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("console", help="the operator console: a web app on the mesh (live campaigns, role controls)",
                       description="Serve the operator console. Needs the extra: pip install 'calsvc[console]'.")
    p.add_argument("--users", type=Path, help="users file (make one with `calsvc console adduser`)")
    p.add_argument("--listen", default="127.0.0.1:8080", help="HOST:PORT to serve on (default 127.0.0.1:8080)")
    p.add_argument("--cert", type=Path, help="TLS certificate (PEM) to serve HTTPS; with --key")
    p.add_argument("--key", type=Path, help="TLS private key (PEM)")
    p.add_argument("--connect", default=None, help="zenoh endpoint of the daemon or router (default tcp/127.0.0.1:7447)")
    p.add_argument("--config", type=Path, help="the daemon's calsvc.toml (its zenoh section is used)")
    p.add_argument("--zenoh-config", type=Path, help="a zenoh JSON5 client configuration for every role")
    p.add_argument("--operator-zenoh", type=Path, metavar="JSON5",
                   help="zenoh client configuration with the operator's credentials (controls and the e-stop)")
    p.add_argument("--viewer-zenoh", type=Path, metavar="JSON5",
                   help="zenoh client configuration with the viewer's credentials (reads, live updates)")
    p.add_argument("--cache-dir", type=Path, help="where rendered reports are kept (default: a new temporary directory)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for a daemon's reply")
    p.add_argument("--log-level", default="INFO")
    p.set_defaults(func=run_console)
    verbs = p.add_subparsers(dest="verb", metavar="VERB")
    add = verbs.add_parser("adduser", help="add a user (or change one's password/role); password read from stdin")
    add.add_argument("--users", type=Path, required=True, help="users file (created when missing, mode 0600)")
    add.add_argument("name", help="user name")
    add.add_argument("--role", choices=["operator", "viewer"], required=True)
    add.set_defaults(func=run_adduser)


NO_USERS = ("no users file: make one with `calsvc console adduser --users console-users.txt NAME --role operator` "
            "(password on stdin), then pass --users console-users.txt")


def _missing_extra(exc: ModuleNotFoundError) -> UsageError:
    return UsageError(f"the console needs the optional extra (missing {exc.name}): pip install 'calsvc[console]'")


def run_console(args: argparse.Namespace) -> int:
    if args.users is None:
        raise UsageError(NO_USERS)
    if (args.cert is None) != (args.key is None):
        raise UsageError("--cert and --key go together (TLS)")
    for path in (args.cert, args.key, args.operator_zenoh, args.viewer_zenoh, args.zenoh_config, args.config):
        if path is not None and not path.is_file():
            raise UsageError(f"{path}: no such file")
    try:
        from calsvc.console.server import ConsoleSetupError, Server, ZenohOptions, bind, make_console, parse_listen
    except ModuleNotFoundError as exc:
        raise _missing_extra(exc) from None
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    roles = {r: p for r, p in (("operator", args.operator_zenoh), ("viewer", args.viewer_zenoh)) if p is not None}
    options = ZenohOptions(connect=args.connect, config=args.config, zenoh_config=args.zenoh_config, roles=roles)
    try:
        parse_listen(args.listen)
        console = make_console(args.users, options, args.cache_dir, secure=args.cert is not None, timeout=args.timeout)
    except ConsoleSetupError as exc:
        raise UsageError(str(exc)) from None
    except RuntimeError as exc:
        print(f"calsvc console: error: {exc}", file=sys.stderr)
        return 1
    try:
        sock = bind(args.listen)
    except OSError as exc:
        console.mesh.close()
        print(f"calsvc console: error: {exc}", file=sys.stderr)
        return 1
    server = Server(console, sock, args.cert, args.key)
    print(f"calsvc console on {server.url} (users: {args.users})", file=sys.stderr, flush=True)
    server.run()
    return 0


def _read_password() -> str:
    if sys.stdin.isatty():
        first = getpass.getpass("password: ")
        if getpass.getpass("again: ") != first:
            raise UsageError("the two passwords differ")
        return first
    return sys.stdin.readline().rstrip("\r\n")


def run_adduser(args: argparse.Namespace) -> int:
    try:
        from calsvc.console.users import UsersFileError, add_user
    except ModuleNotFoundError as exc:
        raise _missing_extra(exc) from None
    password = _read_password()
    try:
        replaced = add_user(args.users, args.name, args.role, password)
    except ModuleNotFoundError as exc:
        raise _missing_extra(exc) from None
    except UsersFileError as exc:
        raise UsageError(str(exc)) from None
    print(f"{'updated' if replaced else 'added'} {args.name} ({args.role}) in {args.users}")
    return 0
