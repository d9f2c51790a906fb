"""The ``ur`` emulator: a simulated UR controller serving RTDE, the dashboard server, and the
primary and secondary interfaces on a :class:`~calsvc.sim.world.World`.

Fault knobs (attributes, changeable while running): ``drop_rate`` (probability an RTDE data
package or a robot-state message is not sent), ``corrupt_rate`` (probability an RTDE data package
goes out with a wrong size field, which breaks the stream's framing), ``silent`` (accept
connections, answer nothing), ``delay`` (seconds before every reply), and :meth:`protective_stop`.
"""

from __future__ import annotations

import random
import select
import socket
import threading
import time
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np
from calsvc_protocols.errors import ProtocolError as CodecError
from calsvc_protocols.ur import dashboard, rtde
from calsvc_protocols.ur.modes import JointMode, RobotMode, RuntimeState, SafetyMode, safety_status_bits
from calsvc_protocols.ur.primary import (
    CartesianInfo,
    JointData,
    JointState,
    KinematicsInfo,
    RobotModeData,
    RobotState,
    SubPackage,
    VersionMessage,
)
from calsvc_protocols.ur.rtde_types import OUTPUTS, TYPE_SIZES, VECTOR_TYPES
from calsvc_protocols.ur.urscript import ScriptBuffer

from calsvc.sim.world import World
from calsvc.transport import Connection, TcpServer
from calsvc_ur.controller import EmulatedController, factory_calibration
from calsvc_ur.kinematics import pose_vector

Handler = Callable[[socket.socket, int], None]


def _on_socket(handler: Handler) -> Callable[[Connection], None]:
    return lambda conn: handler(conn.sock, conn.number)


def _default(typ: str) -> Any:
    if typ in VECTOR_TYPES:
        n = TYPE_SIZES[typ] // (8 if typ.endswith("D") else 4)
        return (0.0,) * n if typ.endswith("D") else (0,) * n
    if typ == "BOOL":
        return False
    return 0.0 if typ == "DOUBLE" else 0


