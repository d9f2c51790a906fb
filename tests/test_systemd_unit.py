"""The systemd units in deploy/systemd: `systemd-analyze verify` and `security --offline` without a
single warning, the hardening the issue asks for, and MemoryDenyWriteExecute=yes proven harmless by
running the daemon under the same seccomp filter systemd installs for it."""

from __future__ import annotations

import json
import os
import platform
import re
import shutil
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
UNITS = REPO / "deploy" / "systemd"
ANALYZE = shutil.which("systemd-analyze")
SYSTEM_UNITS = Path("/usr/lib/systemd/system")
# Exposure scores (0 = locked down, 10 = unprotected) the units must stay at or below. The daemon
# needs the network, serial devices and the dialout group; the router needs only the network.
MAX_EXPOSURE = {"calsvc.service": 2.0, "calsvc-router.service": 1.5}

needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed (apt-get install systemd)")


def directives(unit: Path) -> dict[str, list[str]]:
    """``Section.Key`` -> every value assigned, in order (systemd allows repeated keys)."""
    out: dict[str, list[str]] = {}
    section = ""
    for raw in unit.read_text().splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.setdefault(f"{section}.{key.strip()}", []).append(value.strip())
    return out


def fake_root(tmp: Path, units: list[Path]) -> Path:
    """A file-system root for `verify --root`: the host's system units, the units under test and
    stand-ins for the executables their ExecStart= names (the test machine has no calsvc in /usr/bin)."""
    root = tmp / "root"
    (root / "etc/systemd/system").mkdir(parents=True)
    (root / "usr/lib/systemd").mkdir(parents=True)
    shutil.copytree(SYSTEM_UNITS, root / "usr/lib/systemd/system", symlinks=True)
    for unit in units:
        shutil.copy(unit, root / "etc/systemd/system" / unit.name)
        for cmd in directives(unit).get("Service.ExecStart", []):
            exe = root / cmd.split()[0].lstrip("-@:+!").lstrip("/")
            exe.parent.mkdir(parents=True, exist_ok=True)
            exe.write_text("#!/bin/sh\nexit 0\n")
            exe.chmod(0o755)
    return root


def analyze(*args: str) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return subprocess.run([ANALYZE, *args], capture_output=True, text=True, timeout=60)


@needs_analyze
@pytest.mark.parametrize("name", sorted(MAX_EXPOSURE))
def test_verify_without_warnings(tmp_path: Path, name: str) -> None:
    root = fake_root(tmp_path, [UNITS / name])
    result = analyze("verify", "--man=no", f"--root={root}", name)
    assert result.returncode == 0 and result.stdout == "" and result.stderr == "", result.stdout + result.stderr


@needs_analyze
def test_verify_would_catch_a_bad_unit(tmp_path: Path) -> None:
    """The check above is meaningful: a typo and a missing binary are reported."""
    bad = tmp_path / "calsvc.service"
    bad.write_text((UNITS / "calsvc.service").read_text().replace("ProtectHome=yes", "ProtectHome=yes\nProtectHoem=yes"))
    root = fake_root(tmp_path, [bad])
    result = analyze("verify", "--man=no", f"--root={root}", "calsvc.service")
    assert "Unknown key" in result.stderr and "ProtectHoem" in result.stderr
    (root / "usr/bin/calsvc").unlink()
    result = analyze("verify", "--man=no", f"--root={root}", "calsvc.service")
    assert result.returncode != 0 and "not executable" in result.stderr


@needs_analyze
@pytest.mark.parametrize("name", sorted(MAX_EXPOSURE))
def test_security_exposure(name: str) -> None:
    limit = MAX_EXPOSURE[name]
    result = analyze("security", "--offline=yes", f"--threshold={round(limit * 10)}", str(UNITS / name))
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stderr == "", result.stderr
    m = re.search(rf"Overall exposure level for {re.escape(name)}: (\d+\.\d+) (\w+)", result.stdout)
    assert m is not None, result.stdout
    assert float(m.group(1)) <= limit and m.group(2) == "OK", m.group(0)
    # The pieces that matter most are all green.
    for check in ("NoNewPrivileges=", "MemoryDenyWriteExecute=", "RestrictSUIDSGID=", "ProtectKernelModules=",
                  "CapabilityBoundingSet=~CAP_SYS_ADMIN", "SystemCallArchitectures=", "UMask=",
                  "RestrictNamespaces=~user", "RestrictAddressFamilies=~AF_PACKET", "ProtectSystem="):
        line = next((ln for ln in result.stdout.splitlines() if check in ln), "")
        assert line.lstrip().startswith("✓"), f"{name}: {check}: {line!r}"


