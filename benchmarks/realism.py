"""Model levels and ``auto`` on a simulated world whose errors are not the model's: held-out RMS vs truth.

The world (calsvc.sim, motta preset: IRB2000 with a 30 kg payload) has perturbed link placements
and joint offsets, joint compliance under gravity and payload, reducer cyclic errors at 1x and 2x
per revolution, thermal growth of the links while the arm warms up, an instrument scale error,
repeatability and encoder quantisation; the instrument adds Gaussian noise (``--noise``, default
mocap-like 0.5 mm; the tracker case 10 um). Each size N calibrates on N random poses measured in
that world, fits every model level and ``auto`` (k-fold CV, one-standard-error rule), and FIGAROH's
geometric fit on the same data when it is installed (``pip install -e .[bench]``), then predicts
500 fresh poses measured afterwards; errors are against the noise-free true marker positions.

Columns: held-out RMS (mm) per level; ``auto`` and its level; FIGAROH; ``auto/geo`` = auto over
the best purely geometric level; ``auto s`` = seconds of the whole selection (6 fits + CV).
The last lines time ``calsvc identify`` (default ``--model auto``) as a whole process on the
1000-pose set against FIGAROH's solve on the same data.

Run: ``python benchmarks/realism.py`` (``--quick`` for 20/60/200 poses, one noise level).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calsvc.core.compliance import GravityTorques  # noqa: E402
from calsvc.core.identify import IdentifyOptions  # noqa: E402
from calsvc.core.observations import Observations  # noqa: E402
from calsvc.core.selection import GEOMETRIC_LEVELS, LEVELS, select_model  # noqa: E402
from calsvc.io.observations import write_csv  # noqa: E402
from calsvc.sim.world import World  # noqa: E402
from tests.worlddata import collect, nominal_markers, rms, world_config  # noqa: E402

PAYLOAD = 30.0
ERRORS: dict[str, float] = {
    "translation": 0.35e-3, "rotation": 0.35e-3, "joint_offset": 0.5e-3, "marker_error": 0.5e-3,
    "compliance": 1e-6, "cyclic_1x": 1e-4, "cyclic_2x": 1e-4,
    "thermal_expansion": 11.7e-6, "warmup_kelvin": 3.0, "warmup_time": 1800.0,
    "scale_ppm": 30.0, "repeatability": 1e-5, "encoder_resolution": 2e-5,
}


class _Truth:
    """What FIGAROH's peer asks of a truth: the true positions of the fresh rows."""

    def __init__(self, positions: np.ndarray) -> None:
        self.positions = positions

    def true_positions(self, obs: Observations) -> np.ndarray:
        return self.positions


def run_case(n: int, noise: float, seed: int, peer: Any) -> tuple[dict[str, Any], World, Observations]:
    world = World(world_config("motta", seed=seed, noise=noise, payload=PAYLOAD, **ERRORS))
    world.config.time_scale = 0.0
    cal, _ = collect(world, n, 1000 + seed, margin=0.1)
    fresh, fresh_true = collect(world, 500, 2000 + seed, margin=0.1)
    opts = IdentifyOptions(default_sigma=noise)
    torques = GravityTorques(world.nominal, payload=PAYLOAD)
    t0 = time.perf_counter()
    sel = select_model(world.nominal, cal, marker0=nominal_markers(world), options=opts, torques=torques)
    seconds = time.perf_counter() - t0
    row: dict[str, Any] = {"poses": n, "noise": noise, "auto_level": sel.chosen, "auto_s": seconds}
    for s in sel.scores:
        row[s.level] = rms(s.result.predict(fresh), fresh_true) if s.result is not None else float("nan")
        row[f"{s.level}_p"] = s.parameters
    row["auto"] = row[sel.chosen]
    row["best_geo"] = min(row[lv] for lv in GEOMETRIC_LEVELS if np.isfinite(row[lv]))
    if peer is not None:
        try:
            fig = peer.fit(world.nominal, cal, fresh, _Truth(fresh_true))
            row["figaroh"], row["figaroh_s"] = fig["heldout"], fig["seconds"]
        except Exception as exc:  # a peer failing on some data is a result, not a crash
            row["figaroh"], row["figaroh_s"] = float("nan"), float("nan")
            row["figaroh_error"] = f"{type(exc).__name__}: {exc}"
    return row, world, cal


def whole_process(cal: Observations, noise: float) -> float:
    """Wall time of ``calsvc identify`` (default --model auto) on these observations, as a process."""
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        write_csv(d / "cal.csv", cal)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "calsvc.cli.main", "identify", "--robot", "irb2000",
                        "--observations", str(d / "cal.csv"), "--marker", "tcp=0,0,0.05", "--sigma", str(noise),
                        "--payload", str(PAYLOAD), "--out", str(d / "out"), "--json"],
                       check=True, capture_output=True)
        return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="20, 60 and 200 poses, mocap noise only, no 1000-pose timing")
    ap.add_argument("--no-figaroh", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    peer = None
    if not args.no_figaroh:
        try:
            from benchmarks.peers import figaroh_peer as peer  # type: ignore[no-redef]
        except ImportError as exc:
            print(f"(FIGAROH not available: {exc}; install with pip install -e .[bench])")
    sizes = [20, 60, 200] if args.quick else [20, 35, 60, 200, 1000]
    noises = [0.5e-3] if args.quick else [0.5e-3, 10e-6]
    head = f"{'noise mm':>8s} {'poses':>5s} " + " ".join(f"{lv:>10s}" for lv in LEVELS) + \
        f" {'auto':>8s} {'level':>10s} {'FIGAROH':>8s} {'auto/geo':>8s} {'auto s':>6s}"
    print("held-out RMS against the truth, mm (500 fresh poses)")
    print(head)
    last: tuple[Observations, float, float] | None = None
    for noise in noises:
        for n in sizes:
            row, _, cal = run_case(n, noise, args.seed, peer)
            line = f"{noise * 1e3:8.3f} {n:5d} " + " ".join(f"{row[lv] * 1e3:10.4f}" for lv in LEVELS)
            line += f" {row['auto'] * 1e3:8.4f} {row['auto_level']:>10s}"
            line += f" {row.get('figaroh', float('nan')) * 1e3:8.4f}"
            line += f" {row['auto'] / row['best_geo']:8.2f} {row['auto_s']:6.2f}"
            print(line, flush=True)
            if "figaroh_error" in row:
                print(f"    FIGAROH failed: {row['figaroh_error'][:100]}")
            if n == 1000:
                last = (cal, noise, row.get("figaroh_s", float("nan")))
    if last is not None:
        cal, noise, fig_s = last
        seconds = whole_process(cal, noise)
        print(f"\n`calsvc identify` (--model auto, 6 levels + 5-fold CV) on {cal.n_poses} poses, whole process: "
              f"{seconds:.2f} s; FIGAROH's geometric solve on the same data: {fig_s:.2f} s "
              f"({fig_s / seconds:.1f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
