"""The realistic cell presets: uncalibrated accuracy (vs each paper), model residual after a
calibration, ISO 9283 repeatability of the true tip, and the largest joint deflection.

Per preset and seed: 60 calibration + 40 validation random joint-space poses (tip above 0.1 m),
one marker, measured through the world's physics; calsvc ``calibrate`` on them. "before" is the
nominal model with a best-fit base and marker (how the papers measure the uncalibrated robot),
"after" the identified model's residual on the validation poses. RP: 30 arrivals at one pose from
random other poses (so backlash counts), true tip. The tables in docs/guides/realism.md are this
script's output.

Run: ``python benchmarks/presets.py [--seeds 1 2 3]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calsvc.core.identify import calibrate  # noqa: E402
from calsvc.core.iso9283 import pose_characteristics  # noqa: E402
from calsvc.core.observations import Observations  # noqa: E402
from calsvc.sim.cells import PRESETS, datasheet, preset  # noqa: E402
from calsvc.sim.world import World  # noqa: E402

PAPER_BEFORE_MM = {"motta": "1.5", "ensta-ur10e": "77.7", "ensta-panda": "12.3", "irb120": "n/a in text",
                   "kr240": "~2"}


def _limits(world: World) -> tuple[np.ndarray, np.ndarray]:
    return np.maximum(world.nominal.lower, -np.pi), np.minimum(world.nominal.upper, np.pi)


def before_after(name: str, seed: int, n_cal: int = 60, n_val: int = 40) -> tuple[float, float]:
    world = World(preset(name, seed=seed))
    inst, marker = next(iter(world.instruments)), next(iter(world.markers))
    rng = np.random.default_rng(seed + 10)
    lo, hi = _limits(world)
    q_rows, p_rows, s_rows = [], [], []
    while len(q_rows) < n_cal + n_val:
        q = rng.uniform(lo, hi)
        if world.nominal.fk(q)[2, 3] < 0.1:
            continue
        world.move_joints(q)
        p, s = world.measure(inst, marker)
        q_rows.append(world.encoder_joints())
        p_rows.append(p)
        s_rows.append(s)
    q_all, p_all, s_all = np.array(q_rows), np.array(p_rows), np.array(s_rows)

    def obs(sl: slice) -> Observations:
        n = len(q_all[sl])
        return Observations(np.arange(len(q_all))[sl], q_all[sl], (marker,) * n, p_all[sl], None, s_all[sl])

    res = calibrate(world.nominal, obs(slice(0, n_cal)), obs(slice(n_cal, None)),
                    marker0={marker: world.nominal_markers[marker][:3, 3]})
    st = res.statistics["validation"]
    return st["before"].mean, st["after"].mean


def repeatability(name: str) -> tuple[float, float]:
    world = World(preset(name, seed=1))
    rng = np.random.default_rng(0)
    lo, hi = _limits(world)
    q0 = 0.5 * (lo + hi) + 0.06 * (hi - lo)
    tips = []
    for _ in range(30):
        world.move_joints(rng.uniform(lo, hi) * 0.5 + 0.5 * q0)
        world.move_joints(q0)
        tips.append(world.tip_in_world()[:3, 3])
    deflection = 0.0
    gravity = world._gravity
    for _ in range(200):
        world.move_joints(rng.uniform(lo, hi))
        if gravity is not None:
            torques = gravity.torques(world.true_joints())
            deflection = max(deflection, float(np.max(np.abs(world.config.errors.compliance * torques))))
    pc = pose_characteristics(np.mean(tips, axis=0), np.array(tips))
    return pc.rp, deflection


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    args = parser.parse_args()
    print("| preset | paper before (mm) | before, seeds " + " / ".join(map(str, args.seeds))
          + " (mm) | after (model residual, mm) |")
    print("|---|---|---|---|")
    for name in PRESETS:
        runs = [before_after(name, s) for s in args.seeds]
        print(f"| {name} | {PAPER_BEFORE_MM.get(name, '')} | " + " / ".join(f"{b * 1e3:.3f}" for b, _ in runs)
              + " | " + " / ".join(f"{a * 1e3:.3f}" for _, a in runs) + " |")
    print()
    print("| preset | ISO 9283 RP of the true tip | data sheet | largest joint deflection |")
    print("|---|---|---|---|")
    for name in PRESETS:
        rp, deflection = repeatability(name)
        sheet = datasheet(name)["repeatability"]
        print(f"| {name} | {rp * 1e3:.3f} mm | ±{sheet * 1e3:g} mm | {deflection * 1e3:.3f} mrad |")


if __name__ == "__main__":
    main()
