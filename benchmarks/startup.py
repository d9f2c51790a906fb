"""Start-up benchmark: `calsvc --version` and `calsvc CMD --help` against a bare `import numpy`.

Each command runs as a fresh process several times; the best wall time is reported (the machine
may be shared), with its ratio to ``python -c "import numpy"`` (goal: <= 2).

Run: ``python benchmarks/startup.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

COMMANDS = {
    'python -c "import numpy"': [sys.executable, "-c", "import numpy"],
    "calsvc --version": [sys.executable, "-m", "calsvc.cli.main", "--version"],
    "calsvc --help": [sys.executable, "-m", "calsvc.cli.main", "--help"],
    "calsvc identify --help": [sys.executable, "-m", "calsvc.cli.main", "identify", "--help"],
    "calsvc compensate --help": [sys.executable, "-m", "calsvc.cli.main", "compensate", "--help"],
    "calsvc design --help": [sys.executable, "-m", "calsvc.cli.main", "design", "--help"],
    "calsvc robots": [sys.executable, "-m", "calsvc.cli.main", "robots"],
}


def best(cmd: list[str], repeats: int) -> float:
    out = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        out = min(out, time.perf_counter() - t0)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    times = {label: best(cmd, args.repeats) for label, cmd in COMMANDS.items()}
    ref = times['python -c "import numpy"']
    print(f"{'command':28s} {'seconds':>8s} {'x numpy':>8s}")
    for label, seconds in times.items():
        print(f"{label:28s} {seconds:8.3f} {seconds / ref:8.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
