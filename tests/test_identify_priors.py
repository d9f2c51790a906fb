"""Identification you can trust: priors (MAP), the gauge, noise, per-pose outliers, degenerate data.

The data come from calsvc.sim (perturbed link placements, marker errors, encoder resolution, noise),
which does not use calsvc.core.errormodel.
"""

from __future__ import annotations

import numpy as np
import pytest

from calsvc import robots
from calsvc.core import design
from calsvc.core.identify import DegenerateData, IdentifyOptions, calibrate
from calsvc.core.observations import Observations
from calsvc.core.priors import PriorError, Priors, apply_spec
from calsvc.sim.cells import preset
from calsvc.sim.world import World
from tests.simdata import Truth, random_q

MARKER = np.array([0.0, 0.0, 0.05])


def _world_observations(world: World, q: np.ndarray) -> Observations:
    qs, ps = [], []
    for qi in q:
        world.move_joints(qi)
        p, _ = world.measure("romer", "tcp")
        qs.append(world.encoder_joints())
        ps.append(p)
    return Observations.from_arrays(np.array(qs), np.array(ps), ["tcp"])


def test_motta_writes_no_undetermined_joint_angle_and_agrees_with_design() -> None:
    """Regression: the Motta cell (marker 50 mm out on the last axis, its real offset ~0.5 mm off) used to
    give joint6.q0 = +400..700 mrad (the marker's angle around the axis) and five parameters with standard
    errors over 1 mm / 5 mrad; identify counted 27 identifiable parameters where design counted 25."""
    world = World(preset("motta", seed=3))
    rng = np.random.default_rng(1)
    cal = _world_observations(world, random_q(world.nominal, 99, rng))
    val = _world_observations(world, random_q(world.nominal, 50, rng))
    res = calibrate(world.nominal, cal, val, marker0={"tcp": MARKER})
    written = {p.name: p for p in res.parameters}
    for p in res.parameters:
        if p.name.endswith(".q0"):
            assert abs(p.value) < 10e-3, p
        assert p.std <= (1e-3 if p.unit == "m" else 5e-3), p
    assert "joint6.q0" not in written and "base.rz" in written  # the gauge: marker and base, not joints
    # Everything not written is exactly nominal in the calibrated model.
    assert all(res.x[i] == 0.0 for i, n in enumerate(res.model.names) if n not in written)
    for joint, t in res.model.joint_corrections(res.x).items():
        assert np.linalg.norm(t[:3, 3]) < 3e-3 and np.arccos(np.clip((np.trace(t[:3, :3]) - 1) / 2, -1, 1)) < 10e-3, joint
    pool = random_q(world.nominal, 400, np.random.default_rng(2))
    assert res.identifiability.rank == len(design.regressor(world.nominal, pool, {"tcp": MARKER}).names) == 25
    # Still calibrates (the world's compliance and reducer errors are beyond a geometric model).
    assert res.statistics["validation"]["after"].rms < 0.2 * res.statistics["validation"]["before"].rms


def _narrow_truth() -> tuple[Truth, Observations, Observations]:
    chain = robots.load("irb120")
    truth = Truth(chain, seed=5)
    rng = np.random.default_rng(3)
    centre = random_q(chain, 1, rng)[0]
    q = centre + rng.uniform(-0.15, 0.15, (40, chain.dof))  # a small patch: many weak directions
    tips = truth.base @ truth.chain.fk(q)
    pos = tips[:, :3, 3] + np.einsum("rij,j->ri", tips[:, :3, :3], truth.markers["smr"])
    cal = Observations.from_arrays(q, pos + rng.normal(0, 30e-6, pos.shape), ["smr"])
    fresh = truth.observe(200, seed=9)
    return truth, cal, fresh


