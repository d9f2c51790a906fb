"""``calsvc emulate NAME [NAME ...]``: serve emulated devices of one simulated cell."""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
from typing import Any

from calsvc.cli.main import UsageError, busy
from calsvc.plugins import PluginLoadError, registry
from calsvc.sim import World
from calsvc.sim.cells import names as preset_names
from calsvc.sim.cells import preset


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("emulate", help="run device emulators on one simulated cell until Ctrl-C")
    p.add_argument("devices", nargs="+", help="emulator names (see `calsvc plugins`)")
    p.add_argument("--cell", default=None, help=f"world preset: {', '.join(preset_names())} "
                   "(default: the emulator's own default_cell, else motta)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--time-scale", type=float, default=1.0, help="1: real motion time, 0: instantaneous")
    p.add_argument("--option", "-o", action="append", default=[], metavar="DEVICE.KEY=VALUE",
                   help="an emulator option, e.g. ur.port=30004 or leica.host=0.0.0.0")
    p.set_defaults(func=run)


FALLBACK_CELL = "motta"


def option_value(raw: str) -> Any:
    """How ``-o DEVICE.KEY=VALUE`` is typed: an int, else a float, else true/false, else the string."""
    for cast in (int, float):
        try:
            return cast(raw)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(raw.lower(), raw)


def _port_hint(name: str, options: dict[str, Any]) -> str:
    port = options.get("port")
    where = f" (port {port})" if port is not None else ""
    return f"{where}; choose another with --option {name}.port=N" if name in ("kuka", "leica", "ur", "optitrack") \
        else ""


def default_cell(classes: dict[str, Any]) -> str:
    """The preset the emulators declare (``default_cell``); UsageError when they disagree."""
    declared = {name: getattr(cls, "default_cell", None) or FALLBACK_CELL for name, cls in classes.items()}
    cells = sorted(set(declared.values()))
    if len(cells) > 1:
        listed = ", ".join(f"{name} on {cell}" for name, cell in declared.items())
        raise UsageError(f"the emulators default to different cells ({listed}): choose one with --cell")
    return cells[0]


def run(args: argparse.Namespace) -> int:
    reg = registry()
    classes = {}
    for name in args.devices:
        try:
            classes[name] = reg.get("emulator", name)
        except PluginLoadError as exc:
            raise UsageError(str(exc)) from exc
    cell = args.cell or default_cell(classes)
    try:
        world = World(preset(cell, seed=args.seed, time_scale=args.time_scale))
    except KeyError as exc:
        raise UsageError(str(exc.args[0])) from exc
    options: dict[str, dict[str, Any]] = {d: {} for d in args.devices}
    for spec in args.option:
        key, sep, raw = spec.partition("=")
        device, dot, field = key.partition(".")
        if not sep or not dot or device not in options:
            raise UsageError(f"--option {spec!r}: expected DEVICE.KEY=VALUE for one of {args.devices}")
        options[device][field] = option_value(raw)
    running = []
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        for name, cls in classes.items():
            try:
                emulator = cls(world, **options[name])
            except (TypeError, ValueError, KeyError) as exc:
                raise UsageError(f"emulator {name} on cell {cell}: {exc}") from exc
            try:
                with busy(f"starting the {name} emulator"):
                    address = emulator.start()
            except OSError as exc:  # the port is taken, no pty left, ...
                print(f"calsvc emulate: error: cannot start the {name} emulator: {exc.strerror or exc}"
                      f"{_port_hint(name, options[name])}", file=sys.stderr)
                return 1
            running.append(emulator)
            print(f"{name}: {address}", flush=True)
        print(f"cell {cell} (seed {args.seed}); Ctrl-C to stop", flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            done.wait()
    finally:
        for emulator in running:
            emulator.stop()
    return 0
