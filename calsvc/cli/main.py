"""``calsvc`` entry point: one sub-module per command group, each with ``register(subparsers)``.

Every command exits 0 on success, 2 on bad input (one line on stderr, no traceback), 1 on a
failure at run time.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import Any

from calsvc import __version__

COMMAND_MODULES = [
    "calsvc.cli.identify",
    "calsvc.cli.models",
    "calsvc.cli.plugins",
    "calsvc.cli.emulate",
    "calsvc.cli.service",
    "calsvc.cli.report",
    "calsvc.cli.design",
    "calsvc.cli.compensate",
    "calsvc.cli.regional",
]


def busy(message: str, quiet: bool = False) -> Any:
    """A rich spinner on stderr for a long step; nothing when quiet, under --json or without a terminal."""
    import contextlib

    from rich.console import Console

    console = Console(stderr=True)
    if quiet or not console.is_terminal:
        return contextlib.nullcontext()
    return console.status(message)


class UsageError(Exception):
    """Bad input: printed as one line, exit status 2."""


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is ONE line on stderr (the command and the problem), exit 2."""

    def error(self, message: str) -> Any:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="calsvc", description="Robot calibration service")
    parser.add_argument("--version", action="version", version=f"calsvc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:  # Ctrl-C at any moment, even while the commands are being imported
        print("calsvc: interrupted", file=sys.stderr)
        return 130


def _main(argv: Sequence[str] | None) -> int:
    from calsvc.io.observations import InputError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = args.func(args)
    except (UsageError, InputError) as exc:
        print(f"calsvc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        from calsvc.bus.rpc import RpcError

        if not isinstance(exc, RpcError):
            raise
        print(f"calsvc {args.command}: {exc}", file=sys.stderr)
        return 2 if exc.code in ("bad_request", "invalid", "not_found") else 1
    return int(code or 0)


if __name__ == "__main__":
    # Run the imported module's main, so UsageError here is the class the command modules raise.
    from calsvc.cli.main import main as _entry

    sys.exit(_entry())
