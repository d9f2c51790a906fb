"""URRobot: scripted byte exchanges (pymeasure style), driver <-> emulator over TCP, fault cases."""

from __future__ import annotations

import math
import socket
import struct
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from calsvc_protocols.ur import primary, rtde
from calsvc_protocols.ur.modes import RobotMode, SafetyMode
from calsvc_ur.driver import URConfig, URRobot
from calsvc_ur.emulator import UREmulator
from calsvc_ur.kinematics import factory_chain, pose_vector, vector_matrix

from calsvc.core.dh import LinkRow, table_fk
from calsvc.errors import DeviceFault, DeviceTimeout, LimitViolation, Unreachable
from calsvc.plugins import Pose, RobotDriver, registry
from calsvc.sim.cells import preset
from calsvc.sim.world import World


# --- the scripted-exchange helper -------------------------------------------------------------
class Scripted:
    """A transport replaying an exact exchange: ("send", b) must be the driver's next write,
    ("recv", b) is what its next blocking read gets. Bytes never wait in a buffer: a non-blocking
    read (timeout 0) finds nothing."""

    def __init__(self, steps: list[tuple[str, bytes]]) -> None:
        self.steps = list(steps)
        self.closed = self.finished = False
        self.lock = threading.Lock()

    def send(self, data: bytes) -> None:
        with self.lock:
            assert self.steps, f"unexpected write {data!r} after the script ended"
            kind, expected = self.steps.pop(0)
            assert kind == "send" and data == expected, f"wrote {data!r}, script expected {kind} {expected!r}"

    def recv(self, timeout: float) -> bytes:
        with self.lock:
            if timeout > 0 and self.steps and self.steps[0][0] == "recv":
                return self.steps.pop(0)[1]
        if timeout == 0:
            return b""
        raise DeviceTimeout("scripted transport: nothing more to read")

    def finish(self) -> None:
        self.finished = True

    def close(self) -> None:
        self.closed = True


class Connector:
    def __init__(self, by_port: dict[int, list[Scripted]]) -> None:
        self.by_port = by_port
        self.opened: list[int] = []

    def __call__(self, host: str, port: int, timeout: float) -> Scripted:
        self.opened.append(port)
        assert self.by_port.get(port), f"unexpected connection to port {port}"
        return self.by_port[port].pop(0)

    def assert_consumed(self) -> None:
        for port, transports in self.by_port.items():
            assert not transports, f"port {port}: {len(transports)} scripted connections never opened"


def assert_done(*transports: Scripted) -> None:
    for t in transports:
        assert not t.steps, f"unconsumed script: {t.steps[:2]}"


RECIPE = b"timestamp,actual_q,actual_qd,target_q,actual_TCP_pose,robot_mode,safety_mode,runtime_state"
TYPES = b"DOUBLE,VECTOR6D,VECTOR6D,VECTOR6D,VECTOR6D,INT32,INT32,UINT32"
HOME = (0.1, -1.2, 1.0, -1.0, -1.5, 0.3)


