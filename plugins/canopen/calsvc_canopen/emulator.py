"""``canopen-encoders`` emulator: one CiA 406 encoder node per joint of a simulated world.

Each node is a ``canopen.LocalNode`` built from the shipped EDS, so its SDO server, NMT state
machine and heartbeat producer are the library's. What the EDS cannot say is done here: the
position value 0x6004 is the world's true output-side joint angle (``World.true_joints()``: encoder
+ deflection + jitter), quantised to the configured measuring units; presets shift it; TPDO1 goes
out on the cyclic timer 0x6200 while the node is OPERATIONAL, packed from its 0x1A00 mapping.

Fault knobs: :meth:`kill_node` (the node falls silent: no heartbeat, no PDO, no SDO), :meth:`revive_node`
(it boots again, with its configuration reset), :meth:`malformed_pdo` (its next PDOs have the wrong length).
"""

from __future__ import annotations

import math
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import can
import canopen
from canopen.sdo.exceptions import SdoAbortedError

from calsvc.sim.world import World
from calsvc_canopen import cia406
from calsvc_canopen.bus import DEFAULT_UDP_GROUP, DEFAULT_UDP_PORT, BusAddress, open_bus
from calsvc_canopen.driver import EDS_PATH

ABORT_VALUE_RANGE = 0x06090030  # value range of parameter exceeded
ABORT_VALUE_TOO_HIGH = 0x06090031


