"""S3Robot <-> S3Emulator over a real pty (and over socket:// through a TCP bridge)."""

from __future__ import annotations

import os
import re
import select
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from calsvc_abb import S3Emulator, S3Robot
from calsvc_abb.controller import Controller
from calsvc_protocols import arap

from calsvc.core import se3
from calsvc.errors import DeviceFault, DeviceTimeout, LimitViolation, Unreachable
from calsvc.plugins import Pose, registry
from calsvc.sim.cells import preset
from calsvc.sim.world import World

POSES = np.radians([
    [0, 0, 0, 0, 0, 0],
    [30, 10, -20, 45, 30, -60],
    [-45, -30, 40, -90, -60, 120],
    [90, 60, -50, 180, 100, -250],
])


def fast(**extra: Any) -> dict[str, Any]:
    return {"ack_timeout": 0.05, "retries": 3, "reply_timeout": 0.5, "poll_interval": 0.005, **extra}


@pytest.fixture
def world() -> World:
    return World(preset("motta"))


@pytest.fixture
def emulator(world: World) -> Iterator[S3Emulator]:
    emu = S3Emulator(world, ack_timeout=0.05)
    emu.start()
    yield emu
    emu.stop()


@pytest.fixture
def robot(emulator: S3Emulator) -> Iterator[S3Robot]:
    r = S3Robot(S3Robot.Config(port=emulator.path, **fast()))
    r.connect()
    yield r
    r.close()


def test_entry_points_are_installed(emulator: S3Emulator) -> None:
    reg = registry()
    assert reg.get("emulator", "abb-s3") is S3Emulator
    built = reg.build("robot", {"driver": "abb-s3", "port": emulator.path, **fast()})
    assert isinstance(built, S3Robot)
    built.connect()
    assert built.info.model == "IRB2000 / S3"
    built.close()


def test_start_returns_a_pty_path(emulator: S3Emulator) -> None:
    assert emulator.path.startswith("/dev/") and os.path.exists(emulator.path)
    assert emulator.start() == emulator.path


def test_moves_and_reads_pose_by_pose(robot: S3Robot, world: World) -> None:
    for q in POSES:
        robot.move_joints(q)
        robot.wait_settled(2.0)
        got = robot.read_joints()
        assert np.abs(got - world.encoder_joints()).max() <= arap.counts_to_joint(1)
        assert np.abs(got - q).max() < world.config.errors.encoder_resolution
        tcp = robot.read_tcp_pose()
        truth = world.controller_tcp()
        assert np.abs(np.array(tcp.position) - truth[:3, 3]).max() <= 0.0625e-3 + 1e-12
        counts = np.array(tcp.position) / 0.125e-3
        assert np.allclose(counts, np.round(counts), atol=1e-6)  # a multiple of 0.125 mm
        angle = np.linalg.norm(se3.log3(tcp.matrix()[:3, :3] @ truth[:3, :3].T))
        assert angle < 2.5e-4
    assert robot.status().state == "idle"


def test_cartesian_move_lands_on_target(robot: S3Robot, world: World) -> None:
    robot.move_joints(POSES[1])
    robot.wait_settled(2.0)
    here = robot.read_tcp_pose().matrix()
    target = here.copy()
    target[:3, 3] += [0.08, -0.05, 0.04]
    target[:3, :3] = se3.exp3(np.array([0.0, 0.1, 0.05])) @ here[:3, :3]
    robot.move_cartesian(Pose.from_matrix(target))
    robot.wait_settled(2.0)
    reached = world.controller_tcp()
    # the encoder quantisation (2e-5 rad) of the solved joints is all that separates them
    assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < 0.15e-3
    assert np.linalg.norm(se3.log3(reached[:3, :3] @ target[:3, :3].T)) < 5e-4
    assert bool(world.nominal.within_limits(world.encoder_joints()))


def test_cartesian_out_of_reach_is_refused(robot: S3Robot, world: World) -> None:
    before = world.encoder_joints()
    with pytest.raises(Unreachable):
        robot.move_cartesian(Pose((4.0, 0.0, 1.0)))
    assert np.array_equal(world.encoder_joints(), before)


def test_emulator_refuses_targets_outside_limits(robot: S3Robot, world: World) -> None:
    before = world.encoder_joints()
    beyond = arap.MoveJoints((0, 0, 0, 0, 0, arap.joint_to_counts(np.radians(305))))
    with pytest.raises(LimitViolation, match="JOINT_LIMIT"):
        robot._request(beyond, arap.Done)  # bypasses the driver's own check on purpose
    assert np.array_equal(world.encoder_joints(), before)


