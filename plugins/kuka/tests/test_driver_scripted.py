"""The driver against scripted byte exchanges (pymeasure's expected_protocol shape)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
from calsvc_kuka.driver import KukaRobot
from calsvc_protocols.kuka import Reply, encode_read, encode_reply, encode_write

from calsvc.errors import DeviceFault, DeviceTimeout, LimitViolation, NotConnected, ProtocolError, Unreachable
from calsvc.testing import ScriptedTransport

AXIS_HOME = "{E6AXIS: A1 0.0, A2 -90.0, A3 90.0, A4 0.0, A5 0.0, A6 0.0, E1 0.0, E2 0.0, E3 0.0, E4 0.0, E5 0.0, E6 0.0}"
Step = tuple[bytes, bytes | None]


def rd(msg_id: int, name: str, value: str, ok: bool = True) -> Step:
    return encode_read(msg_id, name), encode_reply(Reply(msg_id, 0, value, ok))


def wr(msg_id: int, name: str, value: str, ok: bool = True) -> Step:
    return encode_write(msg_id, name, value), encode_reply(Reply(msg_id, 1, value, ok))


@contextmanager
def expected_protocol(script: list[Step], **config: Any) -> Iterator[tuple[KukaRobot, ScriptedTransport]]:
    transport = ScriptedTransport(script)  # one script across the driver's reconnections
    robot = KukaRobot(KukaRobot.Config(**{"retry_delay": 0.0, "poll_interval": 0.0, **config}), transport.connector())
    yield robot, transport
    transport.check_consumed()


CONNECT = [rd(1, "$AXIS_ACT", AXIS_HOME), wr(2, "CALSVC_VEL", "10")]


def test_connect_and_read_joints() -> None:
    with expected_protocol([*CONNECT, rd(3, "$AXIS_ACT", "{E6AXIS: A1 10.5, A2 -45.0, A3 0.0, A4 -0.0, "
                                                  "A5 90.0, A6 -180.0, E1 0.0}")]) as (robot, t):
        robot.connect()
        q = robot.read_joints()
    assert np.allclose(np.degrees(q), [10.5, -45.0, 0.0, 0.0, 90.0, -180.0]) and t.opens == 1


def test_read_tcp_pose_converts_mm_and_zyx_euler() -> None:
    pos = "{E6POS: X 1000.0, Y -250.0, Z 1500.0, A 90.0, B 0.0, C 180.0, S 2, T 0}"
    with expected_protocol([*CONNECT, rd(3, "$POS_ACT", pos)]) as (robot, _):
        robot.connect()
        pose = robot.read_tcp_pose()
    assert np.allclose(pose.position, [1.0, -0.25, 1.5])
    rot = pose.matrix()[:3, :3]  # Rz(90) Rx(180): x -> y, y -> x, z -> -z
    assert np.allclose(rot, [[0, 1, 0], [1, 0, 0], [0, 0, -1]], atol=1e-12)


def test_move_joints_writes_target_then_command_and_waits() -> None:
    target = "{E6AXIS: A1 10.0, A2 -60.0, A3 80.0, A4 20.0, A5 -30.0, A6 40.0, E1 0.0, E2 0.0, E3 0.0, " \
             "E4 0.0, E5 0.0, E6 0.0}"
    script = [
        *CONNECT,
        wr(3, "CALSVC_TARGET_AXIS", target),
        wr(4, "CALSVC_CMD", "1"),
        rd(5, "CALSVC_CMD", "1"),  # not yet taken
        rd(6, "CALSVC_CMD", "0"),
        rd(7, "CALSVC_BUSY", "TRUE"),  # moving
        rd(8, "CALSVC_CMD", "0"),
        rd(9, "CALSVC_BUSY", "FALSE"),
        rd(10, "CALSVC_ERROR", "0"),
        rd(11, "CALSVC_DONE", "TRUE"),
    ]
    with expected_protocol(script) as (robot, _):
        robot.connect()
        robot.move_joints(np.radians([10, -60, 80, 20, -30, 40]))
        robot.wait_settled(5.0)


@pytest.mark.parametrize(
    "q",
    [[0, 0, 0, 0, 0, 0], [190, -90, 90, 0, 0, 0], [0, -90, 90, 0, 126, 0], [0, -90, 90, 0, 0, float("nan")],
     [0, -90, 90, 0, 0]],
)
def test_out_of_limit_targets_are_never_sent(q: list[float]) -> None:
    with expected_protocol(CONNECT) as (robot, _):  # nothing scripted after connecting
        robot.connect()
        with pytest.raises(LimitViolation):
            robot.move_joints(np.radians(q))


def test_cartesian_target_outside_limits_or_reach_never_sent() -> None:
    from calsvc.plugins import Pose

    with expected_protocol([*CONNECT, rd(3, "$AXIS_ACT", AXIS_HOME)]) as (robot, _):
        robot.connect()
        with pytest.raises(Unreachable):
            robot.move_cartesian(Pose((9.0, 0.0, 1.0)))


def test_corrupted_reply_is_rejected_and_retried_on_a_new_connection() -> None:
    good = rd(4, "$AXIS_ACT", AXIS_HOME)
    bad_tail = encode_reply(Reply(3, 0, AXIS_HOME, True))[:-3] + b"\x00\x02\x01"
    with expected_protocol([*CONNECT, (encode_read(3, "$AXIS_ACT"), bad_tail), good]) as (robot, t):
        robot.connect()
        assert np.allclose(np.degrees(robot.read_joints()), [0, -90, 90, 0, 0, 0])
    assert t.opens == 2 and t.closings == 1


def test_reply_with_a_stale_id_or_wrong_mode_is_never_accepted() -> None:
    stale = encode_reply(Reply(2, 0, "{E6AXIS: A1 99.0, A2 -90.0, A3 90.0, A4 0.0, A5 0.0, A6 0.0}", True))
    wrong_mode = encode_reply(Reply(4, 1, AXIS_HOME, True))
    script = [*CONNECT, (encode_read(3, "$AXIS_ACT"), stale), (encode_read(4, "$AXIS_ACT"), wrong_mode),
              rd(5, "$AXIS_ACT", AXIS_HOME)]
    with expected_protocol(script, timeout=0.05) as (robot, t):
        robot.connect()
        assert np.allclose(np.degrees(robot.read_joints()), [0, -90, 90, 0, 0, 0])
    assert t.opens == 3


def test_silent_controller_gives_device_timeout_in_the_configured_time() -> None:
    silent = [(encode_read(i, "$AXIS_ACT"), None) for i in (3, 4, 5)]
    with expected_protocol([*CONNECT, *silent], timeout=0.1, retries=2) as (robot, _):
        robot.connect()
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout):
            robot.read_joints()
        assert time.monotonic() - t0 < 0.6


def test_wrong_literal_type_is_a_protocol_error() -> None:
    pos = "{E6POS: X 1.0, Y 2.0, Z 3.0, A 0.0, B 0.0, C 0.0, S 2, T 0}"
    with expected_protocol([*CONNECT, rd(3, "$AXIS_ACT", pos), rd(4, "CALSVC_BUSY", "1")]) as (robot, _):
        robot.connect()
        with pytest.raises(ProtocolError):
            robot.read_joints()
        with pytest.raises(ProtocolError):
            robot._read_bool("CALSVC_BUSY")


def test_failed_read_is_a_device_fault() -> None:
    with expected_protocol([*CONNECT, rd(3, "$AXIS_ACT", "", ok=False)]) as (robot, _):
        robot.connect()
        with pytest.raises(DeviceFault):
            robot.read_joints()


@pytest.mark.parametrize(("code", "error"), [(1, LimitViolation), (2, Unreachable), (4, DeviceFault),
                                             (5, DeviceFault), (42, DeviceFault)])
def test_mover_error_codes_map_to_typed_errors(code: int, error: type[Exception]) -> None:
    script = [*CONNECT, rd(3, "CALSVC_CMD", "0"), rd(4, "CALSVC_BUSY", "FALSE"), rd(5, "CALSVC_ERROR", str(code))]
    with expected_protocol(script) as (robot, _):
        robot.connect()
        with pytest.raises(error):
            robot.wait_settled(1.0)


def test_mover_not_running_times_out_with_a_hint() -> None:
    with expected_protocol([*CONNECT, rd(3, "CALSVC_CMD", "1")]) as (robot, _):
        robot.connect()
        with pytest.raises(DeviceTimeout, match="calsvc_mover"):
            robot.wait_settled(0.0)


def test_status_and_stop() -> None:
    script = [*CONNECT, rd(3, "CALSVC_CMD", "0"), rd(4, "CALSVC_BUSY", "TRUE"),
              rd(5, "CALSVC_CMD", "0"), rd(6, "CALSVC_BUSY", "FALSE"), rd(7, "CALSVC_ERROR", "4"),
              wr(8, "CALSVC_STOP", "TRUE")]
    with expected_protocol(script) as (robot, _):
        assert robot.status().state == "disconnected"
        with pytest.raises(NotConnected):
            robot.read_joints()
        robot.connect()
        assert robot.status().state == "moving"
        assert robot.status().state == "stopped"
        robot.stop()
