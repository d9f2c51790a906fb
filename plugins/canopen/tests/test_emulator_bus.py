"""Driver <-> emulator over python-can's virtual bus (in-process) and udp_multicast (two processes)."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from typing import Any

import can
import numpy as np
import pytest
from calsvc_canopen import cia406
from calsvc_canopen.driver import JointEncoders
from calsvc_canopen.emulator import CanopenEncoderEmulator
from calsvc_canopen.joint_sensor import JointSensor, merge_joints

from calsvc.errors import DeviceFault, DeviceTimeout, NotSupported, ProtocolError
from calsvc.plugins import Instrument, registry
from calsvc.sim.cells import preset
from calsvc.sim.world import World

CPR = 2**22
HB_MS = 10
CONSUMER_MS = 100


def encoder_config(channel: str, dof: int = 6, **overrides: Any) -> JointEncoders.Config:
    joints = overrides.pop("joints", [{"joint": i, "node_id": i + 1, "counts_per_revolution": CPR}
                                      for i in range(dof)])
    return JointEncoders.Config(interface="virtual", channel=channel, cyclic_timer_ms=10, heartbeat_ms=HB_MS,
                                heartbeat_consumer_ms=CONSUMER_MS, sdo_timeout=0.1, sdo_retries=1,
                                read_timeout=0.3, joints=joints, **overrides)


@pytest.fixture
def world() -> World:
    return World(preset("kr240", seed=3))


@pytest.fixture
def emulator(world: World) -> Iterator[CanopenEncoderEmulator]:
    emu = CanopenEncoderEmulator(world)
    emu.start()
    yield emu
    emu.stop()


@pytest.fixture
def driver(emulator: CanopenEncoderEmulator) -> Iterator[JointEncoders]:
    drv = JointEncoders(encoder_config(emulator.channel))
    drv.connect()
    yield drv
    drv.close()


def random_poses(world: World, n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    lo, hi = world.nominal.lower, world.nominal.upper
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    return [mid + rng.uniform(-0.6, 0.6, lo.size) * half for _ in range(n)]


def test_readings_are_the_true_output_joints_to_the_resolution(world: World, driver: JointEncoders) -> None:
    half_count = math.pi / CPR
    deflection_seen = 0.0
    for q in random_poses(world, 6):
        world.move_joints(q)
        reading = driver.read_joints()
        truth = world.true_joints()
        assert np.max(np.abs(reading - truth)) <= half_count + 1e-12
        deflection_seen = max(deflection_seen, float(np.max(np.abs(reading - world.encoder_joints()))))
    # The kr240 cell has compliance and jitter: the output side differs from the motor encoders.
    assert deflection_seen > 100 * half_count
    assert driver.joint_indices == (0, 1, 2, 3, 4, 5)


def test_sdo_configuration_is_in_the_nodes(emulator: CanopenEncoderEmulator) -> None:
    joints = [{"joint": i, "node_id": i + 1, "counts_per_revolution": 2**16 + 1000 * i} for i in range(6)]
    drv = JointEncoders(encoder_config(emulator.channel, joints=joints, revolutions=64))
    drv.connect()
    try:
        for i, node in enumerate(emulator.nodes.values()):
            od = node.local.sdo
            assert od[0x6001].raw == 2**16 + 1000 * i
            assert od[0x6002].raw == (2**16 + 1000 * i) * 64
            assert od[0x6000].raw == 0x0004
            assert od[0x6200].raw == 10
            assert od[0x1017].raw == HB_MS
            assert od[0x1800][1].raw == 0x180 + node.node_id
            assert od[0x1A00][0].raw == 1 and od[0x1A00][1].raw == 0x60040020
            assert node.local.nmt.state == "OPERATIONAL"
        reading = drv.read_joints()
        truth = emulator.world.true_joints()
        assert np.all(np.abs(reading - truth) <= np.pi / np.array([j["counts_per_revolution"] for j in joints]))
    finally:
        drv.close()
    # close() leaves every node PRE-OPERATIONAL: no PDOs on an unsupervised bus.
    time.sleep(0.05)
    assert all(n.local.nmt.state == "PRE-OPERATIONAL" for n in emulator.nodes.values())


def test_resolution_beyond_the_encoder_is_refused(emulator: CanopenEncoderEmulator) -> None:
    joints = [{"joint": 0, "node_id": 1, "counts_per_revolution": 2**25}]
    drv = JointEncoders(encoder_config(emulator.channel, joints=joints, revolutions=4))
    with pytest.raises(DeviceFault, match=r"node 1 \(joint 0\): 33554432 counts per revolution asked"):
        drv.connect()
    assert drv.status().state == "disconnected"


def test_preset_sign_and_mounting(world: World) -> None:
    # Joint 1's encoder is mounted reversed, a tenth of a turn off the joint's zero.
    emu = CanopenEncoderEmulator(world, joints=[1, 2], node_ids=[11, 12], signs=[-1, 1], mount_offsets=[0.1, 0.0])
    emu.start()
    try:
        world.move_joints(random_poses(world, 1, seed=5)[0])
        joints = [{"joint": 1, "node_id": 11, "counts_per_revolution": CPR, "sign": -1,
                   "zero_offset": 2 * math.pi * 0.1},
                  {"joint": 2, "node_id": 12, "counts_per_revolution": CPR, "preset": 1000}]
        drv = JointEncoders(encoder_config(emu.channel, joints=joints))
        drv.connect()
        try:
            q0 = drv.read_joints()
            truth0 = world.true_joints()
            assert abs(q0[0] - truth0[1]) <= math.pi / CPR + 1e-12
            # The preset makes joint 2 read 1000 counts where it stood at connect time.
            assert q0[1] == pytest.approx(2 * math.pi * 1000 / CPR, abs=1e-15)
            assert emu.nodes[12].local.sdo[0x6004].raw == 1000
            q = truth0.copy()
            q[2] += 0.05
            world.move_joints(q)
            q1 = drv.read_joints()
            moved = world.true_joints()[2] - truth0[2]
            assert abs((q1[1] - q0[1]) - moved) <= 2 * math.pi / CPR + 1e-12
            assert merge_joints(world.encoder_joints(), drv.joint_indices, q1)[1] == q1[0]
        finally:
            drv.close()
    finally:
        emu.stop()


def test_node_loss_mid_sequence_is_a_device_fault_within_the_consumer_time(
        world: World, emulator: CanopenEncoderEmulator, driver: JointEncoders) -> None:
    poses = random_poses(world, 6, seed=1)
    for q in poses[:3]:
        world.move_joints(q)
        driver.read_joints()
    world.move_joints(poses[3])
    emulator.kill_node(4)
    killed = time.monotonic()
    # Whichever supervision sees it first (both limits are 100 ms): the missing heartbeat or the
    # missing position PDOs.
    with pytest.raises(DeviceFault, match=r"node 4 \(joint 3\): (heartbeat lost|no valid TPDO1)") as info:
        while time.monotonic() - killed < 1.0:
            driver.read_joints()
    detected = time.monotonic() - killed
    # Consumer time, plus at most one heartbeat that was already on its way and one poll period.
    assert detected <= (CONSUMER_MS + HB_MS + CONSUMER_MS / 4) / 1e3 + 0.03, detected
    assert "consumer time 100 ms" in str(info.value) or "limit 100 ms" in str(info.value)
    status = driver.status()
    assert status.state == "fault" and "node 4 (joint 3)" in status.message
    # The node powers up again: the supervisor sees its boot-up, reconfigures it, and readings resume.
    emulator.revive_node(4)
    deadline = time.monotonic() + 3.0
    while True:
        try:
            reading = driver.read_joints()
            break
        except (DeviceFault, DeviceTimeout):
            assert time.monotonic() < deadline, "node 4 was not reconfigured after its reboot"
            time.sleep(0.02)
    assert np.max(np.abs(reading - world.true_joints())) <= math.pi / CPR + 1e-12
    assert emulator.nodes[4].local.sdo[0x6001].raw == CPR  # its configuration was written again


def test_a_malformed_pdo_never_becomes_a_joint_value(
        world: World, emulator: CanopenEncoderEmulator, driver: JointEncoders) -> None:
    poses = random_poses(world, 4, seed=2)
    emulator.malformed_pdo(2, count=3)
    for q in poses:
        world.move_joints(q)
        reading = driver.read_joints()
        assert np.max(np.abs(reading - world.true_joints())) <= math.pi / CPR + 1e-12
    assert driver.monitors[2].malformed_pdos == 3
    assert driver.status().extra["malformed_pdos"] == 3.0
    # A node that sends nothing but malformed positions yields a ProtocolError, never a value.
    emulator.malformed_pdo(2, count=10**6)
    time.sleep(0.02)
    world.move_joints(poses[0])
    with pytest.raises(ProtocolError, match=r"node 2 \(joint 1\).*malformed TPDO1 rejected"):
        driver.read_joints()
    emulator.nodes[2].malformed = 0
    time.sleep(0.03)
    assert np.max(np.abs(driver.read_joints() - world.true_joints())) <= math.pi / CPR + 1e-12


def test_garbage_frames_on_the_bus_do_not_stop_the_driver(
        world: World, emulator: CanopenEncoderEmulator, driver: JointEncoders) -> None:
    rng = np.random.default_rng(7)
    noise = can.Bus(interface="virtual", channel=emulator.channel)
    try:
        for _ in range(200):
            node = int(rng.integers(1, 7))
            base = int(rng.choice([cia406.HEARTBEAT_BASE, cia406.EMCY_BASE, cia406.NMT_COB_ID]))
            data = bytes(rng.integers(0, 256, int(rng.integers(0, 9))).astype(np.uint8))
            if base == cia406.EMCY_BASE and len(data) == 8:
                data = data[:7]  # a well-formed EMCY would be a real fault report
            if base == cia406.HEARTBEAT_BASE and len(data) == 1:
                data = data + b"\0"
            if base == cia406.NMT_COB_ID:
                data = data[:1]  # too short to be an NMT command the emulated nodes act on
            noise.send(can.Message(arbitration_id=base + (node if base else 0), data=data, is_extended_id=False))
    finally:
        noise.shutdown()
    world.move_joints(random_poses(world, 1, seed=9)[0])
    assert np.max(np.abs(driver.read_joints() - world.true_joints())) <= math.pi / CPR + 1e-12
    assert driver.status().state == "ready"


def test_emcy_from_a_node_is_a_device_fault(emulator: CanopenEncoderEmulator, driver: JointEncoders) -> None:
    bus = can.Bus(interface="virtual", channel=emulator.channel)
    try:
        bus.send(can.Message(arbitration_id=0x80 + 5, data=cia406.encode_emcy(0x7305, 0x01), is_extended_id=False))
        time.sleep(0.02)
        with pytest.raises(DeviceFault, match=r"node 5 \(joint 4\): EMCY error code 0x7305"):
            driver.read_joints()
        bus.send(can.Message(arbitration_id=0x80 + 5, data=cia406.encode_emcy(0x0000), is_extended_id=False))
        time.sleep(0.02)
        assert driver.read_joints().shape == (6,)
    finally:
        bus.shutdown()


def test_absent_encoders_time_out_at_connect() -> None:
    drv = JointEncoders(encoder_config("calsvc-canopen-nobody", dof=2))
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match=r"node 1 \(joint 0\) did not answer"):
        drv.connect()
    assert time.monotonic() - t0 < 0.6


def test_instrument_surface(driver: JointEncoders) -> None:
    assert isinstance(driver, Instrument)
    assert isinstance(driver, JointSensor)
    with pytest.raises(NotSupported):
        driver.measure()


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="share a node id"):
        encoder_config("x", joints=[{"joint": 0, "node_id": 1}, {"joint": 1, "node_id": 1}])
    with pytest.raises(ValueError, match="must exceed"):
        JointEncoders.Config(channel="x", heartbeat_ms=50, heartbeat_consumer_ms=50, joints=[{"joint": 0, "node_id": 1}])
    with pytest.raises(ValueError, match="UNSIGNED32"):
        JointEncoders.Config(channel="x", revolutions=1024, joints=[{"joint": 0, "node_id": 1,
                                                                     "counts_per_revolution": 2**23}])
    with pytest.raises(ValueError):
        JointEncoders.Config(channel="x", joints=[{"joint": 0, "node_id": 1, "bogus": 1}])


def test_entry_points_are_registered() -> None:
    reg = registry()
    assert reg.get("instrument", "canopen-encoders") is JointEncoders
    assert reg.get("emulator", "canopen-encoders") is CanopenEncoderEmulator
    assert reg.config_model("instrument", "canopen-encoders") is JointEncoders.Config


NETNS_SCRIPT = textwrap.dedent("""
    import subprocess, sys
    import numpy as np
    from calsvc.sim.cells import preset
    from calsvc.sim.world import World
    from calsvc_canopen.bus import BusAddress
    from calsvc_canopen.driver import JointEncoders

    pose = "0.3,-1.2,1.1,0.4,0.5,-0.6"
    serve = subprocess.Popen([sys.executable, "-m", "calsvc_canopen.serve", "--preset", "kr240", "--seed", "4",
                              "--interface", "udp_multicast", "--channel", "239.74.163.77", "--port", "47131",
                              "--pose", pose], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        address = BusAddress.parse(serve.stdout.readline().strip())
        cfg = JointEncoders.Config(interface=address.interface, channel=address.channel, port=address.port,
                                   cyclic_timer_ms=10, heartbeat_ms=20, read_timeout=1.0,
                                   joints=[{"joint": i, "node_id": i + 1} for i in range(6)])
        drv = JointEncoders(cfg)
        drv.connect()
        reading = drv.read_joints()
        drv.close()
        world = World(preset("kr240", seed=4))
        world.move_joints(np.array([float(v) for v in pose.split(",")]))
        print("ERR", float(np.max(np.abs(reading - world.true_joints()))))
    finally:
        serve.stdin.close()
        serve.wait(timeout=10)
""")


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("ip") is None,
                    reason="needs root, unshare and ip for a private network namespace")
def test_udp_multicast_across_processes_in_a_private_netns() -> None:
    # A fresh network namespace has only loopback: the multicast traffic cannot leave this machine.
    setup = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"
    cmd = ["unshare", "--net", "sh", "-c", f'{setup} && exec "$0" -c "$1"', sys.executable, NETNS_SCRIPT]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail("udp_multicast exchange did not finish")
    if out.returncode != 0 and "unshare failed" in out.stderr:
        pytest.skip(f"no network namespaces here: {out.stderr.strip()}")
    assert out.returncode == 0, out.stderr
    err = float(out.stdout.split("ERR")[1])
    assert err <= math.pi / 2**23 + 1e-12  # the driver's default resolution