def test_targets_on_the_limits_are_accepted(robot: S3Robot, world: World) -> None:
    robot.move_joints(world.nominal.upper)
    robot.move_joints(world.nominal.lower)
    assert np.abs(world.encoder_joints() - world.nominal.lower).max() < world.config.errors.encoder_resolution


def test_status_while_moving_and_stop() -> None:
    world = World(preset("motta", time_scale=0.5))
    with S3Emulator(world, ack_timeout=0.05) as emu:
        robot = S3Robot(S3Robot.Config(port=emu.path, **fast()))
        robot.connect()
        robot.move_joints(np.radians([20, 0, 0, 0, 0, 0]))
        assert robot.status().state == "moving"
        with pytest.raises(DeviceTimeout):
            robot.wait_settled(0.02)
        robot.wait_settled(2.0)
        assert robot.status().state == "idle"
        robot.move_joints(np.radians([-20, 0, 0, 0, 0, 0]))
        robot.stop()
        assert robot.status().state == "stopped"
        assert -np.radians(20) < robot.read_joints()[0] < np.radians(20)
        robot.close()


def test_fault_state(robot: S3Robot, emulator: S3Emulator) -> None:
    emulator.fault = 0x0301
    status = robot.status()
    assert status.state == "fault" and "0x0301" in status.message
    with pytest.raises(DeviceFault, match="FAULT"):
        robot.move_joints(POSES[1])
    emulator.fault = 0
    robot.move_joints(POSES[1])


@pytest.mark.parametrize("knob", ["corrupt_rate", "drop_rate"])
def test_bad_line_is_survived_with_correct_values(world: World, knob: str) -> None:
    # retries enough on both ends that losing one frame 7 times in a row (0.2^7) does not happen
    emulator = S3Emulator(world, ack_timeout=0.05, retries=6, seed=3)
    emulator.start()
    robot = S3Robot(S3Robot.Config(port=emulator.path, **fast(retries=6, reply_timeout=1.0)))
    robot.connect()
    setattr(emulator, knob, 0.2)
    for q in POSES[1:]:
        robot.move_joints(q)
        robot.wait_settled(2.0)
        assert np.abs(robot.read_joints() - world.encoder_joints()).max() <= arap.counts_to_joint(1)
        pos = robot.read_tcp_pose().position
        assert np.abs(np.array(pos) - world.controller_tcp()[:3, 3]).max() <= 0.0625e-3 + 1e-12
    if knob == "corrupt_rate":
        assert emulator.corrupted > 0
        assert robot._link.stats.rejected > 0 and robot._link.stats.naks_sent > 0
    else:
        assert emulator.dropped > 0
    # every request was executed exactly once although frames were lost and repeated
    assert emulator.requests == robot._tag
    robot.close()
    emulator.stop()


def test_silent_emulator_gives_device_timeout_in_time(robot: S3Robot, emulator: S3Emulator) -> None:
    emulator.silent = True
    start = time.monotonic()
    with pytest.raises(DeviceTimeout):
        robot.read_joints()
    elapsed = time.monotonic() - start
    assert 0.2 <= elapsed < 0.2 + 0.3  # (retries + 1) x ack_timeout
    emulator.silent = False
    assert robot.read_joints().shape == (6,)


def test_silent_emulator_at_connect(emulator: S3Emulator) -> None:
    emulator.silent = True
    robot = S3Robot(S3Robot.Config(port=emulator.path, ack_timeout=0.05, retries=1))
    start = time.monotonic()
    with pytest.raises(DeviceTimeout):
        robot.connect()
    assert time.monotonic() - start < 0.4  # ENQ sent twice, 0.05 s each
    assert robot.status().state == "disconnected"


def test_delay(robot: S3Robot, emulator: S3Emulator) -> None:
    emulator.delay = 0.02
    start = time.monotonic()
    robot.read_joints()
    assert time.monotonic() - start >= 0.02
    emulator.delay = 1.0
    with pytest.raises(DeviceTimeout):
        robot.read_joints()


def test_reconnect_resets_the_link(emulator: S3Emulator, world: World) -> None:
    for _ in range(3):
        robot = S3Robot(S3Robot.Config(port=emulator.path, **fast()))
        robot.connect()
        robot.move_joints(POSES[2])
        assert np.abs(robot.read_joints() - POSES[2]).max() < 1e-4
        robot.close()
    assert emulator.requests == 9