def test_posterior_sigma_within_prior_and_unseen_directions_stay_nominal() -> None:
    truth, cal, fresh = _narrow_truth()
    opts = IdentifyOptions(default_sigma=30e-6, check_data=False)
    res = calibrate(truth.nominal, cal, marker0={"smr": truth.markers["smr"]}, options=opts)
    ml = calibrate(truth.nominal, cal, marker0={"smr": truth.markers["smr"]},
                   options=IdentifyOptions(default_sigma=30e-6, check_data=False, priors=None))
    for p in res.parameters:
        if p.prior_std is not None:
            assert p.std <= p.prior_std * (1 + 1e-9) and 0.5 <= p.information <= 1.0, p
    # Maximum likelihood on the same data: directions it can hardly determine drift far from nominal ...
    prior = {p.name: p.prior_std for p in res.parameters} | {h.name: h.prior_std for h in res.held}
    weak = [p for p in ml.parameters if prior.get(p.name) is not None and p.std > 3 * prior[p.name]]  # type: ignore[operator]
    assert len(weak) >= 3
    # ... in the MAP result they stay within their prior of nominal, or exactly at nominal (held, not written).
    held = {h.name for h in res.held}
    assert held and all(res.x[res.model.names.index(n)] == 0.0 for n in held)
    for p in weak:
        assert abs(res.x[res.model.names.index(p.name)]) <= 2 * prior[p.name], p  # type: ignore[operator]
    # The priors pay off away from the patch the data cover.
    err = lambda r: float(np.sqrt(np.mean(np.sum((r.predict(fresh) - truth.true_positions(fresh)) ** 2, 1))))  # noqa: E731
    assert err(res) < 0.7 * err(ml)
    report = res.report()
    assert {h["name"] for h in report["held_at_nominal"]} == held
    assert all({"prior_std", "information", "std"} <= set(p) for p in report["parameters"])


def test_huge_prior_equals_maximum_likelihood() -> None:
    chain = robots.load("irb2000")
    truth = Truth(chain, seed=8)
    cal = truth.observe(60, sigma=30e-6)
    huge = Priors(groups={g: 1e3 for g in Priors().groups})
    kw = {"marker0": {"smr": np.zeros(3)}}
    a = calibrate(chain, cal, options=IdentifyOptions(default_sigma=30e-6, priors=huge), **kw)  # type: ignore[arg-type]
    b = calibrate(chain, cal, options=IdentifyOptions(default_sigma=30e-6, priors=None), **kw)  # type: ignore[arg-type]
    assert [p.name for p in a.parameters] == [p.name for p in b.parameters]
    assert np.allclose(a.x, b.x, atol=1e-9)
    assert np.allclose([p.std for p in a.parameters], [p.std for p in b.parameters], rtol=1e-4)


def test_one_gross_error_with_the_default_loss_is_flagged_per_pose() -> None:
    chain = robots.load("irb120")
    markers = {"a": np.array([0.03, -0.02, 0.08]), "b": np.array([-0.03, 0.02, 0.06])}
    truth = Truth(chain, seed=6, markers=markers)
    sigma = 30e-6
    clean = truth.observe(60, sigma=sigma)
    val = truth.observe(40, sigma=sigma, seed=21)
    fresh = truth.observe(300, seed=11)
    bad = clean.position.copy()
    bad[2 * 17 + 1] += np.array([0.03, 0.0, 0.0])  # pose 17, marker b: 30 mm
    dirty = Observations(clean.pose, clean.q, clean.marker, bad)
    vbad = val.position.copy()
    vbad[2 * 5] += np.array([0.0, 0.02, 0.0])  # a validation pose off by 20 mm
    vdirty = Observations(val.pose, val.q, val.marker, vbad)
    opts = IdentifyOptions(default_sigma=sigma)

    def held_out(r: object) -> float:
        e = np.linalg.norm(r.predict(fresh) - truth.true_positions(fresh), axis=1)  # type: ignore[attr-defined]
        return float(np.sqrt(np.mean(e**2)))

    ref = calibrate(chain, clean, val, marker0=markers, options=opts)
    res = calibrate(chain, dirty, vdirty, marker0=markers, options=opts)
    assert set(np.flatnonzero(res.outliers)) == {34, 35}  # the whole pose, both markers
    assert set(np.flatnonzero(res.validation_outliers)) == {10, 11}
    assert res.report()["outlier_poses"] == {"calibration": [17], "validation": [5]}
    assert abs(held_out(res) - held_out(ref)) <= 0.1 * held_out(ref)
    assert res.statistics["validation"]["after"].max < 0.2e-3  # screened: the 20 mm pose is not in it
    assert res.statistics["validation"]["after"].count == val.rows - 2