class EncoderNode:
    """One emulated encoder: a LocalNode plus the position physics of its joint."""

    def __init__(self, node_id: int, joint: int, eds: str, read_angle: Callable[[], float], sign: int = 1,
                 mount_offset: float = 0.0) -> None:
        self.node_id = node_id
        self.read_angle = read_angle
        self.joint = joint
        self.sign = sign
        self.mount_offset = mount_offset  # revolutions between the joint's zero and the encoder's zero
        self.local = canopen.LocalNode(node_id, eds)
        self.local.add_read_callback(self._on_read)
        self.local.add_write_callback(self._on_write)
        self.angle = 0.0
        self.shift = 0  # measuring units added by the preset
        self.alive = True
        self.malformed = 0
        self.next_due = 0.0
        self.sent_pdos = 0

    # --- object dictionary --------------------------------------------------------------------
    def _od(self, index: int, sub: int = 0) -> int:
        raw = self.local.get_data(index, sub)
        return int.from_bytes(raw, "little")

    def scaling(self) -> tuple[int, int]:
        """(measuring units per revolution, total measuring range) now in force."""
        physical = self._od(cia406.SINGLETURN_RESOLUTION)
        revolutions = self._od(cia406.NUMBER_OF_REVOLUTIONS)
        if self._od(cia406.OPERATING_PARAMETERS) & cia406.SCALING_FUNCTION:
            return self._od(cia406.MEASURING_UNITS_PER_REVOLUTION), self._od(cia406.TOTAL_MEASURING_RANGE)
        return physical, min(physical * revolutions, 0xFFFFFFFF)

    def _raw_units(self, units_per_rev: int) -> int:
        return cia406.angle_to_units(self.sign * self.angle + 2 * math.pi * self.mount_offset, units_per_rev)

    def position_value(self) -> int:
        units, total = self.scaling()
        return (self._raw_units(units) + self.shift) % total

    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        if index == cia406.POSITION_VALUE:
            self.angle = self.read_angle()
            return self.position_value()
        return None

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        value = int.from_bytes(data, "little")
        units, total = self.scaling()
        if index == cia406.MEASURING_UNITS_PER_REVOLUTION:
            if not 1 <= value <= self._od(cia406.SINGLETURN_RESOLUTION):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self.shift = round(self.shift * value / units)
        elif index == cia406.TOTAL_MEASURING_RANGE:
            if value < 2:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif index == cia406.PRESET_VALUE:
            if value >= total:
                raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
            self.angle = self.read_angle()
            self.shift = value - self._raw_units(units)

    # --- TPDO1 ----------------------------------------------------------------------------------
    def tpdo1(self) -> tuple[int, bytes] | None:
        """(COB-ID, payload) of TPDO1 now, or None when it is disabled / not OPERATIONAL."""
        if self.local.nmt.state != "OPERATIONAL":
            return None
        cob_id = self._od(cia406.TPDO1_COMMUNICATION, 1)
        if cob_id & cia406.COB_ID_INVALID:
            return None
        payload = b""
        for sub in range(1, self._od(cia406.TPDO1_MAPPING, 0) + 1):
            entry = self._od(cia406.TPDO1_MAPPING, sub)
            index, subindex, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            if index == cia406.POSITION_VALUE:
                payload += cia406.encode_position(self.position_value())[: bits // 8]
            else:
                payload += self.local.get_data(index, subindex)[: bits // 8]
        if self.malformed:
            self.malformed -= 1
            payload = payload[:-1] if len(payload) > 1 else payload + b"\0"
        return cob_id & 0x7FF, payload[:8]

    def period(self) -> float:
        """TPDO1 period in seconds (0: no cyclic transmission)."""
        return self._od(cia406.CYCLIC_TIMER) / 1e3

    def reset(self) -> None:
        """Power-on: every object back to its EDS default, the preset gone."""
        self.local.data_store.clear()
        self.shift = 0


class CanopenEncoderEmulator:
    """CiA 406 encoder nodes for the joints of ``world`` on a virtual or UDP-multicast CAN bus."""

    name: ClassVar[str] = "canopen-encoders"
    default_cell: ClassVar[str] = "motta"

    def __init__(
        self,
        world: World,
        interface: str = "virtual",
        channel: str | None = None,
        port: int = DEFAULT_UDP_PORT,
        node_ids: Sequence[int] | None = None,
        joints: Sequence[int] | None = None,
        signs: Sequence[int] | None = None,
        mount_offsets: Sequence[float] | None = None,
        eds: str | None = None,
        bitrate: int = 500_000,
        bus: can.BusABC | None = None,
    ) -> None:
        """``joints``: the chain indices that carry an encoder (default all); ``node_ids``: their node
        ids (default 1, 2, ...); ``signs`` / ``mount_offsets`` (revolutions): how each is mounted.
        ``channel`` defaults to a fresh virtual channel name, or python-can's multicast group."""
        if interface not in ("virtual", "udp_multicast"):
            raise ValueError("the emulator serves the virtual and udp_multicast buses only")
        self.world = world
        self.interface = interface
        if channel is None:
            fresh = f"calsvc-canopen-{uuid.uuid4().hex[:8]}"
            channel = DEFAULT_UDP_GROUP if interface == "udp_multicast" else fresh
        self.channel = channel
        self.port = port
        self.bitrate = bitrate
        joints = list(range(world.nominal.dof)) if joints is None else list(joints)
        node_ids = list(range(1, len(joints) + 1)) if node_ids is None else list(node_ids)
        signs = [1] * len(joints) if signs is None else list(signs)
        offsets = [0.0] * len(joints) if mount_offsets is None else list(mount_offsets)
        if not (len(joints) == len(node_ids) == len(signs) == len(offsets)):
            raise ValueError("joints, node_ids, signs and mount_offsets must have one entry per encoder")
        self.nodes = {n: EncoderNode(n, j, eds or EDS_PATH, self._angle_of(j), s, o)
                      for n, j, s, o in zip(node_ids, joints, signs, offsets, strict=True)}
        self._given_bus = bus
        self._network: canopen.Network | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()

    @property
    def address(self) -> BusAddress:
        return BusAddress(self.interface, self.channel, self.port)

    def start(self) -> str:
        bus = self._given_bus or open_bus(self.interface, self.channel, self.bitrate, self.port)
        self._network = canopen.Network(bus)
        self._network.NOTIFIER_CYCLE = 0.05
        self._network.connect()
        self._update_angles()
        for node in self.nodes.values():
            self._boot(node)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="canopen-encoders-emulator", daemon=True)
        self._thread.start()
        return str(self.address)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        network, self._network = self._network, None
        if network is None:
            return
        for node in self.nodes.values():
            node.local.nmt.stop_heartbeat()
        network.disconnect()

    # --- fault knobs ------------------------------------------------------------------------------
    def kill_node(self, node_id: int) -> None:
        """The node falls silent: heartbeats, PDOs and SDO answers stop."""
        with self._lock:
            node = self.nodes[node_id]
            if not node.alive:
                return
            node.alive = False
            node.local.nmt.stop_heartbeat()
            if self._network is not None:
                del self._network[node_id]

    def revive_node(self, node_id: int) -> None:
        """The node powers up again: boot-up message, every object back to its default."""
        with self._lock:
            node = self.nodes[node_id]
            if node.alive:
                return
            node.reset()
            node.alive = True
            if self._network is not None:
                self._boot(node)

    def malformed_pdo(self, node_id: int, count: int = 1) -> None:
        """The node's next ``count`` TPDO1 frames have one byte too few (or too many)."""
        with self._lock:
            self.nodes[node_id].malformed += count

    # --- the node loop ----------------------------------------------------------------------------
    def _boot(self, node: EncoderNode) -> None:
        assert self._network is not None
        self._network[node.node_id] = node.local  # associates the LocalNode with the bus
        node.local.nmt.send_command(cia406.NMT_RESET_NODE)  # INITIALISING, sends the boot-up frame
        node.local.nmt.send_command(cia406.NMT_ENTER_PRE_OPERATIONAL)  # starts the 0x1017 heartbeat
        node.next_due = time.monotonic()

    def _angle_of(self, joint: int) -> Callable[[], float]:
        return lambda: float(self.world.true_joints()[joint])

    def _update_angles(self) -> None:
        q = self.world.true_joints()
        for node in self.nodes.values():
            node.angle = float(q[node.joint])

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                due = [n for n in self.nodes.values() if n.alive and n.period() > 0 and n.next_due <= now]
                if due:
                    self._update_angles()
                for node in due:
                    frame = node.tpdo1()
                    node.next_due = max(node.next_due + node.period(), now)
                    if frame is not None and self._network is not None:
                        try:
                            self._network.send_message(*frame)
                            node.sent_pdos += 1
                        except can.CanError:
                            pass  # a full queue drops a frame, as a real bus would
                pending = [n.next_due for n in self.nodes.values() if n.alive and n.period() > 0]
            wait = min(pending) - time.monotonic() if pending else 0.01
            self._stop.wait(min(max(wait, 0.0005), 0.05))