def test_stale_bytes_in_the_line_are_harmless(emulator: S3Emulator) -> None:
    from calsvc_protocols.adlp10 import Frame, Kind, encode_frame

    first = S3Robot(S3Robot.Config(port=emulator.path, **fast()))
    first.connect()  # ENQ 0, READ_INFO 1: the controller's last delivered frame is 1
    first.close()
    # left unread from an earlier session: an ACK 0 and a stray reply
    assert emulator.line.write(encode_frame(Frame(Kind.ACK, 0)) + encode_frame(Frame(Kind.DATA, 7, b"\x86\x02\x00\x00\x00")))
    time.sleep(0.05)
    second = S3Robot(S3Robot.Config(port=emulator.path, **fast()))
    second.connect()
    assert second.read_joints().shape == (6,)
    second.close()


def test_controller_answers_bad_telegrams_with_typed_errors(world: World) -> None:
    ctl = Controller(world)
    _, rep = arap.decode_reply(ctl.handle(bytes([0x04, 0x07, 0x02, 0x00])))
    assert rep == arap.ErrorReply(arap.Function.MOVE_JOINTS, arap.ErrorCode.BAD_TELEGRAM)
    _, rep = arap.decode_reply(ctl.handle(bytes([0x55, 0x07])))
    assert rep == arap.ErrorReply(0x55, arap.ErrorCode.UNKNOWN_FUNCTION)
    _, rep = arap.decode_reply(ctl.handle(arap.encode_request(1, arap.MoveJoints((0, 0, 0)))))
    assert rep == arap.ErrorReply(arap.Function.MOVE_JOINTS, arap.ErrorCode.AXIS_COUNT)
    _, rep = arap.decode_reply(ctl.handle(arap.encode_request(1, arap.MoveCartesian((0, 0, 0), (100, 0, 0, 0)))))
    assert rep == arap.ErrorReply(arap.Function.MOVE_CARTESIAN, arap.ErrorCode.BAD_ORIENTATION)


class TcpBridge:
    """Relays one TCP client to the emulator's pty, like a serial device server (ser2net)."""

    def __init__(self, pty_path: str) -> None:
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.fd = os.open(pty_path, os.O_RDWR | os.O_NOCTTY)
        self.done = threading.Event()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        conn, _ = self.server.accept()
        with conn:
            while not self.done.is_set():
                ready, _, _ = select.select([conn, self.fd], [], [], 0.01)
                if conn in ready:
                    data = conn.recv(4096)
                    if not data:
                        break
                    os.write(self.fd, data)
                if self.fd in ready:
                    conn.sendall(os.read(self.fd, 4096))

    def close(self) -> None:
        self.done.set()
        self.server.close()
        os.close(self.fd)


def test_socket_url(emulator: S3Emulator, world: World) -> None:
    import tty

    bridge = TcpBridge(emulator.path)
    tty.setraw(bridge.fd)
    try:
        robot = S3Robot(S3Robot.Config(port=f"socket://127.0.0.1:{bridge.port}", **fast()))
        robot.connect()
        robot.move_joints(POSES[1])
        assert np.abs(robot.read_joints() - POSES[1]).max() < 1e-4
        robot.close()
    finally:
        bridge.close()


def test_docs_example_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    doc = Path(__file__).resolve().parents[3] / "docs" / "plugins" / "abb.md"
    blocks = re.findall(r"```python\n(.*?)```", doc.read_text(), flags=re.S)
    assert blocks, "docs/plugins/abb.md has no python example"
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, Any] = {}
    exec(compile(blocks[0], str(doc), "exec"), namespace)  # the documented example itself
    lines = (tmp_path / "observations.csv").read_text().splitlines()
    assert lines[0] == "pose,q1,q2,q3,q4,q5,q6,marker,x,y,z" and len(lines) == 31
    world = namespace["world"]
    up = namespace["up"]
    assert np.linalg.norm(world.controller_tcp()[:3, 3] - np.array(up.position)) < 0.15e-3


def test_emulator_gone_is_a_typed_error(world: World) -> None:
    emu = S3Emulator(world, ack_timeout=0.05)
    robot = S3Robot(S3Robot.Config(port=emu.start(), **fast()))
    robot.connect()
    emu.stop()
    with pytest.raises((DeviceFault, DeviceTimeout)):
        robot.read_joints()
    robot.close()
