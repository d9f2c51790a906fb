"""The real ``ur-rtde`` client (RTDEReceiveInterface) against the emulator.

ur-rtde's Python binding has no port argument (it always dials 30004), so this one test binds
127.0.0.1:30004; the other three ports are ephemeral. The client runs in a subprocess because its
constructor holds the GIL while it waits for the server's replies.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import numpy as np
import rtde_receive  # noqa: F401  (ur-rtde must be installed: this test is not optional)
from calsvc_ur.emulator import UREmulator
from calsvc_ur.kinematics import pose_vector

from calsvc.sim.cells import preset
from calsvc.sim.world import World

CLIENT = """
import json, rtde_receive
r = rtde_receive.RTDEReceiveInterface("127.0.0.1")
out = {"connected": r.isConnected(), "q": r.getActualQ(), "tcp": r.getActualTCPPose(), "mode": r.getRobotMode(),
       "safety": r.getSafetyMode(), "runtime": r.getRuntimeState(), "protective": r.isProtectiveStopped(),
       "timestamp": r.getTimestamp()}
r.disconnect()
print(json.dumps(out))
"""


def test_ur_rtde_receive_interface_reads_the_world() -> None:
    world = World(preset("ensta-ur10e"))
    emu = UREmulator(world, rtde_port=30004, dashboard_port=0, primary_port=0, secondary_port=0, powered=True)
    for attempt in range(50):  # another test run on this machine may hold 30004 for a moment
        try:
            emu.start()
            break
        except OSError:
            if attempt == 49:
                raise
            time.sleep(0.2)
    try:
        target = [0.3, -1.4, 1.1, -1.2, -1.5, 0.7]
        with socket.create_connection(("127.0.0.1", emu.ports["secondary"])) as s:
            s.sendall(f"movej({target}, a=1.2, v=0.5)\n".encode())
            s.shutdown(socket.SHUT_WR)
            s.settimeout(2.0)
            while s.recv(65536):
                pass
        deadline = time.monotonic() + 2.0
        count = world.config.errors.encoder_resolution / 2 + 1e-12  # an encoder reading is the target to half a count
        while not np.allclose(world.encoder_joints(), target, atol=count) and time.monotonic() < deadline:
            time.sleep(0.01)
        done = subprocess.run([sys.executable, "-c", CLIENT], capture_output=True, text=True, timeout=30)
        assert done.returncode == 0, done.stderr
        got = json.loads(done.stdout.strip().splitlines()[-1])
    finally:
        emu.stop()
    assert got["connected"] and got["mode"] == 7 and got["safety"] == 1 and not got["protective"]
    assert np.allclose(got["q"], world.encoder_joints(), atol=1e-12)
    assert np.allclose(got["q"], target, atol=count)
    assert np.allclose(got["tcp"], pose_vector(world.controller_tcp()), atol=1e-12)
    assert got["timestamp"] > 0
