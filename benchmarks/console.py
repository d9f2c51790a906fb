"""Console benchmark: does a console with many open pages slow a campaign down?

A daemon on the abb-s3 + romer serial emulators (zero-time motion) runs the same random campaign
three ways while `calsvc console` (its own process, a zenoh client) serves: no page, N pages that
read their live stream, and N pages that never read it (the console drops a page once its queue is
full; until then the kernel's socket buffers take what it writes). The pages are SSE streams opened
by a third process. ``--repeat`` rounds of the three, interleaved, show the machine's own noise.
Prints per-pose time (the daemon's own figure, Progress.pose_seconds: median and p95), the wall
time per pose, the CPU time the console and the pages used, and what the streams carried.

    .venv/bin/python benchmarks/console.py [--poses 150] [--clients 50] [--repeat 2]
"""

from __future__ import annotations

import argparse
import asyncio
import http.client
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

PASSWORD = "bench-password"


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def sign_in(host: str, port: int) -> str:
    """The session cookie of user 'bench' (the console's sign-in form, as a browser posts it)."""
    conn = http.client.HTTPConnection(host, port, timeout=10)
    conn.request("GET", "/login")
    r = conn.getresponse()
    page = r.read().decode()
    pre = re.search(r"calsvc_signin=([^;]+)", r.getheader("set-cookie") or "").group(1)  # type: ignore[union-attr]
    token = re.search(r'name="csrf" value="([^"]+)"', page).group(1)  # type: ignore[union-attr]
    conn.request("POST", "/login", body=f"csrf={token}&user=bench&password={PASSWORD}&next=/",
                 headers={"content-type": "application/x-www-form-urlencoded", "cookie": f"calsvc_signin={pre}"})
    r = conn.getresponse()
    r.read()
    cookies = r.getheader("set-cookie") or ""
    return re.search(r"calsvc_session=([^;]+)", cookies).group(1)  # type: ignore[union-attr]


async def _pages(host: str, port: int, cookie: str, count: int, read: bool) -> dict[str, int]:
    """COUNT event streams until SIGTERM; a page that does not read lets its socket buffers fill up."""
    import signal

    stats = {"events": 0, "ended": 0}
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)

    async def page() -> None:
        reader, writer = await asyncio.open_connection(host, port)
        writer.write(f"GET /api/events HTTP/1.1\r\nHost: {host}:{port}\r\nCookie: calsvc_session={cookie}\r\n"
                     "Accept: text/event-stream\r\n\r\n".encode())
        await writer.drain()
        try:
            if not read:
                await stop.wait()
                return
            while line := await reader.readline():
                if line.startswith(b"event: "):
                    stats["events"] += 1
            stats["ended"] += 1
        finally:
            writer.close()

    tasks = [asyncio.create_task(page()) for _ in range(count)]
    await stop.wait()
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    return stats


