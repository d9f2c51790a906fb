"""Worlds shared by name inside one process, so a cell's sim drivers and emulators see one robot.

A world exists once something created it: the daemon puts each ``[cells.<name>.sim]`` world
under the cell's name (or ``sim.world``) before it builds the cell's devices. Asking for a name
nobody created is an error listing the known names; it never creates a fresh default world, which
would be a different robot from the one the cell's emulators and instruments see.
"""

from __future__ import annotations

import threading

from calsvc.sim.world import World


class UnknownWorld(LookupError):
    """No world of that name exists in this process."""

    def __init__(self, name: str, known: list[str]) -> None:
        listed = ", ".join(known) if known else "none: a cell gets one from its [cells.<name>.sim] section"
        super().__init__(f"no simulated world {name!r} (known: {listed})")
        self.name, self.known = name, known


_worlds: dict[str, World] = {}
_lock = threading.Lock()


def get(name: str) -> World:
    """The world called ``name``; :class:`UnknownWorld` (naming the known ones) if none is."""
    with _lock:
        try:
            return _worlds[name]
        except KeyError:
            raise UnknownWorld(name, sorted(_worlds)) from None


def put(name: str, world: World) -> World:
    """Register ``world`` as ``name`` (replacing an older one of that name) and return it."""
    with _lock:
        _worlds[name] = world
        return world


def names() -> list[str]:
    with _lock:
        return sorted(_worlds)


def remove(name: str) -> None:
    with _lock:
        _worlds.pop(name, None)


def clear() -> None:
    with _lock:
        _worlds.clear()