def test_daemon_unit_hardening() -> None:
    d = directives(UNITS / "calsvc.service")
    want = {
        "Service.Type": ["notify"], "Service.NotifyAccess": ["main"], "Service.Restart": ["on-failure"],
        "Service.ExecStart": ["/usr/bin/calsvc serve --config /etc/calsvc/calsvc.toml"],
        "Service.DynamicUser": ["yes"], "Service.StateDirectory": ["calsvc"], "Service.RuntimeDirectory": ["calsvc"],
        "Service.ConfigurationDirectory": ["calsvc"], "Service.ProtectSystem": ["strict"],
        "Service.PrivateTmp": ["yes"], "Service.NoNewPrivileges": ["yes"], "Service.ProtectHome": ["yes"],
        "Service.ProtectKernelTunables": ["yes"], "Service.ProtectKernelModules": ["yes"],
        "Service.ProtectKernelLogs": ["yes"], "Service.ProtectControlGroups": ["yes"], "Service.ProtectClock": ["yes"],
        "Service.ProtectHostname": ["yes"], "Service.RestrictNamespaces": ["yes"], "Service.LockPersonality": ["yes"],
        "Service.MemoryDenyWriteExecute": ["yes"], "Service.RestrictRealtime": ["yes"],
        "Service.RestrictSUIDSGID": ["yes"], "Service.CapabilityBoundingSet": [""], "Service.AmbientCapabilities": [""],
        "Service.SystemCallArchitectures": ["native"], "Service.SupplementaryGroups": ["dialout"],
        "Service.UMask": ["0077"], "Service.DevicePolicy": ["closed"],
        "Service.DeviceAllow": ["char-ttyS rw", "char-ttyUSB rw", "char-ttyACM rw", "/dev/ptmx rw", "char-pts rw"],
        # Loopback only unless a drop-in allows the mesh and device subnets; local-only with credentials.
        "Service.IPAddressDeny": ["any"], "Service.IPAddressAllow": ["localhost"],
        "Service.LoadCredential": ["credentials.txt:/etc/calsvc/secrets/credentials.txt"],
    }
    for key, values in want.items():
        assert d.get(key) == values, f"{key}: {d.get(key)}"
    assert d["Service.SystemCallFilter"][0] == "@system-service"
    assert set(d["Service.RestrictAddressFamilies"][0].split()) == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK",
                                                                    "AF_CAN"}
    watchdog = float(d["Service.WatchdogSec"][0].removesuffix("s"))
    restart = float(d["Service.RestartSec"][0].removesuffix("s"))
    assert 10 <= watchdog <= 120 and 1 <= restart <= 30
    assert int(d["Unit.StartLimitBurst"][0]) >= 3 and int(d["Unit.StartLimitIntervalSec"][0]) >= 60
    assert d["Install.WantedBy"] == ["multi-user.target"]


