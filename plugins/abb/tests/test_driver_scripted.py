"""S3Robot against scripted byte exchanges (pymeasure's ``expected_protocol`` shape)."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
from calsvc_abb import S3Robot
from calsvc_protocols import arap
from calsvc_protocols.adlp10 import Frame, Kind, encode_frame

from calsvc.errors import DeviceFault, DeviceTimeout, LimitViolation, NotConnected, ProtocolError, Unreachable
from calsvc.plugins import Pose, RobotDriver
from calsvc.testing import ScriptedSerial

Pairs = list[tuple[bytes | None, bytes | None]]


def ScriptedPort(pairs: Pairs) -> ScriptedSerial:  # noqa: N802
    """A fake serial port (calsvc.testing): each (written, answer) pair expects exactly ``written``
    from the driver, then makes ``answer`` readable; ``written`` None answers without waiting."""
    return ScriptedSerial(pairs)


@contextmanager
def expected_protocol(pairs: Pairs, connect: bool = True, **config: Any) -> Iterator[S3Robot]:
    """Yields a driver on a scripted port; on exit asserts every scripted byte was used."""
    port = ScriptedPort((CONNECT if connect else []) + pairs)
    config.setdefault("ack_timeout", 0.05)
    config.setdefault("reply_timeout", 0.3)
    robot = S3Robot(S3Robot.Config(port="scripted", **config), transport=port)
    if connect:
        robot.connect()
    yield robot
    port.check_consumed()


def data(seq: int, payload: bytes) -> bytes:
    return encode_frame(Frame(Kind.DATA, seq, payload))


def ack(seq: int) -> bytes:
    return encode_frame(Frame(Kind.ACK, seq))


def nak(seq: int) -> bytes:
    return encode_frame(Frame(Kind.NAK, seq))


def request(seq: int, tag: int, req: arap.Request) -> bytes:
    return data(seq, arap.encode_request(tag, req))


def reply(seq: int, tag: int, rep: arap.Reply) -> bytes:
    return data(seq, arap.encode_reply(tag, rep))


# The connect exchange, pinned byte for byte: ENQ 0 (its CRC 0x1000 holds a stuffed DLE) / ACK 0,
# READ_INFO (seq 1, tag 1) / ACK 1 + the info reply.
CONNECT: Pairs = [
    (bytes.fromhex("10020500001010011003"), bytes.fromhex("1002060000e0011003")),
    (bytes.fromhex("100201010201015dac1003"),
     bytes.fromhex("1002060100e1911003") + reply(40, 1, arap.InfoReply(6, "IRB2000"))),
    (ack(40), None),
]


def test_connect_is_pinned_and_satisfies_the_protocol() -> None:
    assert CONNECT[0][0] == encode_frame(Frame(Kind.ENQ, 0))
    assert CONNECT[1][0] == request(1, 1, arap.ReadInfo())
    with expected_protocol([]) as robot:
        assert isinstance(robot, RobotDriver)
        assert robot.info.model == "IRB2000 / S3"


def test_read_joints() -> None:
    counts = (100_000, -250_000, 0, 1, -1, 3_000_000)
    with expected_protocol([
        (request(2, 2, arap.ReadJoints()), ack(2) + reply(41, 2, arap.JointsReply(counts))),
        (ack(41), None),
    ]) as robot:
        q = robot.read_joints()
    assert q == pytest.approx(np.radians(np.array(counts) * 1e-4))


def test_read_tcp_pose() -> None:
    with expected_protocol([
        (request(2, 2, arap.ReadTcp()), ack(2) + reply(41, 2, arap.TcpReply((8000, -1, 12345), (0, 16384, 0, 0)))),
        (ack(41), None),
    ]) as robot:
        pose = robot.read_tcp_pose()
    assert pose.position == pytest.approx((1.0, -0.000125, 1.543125))
    assert pose.quaternion == pytest.approx((1.0, 0.0, 0.0, 0.0))  # (x, y, z, w) from q1=w=0, q2=x=1


def test_move_joints_then_settle() -> None:
    q = np.radians([10.0, -20.0, 15.0, 0.0, 30.0, -45.0])
    counts = tuple(round(v * 10_000) for v in (10.0, -20.0, 15.0, 0.0, 30.0, -45.0))
    moving = arap.StatusReply(arap.State.MOVING, 0)
    idle = arap.StatusReply(arap.State.IDLE, 0)
    with expected_protocol([
        (request(2, 2, arap.MoveJoints(counts)), ack(2) + reply(41, 2, arap.Done(arap.Function.MOVE_JOINTS))),
        (ack(41), None),
        (request(3, 3, arap.ReadStatus()), ack(3) + reply(42, 3, moving)),
        (ack(42), None),
        (request(4, 4, arap.ReadStatus()), ack(4) + reply(43, 4, idle)),
        (ack(43), None),
    ], poll_interval=0.001) as robot:
        robot.move_joints(q)
        robot.wait_settled(1.0)


def test_move_cartesian_and_unreachable_reply() -> None:
    target = Pose((1.0, 0.0, 1.2), (0.0, 1.0, 0.0, 0.0))
    wire = arap.MoveCartesian((8000, 0, 9600), (0, 0, 16384, 0))
    refused = arap.ErrorReply(arap.Function.MOVE_CARTESIAN, arap.ErrorCode.UNREACHABLE)
    with expected_protocol([
        (request(2, 2, wire), ack(2) + reply(41, 2, arap.Done(arap.Function.MOVE_CARTESIAN))),
        (ack(41), None),
        (request(3, 3, wire), ack(3) + reply(42, 3, refused)),
        (ack(42), None),
    ]) as robot:
        robot.move_cartesian(target)
        with pytest.raises(Unreachable, match="UNREACHABLE"):
            robot.move_cartesian(target)


def test_controller_error_replies_are_typed() -> None:
    stop_refused = arap.ErrorReply(arap.Function.STOP, arap.ErrorCode.FAULT)
    with expected_protocol([
        (request(2, 2, arap.Stop()), ack(2) + reply(41, 2, stop_refused)),
        (ack(41), None),
        (request(3, 3, arap.ReadStatus()), ack(3) + reply(42, 3, arap.StatusReply(arap.State.FAULT, 0x0301))),
        (ack(42), None),
    ]) as robot:
        with pytest.raises(DeviceFault):
            robot.stop()
        with pytest.raises(DeviceFault, match="0x0301"):
            robot.wait_settled(1.0)


@pytest.mark.parametrize("damage", ["flipped", "truncated", "wrong_check"])
def test_damaged_reply_is_rejected_and_retransmission_used(damage: str) -> None:
    good = reply(41, 2, arap.JointsReply((1, 2, 3, 4, 5, 6)))
    if damage == "flipped":
        bad = good[:6] + bytes([good[6] ^ 0x20]) + good[7:]
    elif damage == "wrong_check":
        bad = good[:-4] + bytes([good[-4] ^ 0xFF]) + good[-3:]
    else:
        bad = good[: len(good) // 2]
    if damage == "truncated":
        # a truncated frame ends when the controller's retransmission (after its ACK timeout) begins
        pairs: Pairs = [(request(2, 2, arap.ReadJoints()), ack(2) + bad), (None, good), (ack(41), None)]
    else:
        # a complete frame with a bad block check is NAKed at once; the controller repeats it
        # (the NAK names the last frame the driver accepted: 40, the connect reply)
        pairs = [(request(2, 2, arap.ReadJoints()), ack(2) + bad), (nak(40), good), (ack(41), None)]
    with expected_protocol(pairs) as robot:
        q = robot.read_joints()
        assert robot._link.stats.rejected == 1
    assert q == pytest.approx([arap.counts_to_joint(c) for c in (1, 2, 3, 4, 5, 6)])


def test_nak_from_controller_makes_the_driver_retransmit() -> None:
    req = request(2, 2, arap.ReadStatus())
    with expected_protocol([
        (req, nak(1)),
        (req, ack(2) + reply(41, 2, arap.StatusReply(arap.State.IDLE, 0))),
        (ack(41), None),
    ]) as robot:
        assert robot.status().state == "idle"
        assert robot._link.stats.retransmitted == 1


def test_lost_ack_reply_still_accepted_and_duplicate_reply_reacked() -> None:
    req = request(2, 2, arap.ReadStatus())
    idle = reply(41, 2, arap.StatusReply(arap.State.IDLE, 0))
    with expected_protocol([
        (req, idle),  # the ACK of our request was lost, the reply arrives anyway
        (ack(41), idle),  # the controller did not see our ACK and repeats its reply
        # the next exchange reads the duplicate first: ACKed again, not taken as the new reply
        (request(3, 3, arap.ReadStatus()), ack(3) + reply(42, 3, arap.StatusReply(arap.State.MOVING, 0))),
        (ack(41) + ack(42), None),
    ]) as robot:
        assert robot.status().state == "idle"
        assert robot.status().state == "moving"


def test_stale_reply_with_old_tag_is_ignored() -> None:
    with expected_protocol([
        (request(2, 2, arap.ReadStatus()),
         ack(2) + reply(41, 1, arap.StatusReply(arap.State.FAULT, 9)) + reply(42, 2, arap.StatusReply(
             arap.State.STOPPED, 0))),
        (ack(41) + ack(42), None),
    ]) as robot:
        assert robot.status().state == "stopped"


def test_silent_controller_times_out_within_configured_time() -> None:
    req = request(2, 2, arap.ReadJoints())
    with expected_protocol([(req, None)] * 3, ack_timeout=0.1, retries=2) as robot:
        start = time.monotonic()
        with pytest.raises(DeviceTimeout, match="3 transmissions"):
            robot.read_joints()
        elapsed = time.monotonic() - start
    assert 0.3 <= elapsed < 0.6


def test_acked_but_unanswered_request_times_out() -> None:
    with expected_protocol([(request(2, 2, arap.ReadJoints()), ack(2))], reply_timeout=0.2) as robot:
        start = time.monotonic()
        with pytest.raises(DeviceTimeout, match="no ARAP reply"):
            robot.read_joints()
        assert 0.2 <= time.monotonic() - start < 0.5


def test_undecodable_reply_is_a_protocol_error() -> None:
    with expected_protocol([
        (request(2, 2, arap.ReadTcp()), ack(2) + data(41, bytes([0x83, 0x02, 0x00]))),
        (ack(41), None),
    ]) as robot, pytest.raises(ProtocolError):
        robot.read_tcp_pose()


def test_wrong_axis_count_refused_at_connect() -> None:
    port = ScriptedPort([
        CONNECT[0],
        (CONNECT[1][0], ack(1) + reply(40, 1, arap.InfoReply(5, "IRB2000"))),
        (ack(40), None),
    ])
    robot = S3Robot(S3Robot.Config(port="scripted"), transport=port)
    with pytest.raises(ProtocolError, match="5 axes"):
        robot.connect()
    assert port.closed and port.consumed()


@pytest.mark.parametrize(
    "target",
    [
        np.radians([0, 0, 0, 0, 0, 301]),  # joint 6 beyond +300 deg
        np.radians([-180, 0, 0, 0, 0, 0]),  # joint 1 beyond -179 deg
        np.array([0, 0, 0, 0, math.nan, 0]),
        np.zeros(5),
    ],
)
def test_target_outside_limits_is_never_sent(target: np.ndarray) -> None:
    with expected_protocol([]) as robot:
        before = len(robot._given.written)  # type: ignore[union-attr]
        with pytest.raises(LimitViolation):
            robot.move_joints(target)
        assert len(robot._given.written) == before  # type: ignore[union-attr]


def test_target_on_the_limit_is_rounded_inside_it() -> None:
    upper = np.array([j.upper for j in S3Robot(S3Robot.Config()).chain.joints])
    counts = (1_790_000, 1_100_000, 650_000, 2_000_000, 1_200_000, 3_000_000)  # the IRB2000's limits in 1e-4 deg
    with expected_protocol([
        (request(2, 2, arap.MoveJoints(counts)), ack(2) + reply(41, 2, arap.Done(arap.Function.MOVE_JOINTS))),
        (ack(41), None),
    ]) as robot:
        robot.move_joints(upper)
    assert all(arap.counts_to_joint(c) <= u + 1e-12 for c, u in zip(counts, upper, strict=True))


def test_non_finite_cartesian_target_is_never_sent() -> None:
    with expected_protocol([]) as robot:
        before = len(robot._given.written)  # type: ignore[union-attr]
        with pytest.raises(LimitViolation):
            robot.move_cartesian(Pose((math.inf, 0.0, 1.0)))
        with pytest.raises(LimitViolation):
            robot.move_cartesian(Pose((1.0, 0.0, 1.0), (0.0, 0.0, 0.0, 0.0)))
        assert len(robot._given.written) == before  # type: ignore[union-attr]


def test_stale_ack_in_the_line_does_not_settle_the_enq() -> None:
    # The first ENQ is lost; an ACK 0 left over from an earlier session must not be taken for its ACK
    # (the controller would then see READ_INFO 1 as a duplicate of its last frame and never answer).
    port = ScriptedPort([(CONNECT[0][0], None), *CONNECT])
    port.readable += ack(0)
    robot = S3Robot(S3Robot.Config(port="scripted", ack_timeout=0.05), transport=port)
    robot.connect()
    assert port.consumed() and robot.info.model == "IRB2000 / S3"


def test_port_failures_are_typed() -> None:
    with pytest.raises(NotConnected, match="cannot open"):
        S3Robot(S3Robot.Config(port="/dev/does-not-exist")).connect()

    class Unplugged(ScriptedSerial):
        def read(self, size: int = 1) -> bytes:
            raise OSError(5, "Input/output error")

    port = Unplugged(CONNECT)
    robot = S3Robot(S3Robot.Config(port="scripted"), transport=port)
    with pytest.raises(DeviceFault, match="failed"):
        robot.connect()
    assert port.closed


def test_verbs_need_a_connection() -> None:
    robot = S3Robot(S3Robot.Config(port="scripted"), transport=ScriptedPort([]))
    assert robot.status().state == "disconnected"
    with pytest.raises(NotConnected):
        robot.read_joints()
