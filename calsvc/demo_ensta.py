"""``calsvc demo --cell ensta-ur10e | ensta-panda``: the ENSTA slides' experiment, emulated end to end.

A UR10e (the ``ur`` emulator: RTDE, dashboard, URScript, primary interface) or a Franka Panda (the
``sim`` robot driver) carries a measurement body of seven reflective spheres m1..m7; an OptiTrack
system (the ``optitrack`` NatNet emulator, 0.1 mm 1 sigma per frame = the slides' +-0.2 mm) films it.
An in-process daemon runs the cell; a client over zenoh starts a campaign of random reachable poses
(as many as the slides measured), fresh random validation poses, watches it, and prints the slides'
result table next to ours.

Line of sight: the emulator hides a sphere the robot's links cover, the driver (``on_missing =
"skip"``) leaves it out, so an occluded marker is simply missing from that pose's observations.

``full_pose``: the rigid body (solved by the cameras from the spheres; its frame is sphere m1's)
is measured instead, position and orientation, and identification runs on full poses.

The geometric floor: in simulation the world's truth is known, so the demo also fits the world's
own geometric parameterisation (started at the truth, every placement parameter free) to the same
calibration data and evaluates it on the same validation measurements. That is the best any
geometric calibrator can do on these measurements. The cell also has what no geometric model
holds (reducer cyclic errors, compliance, warm-up, the camera's volume distortion): the geometric
truth itself is off the measurements by those, and the floor fit cannot remove them either.

The headline is measured, as in the slides: after identification the robot is moved to fresh
configurations' targets with the compensated model and the cameras measure where it went
(``verified``).
"""

from __future__ import annotations

import io
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calsvc.core import se3
from calsvc.core.errormodel import ErrorModel
from calsvc.core.identify import IdentifyOptions
from calsvc.core.observations import Observations
from calsvc.core.stats import error_stats, position_errors
from calsvc.demo import VERIFY_TARGETS, DemoError, comparison, free_port, uniform


@dataclass(frozen=True)
class SlideFigures:
    """One result table of the ENSTA slides (Pascal, robot_arm_calibration, 2023)."""

    robot: str
    parameters: int
    configurations: int
    initial_mm: float
    final_mm: float
    improvement: float


SLIDES = {
    "ensta-ur10e": SlideFigures("UR10e", 45, 90, 77.7, 2.0, 97.4),
    "ensta-panda": SlideFigures("F.E. Panda", 49, 98, 12.3, 1.7, 86.0),
}
CELLS = tuple(SLIDES)
MODELS = {"ensta-ur10e": "ur10e", "ensta-panda": "panda"}
BODY = "m1"
"""Full-pose mode: the rigid body is named after the sphere whose frame it is (see the emulator)."""
FRAMES = 10
"""Camera frames the OptiTrack driver averages into one measurement."""
ENVELOPE = {"min": (-1.6, -1.6, 0.1), "max": (1.6, 1.6, 1.8)}
"""Tip and spheres stay above the table (10 cm) and inside the camera volume."""


def nominal_markers(cell: str) -> dict[str, tuple[float, float, float]]:
    """The measurement body's drawing: each sphere's nominal offset in the flange frame (m)."""
    from calsvc.sim.cells import PRESETS

    return {m: tuple(spec["xyz"]) for m, spec in PRESETS[cell]["markers"].items()}