def test_noise_estimate_and_warning() -> None:
    chain = robots.load("ur10e")
    truth = Truth(chain, seed=2)
    cal = truth.observe(80, sigma=0.5e-3)
    res = calibrate(chain, cal, marker0={"smr": truth.markers["smr"]}, options=IdentifyOptions(default_sigma=50e-6))
    assert res.noise is not None and 0.35e-3 < res.noise.sigma < 0.65e-3
    assert any("stated position sigma 50 um is off" in w for w in res.warnings)
    ok = calibrate(chain, cal, marker0={"smr": truth.markers["smr"]}, options=IdentifyOptions(default_sigma=0.5e-3))
    assert not any("sigma" in w for w in ok.warnings)
    assert ok.report()["noise"]["ratio"] == pytest.approx(1.0, abs=0.3)


def test_full_pose_orientation_errors_and_angular_sigma() -> None:
    from calsvc.core import se3

    chain = robots.load("ur10e")
    body = se3.transform(se3.exp3(np.array([0.1, 0.2, 0.3])), np.array([0.05, 0.0, 0.03]))
    truth = Truth(chain, seed=3, markers={"body": body})
    cal = truth.observe(50, sigma=50e-6, full_pose=True)
    res = calibrate(chain, cal, options=IdentifyOptions(angular_sigma=0.2e-3))
    o = res.orientation["calibration"]
    assert o["after"].rms < 0.1 * o["before"].rms and o["before"].rms > 1e-4
    assert res.noise is not None and res.noise.angular_sigma is not None
    assert res.noise.angular_sigma < 0.2e-3  # orientations here are noise-free
    assert res.report()["orientation_statistics"]["calibration"]["after"]["rms"] == o["after"].rms


def test_degenerate_data_is_refused() -> None:
    chain = robots.load("irb120")
    truth = Truth(chain, seed=1)
    cal = truth.observe(40, sigma=20e-6)
    rng = np.random.default_rng(4)
    frozen = Observations(cal.pose, cal.q, cal.marker, np.array([1.0, 2.0, 0.5]) + rng.uniform(-10e-6, 10e-6, (cal.rows, 3)))
    with pytest.raises(DegenerateData, match="measured points spread over"):
        calibrate(chain, frozen)
    shuffled = Observations(cal.pose, cal.q[rng.permutation(cal.rows)], cal.marker, cal.position)
    with pytest.raises(DegenerateData, match="physically implausible"):
        calibrate(chain, shuffled)


def test_prior_specs() -> None:
    p = apply_spec(Priors(), "joint-offsets=1mrad")
    p = apply_spec(p, "markers=2mm")
    p = apply_spec(p, "joint2.=0.5mm")
    p = apply_spec(p, "base=free")
    assert p.groups["joint-offsets"] == pytest.approx(1e-3) and p.groups["marker-lengths"] == pytest.approx(2e-3)
    names = ["joint2.tx", "joint2.rx", "joint2.q0"]
    sig = p.sigmas(names, ["lengths", "angles", "joint-offsets"], ["length", "angle", "angle"])
    assert sig[0] == pytest.approx(0.5e-3) and sig[1] == pytest.approx(2e-3) and sig[2] == pytest.approx(1e-3)
    for bad in ("joint-offsets", "lengths=5mrad", "wheels=1mm", "angles=-1mrad", "angles=3 parsecs"):
        with pytest.raises(PriorError):
            apply_spec(Priors(), bad)
    with pytest.raises(PriorError, match="no such parameter"):
        apply_spec(Priors(), "joint9.q0=1mrad").sigmas(names, ["lengths"] * 3, ["length"] * 3)
