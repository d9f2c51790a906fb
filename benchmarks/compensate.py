"""Compensation benchmark: ``calsvc compensate`` as a whole process, 10 to 10,000 targets.

A calibrated model is identified once on the simulated IRB120 cell (``calsvc identify --model
geometric``). Targets
are tool points (or full tool poses) the calibrated robot reaches at random joint values inside
its limits, written as a CSV with or without joint seed columns (the true joints + 0.05 rad).
Each row runs ``calsvc compensate`` in a fresh process and reports:

- seconds: wall time of the whole process (start-up, reading, solving, writing), best of 7 after
  one untimed run, the sizes of a kind timed in turn within each repeat (this shared machine runs
  for seconds at a time about 1.4x slower; timed one size after the other, a best of 3 could
  catch the sizes in different spells), with compiled bytecode as an installed package has it (benchmarks/installed.py);
- ratio: seconds / seconds of the 10-target run of the same kind (goal: <= 2 at 10,000);
- CPU s, ratio: the same in CPU time (user + system of the process, best of 7): steadier than
  wall time when the machine is shared;
- converged: fraction of targets the solver reports as reached;
- max err: the largest distance, over converged targets, between the target and where pinocchio's
  forward kinematics of the output ``robot.urdf`` puts the tool for the output joints (an
  independent check of the solver's answer; goal: <= 10 um).

Run: ``python benchmarks/compensate.py [--quick]`` (``--quick``: 10 and 1,000 targets only).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.installed import installed_env, warm  # noqa: E402
from calsvc.cli.main import main  # noqa: E402
from calsvc.core import se3  # noqa: E402
from calsvc.core.observations import Observations  # noqa: E402
from calsvc.io.observations import write_csv  # noqa: E402
from calsvc.sim.cells import preset  # noqa: E402
from calsvc.sim.world import World  # noqa: E402

INSTRUMENT, MARKER = "at960", "smr1"
CALSVC = [sys.executable, "-m", "calsvc.cli.main"]


def identify(d: Path) -> World:
    world = World(preset("irb120", seed=6))
    rng = np.random.default_rng(1)
    lo, hi = world.nominal.lower, world.nominal.upper
    enc, pos = [], []
    for q in lo + (0.15 + 0.7 * rng.random((80, world.nominal.dof))) * (hi - lo):
        world.move_joints(q)
        enc.append(world.encoder_joints())
        pos.append(world.measure(INSTRUMENT, MARKER)[0])
    write_csv(d / "cal.csv", Observations.from_arrays(np.array(enc), np.array(pos), [MARKER], sigma=10e-6))
    xyz = ",".join(str(v) for v in world.nominal_markers[MARKER][:3, 3])
    # The geometric level: robot.urdf is then the whole model, so pinocchio on it is an independent
    # check of the answers (a compliant level would add model.json's joint deflections).
    with contextlib.redirect_stdout(io.StringIO()):
        code = main(["identify", "--robot", "irb120", "--model", "geometric", "--observations", str(d / "cal.csv"),
                     "--marker", f"{MARKER}={xyz}", "--out", str(d / "model"), "--json"])
    assert code == 0
    return world


class Reference:
    """Pinocchio forward kinematics of the calibrated robot.urdf with the identified marker."""

    def __init__(self, model_dir: Path) -> None:
        import pinocchio as pin

        report = json.loads((model_dir / "report.json").read_text())
        self.pin = pin
        self.model = pin.buildModelFromUrdf(str(model_dir / "robot.urdf"))
        self.data = self.model.createData()
        self.fid = self.model.getFrameId(report["tip"])
        m = report["markers"][MARKER]
        self.marker = se3.transform(se3.quat_to_matrix(np.array(m["quaternion"])), np.array(m["xyz"]))

    def tool(self, q: np.ndarray) -> np.ndarray:
        out = []
        for qi in q:
            self.pin.framesForwardKinematics(self.model, self.data, qi)
            out.append(self.data.oMf[self.fid].homogeneous @ self.marker)
        return np.array(out)


def write_targets(path: Path, poses: np.ndarray, seeds: np.ndarray | None, full: bool) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "x", "y", "z", *(["qx", "qy", "qz", "qw"] if full else []),
                    *([f"q{i + 1}" for i in range(seeds.shape[1])] if seeds is not None else [])])
        for i, t in enumerate(poses):
            row = [f"t{i}", *t[:3, 3]]
            if full:
                row += list(se3.matrix_to_quat(t[:3, :3]))
            if seeds is not None:
                row += list(seeds[i])
            w.writerow(row)


def run(d: Path, ref: Reference, q_true: np.ndarray, sizes: list[int], seeded: bool, full: bool
        ) -> list[dict[str, float]]:
    """Every size of one kind, timed interleaved (size by size within each repeat, so that a slow
    spell of the machine falls on all of them), best of REPEATS."""
    env = installed_env(d / "pycache")
    runs = []
    for n in sizes:
        poses = ref.tool(q_true[:n])
        targets, out = d / f"t{n}{seeded}{full}.csv", d / f"o{n}{seeded}{full}.csv"
        write_targets(targets, poses, q_true[:n] + 0.05 if seeded else None, full)
        cmd = [*CALSVC, "compensate", "--model", str(d / "model"), "--targets", str(targets), "--out", str(out),
               "--json"]
        warm(cmd, env)
        runs.append({"cmd": cmd, "out": out, "poses": poses, "seconds": float("inf"), "cpu": float("inf")})
    for _ in range(REPEATS):  # best of a few: the machine may be shared
        for r in runs:
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            started = time.perf_counter()
            proc = subprocess.run(r["cmd"], capture_output=True, text=True, env=env)
            r["seconds"] = min(r["seconds"], time.perf_counter() - started)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            r["cpu"] = min(r["cpu"], after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
            if proc.returncode not in (0, 1):
                raise SystemExit(proc.stderr)
    results = []
    for r in runs:
        rows = list(csv.DictReader(r["out"].read_text().splitlines()))
        q = np.array([[float(row[f"q{i + 1}"]) for i in range(q_true.shape[1])] for row in rows])
        ok = np.array([row["converged"] == "1" for row in rows])
        err = np.linalg.norm(ref.tool(q)[:, :3, 3] - r["poses"][:, :3, 3], axis=1)
        results.append({"seconds": r["seconds"], "cpu": r["cpu"], "converged": float(ok.mean()),
                        "max_err": float(err[ok].max()) if ok.any() else np.nan})
    return results


REPEATS = 7


def main_() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10 and 1,000 targets only")
    args = parser.parse_args()
    sizes = [10, 1000] if args.quick else [10, 1000, 10_000]
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        world = identify(d)
        ref = Reference(d / "model")
        lo, hi = world.nominal.lower, world.nominal.upper
        rng = np.random.default_rng(5)
        q_true = lo + (0.05 + 0.9 * rng.random((max(sizes), world.nominal.dof))) * (hi - lo)
        print(f"{'targets':>8} {'kind':>14} {'seconds':>8} {'ratio':>6} {'CPU s':>6} {'ratio':>6} {'converged':>10} "
              f"{'max err um':>11}")
        for full in (False, True):
            for seeded in (True, False):
                kind = ("pose" if full else "position") + (" seeded" if seeded else "")
                results = run(d, ref, q_true, sizes, seeded, full)
                base = results[0]
                for n, r in zip(sizes, results, strict=True):
                    print(f"{n:>8} {kind:>14} {r['seconds']:>8.2f} {r['seconds'] / base['seconds']:>6.2f} "
                          f"{r['cpu']:>6.2f} {r['cpu'] / base['cpu']:>6.2f} "
                          f"{r['converged']:>10.4f} {r['max_err'] * 1e6:>11.3f}", flush=True)


if __name__ == "__main__":
    main_()
