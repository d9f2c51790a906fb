"""The ``sim`` robot and instrument: no wire protocol, straight onto a simulated world.

Like python-can's virtual bus, they are the quickest way to try a campaign on any bundled or URDF
robot. Worlds are shared by name within a process (``calsvc.sim.worlds``); in a daemon cell with a
``[cells.<name>.sim]`` section, ``world`` (and a single-instrument world's ``instrument``) default
to that cell's world, filled in by ``calsvc.config``. An unknown world or instrument is refused.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import ClassVar, Literal

import numpy as np
from pydantic import Field

from calsvc.errors import DeviceTimeout, NotConnected, NotSupported, Unreachable
from calsvc.plugins import (
    DeviceInfo,
    InstrumentStatus,
    Measurement,
    PluginConfig,
    Pose,
    RobotStatus,
    check_joint_target,
)
from calsvc.sim import worlds
from calsvc.sim.world import World


class SimRobotConfig(PluginConfig):
    driver: Literal["sim"] = "sim"
    world: str | None = Field(default=None, description="the simulated world driven (default: the cell's own)")


def _world(name: str | None, world: World | None) -> World:
    if world is not None:
        return world
    if name is None:
        raise worlds.UnknownWorld("(none given: set world = NAME)", worlds.names())
    return worlds.get(name)


class SimRobot:
    Config: ClassVar[type[SimRobotConfig]] = SimRobotConfig

    def __init__(self, config: SimRobotConfig, world: World | None = None) -> None:
        self.config = config
        self.world = _world(config.world, world)
        self.info = DeviceInfo("calsvc", f"simulated {self.world.nominal.name}")
        self.connected = False

    def connect(self) -> None:
        self.connected = True

    def close(self) -> None:
        self.connected = False

    def _check(self) -> None:
        if not self.connected:
            raise NotConnected("sim robot is not connected")

    def read_joints(self) -> np.ndarray:
        self._check()
        return self.world.encoder_joints()

    def read_tcp_pose(self) -> Pose:
        self._check()
        return Pose.from_matrix(self.world.controller_tcp())

    def move_joints(self, q: np.ndarray) -> None:
        self._check()
        self.world.move_joints(check_joint_target(self.world.nominal, q))

    def move_cartesian(self, pose: Pose) -> None:
        raise NotSupported("the sim robot takes joint targets only")

    def wait_settled(self, timeout: float) -> None:
        self._check()
        wait = self.world.time_to_settle()
        if wait > timeout:
            time.sleep(timeout)
            raise DeviceTimeout(f"robot still moving after {timeout:.1f} s")
        time.sleep(wait)

    def status(self) -> RobotStatus:
        if not self.connected:
            return RobotStatus("disconnected")
        return RobotStatus("moving" if self.world.moving() else ("stopped" if self.world.stopped else "idle"))

    def stop(self) -> None:
        self.world.stop()


class SimInstrumentConfig(PluginConfig):
    driver: Literal["sim"] = "sim"
    world: str | None = Field(default=None, description="the simulated world measured (default: the cell's own)")
    instrument: str | None = Field(default=None, description="the world's instrument measuring "
                                   "(default: the world's only one)")
    full_pose: bool = Field(default=False, description="measure full marker poses, not positions")
    line_of_sight: bool | None = Field(default=None, description="leave out markers the robot hides "
                                       "(default: the world instrument's own line_of_sight)")


def pick_instrument(world: World, name: str | None) -> str:
    """``name`` if the world has it, the world's only instrument for None; ValueError otherwise."""
    known = sorted(world.instruments)
    if name is None:
        if len(known) == 1:
            return known[0]
        raise ValueError(f"the world has instruments {', '.join(known)}: name one (instrument = NAME)")
    if name not in world.instruments:
        raise ValueError(f"the world has no instrument {name!r} (instruments: {', '.join(known)})")
    return name


class SimInstrument:
    Config: ClassVar[type[SimInstrumentConfig]] = SimInstrumentConfig

    def __init__(self, config: SimInstrumentConfig, world: World | None = None) -> None:
        self.config = config
        self.world = _world(config.world, world)
        self.instrument = pick_instrument(self.world, config.instrument)
        spec = self.world.instruments[self.instrument]
        self.line_of_sight = spec.line_of_sight if config.line_of_sight is None else config.line_of_sight
        self.info = DeviceInfo("calsvc", f"simulated instrument {self.instrument}")
        self.connected = False

    def connect(self) -> None:
        self.connected = True

    def close(self) -> None:
        self.connected = False

    def measure(self, markers: Sequence[str] | None = None) -> list[Measurement]:
        if not self.connected:
            raise NotConnected("sim instrument is not connected")
        names = list(markers) if markers is not None else list(self.world.markers)
        unknown = [n for n in names if n not in self.world.markers]
        if unknown:
            raise NotSupported(f"no marker {', '.join(map(repr, unknown))} in the simulated world "
                               f"(markers: {', '.join(self.world.markers)})")
        out = []
        now = time.time()
        inst = self.instrument
        for name in names:
            if not self.world.in_range(inst, name):
                raise Unreachable(f"marker {name!r} is out of the instrument's range")
            if self.line_of_sight and not self.world.visible(inst, name):
                continue
            if self.config.full_pose:
                t, sigma, ang = self.world.measure_pose(inst, name)
                from calsvc.core import se3

                q = se3.matrix_to_quat(t[:3, :3])
                pos = (float(t[0, 3]), float(t[1, 3]), float(t[2, 3]))
                quat = (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
                out.append(Measurement(name, pos, sigma, now, quat, ang))
            else:
                p, sigma = self.world.measure(inst, name)
                out.append(Measurement(name, (float(p[0]), float(p[1]), float(p[2])), sigma, now))
        return out

    def status(self) -> InstrumentStatus:
        return InstrumentStatus("ready" if self.connected else "disconnected")
