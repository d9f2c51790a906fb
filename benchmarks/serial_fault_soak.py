"""The serial-fault test under load: N runs in a row with two busy loops on the cores.

tests/test_daemon.py::test_serial_device_fault_pauses_with_the_reason_then_resume_completes used to
fail about 1 run in 10 on a loaded machine (a silent controller during a settle was waited out as
"still moving" for the whole settle timeout). This script runs it ``--runs`` times (default 50)
in fresh pytest processes while ``--busy`` processes (default 2) spin, and prints a table.

    .venv/bin/python benchmarks/serial_fault_soak.py [--runs 50] [--busy 2] [--json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TEST = "tests/test_daemon.py::test_serial_device_fault_pauses_with_the_reason_then_resume_completes"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--busy", type=int, default=2, help="busy-loop processes spinning meanwhile")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    results = []
    try:
        for i in range(args.runs):
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", TEST],
                                  cwd=REPO, capture_output=True, text=True)
            seconds = time.perf_counter() - t0
            last = next((ln for ln in reversed(proc.stdout.splitlines()) if " passed" in ln or " failed" in ln), "")
            if proc.returncode != 0:  # what failed: the assertion lines
                last += " | " + " ".join(ln.strip() for ln in proc.stdout.splitlines() if ln.startswith("E  "))[:600]
            results.append({"run": i + 1, "passed": proc.returncode == 0, "seconds": seconds, "summary": last})
            if not args.json:
                print(f"run {i + 1:3d}: {'pass' if proc.returncode == 0 else 'FAIL'}  {seconds:6.1f} s  {last}",
                      flush=True)
    finally:
        for p in spinners:
            p.kill()
            p.wait()
    passed = sum(r["passed"] for r in results)
    times = sorted(r["seconds"] for r in results)
    summary = {"runs": len(results), "passed": passed, "busy_loops": args.busy,
               "median_seconds": times[len(times) // 2] if times else 0.0, "max_seconds": times[-1] if times else 0.0}
    if args.json:
        print(json.dumps({"summary": summary, "runs": results}, indent=2))
    else:
        print(f"\n{passed}/{len(results)} passed with {args.busy} busy loops; per run median "
              f"{summary['median_seconds']:.1f} s, max {summary['max_seconds']:.1f} s")
    return 0 if passed == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
