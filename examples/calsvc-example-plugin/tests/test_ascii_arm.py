"""The ascii-arm robot plugin: scripted exchanges and calsvc's robot conformance suite (runs without calsvc's tree)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from calsvc_example_plugin.ascii_arm import AsciiArm, AsciiArmConfig, AsciiArmEmulator, frame

from calsvc.errors import DeviceFault, DeviceTimeout, LimitViolation
from calsvc.testing import RobotConformance, expected_protocol


def answer(body: str) -> bytes:
    return (frame(body) + "\n").encode()


HOME = (b"JNT?\n", answer("JNT,0.000000,0.000000,0.000000,0.000000,0.000000,0.000000"))


def arm(transport: Any, **config: Any) -> AsciiArm:
    return AsciiArm(AsciiArmConfig(host="scripted", robot="irb120", timeout=0.05, retries=1, poll_interval=0.0,
                                   **config), connect=transport.connector())


def test_move_then_wait_until_the_controller_is_idle() -> None:
    move = b"MOVJ,10.000000,-20.000000,30.000000,0.000000,45.000000,-90.000000\n"
    script = [HOME, (move, answer("OK")), (b"STAT?\n", answer("STAT,MOVING")), (b"STAT?\n", answer("STAT,IDLE")),
              (b"JNT?\n", answer("JNT,10.000000,-20.000000,30.000000,0.000000,45.000000,-90.000000"))]
    with expected_protocol(arm, script) as robot:
        robot.connect()
        robot.move_joints(np.radians([10, -20, 30, 0, 45, -90]))
        robot.wait_settled(1.0)
        assert np.allclose(np.degrees(robot.read_joints()), [10, -20, 30, 0, 45, -90])


def test_targets_outside_the_limits_are_never_sent() -> None:
    with expected_protocol(arm, [HOME]) as robot:  # nothing scripted after connecting: nothing may be written
        robot.connect()
        for q in ([200, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0], [0, 0, 0, 0, 0, float("nan")]):
            with pytest.raises(LimitViolation):
                robot.move_joints(np.radians(q))


def test_refusals_corruption_and_silence_are_typed() -> None:
    move = b"MOVJ,0.000000,0.000000,0.000000,0.000000,0.000000,0.000000\n"
    bad = answer("JNT,1.000000,0.000000,0.000000,0.000000,0.000000,0.000000").replace(b"JNT,1", b"JNT,7")
    script = [HOME, (move, answer("ERR,2,fault")), (b"JNT?\n", bad), HOME, (b"JNT?\n", None), (b"JNT?\n", None)]
    with expected_protocol(arm, script) as robot:
        robot.connect()
        with pytest.raises(DeviceFault, match="fault"):
            robot.move_joints(np.zeros(6))
        assert np.allclose(robot.read_joints(), 0.0)  # the corrupt answer was asked again, never used
        with pytest.raises(DeviceTimeout):
            robot.read_joints()


class TestAsciiArmConformance(RobotConformance):
    emulator_class = AsciiArmEmulator
    driver_class = AsciiArm
    preset = "irb120"
    emulator_options = {"port": 0}

    def driver_config(self, address: str) -> dict[str, Any]:
        return {"driver": "ascii-arm", "host": address, "robot": "irb120", "timeout": 0.2, "retries": 2}