def pages_main(argv: list[str]) -> int:
    """Child process: open COUNT pages until SIGTERM, then print what they received as JSON."""
    host, port, count, read = argv[0], int(argv[1]), int(argv[2]), argv[3] == "read"
    cookie = sign_in(host, port)
    print("ready", flush=True)
    print(json.dumps(asyncio.run(_pages(host, port, cookie, count, read))), flush=True)
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--poses", type=int, default=150)
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--repeat", type=int, default=2, help="rounds of the three runs, interleaved (machine noise)")
    args = parser.parse_args()

    import zenoh

    from calsvc.bus import keys
    from calsvc.bus.messages import CampaignInfo, CampaignStart, Progress
    from calsvc.bus.rpc import call
    from calsvc.campaign.plans import RandomPlan
    from calsvc.config import ZenohConfig, parse_config
    from calsvc.console.users import add_user
    from calsvc.daemon import Daemon
    from calsvc.demo import demo_config, free_port

    state = Path(tempfile.mkdtemp(prefix="calsvc-bench-console-"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    daemon = Daemon(parse_config(demo_config(state, endpoint, seed=1, use_emulators=True), "benchmark")).start()
    session = zenoh.open(ZenohConfig(listen=[], connect=[endpoint]).to_zenoh())
    users = state / "users.txt"
    add_user(users, "bench", "viewer", PASSWORD)
    port = free_port()
    console = subprocess.Popen([sys.executable, "-m", "calsvc.cli.main", "console", "--users", str(users), "--connect",
                                endpoint, "--listen", f"127.0.0.1:{port}", "--log-level", "WARNING"],
                               stderr=subprocess.PIPE, text=True)
    rows: list[tuple[str, int, float, float, float, float, float, str]] = []
    try:
        line = console.stderr.readline() if console.stderr else ""  # "calsvc console on http://..."
        assert "calsvc console on" in line, line
        runs = [("no page", 0, True), (f"{args.clients} pages reading", args.clients, True),
                (f"{args.clients} pages not reading", args.clients, False)] * args.repeat
        for label, count, read in runs:
            pages = None
            if count:
                pages = subprocess.Popen([sys.executable, __file__, "--pages", "127.0.0.1", str(port), str(count),
                                          "read" if read else "stall"], stdout=subprocess.PIPE, text=True)
                assert pages.stdout is not None and pages.stdout.readline().strip() == "ready"
                time.sleep(1.0)  # every stream open
            progress: list[Progress] = []
            finished = threading.Event()

            def on_progress(sample: Any, progress: list[Progress] = progress, finished: threading.Event = finished) -> None:
                msg = Progress.model_validate_json(sample.payload.to_bytes())
                progress.append(msg)
                if msg.status in ("done", "failed", "aborted"):
                    finished.set()

            sub = session.declare_subscriber(keys.key("motta", keys.PROGRESS), on_progress)
            time.sleep(0.3)
            cpu0 = cpu_seconds(console.pid), cpu_seconds(pages.pid) if pages is not None else 0.0
            t0 = time.perf_counter()
            request = CampaignStart(calibration=[RandomPlan(count=args.poses, seed=3)], validation=[], identify=False)
            call(session, keys.key("motta", keys.CAMPAIGN_START), request, CampaignInfo, timeout=60)
            assert finished.wait(300), "the campaign did not finish"
            wall = time.perf_counter() - t0
            cpu = (cpu_seconds(console.pid) - cpu0[0], cpu_seconds(pages.pid) - cpu0[1] if pages is not None else 0.0)
            sub.undeclare()
            pose_s = sorted(p.pose_seconds for p in progress if p.pose is not None and p.pose_seconds > 0)
            seen = ""
            if pages is not None:
                pages.terminate()
                out, _ = pages.communicate(timeout=60)
                got = json.loads(out.strip().splitlines()[-1])
                seen = f"pages got {got['events']} events" + (f", {got['ended']} streams ended" if got["ended"] else "")
            rows.append((label, len(pose_s), statistics.median(pose_s) * 1e3,
                         pose_s[int(0.95 * (len(pose_s) - 1))] * 1e3, wall / args.poses * 1e3, *cpu, seen))
            health = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
            health.request("GET", "/healthz")
            hz = json.loads(health.getresponse().read())
            totals = f"console totals: {hz['delivered']} queued, {hz['dropped']} dropped"
            rows[-1] = (*rows[-1][:7], "; ".join(x for x in (rows[-1][7], totals) if x))
    finally:
        console.terminate()
        console.wait(timeout=20)
        session.close()
        daemon.stop()
    print(f"\ncampaign of {args.poses} random poses on the abb-s3 + romer emulators (zero-time motion), "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}\n")
    print(f"{'pages':<24} {'poses':>5} {'pose median ms':>15} {'pose p95 ms':>12} {'wall/pose ms':>13} "
          f"{'console CPU s':>14} {'pages CPU s':>12}  stream")
    for label, n, med, p95, per, c_cpu, p_cpu, seen in rows:
        print(f"{label:<24} {n:>5} {med:>15.1f} {p95:>12.1f} {per:>13.1f} {c_cpu:>14.2f} {p_cpu:>12.2f}  {seen}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--pages":
        sys.exit(pages_main(sys.argv[2:]))
    sys.exit(main())