def frame(kind: str, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", 3 + len(payload), ord(kind)) + payload


def package(
    q: tuple[float, ...] = HOME,
    qd: tuple[float, ...] = (0.0,) * 6,
    mode: int = 7,
    safety: int = 1,
    runtime: int = 1,
    tcp: tuple[float, ...] = (0.5, 0.1, 0.4, 0.0, 3.14, 0.0),
    stamp: float = 1.0,
) -> bytes:
    body = struct.pack(">Bd6d6d6d6diiI", 1, stamp, *q, *qd, *q, *tcp, mode, safety, runtime)
    return frame("U", body)


def rtde_handshake(frequency: float = 125.0) -> list[tuple[str, bytes]]:
    return [
        ("send", bytes.fromhex("0005560002")),
        ("recv", bytes.fromhex("00045601")),
        ("send", b"\x00\x03v"),
        ("recv", frame("v", struct.pack(">4I", 5, 11, 1, 108318))),
        ("send", frame("O", struct.pack(">d", frequency) + RECIPE)),
        ("recv", frame("O", b"\x01" + TYPES)),
        ("send", b"\x00\x03S"),
        ("recv", frame("S", b"\x01")),
    ]


def dashboard_connect(mode: str = "RUNNING") -> list[tuple[str, bytes]]:
    return [
        ("recv", b"Connected: Universal Robots Dashboard Server\n"),
        ("send", b"get robot model\n"),
        ("recv", b"UR10\n"),
        ("send", b"get serial number\n"),
        ("recv", b"20205500123\n"),
        ("send", b"robotmode\n"),
        ("recv", f"Robotmode: {mode}\n".encode()),
    ]


def config(**kw: object) -> URConfig:
    return URConfig.model_validate({"timeout": 0.3, "settle_samples": 2, **kw})


# --- scripted exchanges -----------------------------------------------------------------------
def test_scripted_connect_power_up_move_settle_close() -> None:
    rtde_t = Scripted(
        rtde_handshake()
        + [
            ("recv", package(q=(0.0,) * 6, mode=5)),  # RTDE still shows IDLE after the brake release
        ("recv", package(q=(0.0,) * 6)),  # now RUNNING: power-up done
        ("recv", package(q=(0.0,) * 6)),  # the readiness check before the move
            ("recv", package(q=HOME, qd=(0.2,) * 6, runtime=2)),  # still moving
            ("recv", package(q=HOME, runtime=2)),
            ("recv", package(q=HOME, stamp=2.0)),  # second still sample at the target: settled
            ("send", b"\x00\x03P"),
        ]
    )
    dash = Scripted(
        dashboard_connect("POWER_OFF")
        + [
            ("send", b"power on\n"),
            ("recv", b"Powering on\n"),
            ("send", b"robotmode\n"),
            ("recv", b"Robotmode: IDLE\n"),
            ("send", b"brake release\n"),
            ("recv", b"Brake releasing\n"),
            ("send", b"robotmode\n"),
            ("recv", b"Robotmode: RUNNING\n"),
        ]
    )
    script = Scripted([("send", b"movej([0.1, -1.2, 1.0, -1.0, -1.5, 0.3], a=1.0, v=0.5)\n")])
    conn = Connector({30004: [rtde_t], 29999: [dash], 30002: [script]})
    robot = URRobot(config(), connector=conn)
    robot.connect()
    assert (robot.info.model, robot.info.serial, robot.info.firmware) == (
        "UR10",
        "20205500123",
        "5.11.1.108318",
    )
    robot.move_joints(np.array(HOME))
    robot.wait_settled(2.0)
    robot.close()
    assert_done(rtde_t, dash, script)
    conn.assert_consumed()
    assert script.finished and script.closed and rtde_t.closed


def test_scripted_read_joints_and_tcp_pose() -> None:
    tcp = (0.5, 0.1, 0.4, 0.0, 3.0, 0.1)
    rtde_t = Scripted(
        rtde_handshake() + [("recv", package(q=HOME)), ("recv", package(tcp=tcp)), ("send", b"\x00\x03P")]
    )
    dash = Scripted(dashboard_connect())
    conn = Connector({30004: [rtde_t], 29999: [dash]})
    robot = URRobot(config(), connector=conn)
    robot.connect()
    assert np.array_equal(robot.read_joints(), HOME)
    pose = robot.read_tcp_pose()
    assert np.allclose(pose.matrix(), vector_matrix(tcp), atol=1e-12)
    robot.close()
    assert_done(rtde_t, dash)


def _kinematics_message() -> bytes:
    info = primary.KinematicsInfo(
        (11, 12, 13, 14, 15, 16),
        (1e-3, -2e-3, 3e-3, 0.0, 1e-3, -1e-3),
        (0.0, -0.6129, -0.5713, 0.0002, 0.0, 0.0),
        (0.1809, 0.0, 0.0001, 0.1741, 0.1199, 0.1165),
        (math.pi / 2, 0.001, -0.002, math.pi / 2, -math.pi / 2, 0.0),
    )
    body = struct.pack(
        ">iB6I24dI", 225, 5, *info.checksum, *info.dh_theta, *info.dh_a, *info.dh_d, *info.dh_alpha, 0
    )
    return struct.pack(">iB", 5 + len(body), 16) + body


def test_scripted_factory_calibration_becomes_the_nominal_chain() -> None:
    rtde_t = Scripted(rtde_handshake() + [("send", b"\x00\x03P")])
    dash = Scripted(dashboard_connect())
    version = primary.VersionMessage(0, -2, "URControl", 5, 11, 1, 108318, "x").encode()
    prim = Scripted([("recv", version), ("recv", _kinematics_message())])
    conn = Connector({30004: [rtde_t], 29999: [dash], 30001: [prim]})
    robot = URRobot(config(nominal="factory"), connector=conn)
    robot.connect()
    robot.close()
    assert_done(rtde_t, dash, prim)
    assert robot.factory is not None and robot.factory.checksum == (11, 12, 13, 14, 15, 16)
    f = robot.factory
    rows = [
        LinkRow("dh", a=a, d=d, alpha=al, offset=th)
        for th, a, d, al in zip(f.dh_theta, f.dh_a, f.dh_d, f.dh_alpha, strict=True)
    ]
    for q in np.random.default_rng(1).uniform(-3, 3, (5, 6)):
        assert np.allclose(robot.chain.fk(q), table_fk(rows, q), atol=1e-12)
    assert np.allclose(robot.chain.lower, robot.generic.lower)


def test_scripted_garbled_package_is_never_read_and_the_stream_reconnects() -> None:
    bad = bytearray(package(q=(9.0,) * 6))
    bad[1] -= 1  # wrong size field: the frame no longer matches the recipe
    first = Scripted(rtde_handshake() + [("recv", bytes(bad))])
    second = Scripted(rtde_handshake() + [("recv", package(q=HOME)), ("send", b"\x00\x03P")])
    dash = Scripted(dashboard_connect())
    conn = Connector({30004: [first, second], 29999: [dash]})
    robot = URRobot(config(), connector=conn)
    robot.connect()
    assert np.array_equal(robot.read_joints(), HOME)
    assert robot.rtde.reconnects == 1 and first.closed
    robot.close()
    assert_done(first, second, dash)


def test_scripted_implausible_values_are_rejected() -> None:
    rtde_t = Scripted(
        rtde_handshake()
        + [
            ("recv", package(q=(math.nan,) * 6)),
            ("recv", package(mode=42)),
            ("recv", package(q=HOME)),
            ("send", b"\x00\x03P"),
        ]
    )
    conn = Connector({30004: [rtde_t], 29999: [Scripted(dashboard_connect())]})
    robot = URRobot(config(), connector=conn)
    robot.connect()
    assert np.array_equal(robot.read_joints(), HOME)
    assert robot.rtde.rejected == 2
    robot.close()
    assert_done(rtde_t)


def test_scripted_limits_checked_before_anything_is_sent() -> None:
    rtde_t = Scripted(rtde_handshake() + [("send", b"\x00\x03P")])
    conn = Connector({30004: [rtde_t], 29999: [Scripted(dashboard_connect())]})
    robot = URRobot(config(), connector=conn)
    robot.connect()
    for bad in ([7.0, 0, 0, 0, 0, 0], [0, 0, 0], [0, 0, math.inf, 0, 0, 0]):
        with pytest.raises(LimitViolation):
            robot.move_joints(np.array(bad, dtype=float))
    robot.close()
    assert 30002 not in conn.opened  # no script connection was ever made
    assert_done(rtde_t)


def test_scripted_refused_recipe_names_the_missing_field() -> None:
    rtde_t = Scripted(
        rtde_handshake()[:5]
        + [
            ("recv", frame("O", b"\x00" + TYPES.replace(b"UINT32", b"NOT_FOUND"))),
        ]
    )
    robot = URRobot(config(), connector=Connector({30004: [rtde_t]}))
    with pytest.raises(Exception, match="runtime_state"):
        robot.connect()
    assert rtde_t.closed


# --- driver <-> emulator ----------------------------------------------------------------------
def quantum(world: World) -> float:
    """How far an encoder reading may be from the commanded angle: half a count, plus rounding."""
    return world.config.errors.encoder_resolution / 2 + 1e-12


@pytest.fixture
def cell() -> Iterator[tuple[World, UREmulator, URConfig]]:
    world = World(preset("ensta-ur10e"))
    emu = UREmulator(world, rtde_port=0, dashboard_port=0, primary_port=0, secondary_port=0)
    emu.start()
    emu.kinematics()  # the factory calibration is computed in the background at start: wait for it
    p = emu.ports
    cfg = config(
        rtde_port=p["rtde"],
        dashboard_port=p["dashboard"],
        primary_port=p["primary"],
        script_port=p["secondary"],
        timeout=1.0,
    )
    yield world, emu, cfg
    emu.stop()


POSES = [
    np.array(q)
    for q in (
        [0.1, -1.2, 1.0, -1.0, -1.5, 0.3],
        [-0.6, -1.8, 1.4, -0.5, -1.2, 1.0],
        [1.2, -1.0, 0.6, -1.9, -1.6, -0.4],
    )
]


def test_emulator_pose_by_pose(cell: tuple[World, UREmulator, URConfig]) -> None:
    world, emu, cfg = cell
    robot = URRobot(cfg)
    assert isinstance(robot, RobotDriver)
    assert emu.controller.robot_mode == RobotMode.POWER_OFF
    robot.connect()
    assert emu.controller.robot_mode == RobotMode.RUNNING and robot.status().state == "idle"
    for q in POSES:
        robot.move_joints(q)
        robot.wait_settled(3.0)
        assert np.allclose(robot.read_joints(), world.encoder_joints(), atol=1e-12)  # exactly what the encoders read
        assert np.allclose(world.encoder_joints(), q, atol=quantum(world))  # the target, to an encoder count
        assert np.allclose(robot.read_tcp_pose().matrix(), world.controller_tcp(), atol=1e-9)
    robot.close()
    assert emu.controller.errors == [] and emu.controller.ignored == []


def test_emulator_cartesian_move(cell: tuple[World, UREmulator, URConfig]) -> None:
    world, emu, cfg = cell
    robot = URRobot(cfg)
    robot.connect()
    robot.move_joints(POSES[0])
    robot.wait_settled(3.0)
    goal = robot.read_tcp_pose().matrix()
    goal[:3, 3] += [0.03, -0.02, 0.05]
    robot.move_cartesian(Pose.from_matrix(goal))
    robot.wait_settled(3.0)
    assert np.allclose(world.controller_tcp(), goal, atol=1e-7 + 12 * quantum(world))  # 6 joints, arm < 2 m
    with pytest.raises(Unreachable):
        robot.move_cartesian(Pose((5.0, 0.0, 0.0)))
    robot.close()


def test_emulator_factory_calibration_import(cell: tuple[World, UREmulator, URConfig]) -> None:
    world, emu, cfg = cell
    robot = URRobot(cfg.model_copy(update={"nominal": "factory"}))
    robot.connect()
    robot.close()
    assert robot.factory == emu.kinematics()
    qs = np.random.default_rng(3).uniform(-3, 3, (50, 6))
    truth = world.truth.fk(qs)[:, :3, 3]
    generic_err = np.linalg.norm(robot.generic.fk(qs)[:, :3, 3] - truth, axis=1).mean()
    factory_err = np.linalg.norm(robot.chain.fk(qs)[:, :3, 3] - truth, axis=1).mean()
    assert factory_err < 0.5 * generic_err  # the controller's own table is closer to the truth
    assert np.allclose(robot.chain.fk(qs), factory_chain(emu.kinematics()).fk(qs))


def test_emulator_protective_stop_is_a_fault_then_unlocks(cell: tuple[World, UREmulator, URConfig]) -> None:
    world, emu, cfg = cell
    robot = URRobot(cfg)
    robot.connect()
    robot.move_joints(POSES[1])
    emu.protective_stop()
    time.sleep(0.05)  # RTDE reports it with the next packages
    with pytest.raises(DeviceFault, match="PROTECTIVE_STOP"):
        robot.wait_settled(2.0)
    assert robot.status().state == "fault"
    with pytest.raises(DeviceFault):
        robot.move_joints(POSES[0])
    assert robot.dashboard.request("safetystatus") == "Safetystatus: PROTECTIVE_STOP"
    assert robot.dashboard.request("unlock protective stop") == "Protective stop releasing"
    assert emu.controller.safety_mode == SafetyMode.NORMAL
    robot.move_joints(POSES[0])
    robot.wait_settled(2.0)
    assert np.allclose(robot.read_joints(), POSES[0], atol=quantum(world))
    robot.close()


def test_emulator_silent_gives_device_timeout_in_time(cell: tuple[World, UREmulator, URConfig]) -> None:
    world, emu, cfg = cell
    emu.silent = True
    robot = URRobot(cfg.model_copy(update={"timeout": 0.3}))
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout):
        robot.connect()
    assert time.monotonic() - t0 < 1.0
    emu.silent = False
    robot.connect()
    emu.silent = True
    time.sleep(0.05)  # packages already on the wire are fresh, not a fault: let them arrive
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout):
        robot.read_joints()
    assert time.monotonic() - t0 < 1.0
    robot.close()