def ensta_config(cell: str, state_dir: Path, endpoint: str, seed: int, full_pose: bool = False,
                 repeats: int = 1, rate: float = 240.0) -> dict[str, Any]:
    """The daemon configuration of one ENSTA cell on its emulators (ports chosen free now)."""
    if cell not in SLIDES:
        raise DemoError(f"no ENSTA cell {cell!r} (cells: {', '.join(CELLS)})")
    markers = nominal_markers(cell)
    camera: dict[str, Any] = {"port": 0, "rate": rate}
    instrument: dict[str, Any] = {"driver": "optitrack", "server": "${emulator:optitrack}", "on_missing": "skip",
                                  "frames": FRAMES, "max_invalid_frames": 12}
    if full_pose:
        # Motive solves the body from any three spheres; the marker set is one body pose per pose.
        camera |= {"rigid_body": BODY, "body_marker": BODY, "min_tracked": 3}
        instrument["rigid_bodies"] = [BODY]
        markers = {BODY: markers[BODY]}
    emulators: dict[str, Any] = {"optitrack": camera}
    if cell == "ensta-ur10e":
        ports = {k: free_port() for k in ("rtde", "dashboard", "primary", "secondary")}
        emulators["ur"] = {"rtde_port": ports["rtde"], "dashboard_port": ports["dashboard"],
                           "primary_port": ports["primary"], "secondary_port": ports["secondary"]}
        robot: dict[str, Any] = {"driver": "ur", "robot": "ur10e", "rtde_port": ports["rtde"],
                                 "dashboard_port": ports["dashboard"], "script_port": ports["secondary"],
                                 "primary_port": ports["primary"]}
    else:
        robot = {"driver": "sim", "world": cell}
    return {
        "service": {"state_dir": str(state_dir), "zenoh": {"listen": [endpoint]}},
        "cells": {cell: {
            "robot": robot, "instruments": [instrument], "model": {"robot": MODELS[cell]},
            "markers": {m: list(xyz) for m, xyz in markers.items()},
            "safety": {"envelope": ENVELOPE},
            "measure": {"repeats": repeats},
            "sim": {"preset": cell, "seed": seed, "time_scale": 0.0, "world": cell, "emulators": emulators},
        }},
    }


def _require_plugins(cell: str) -> None:
    from calsvc.plugins import PluginLoadError, registry

    reg = registry()
    needed = [("emulator", "optitrack"), ("instrument", "optitrack")]
    if cell == "ensta-ur10e":
        needed += [("emulator", "ur"), ("robot", "ur")]
    for kind, name in needed:
        try:
            reg.get(kind, name)
        except PluginLoadError as exc:
            raise DemoError(f"the {cell} demo needs the {name} plugin: {exc}") from None


# --- step 2 of the slides: pose selection by identifiability ---------------------------------------
DESIGN_POOL = 400
"""Random joint candidates drawn for the design (those with every sphere inside the envelope are the pool)."""


def designed_poses(cell: str, n: int, seed: int) -> tuple[list[list[float]], dict[str, Any]]:
    """``n`` calibration configurations chosen from a random pool for the D-criterion of the
    identifiable parameters (``calsvc design``: greedy, then exchange), as the slides' step 2."""
    from calsvc import robots
    from calsvc.core.design import feasible, joint_candidates, regressor, select

    chain = robots.load(MODELS[cell])
    offsets = {m: np.array(xyz) for m, xyz in nominal_markers(cell).items()}
    pool = joint_candidates(chain, DESIGN_POOL, np.random.default_rng(seed + 500))
    box = (np.array(ENVELOPE["min"]), np.array(ENVELOPE["max"]))
    pool = pool[feasible(chain, pool, list(offsets.values()), box=box)]
    if len(pool) < n:
        raise DemoError(f"pose design: only {len(pool)} of {DESIGN_POOL} candidates fit the envelope, {n} needed")
    reg = regressor(chain, pool, offsets)
    chosen = select(reg, n, exchange_passes=1)  # one pass: the demo stays quick
    poses = [[float(v) for v in pool[i]] for i in chosen.chosen]
    return poses, {"method": "D-optimal (calsvc design): greedy + one exchange pass", "pool": int(len(pool)),
                   "parameters": len(chosen.names), "exchanges": chosen.exchanges,
                   "O1": chosen.indices.get("O1"), "log_det": chosen.indices.get("logdet")}