# --- the unit's seccomp sandbox, reproduced: the daemon must run a whole campaign inside it ----------
# systemd turns three of the unit's settings into seccomp filters (src/shared/seccomp-util.c), and the
# wrapper below installs equivalent ones (x86-64) before it execs the real daemon:
# - MemoryDenyWriteExecute=yes: mmap with PROT_WRITE|PROT_EXEC, mprotect/pkey_mprotect adding
#   PROT_EXEC and shmat with SHM_EXEC fail with EPERM;
# - RestrictAddressFamilies=: socket() of any other family fails with EAFNOSUPPORT;
# - SystemCallFilter=@system-service ~@privileged, SystemCallErrorNumber=EPERM: every other system call
#   fails with EPERM, and calls newer than the filter's table with ENOSYS (so libc falls back).
# The allowed calls come from `systemd-analyze syscall-filter`, their numbers from <asm/unistd_64.h>.
SANDBOX_WRAPPER = r'''
import ctypes, errno, json, mmap, os, socket, struct, sys
spec = json.loads(os.environ.pop("CALSVC_TEST_SECCOMP"))
LD, JEQ, JGT, JSET, AND, RET = 0x20, 0x15, 0x25, 0x45, 0x54, 0x06
ALLOW = 0x7FFF0000
def ERR(e): return 0x00050000 | e
ARCH_X86_64, PROT_WRITE, PROT_EXEC, SHM_EXEC = 0xC000003E, 2, 4, 0o100000
NR, ARCH, ARG0, ARG2 = 0, 4, 16, 32  # offsets in seccomp_data (low 32 bits of the arguments)
p = [(LD, 0, 0, ARCH), (JEQ, 1, 0, ARCH_X86_64), (RET, 0, 0, ERR(errno.EPERM)), (LD, 0, 0, NR)]
p += [(JEQ, 0, 5, 9), (LD, 0, 0, ARG2), (AND, 0, 0, PROT_WRITE | PROT_EXEC),                  # mmap
      (JEQ, 0, 1, PROT_WRITE | PROT_EXEC), (RET, 0, 0, ERR(errno.EPERM)), (RET, 0, 0, ALLOW)]
p += [(JEQ, 1, 0, 10), (JEQ, 0, 4, 329), (LD, 0, 0, ARG2),                                     # mprotect
      (JSET, 0, 1, PROT_EXEC), (RET, 0, 0, ERR(errno.EPERM)), (RET, 0, 0, ALLOW)]
p += [(JEQ, 0, 4, 30), (LD, 0, 0, ARG2), (JSET, 0, 1, SHM_EXEC),                               # shmat
      (RET, 0, 0, ERR(errno.EPERM)), (RET, 0, 0, ALLOW)]
families = spec["families"]
p += [(JEQ, 0, 2 * len(families) + 2, 41), (LD, 0, 0, ARG0)]                                    # socket
for fam in families:
    p += [(JEQ, 0, 1, fam), (RET, 0, 0, ALLOW)]
p += [(RET, 0, 0, ERR(errno.EAFNOSUPPORT))]
if spec["syscalls"]:
    p += [(JGT, 0, 1, spec["max_nr"]), (RET, 0, 0, ERR(errno.ENOSYS))]
    for nr in spec["syscalls"]:
        p += [(JEQ, 0, 1, nr), (RET, 0, 0, ALLOW)]
    p += [(RET, 0, 0, ERR(errno.EPERM))]
else:
    p += [(RET, 0, 0, ALLOW)]
buf = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *ins) for ins in p))
class Prog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_void_p)]
libc = ctypes.CDLL(None, use_errno=True)
libc.prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_void_p, ctypes.c_ulong, ctypes.c_ulong]
fprog = Prog(len(p), ctypes.addressof(buf))
if libc.prctl(38, 1, None, 0, 0) != 0 or libc.prctl(22, 2, ctypes.addressof(fprog), 0, 0) != 0:
    sys.exit(77)  # PR_SET_NO_NEW_PRIVS / PR_SET_SECCOMP refused: this kernel or sandbox has no seccomp
# The filters are active: each forbidden thing fails, and the ordinary ones still work.
try:
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
    sys.exit("a W+X mapping was allowed")
except PermissionError:
    pass
mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE).close()
try:
    socket.socket(socket.AF_PACKET, socket.SOCK_RAW)
    sys.exit("an AF_PACKET socket was allowed")
except OSError as exc:
    assert exc.errno == errno.EAFNOSUPPORT, exc
if spec["syscalls"]:
    try:
        os.chroot("/")  # @privileged
        sys.exit("chroot was allowed")
    except PermissionError:
        pass
os.execv(sys.executable, [sys.executable] + sys.argv[1:])
'''

FAMILIES = {"AF_UNIX": 1, "AF_INET": 2, "AF_INET6": 10, "AF_NETLINK": 16, "AF_CAN": 29}
UNISTD = Path("/usr/include/x86_64-linux-gnu/asm/unistd_64.h")


def syscall_group(name: str, seen: set[str] | None = None) -> set[str]:
    """The system calls of a systemd syscall group, nested groups expanded."""
    seen = set() if seen is None else seen
    out = analyze("syscall-filter", name).stdout.splitlines()
    calls: set[str] = set()
    for line in out[1:]:
        item = line.strip()
        if not item or item.startswith("#"):
            continue
        if item.startswith("@"):
            if item not in seen:
                seen.add(item)
                calls |= syscall_group(item, seen)
        else:
            calls.add(item)
    return calls


def sandbox_spec(unit: dict[str, list[str]]) -> dict[str, Any]:
    families = sorted(FAMILIES[f] for f in unit["Service.RestrictAddressFamilies"][0].split())
    if ANALYZE is None or not UNISTD.exists():
        return {"families": families, "syscalls": [], "max_nr": 0}
    numbers = {m.group(1): int(m.group(2))
               for m in re.finditer(r"#define __NR_(\w+) (\d+)", UNISTD.read_text())}
    allowed: set[str] = set()
    for value in unit["Service.SystemCallFilter"]:
        deny = value.startswith("~")
        group: set[str] = set()
        for item in value.lstrip("~").split():
            group |= syscall_group(item) if item.startswith("@") else {item}
        allowed = allowed - group if deny else allowed | group
    return {"families": families, "syscalls": sorted(numbers[c] for c in allowed if c in numbers),
            "max_nr": max(numbers.values())}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.skipif(platform.machine() != "x86_64" or sys.platform != "linux",
                    reason="the seccomp filters here are written for x86-64 Linux")