def test_emulator_delay_beyond_timeout_never_pairs_a_late_reply(cell: tuple[World, UREmulator, URConfig]) -> None:
    world, emu, cfg = cell
    robot = URRobot(cfg.model_copy(update={"timeout": 0.3}))
    robot.connect()
    emu.delay = 0.5
    with pytest.raises(DeviceTimeout):
        robot.dashboard.request("robotmode")
    emu.delay = 0.1  # slower than usual but within the timeout
    time.sleep(0.5)  # the late "Robotmode" reply has arrived by now
    assert robot.dashboard.request("get serial number") == emu.serial
    assert robot.dashboard.request("robotmode") == "Robotmode: RUNNING"
    robot.close()


def test_emulator_dropped_and_garbled_packages_never_give_a_wrong_value(
    cell: tuple[World, UREmulator, URConfig],
) -> None:
    world, emu, cfg = cell
    robot = URRobot(cfg.model_copy(update={"retries": 20}))
    robot.connect()
    robot.move_joints(POSES[2])
    robot.wait_settled(3.0)
    emu.drop_rate, emu.corrupt_rate = 0.3, 0.25
    for _ in range(60):
        assert np.allclose(robot.read_joints(), world.encoder_joints(), atol=1e-12)
    assert robot.rtde.reconnects > 0
    robot.close()