# --- the floor ------------------------------------------------------------------------------------
def truth_model(world: Any, instrument: str, markers: list[str], full_pose: bool) -> ErrorModel:
    """The world's generating model in the calibration parameterisation: x = 0 is the truth."""
    base = se3.inverse(world.instrument_poses[instrument]) @ world.base
    return ErrorModel(world.truth, markers, base0=base, marker0={m: world.markers[m] for m in markers},
                      full_pose=full_pose)


def floor_fit(model: ErrorModel, cal: Observations) -> np.ndarray:
    """Gauss-Newton with a pseudo-inverse from the truth, every (redundant) parameter free."""
    x = np.zeros(model.size)
    sigma = cal.sigma if cal.sigma is not None else np.full(cal.rows, 1e-4)
    # The weights calibrate() uses: the rows' own sigma, IdentifyOptions' angular sigma.
    weights = np.repeat(1.0 / sigma, 3)
    if cal.full_pose:
        angular = np.full((cal.rows, 3), 1.0 / IdentifyOptions().angular_sigma)
        weights = np.column_stack([np.repeat(1.0 / sigma[:, None], 3, 1), angular]).reshape(-1)
    for _ in range(8):
        r, j = model.residuals_and_jacobian(x, cal, 1.0 if cal.full_pose else 0.0)
        r, j = r * weights, j * weights[:, None]
        scale = np.linalg.norm(j, axis=0)
        scale[scale == 0] = 1.0
        step = np.linalg.lstsq(j / scale, -r, rcond=1e-9)[0] / scale
        x = x + step
        if np.linalg.norm(step) < 1e-13:
            break
    return x


def floors(world: Any, instrument: str, cal: Observations, val: Observations,
           predict_ours: np.ndarray, samples: int = FRAMES) -> dict[str, Any]:
    """Validation errors (m) of the truth and of the floor fit, against the measurements and the truth."""
    markers = sorted(set(cal.markers) | set(val.markers))
    model = truth_model(world, instrument, markers, cal.full_pose)
    true_val = model.predict(np.zeros(model.size), val)[:, :3, 3]
    x = floor_fit(model, cal)
    floor_val = model.predict(x, val)[:, :3, 3]
    measured = val.position

    def stats(pred: np.ndarray, ref: np.ndarray) -> dict[str, float]:
        st = error_stats(position_errors(pred, ref))
        return {"mean": st.mean, "rms": st.rms, "max": st.max, "std": st.std}

    # Mean length of a 3-D Gaussian error of sigma per axis: sigma sqrt(8 / pi).
    sigma = world.instruments[instrument].noise.sigma / np.sqrt(samples)
    return {
        "floor_fit": stats(floor_val, measured),
        "truth": stats(true_val, measured),
        "expected_noise_mean": float(sigma * np.sqrt(8 / np.pi)),
        "samples_per_measurement": samples,
        "frame_sigma": float(world.instruments[instrument].noise.sigma),
        "floor_fit_vs_truth": stats(floor_val, true_val),
        "ours_vs_truth": stats(predict_ours, true_val),
        "floor_parameters": model.size,
    }


# --- orientation (full pose) -----------------------------------------------------------------------
def predict_calibrated(result_dir: Path, tip: str, obs: Observations) -> np.ndarray:
    """Poses (R, 4, 4) the calibration written to ``result_dir`` predicts for ``obs``."""
    import json

    from calsvc.io.models import load_model

    report = json.loads((result_dir / "report.json").read_text())
    chain = load_model(urdf=result_dir / "robot.urdf", tip=tip).chain

    def pose(d: dict[str, list[float]]) -> np.ndarray:
        return se3.transform(se3.quat_to_matrix(np.array(d["quaternion"])), np.array(d["xyz"]))

    base = pose(report["base_in_measurement"])
    markers = {m: pose(v) for m, v in report["markers"].items()}
    tips = chain.fk(obs.q)
    return np.array([base @ t @ markers[m] for t, m in zip(tips, obs.marker, strict=True)])


def angle_errors(poses: np.ndarray, quaternions: np.ndarray) -> np.ndarray:
    measured = se3.quat_to_matrix(quaternions)
    return np.asarray(np.linalg.norm(se3.log3(np.swapaxes(measured, -1, -2) @ poses[:, :3, :3]), axis=-1))