def test_daemon_runs_in_the_units_seccomp_sandbox(tmp_path: Path) -> None:
    import zenoh

    from calsvc.bus import keys
    from calsvc.bus.messages import CampaignInfo, CampaignRef, CampaignStart, CellState
    from calsvc.bus.rpc import call
    from calsvc.campaign.plans import RandomPlan
    from calsvc.config import ZenohConfig

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = tmp_path / "calsvc.toml"
    config.write_text(f'''[service]
state_dir = "{tmp_path / 'state'}"
[service.zenoh]
listen = ["{endpoint}"]
[cells.mdwe]
robot = {{ driver = "sim", world = "mdwe" }}
instruments = [{{ driver = "sim", world = "mdwe", instrument = "romer" }}]
model = {{ robot = "irb2000" }}
markers = {{ tcp = [0.0, 0.0, 0.05] }}
[cells.mdwe.sim]
preset = "motta"
seed = 3
[cells.serial]
robot = {{ driver = "abb-s3", port = "${{emulator:abb-s3}}" }}
instruments = [{{ driver = "romer", port = "${{emulator:romer}}" }}]
model = {{ robot = "irb2000" }}
markers = {{ tcp = [0.0, 0.0, 0.05] }}
measure = {{ repeats = 1 }}
[cells.serial.sim]
preset = "motta"
seed = 4
[cells.serial.sim.emulators]
"abb-s3" = {{}}
romer = {{}}
''')
    name = f"calsvc-sandbox-{uuid.uuid4().hex}"
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind("\0" + name)
    notify.settimeout(60)
    spec = sandbox_spec(directives(UNITS / "calsvc.service"))
    env = dict(os.environ, NOTIFY_SOCKET="@" + name, CALSVC_TEST_SECCOMP=json.dumps(spec))
    proc = subprocess.Popen([sys.executable, "-c", SANDBOX_WRAPPER, "-m", "calsvc.cli.main", "serve", "--config",
                             str(config), "--log-level", "WARNING"], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    session = None
    try:
        got = b""
        ready_by = time.monotonic() + 60
        while not got.startswith(b"READY=1"):
            assert time.monotonic() < ready_by, "no READY=1 within 60 s"
            try:
                notify.settimeout(0.2)
                got = notify.recv(4096)
            except TimeoutError:
                if proc.poll() == 77:
                    pytest.skip("seccomp filters are not available here")
                assert proc.poll() is None, proc.stderr.read() if proc.stderr else proc.returncode
        notify.settimeout(60)
        session = zenoh.open(ZenohConfig(listen=[], connect=[endpoint]).to_zenoh())
        state = call(session, keys.key("mdwe", keys.STATUS), None, CellState, timeout=10)
        assert state.state == "idle"
        # numpy, scipy (identification) and pinocchio (kinematics) all run under the filter.
        start = CampaignStart(calibration=[RandomPlan(count=25, seed=1)], validation=[RandomPlan(count=5, seed=2)])
        info = call(session, keys.key("mdwe", keys.CAMPAIGN_START), start, CampaignInfo, timeout=30)
        deadline = time.monotonic() + 60
        while info.status not in ("done", "failed", "aborted"):
            assert time.monotonic() < deadline, info
            time.sleep(0.1)
            info = call(session, keys.key("mdwe", keys.CAMPAIGN_STATUS), CampaignRef(campaign=info.id), CampaignInfo)
        assert info.status == "done" and info.statistics is not None, info.reason
        # pyserial on pseudo-terminals (the serial emulators): termios, ioctls, select.
        serial = call(session, keys.key("serial", keys.STATUS), None, CellState, timeout=10)
        assert serial.state == "idle" and [d.state for d in serial.devices] == ["connected", "connected"], serial
        start = CampaignStart(calibration=[RandomPlan(count=4, seed=3)], validation=[], identify=False)
        info = call(session, keys.key("serial", keys.CAMPAIGN_START), start, CampaignInfo, timeout=30)
        while info.status not in ("done", "failed", "aborted", "paused"):
            assert time.monotonic() < deadline, info
            time.sleep(0.1)
            info = call(session, keys.key("serial", keys.CAMPAIGN_STATUS), CampaignRef(campaign=info.id), CampaignInfo)
        assert info.status == "done" and info.measured == 4, info
        proc.terminate()
        assert proc.wait(30) == 0
        rest = []
        notify.settimeout(1)
        try:
            while True:
                rest.append(notify.recv(4096))
        except TimeoutError:
            pass
        assert any(d.startswith(b"STOPPING=1") for d in rest), rest
    finally:
        if session is not None:
            session.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        notify.close()
        stderr = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    assert "Traceback" not in stderr and "Operation not permitted" not in stderr, stderr