def test_emulator_rtde_stream_rate_and_raw_urscript_program(cell: tuple[World, UREmulator, URConfig]) -> None:
    world, emu, cfg = cell
    emu.controller.power_on()
    emu.controller.brake_release()
    with socket.create_connection(("127.0.0.1", emu.ports["secondary"])) as s:
        s.sendall(b"def calsvc():\n  movej([0.2, -1.0, 0.8, -1.2, -1.5, 0.0], a=1.2, v=0.3)\nend\n")
        s.shutdown(socket.SHUT_WR)  # half-close, then read until the controller closes: no reset
        s.settimeout(2.0)
        while s.recv(65536):
            pass
    client = rtde.RTDEClient()
    with socket.create_connection(("127.0.0.1", emu.ports["rtde"])) as s:
        s.sendall(client.setup_outputs(["timestamp", "actual_q"], 500.0) + client.start())
        s.settimeout(2.0)
        packages: list[rtde.DataPackage] = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.4:
            packages += [m for m in client.receive(s.recv(65536)) if isinstance(m, rtde.DataPackage)]
    assert len(packages) > 60  # > 150 Hz (a CB3 streams 125 Hz); 500 Hz nominal, fewer on a loaded machine
    stamps = [p.values["timestamp"] for p in packages]
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    assert np.allclose(packages[-1].values["actual_q"], [0.2, -1.0, 0.8, -1.2, -1.5, 0.0], atol=quantum(world))