# --- the run -------------------------------------------------------------------------------------
def run(cell: str = "ensta-ur10e", seed: int = 1, calibration: int | None = None, validation: int = 50,
        state_dir: Path | None = None, as_json: bool = False, full_pose: bool = False,
        repeats: int = 1, verify: int = VERIFY_TARGETS, design: bool = True) -> dict[str, Any]:
    import zenoh

    from calsvc.bus import keys
    from calsvc.bus.messages import CampaignInfo, CampaignResults, CampaignStart, ResultsRequest
    from calsvc.bus.rpc import RpcError, call
    from calsvc.campaign.plans import JointsPlan, RandomPlan
    from calsvc.cli.service import watch
    from calsvc.config import ConfigError, ZenohConfig, parse_config
    from calsvc.daemon import Daemon
    from calsvc.io.observations import read_csv

    if cell not in SLIDES:
        raise DemoError(f"no ENSTA cell {cell!r} (cells: {', '.join(CELLS)})")
    slide = SLIDES[cell]
    n_cal = calibration if calibration is not None else slide.configurations
    started = time.perf_counter()
    say = (lambda text: print(text, file=sys.stderr)) if as_json else print
    _require_plugins(cell)
    state = Path(state_dir) if state_dir is not None else Path(tempfile.mkdtemp(prefix=f"calsvc-{cell}-"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    if n_cal < 1 or validation < 1 or repeats < 1 or verify < 1:
        raise DemoError("the calibration, validation and verification counts and the repeats must be at least 1")
    try:
        config = parse_config(ensta_config(cell, state, endpoint, seed, full_pose, repeats), "demo configuration")
    except ConfigError as exc:
        raise DemoError(str(exc)) from None
    daemon = Daemon(config).start()
    try:
        runtime = daemon.cells[cell]
        if runtime.devices is None:
            raise DemoError(f"the demo cell did not come up: {runtime.error}")
        world = runtime.world
        for emu in runtime.emulators:
            ports = getattr(emu, "ports", None)
            say(f"emulator {emu.name}: {ports if ports else f'{emu.host}:{emu.port}'}")
        say(f"daemon on {endpoint}, state in {state}")
        session = zenoh.open(ZenohConfig(listen=[], connect=[endpoint]).to_zenoh())
        try:
            # Fresh random configurations; their targets are the nominal model's m1 positions there.
            cal_plans: list[Any] = [RandomPlan(count=n_cal, seed=seed)]
            selection: dict[str, Any] = {"method": "random joint configurations"}
            if design:
                poses, selection = designed_poses(cell, n_cal, seed)
                cal_plans = [JointsPlan(poses=poses)]
            say(f"calibration poses: {selection['method']}"
                + (f", {n_cal} of {selection['pool']} candidates" if design else ""))
            request = CampaignStart(calibration=cal_plans,
                                    validation=[RandomPlan(count=validation, seed=seed + 1000)],
                                    verification=[RandomPlan(count=verify, seed=seed + 2000)],
                                    seed=seed, name=f"demo {cell}")
            try:
                info = call(session, keys.key(cell, keys.CAMPAIGN_START), request, CampaignInfo, timeout=60.0)
                what = "rigid-body poses" if full_pose else "poses x 7 spheres"
                say(f"campaign {info.id}: {n_cal} calibration + {validation} random validation {what}, "
                    f"{verify} verification targets x nominal + compensated")
                final = watch(session, cell, info.id, as_json=False, quiet=as_json, until_paused=True)
                results = call(session, keys.key(cell, keys.CAMPAIGN_RESULTS),
                               ResultsRequest(campaign=info.id, observations=True), CampaignResults, timeout=60.0)
            except RpcError as exc:
                raise DemoError(str(exc)) from None
        finally:
            session.close()  # type: ignore[no-untyped-call]
    finally:
        daemon.stop()
    if final.status != "done" or not final.statistics or results.report is None:
        raise DemoError(f"campaign {final.id} ended {final.status}: {final.reason}")
    details = summarise(cell, world, results, final, full_pose, read_csv, repeats)
    details["pose_selection"] = selection
    out = uniform(cell, final, details.pop("devices"), time.perf_counter() - started, details)
    for warning in results.report.get("warnings", []):
        say(f"warning: {warning}")
    if not as_json:
        print(table(details))
        print(comparison(out))
        print(f"finished in {out['seconds']:.1f} s")
    return out


def _obs(text: str, read_csv: Any) -> Observations:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "obs.csv"
        path.write_text(text)
        result: Observations = read_csv(path)
        return result


def summarise(cell: str, world: Any, results: Any, final: Any, full_pose: bool, read_csv: Any,
              repeats: int = 1) -> dict[str, Any]:
    report = results.report
    texts = results.observations or {}
    if "calibration" not in texts or "validation" not in texts:
        raise DemoError("the campaign has no validation observations to judge the calibration on")
    cal, val = _obs(texts["calibration"], read_csv), _obs(texts["validation"], read_csv)
    stats = report["statistics"]["validation"]
    result_dir = Path(str(final.result_dir))
    predicted = predict_calibrated(result_dir, report["tip"], val)
    floor = floors(world, "optitrack", cal, val, predicted[:, :3, 3], FRAMES * repeats)
    before, after = stats["before"]["mean"], stats["after"]["mean"]
    names = [p["name"] for p in report["parameters"]]
    counts = {"base": sum(n.startswith("base.") for n in names),
              "marker": sum(n.startswith("marker.") for n in names)}
    counts["kinematic"] = len(names) - counts["base"] - counts["marker"]
    slide = SLIDES[cell]
    planned = sum(p.set == "calibration" for p in results.poses)
    per_marker = {m: {"before": v["validation_before"]["mean"], "after": v["validation_after"]["mean"],
                      "count": v["validation_after"]["count"]}
                  for m, v in report["per_marker"].items() if "validation_after" in v}
    seen = {"calibration": _spheres_per_pose(cal), "validation": _spheres_per_pose(val)}
    out: dict[str, Any] = {
        "cell": cell,
        "mode": "full pose (rigid body)" if full_pose else "7 spheres (positions)",
        "slides": slide.__dict__,
        "ours": {
            "parameters": report["identifiable"], "candidates": report["candidates"], "parameter_split": counts,
            "configurations": {"planned": planned, "calibration": int(cal.n_poses), "validation": int(val.n_poses),
                               "skipped": final.skipped},
            "initial_mm": before * 1e3, "final_mm": after * 1e3, "improvement": 100.0 * (1 - after / before),
            "validation": {k: stats["after"][k] for k in ("mean", "rms", "max", "std")},
            "validation_before": {k: stats["before"][k] for k in ("mean", "rms", "max", "std")},
        },
        "per_marker": per_marker,
        "spheres_per_pose": seen,
        "floor": floor,
        "campaign": final.id,
        "results": final.result_dir,
        "devices": ("ur emulator (RTDE/dashboard/URScript/primary) + OptiTrack NatNet emulator"
                    if cell == "ensta-ur10e" else "sim robot driver + OptiTrack NatNet emulator"),
    }
    if full_pose and val.quaternion is not None:
        ang = angle_errors(predicted, val.quaternion)
        model = truth_model(world, "optitrack", val.markers, True)
        truth_ang = angle_errors(model.predict(np.zeros(model.size), val), val.quaternion)
        out["orientation_mrad"] = {"final_mean": float(np.mean(ang) * 1e3),
                                   "truth_mean": float(np.mean(truth_ang) * 1e3)}
    return out


def _spheres_per_pose(obs: Observations) -> dict[str, float]:
    counts = np.bincount(np.unique(obs.pose, return_inverse=True)[1])
    return {"mean": float(np.mean(counts)), "min": int(np.min(counts)), "max": int(np.max(counts))}


def table(out: dict[str, Any]) -> str:
    """The slides' result table next to ours (model residuals), per-sphere errors and the floor, as text."""
    s, o, f = out["slides"], out["ours"], out["floor"]
    buf = io.StringIO()
    w = buf.write
    w(f"\n{out['cell']} ({out['mode']}), validated on {o['configurations']['validation']} fresh poses\n")
    w(f"{'':34s} {'slides (' + s['robot'] + ')':>22s} {'calsvc (simulated)':>20s}\n")
    split = o["parameter_split"]
    w(f"{'Total parameters':34s} {s['parameters']:>22d} {o['parameters']:>20d}\n")
    parts = f"{split['kinematic']} + {split['base']} + {split['marker']}"
    w(f"{'  (joints + base + spheres, by QR)':34s} {'':>22s} {parts:>20s}\n")
    configs = f"{o['configurations']['calibration']} of {o['configurations']['planned']}"
    w(f"{'Measurements configurations':34s} {s['configurations']:>22d} {configs:>20s}\n")
    w(f"{'Initial accuracy (mm)':34s} {s['initial_mm']:>22.1f} {o['initial_mm']:>20.3f}\n")
    w(f"{'(Best) final accuracy, model (mm)':34s} {s['final_mm']:>22.1f} {o['final_mm']:>20.3f}\n")
    w(f"{'Improvement rate':34s} {s['improvement']:>21.1f}% {o['improvement']:>19.1f}%\n")
    w("\nmean positioning error per sphere on the validation poses (mm)\n")
    w(f"{'sphere':8s} {'rows':>5s} {'before':>9s} {'after':>9s}\n")
    for m, v in out["per_marker"].items():
        w(f"{m:8s} {v['count']:>5d} {v['before'] * 1e3:>9.3f} {v['after'] * 1e3:>9.3f}\n")
    w(f"{'all':8s} {sum(v['count'] for v in out['per_marker'].values()):>5d} "
      f"{o['validation_before']['mean'] * 1e3:>9.3f} {o['validation']['mean'] * 1e3:>9.3f}\n")
    sp = out["spheres_per_pose"]["calibration"]
    if out["mode"].startswith("full pose"):
        w(f"the rigid body ({BODY}'s frame) is one full pose per configuration; {o['configurations']['skipped']} "
          "poses skipped (fewer than 3 spheres in sight: not tracked)\n")
    else:
        w(f"spheres seen per calibration pose: mean {sp['mean']:.1f}, min {sp['min']}, max {sp['max']} "
          f"(occluded ones are missing); {o['configurations']['skipped']} poses skipped (none in sight)\n")
    w("\nthe geometric floor (simulation only: the world's truth is known)\n")
    w(f"  fit of the world's geometric model ({f['floor_parameters']} parameters, from the truth) on the same "
      f"data: {f['floor_fit']['mean'] * 1e3:.4f} mm mean on the validation measurements\n")
    w(f"  the geometric truth itself (camera noise + what no geometric model holds): {f['truth']['mean'] * 1e3:.4f} mm "
      f"(expected for {f['frame_sigma'] * 1e3:g} mm per frame over {f['samples_per_measurement']} frames: "
      f"{f['expected_noise_mean'] * 1e3:.4f} mm)\n")
    w(f"  ours: {o['final_mm']:.4f} mm = {o['validation']['mean'] / f['floor_fit']['mean']:.2f} x the floor; "
      f"against the noise-free truth ours {f['ours_vs_truth']['mean'] * 1e3:.4f} mm, "
      f"floor fit {f['floor_fit_vs_truth']['mean'] * 1e3:.4f} mm\n")
    if "orientation_mrad" in out:
        a = out["orientation_mrad"]
        w(f"  orientation: {a['final_mean']:.4f} mrad mean after calibration, truth (noise) {a['truth_mean']:.4f} mrad\n")
    return buf.getvalue()