class UREmulator:
    name: ClassVar[str] = "ur"
    default_cell: ClassVar[str] = "ensta-ur10e"

    def __init__(
        self,
        world: World,
        host: str = "127.0.0.1",
        rtde_port: int = 30004,
        dashboard_port: int = 29999,
        primary_port: int = 30001,
        secondary_port: int = 30002,
        frequency: float = 500.0,
        state_frequency: float = 10.0,
        powered: bool = False,
        factory_fraction: float = 1.0,
        factory_noise: float = 20e-6,
        drop_rate: float = 0.0,
        corrupt_rate: float = 0.0,
        silent: bool = False,
        delay: float = 0.0,
        version: tuple[int, int, int, int] = (5, 11, 1, 108318),
        model: str = "UR10",
        serial: str = "20235500001",
        seed: int | None = None,
        port: int | None = None,
    ) -> None:
        self.world = world
        self.host = host
        if port is not None:  # the generic emulator option: the address start() returns is RTDE's
            rtde_port = port
        self.requested_ports = {
            "rtde": rtde_port,
            "dashboard": dashboard_port,
            "primary": primary_port,
            "secondary": secondary_port,
        }
        self.frequency, self.state_frequency = frequency, state_frequency
        self.factory_fraction, self.factory_noise = factory_fraction, factory_noise
        self._knobs = threading.Lock()
        self.drop_rate, self.corrupt_rate, self.silent, self.delay = drop_rate, corrupt_rate, silent, delay
        self.version, self.model, self.serial = version, model, serial
        self.seed = world.config.seed if seed is None else seed
        self.random = random.Random(self.seed)
        self.controller = EmulatedController(world, powered=powered)
        self.ports: dict[str, int] = {}
        self._servers: list[TcpServer] = []
        self._stopping = threading.Event()
        self._kinematics: KinematicsInfo | None = None
        self._kin_lock = threading.Lock()
        self._defaults = {name: _default(typ) for name, typ in OUTPUTS.items()}

    # --- lifecycle ----------------------------------------------------------------------------
    def start(self) -> str:
        handlers: dict[str, Handler] = {
            "rtde": self._serve_rtde,
            "dashboard": self._serve_dashboard,
            "primary": self._serve_primary,
            "secondary": self._serve_primary,
        }
        self._stopping.clear()
        servers = [TcpServer(_on_socket(handlers[name]), self.host, port, name=f"ur-emulator-{name}")
                   for name, port in self.requested_ports.items()]
        try:
            for server in servers:  # claim every port, or none
                server.bind()
        except OSError:
            for server in servers:
                server.stop()
            raise
        self._servers = servers
        self.ports = {name: server.port for name, server in zip(self.requested_ports, servers, strict=True)}
        self.controller.start()
        threading.Thread(target=self.kinematics, name="ur-emulator-calibration", daemon=True).start()
        for server in servers:
            server.start()
        return f"{self.host}:{self.ports['rtde']}"

    def stop(self) -> None:
        self._stopping.set()
        for server in self._servers:
            server.stop()
        self.controller.shutdown()

    def reset_connections(self) -> None:
        """Reset every open connection on every port, as a controller reboot does."""
        for server in self._servers:
            server.reset_connections()

    # --- fault knobs --------------------------------------------------------------------------
    @property
    def silent(self) -> bool:
        """Accept connections and requests but send nothing."""
        return self._silent

    @silent.setter
    def silent(self, value: bool) -> None:
        with self._knobs:  # waits for a data package being sent
            self._silent = bool(value)

    def protective_stop(self) -> None:
        """Stop the robot as its safety system would: motion aborted, safety mode PROTECTIVE_STOP."""
        self.controller.protective_stop()

    def _reply(self, conn: socket.socket, data: bytes) -> None:
        if self.silent:
            return
        if self.delay > 0:
            time.sleep(self.delay)
        conn.sendall(data)

    def _drop(self) -> bool:
        return self.drop_rate > 0 and self.random.random() < self.drop_rate

    # --- shared state -------------------------------------------------------------------------
    def kinematics(self) -> KinematicsInfo:
        """The factory calibration this controller reports (computed once, on first use)."""
        with self._kin_lock:
            if self._kinematics is None:
                self._kinematics = factory_calibration(
                    self.world, self.world.config.robot, self.factory_fraction, self.factory_noise, self.seed
                )
            return self._kinematics

    def _state(self) -> tuple[np.ndarray, np.ndarray, RobotMode, SafetyMode, RuntimeState]:
        c = self.controller
        q = self.world.encoder_joints()
        tcp = self.world.controller_tcp()
        return q, tcp, c.robot_mode, c.safety_mode, c.runtime_state

    def _joint_mode(self, mode: RobotMode) -> int:
        if mode == RobotMode.RUNNING:
            return int(JointMode.RUNNING)
        if mode == RobotMode.IDLE:
            return int(JointMode.IDLE)
        return int(JointMode.POWER_OFF)

    def outputs(self, qd: np.ndarray) -> dict[str, Any]:
        """Every RTDE output's current value (the registers and unused I/O stay zero)."""
        q, tcp, mode, safety, runtime = self._state()
        powered = mode in (RobotMode.IDLE, RobotMode.RUNNING)
        pose = pose_vector(tcp)
        qv = tuple(float(x) for x in q)
        qdv = tuple(float(x) for x in qd)
        elbow = self.world.controller.joint_origins(q)[0][2]
        values = dict(self._defaults)
        values.update(
            {
                "timestamp": self.controller.timestamp(),
                "target_q": qv,
                "actual_q": qv,
                "target_qd": qdv,
                "actual_qd": qdv,
                "actual_TCP_pose": pose,
                "target_TCP_pose": pose,
                "robot_mode": int(mode),
                "safety_mode": int(safety),
                "safety_status": int(safety),
                "runtime_state": int(runtime),
                "joint_mode": (self._joint_mode(mode),) * 6,
                "robot_status_bits": (1 if powered else 0) | (2 if runtime == RuntimeState.PLAYING else 0),
                "safety_status_bits": safety_status_bits(safety),
                "speed_scaling": 1.0,
                "target_speed_fraction": 1.0,
                "actual_main_voltage": 48.0,
                "actual_robot_voltage": 48.0 if powered else 0.0,
                "actual_joint_voltage": (48.0 if powered else 0.0,) * 6,
                "joint_temperatures": (30.0,) * 6,
                "tool_temperature": 30.0,
                "actual_execution_time": 0.3,
                "elbow_position": tuple(float(x) for x in elbow),
                "actual_tool_accelerometer": (0.0, 0.0, 9.81),
                "payload": float(self.world.config.payload),
            }
        )
        return values

    # --- RTDE ---------------------------------------------------------------------------------
    def _serve_rtde(self, conn: socket.socket, cid: int) -> None:
        server = rtde.RTDEServer()
        started = False
        period = 1.0 / self.frequency
        due = time.monotonic()
        prev_q: np.ndarray | None = None
        prev_t = 0.0
        while not self._stopping.is_set():
            wait = max(0.0, due - time.monotonic()) if started else 0.1
            readable, _, _ = select.select([conn], [], [], wait)
            if readable:
                data = conn.recv(65536)
                if not data:
                    return
                try:
                    messages = server.receive(data)
                except CodecError as exc:
                    if not self.silent:
                        conn.sendall(rtde.encode(rtde.TextMessage(f"protocol error: {exc}", "RTDE", 1)))
                    return
                for msg in messages:
                    started, period = self._rtde_request(conn, server, msg, started, period)
                    due = time.monotonic()
            if started and time.monotonic() >= due:
                due = max(due + period, time.monotonic() - period)
                now = time.monotonic()
                q = self.world.encoder_joints()
                qd = (
                    (q - prev_q) / (now - prev_t) if prev_q is not None and now > prev_t else np.zeros_like(q)
                )
                prev_q, prev_t = q, now
                # Checked and sent under the knob lock: once `silent = True` has returned, no data
                # package computed before it can still go out (a test's read would get it).
                with self._knobs:
                    if self.silent or self._drop():
                        continue
                    values = self.outputs(qd)
                    for recipe_id in server.output_recipes:
                        packet = server.data_package(recipe_id, values)
                        if self.corrupt_rate > 0 and self.random.random() < self.corrupt_rate:
                            size = int.from_bytes(packet[:2], "big")
                            packet = (size - 1).to_bytes(2, "big") + packet[2:]
                        _, writable, _ = select.select([], [conn], [], 0)
                        if writable:  # a real-time controller never waits for a slow client
                            conn.sendall(packet)

    def _rtde_request(
        self, conn: socket.socket, server: rtde.RTDEServer, msg: rtde.Message, started: bool, period: float
    ) -> tuple[bool, float]:
        if isinstance(msg, rtde.ProtocolVersionRequest):
            self._reply(conn, rtde.encode(rtde.ProtocolVersionReply(msg.version == rtde.PROTOCOL_VERSION)))
        elif isinstance(msg, rtde.ControllerVersionRequest):
            self._reply(conn, rtde.encode(rtde.ControllerVersion(*self.version)))
        elif isinstance(msg, rtde.SetupOutputsRequest):
            self._reply(conn, server.accept_outputs(msg))
            if server.frequencies:
                period = 1.0 / min(self.frequency, max(server.frequencies.values()))
        elif isinstance(msg, rtde.SetupInputsRequest):
            self._reply(conn, server.accept_inputs(msg))
        elif isinstance(msg, rtde.StartRequest):
            ok = bool(server.output_recipes) or bool(server.input_recipes)
            self._reply(conn, rtde.encode(rtde.StartReply(ok)))
            started = ok and bool(server.output_recipes)
        elif isinstance(msg, rtde.PauseRequest):
            self._reply(conn, rtde.encode(rtde.PauseReply(True)))
            started = False
        return started, period

    # --- dashboard ----------------------------------------------------------------------------
    def _serve_dashboard(self, conn: socket.socket, cid: int) -> None:
        lines = dashboard.LineBuffer()
        self._reply(conn, (dashboard.GREETING + "\n").encode())
        while not self._stopping.is_set():
            data = conn.recv(4096)
            if not data:
                return
            try:
                received = lines.feed(data)
            except CodecError:
                self._reply(conn, b"could not understand: line too long or not ASCII\n")
                continue
            for line in received:
                reply = self.dashboard_reply(line)
                self._reply(conn, (reply + "\n").encode())
                if reply == dashboard.ACCEPTED_REPLY["quit"]:
                    return

    def dashboard_reply(self, line: str) -> str:
        c = self.controller
        cmd = dashboard.parse_command(line)
        if cmd is None:
            return dashboard.not_understood(line)
        name = cmd.name
        ok = dashboard.ACCEPTED_REPLY.get(name, "")
        running = c.runtime_state == RuntimeState.PLAYING
        simple: dict[str, Callable[[], str]] = {
            "robotmode": lambda: dashboard.format_robotmode(c.robot_mode),
            "safetystatus": lambda: dashboard.format_safetystatus(c.safety_mode),
            "safetymode": lambda: dashboard.format_safetymode(c.safety_mode),
            "programState": lambda: dashboard.format_program_state(
                "PLAYING" if running else "STOPPED", c.loaded_program
            ),
            "running": lambda: f"Program running: {str(running).lower()}",
            "get robot model": lambda: self.model,
            "get serial number": lambda: self.serial,
            "PolyscopeVersion": lambda: "URSoftware " + ".".join(str(v) for v in self.version),
            "version": lambda: ".".join(str(v) for v in self.version),
            "is in remote control": lambda: "true",
            "get loaded program": lambda: f"Loaded program: {c.loaded_program}",
            "isProgramSaved": lambda: f"true {c.loaded_program}",
        }
        if name in simple:
            return simple[name]()
        if name == "power on":
            return ok if c.power_on() else dashboard.failed(name)
        if name in ("power off", "shutdown"):
            c.power_off()
            return ok
        if name == "brake release":
            return ok if c.brake_release() else dashboard.failed(name)
        if name == "unlock protective stop":
            return ok if c.unlock_protective_stop() else dashboard.failed(name)
        if name in ("stop", "pause"):
            if not running:
                return dashboard.failed(name)
            c.abort()
            return ok
        if name == "play":
            return ok if c.ready() else dashboard.failed(name)
        if name == "load":
            c.loaded_program = cmd.argument
            return f"Loading program: {cmd.argument}"
        return ok

    # --- primary / secondary ------------------------------------------------------------------
    def robot_state(self, qd: np.ndarray) -> RobotState:
        q, tcp, mode, safety, runtime = self._state()
        c = self.controller
        powered = mode in (RobotMode.IDLE, RobotMode.RUNNING)
        mode_data = RobotModeData(
            int(c.timestamp() * 1e6),
            True,
            True,
            powered,
            safety in (SafetyMode.SYSTEM_EMERGENCY_STOP, SafetyMode.ROBOT_EMERGENCY_STOP),
            safety == SafetyMode.PROTECTIVE_STOP,
            runtime == RuntimeState.PLAYING,
            False,
            int(mode),
            0,
            1.0,
            1.0,
            1.0,
        )
        target = c.target_q
        joints = JointData(
            tuple(
                JointState(
                    float(q[i]),
                    float(target[i]),
                    float(qd[i]),
                    0.0,
                    48.0 if powered else 0.0,
                    30.0,
                    30.0,
                    self._joint_mode(mode),
                )
                for i in range(6)
            )
        )
        packages: list[SubPackage] = [mode_data, joints, CartesianInfo(pose_vector(tcp))]
        if self._kinematics is not None:  # still being computed right after start(): sent once known
            packages.append(self._kinematics)
        return RobotState(tuple(packages))

    def _serve_primary(self, conn: socket.socket, cid: int) -> None:
        major, minor, bugfix, build = self.version
        version: bytes | None = VersionMessage(
            int(time.time() * 1e6), -2, "URControl", major, minor, bugfix, build, "01-01-2024, 00:00:00"
        ).encode()
        script = ScriptBuffer()
        first = True
        period = 1.0 / self.state_frequency
        # Read a script that comes straight after connecting before writing anything back: a client
        # that sends and closes at once would otherwise reset the connection over unread bytes.
        due = time.monotonic() + 0.02
        prev_q, prev_t = self.world.encoder_joints(), time.monotonic()
        while not self._stopping.is_set():
            readable, _, _ = select.select([conn], [], [], max(0.0, due - time.monotonic()))
            if readable:
                data = conn.recv(65536)
                if not data:
                    return
                try:
                    statements = script.feed(data)
                except CodecError as exc:
                    self.controller.errors.append(f"script: {exc}")
                    script = ScriptBuffer()
                    continue
                for statement in statements:
                    self.controller.submit(statement, cid, first)
                    first = False
            if time.monotonic() >= due:
                if version is not None:
                    self._reply(conn, version)
                    version = None
                due = max(due + period, time.monotonic() - period)
                now = time.monotonic()
                q = self.world.encoder_joints()
                qd = (q - prev_q) / (now - prev_t) if now > prev_t else np.zeros_like(q)
                prev_q, prev_t = q, now
                if self.silent or self._drop():
                    continue
                state = self.robot_state(qd)
                _, writable, _ = select.select([], [conn], [], 0)
                if writable:
                    if self.delay > 0:
                        time.sleep(self.delay)
                    conn.sendall(state.encode())