def test_emulator_dashboard_and_primary_interface(cell: tuple[World, UREmulator, URConfig]) -> None:
    world, emu, cfg = cell
    with socket.create_connection(("127.0.0.1", emu.ports["dashboard"])) as s:
        f = s.makefile("rwb")
        assert f.readline() == b"Connected: Universal Robots Dashboard Server\n"
        for cmd, reply in (
            (b"robotmode", b"Robotmode: POWER_OFF"),
            (b"brake release", b"Failed to execute: brake release"),
            (b"power on", b"Powering on"),
            (b"robotmode", b"Robotmode: IDLE"),
            (b"brake release", b"Brake releasing"),
            (b"programState", b"STOPPED <unnamed>"),
            (b"dance", b"could not understand: 'dance'"),
            (b"quit", b"Disconnected"),
        ):
            f.write(cmd + b"\n")
            f.flush()
            assert f.readline() == reply + b"\n"
    decoder = primary.PrimaryDecoder()
    messages: list[primary.PrimaryMessage] = []
    with socket.create_connection(("127.0.0.1", emu.ports["primary"])) as s:
        s.settimeout(2.0)
        while not any(isinstance(m, primary.RobotState) for m in messages):
            messages += decoder.feed(s.recv(65536))
    assert isinstance(messages[0], primary.VersionMessage) and messages[0].major == 5
    state = next(m for m in messages if isinstance(m, primary.RobotState))
    mode = state.find(primary.RobotModeData)
    cart = state.find(primary.CartesianInfo)
    assert isinstance(mode, primary.RobotModeData) and mode.robot_mode == RobotMode.RUNNING
    assert isinstance(cart, primary.CartesianInfo)
    assert np.allclose(cart.tcp, pose_vector(world.controller_tcp()))
    assert state.find(primary.KinematicsInfo) == emu.kinematics()


def test_entry_points() -> None:
    reg = registry()
    assert reg.get("robot", "ur") is URRobot
    assert reg.get("emulator", "ur") is UREmulator
    robot = reg.build("robot", {"driver": "ur", "host": "10.0.0.5", "nominal": "factory"})
    assert isinstance(robot, URRobot) and robot.config.host == "10.0.0.5"
