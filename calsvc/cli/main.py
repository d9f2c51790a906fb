"""``calsvc`` entry point: one sub-module per command group, each with ``register(subparsers)``.

Only the chosen command's module is imported (numpy, scipy, pinocchio and zenoh are loaded by the
commands that need them), so ``calsvc --version`` and ``calsvc CMD --help`` start quickly.
``COMMANDS`` names every command, its module and its one-line help, so ``calsvc --help`` lists them
all without importing any; ``tests/test_cli_startup.py`` checks it agrees with the modules.

Every command exits 0 on success, 2 on bad input (one line on stderr, no traceback), 1 on a
failure at run time.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import sys
from collections.abc import Iterator, Sequence
from typing import Any

from calsvc import __version__
from calsvc.cli import batch

COMMANDS: dict[str, tuple[str, str]] = {
    "identify": ("calsvc.cli.identify", "identify a calibrated model from an observation CSV"),
    "sphere-fit": ("calsvc.cli.identify", "centre of a flange/SMR from points measured over reorientations"),
    "robots": ("calsvc.cli.models", "list the bundled robot models"),
    "urdf": ("calsvc.cli.models", "print a bundled robot (or a YAML table) as URDF"),
    "plugins": ("calsvc.cli.plugins", "list installed robot, instrument and emulator plugins"),
    "emulate": ("calsvc.cli.emulate", "run device emulators on one simulated cell until Ctrl-C"),
    "serve": ("calsvc.cli.service", "run the calibration daemon"),
    "schema": ("calsvc.cli.service", "the JSON Schemas of every zenoh payload (stdout, or files with --out)"),
    "status": ("calsvc.cli.service", "state of a running daemon's cells"),
    "campaign": ("calsvc.cli.service", "start, watch, list, export, pause, resume or abort campaigns"),
    "demo": ("calsvc.cli.service", "the whole job on emulated devices: ABB IRB2000 + ROMER (default), or an "
             "ENSTA cell (UR10e / Panda + OptiTrack)"),
    "report": ("calsvc.cli.report", "HTML report (with PNG figures) of a calibration result directory"),
    "design": ("calsvc.cli.design", "choose calibration poses (D-optimal / O1-O5) and predict the accuracy"),
    "compensate": ("calsvc.cli.compensate", "corrected joint / filtered Cartesian targets from a calibrated model"),
    "regional": ("calsvc.cli.regional", "non-parametric regional calibration: per-region TCP offsets"),
    "predict": ("calsvc.cli.predict", "predicted marker positions for joint values, with every model term"),
    "console": ("calsvc.cli.console", "the operator console: a web app on the mesh (live campaigns, role controls)"),
}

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
    "calsvc.cli.predict",
    "calsvc.cli.console",
]
"""Every command module. One whose commands are not in ``COMMANDS`` is imported eagerly (slow but correct)."""


def busy(message: str, quiet: bool = False) -> Any:
    """A rich spinner on stderr for a long step; nothing when quiet, under --json or without a terminal."""
    import contextlib

    if quiet or not sys.stderr.isatty():  # before importing rich: --json runs never need it
        return contextlib.nullcontext()
    from rich.console import Console

    console = Console(stderr=True)
    if not console.is_terminal:
        return contextlib.nullcontext()
    return console.status(message)


@contextlib.contextmanager
def status_line(message: str, quiet: bool = False, stream: Any = None) -> Iterator[None]:
    """A one-line status on stderr for a step of a second or so, erased when it ends; nothing when
    quiet or without a terminal. Plain text: no rich import (its spinner costs a short command
    more than the step it decorates)."""
    out = sys.stderr if stream is None else stream
    show = not quiet and out.isatty()
    if show:
        out.write(f"{message} ...")
        out.flush()
    try:
        yield
    finally:
        if show:
            out.write("\r\033[K")
            out.flush()


class UsageError(Exception):
    """Bad input: printed as one line, exit status 2."""


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is ONE line on stderr (the command and the problem), exit 2."""

    def error(self, message: str) -> Any:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions keep their layout; an option's help ends with its default unless it names one already."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if ("default" in text or default is None or default is False or default == [] or default is argparse.SUPPRESS
                or not action.option_strings or isinstance(action, argparse._VersionAction)):
            return action.help
        return f"{text} (default: %(default)s)" if text else "(default: %(default)s)"


def _register(sub: argparse._SubParsersAction, module_name: str) -> bool:  # type: ignore[type-arg]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            return False
        raise
    module.register(sub)
    return True


def _apply_formatter(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = HelpFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in set(action.choices.values()):
                _apply_formatter(child)


def _chosen(argv: Sequence[str]) -> str | None:
    """The command word: the first argument that is not an option (the top level has no valued options)."""
    for arg in argv:
        if arg == "--":
            return None
        if not arg.startswith("-"):
            return arg
    return None


def build_parser(argv: Sequence[str] | None = None, everything: bool = False) -> argparse.ArgumentParser:
    """The parser; only the module of the command in ``argv`` is imported (all of them with ``everything``)."""
    parser = OneLineParser(prog="calsvc", description="Robot calibration service", formatter_class=HelpFormatter)
    parser.add_argument("--version", action="version", version=f"calsvc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    chosen = _chosen(sys.argv[1:] if argv is None else argv)
    listed = {module for module, _ in COMMANDS.values()}
    wanted = set(COMMAND_MODULES) - listed
    if everything:
        wanted |= listed
    elif chosen in COMMANDS:
        wanted.add(COMMANDS[chosen][0])
    for name in [*COMMAND_MODULES, *sorted(listed - set(COMMAND_MODULES))]:
        if name in wanted:
            _register(sub, name)
    for command, (_, helptext) in COMMANDS.items():
        if command not in sub.choices:
            # A placeholder for the listing; choosing it imports the real parser (see above).
            sub.add_parser(command, help=helptext, add_help=False)
    _apply_formatter(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        code = _main(argv)
    except KeyboardInterrupt:  # Ctrl-C at any moment, even while the commands are being imported
        print("calsvc: interrupted", file=sys.stderr)
        return 130
    if argv is None and _chosen(sys.argv[1:]) in batch.COMMANDS:
        batch.finish(code)  # a batch command as the process: no interpreter teardown (calsvc.cli.batch)
    return code


def _main(argv: Sequence[str] | None) -> int:
    batch.prepare(_chosen(sys.argv[1:] if argv is None else argv), as_process=argv is None)
    from calsvc.io.observations import InputError

    parser = build_parser(argv)
    args = parser.parse_args(argv)

    if not hasattr(args, "func"):
        # The command's module could not be imported (an optional part not installed).
        print(f"calsvc {args.command}: error: this command is not available in this installation", file=sys.stderr)
        return 2
    try:
        code = args.func(args)
    except (UsageError, InputError) as exc:
        print(f"calsvc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # The reader went away (`calsvc robots --json | head`): stop quietly, as other tools do.
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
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
