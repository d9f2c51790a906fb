"""Identification on synthetic data from known perturbed models."""

from __future__ import annotations

import numpy as np
import pytest

from calsvc import robots
from calsvc.core import se3
from calsvc.core.errormodel import ErrorModel
from calsvc.core.frames import fit_sphere, linear_transform, orthonormalised, register
from calsvc.core.identify import IdentifyOptions, InsufficientData, calibrate, structural_rank
from calsvc.core.observations import Observations
from tests.simdata import Truth, random_q


def _numeric_jacobian(model: ErrorModel, x: np.ndarray, obs: Observations, w: float) -> np.ndarray:
    h = 1e-7
    cols = []
    for i in range(model.size):
        dx = np.zeros(model.size)
        dx[i] = h
        cols.append((model.residuals(x + dx, obs, w) - model.residuals(x - dx, obs, w)) / (2 * h))
    return np.column_stack(cols)


@pytest.mark.parametrize("name,full_pose", [("irb2000", False), ("ur10e", True), ("panda", False)])
def test_jacobian_matches_finite_differences(name: str, full_pose: bool) -> None:
    rng = np.random.default_rng(1)
    chain = robots.load(name)
    truth = Truth(chain, markers={"a": np.array([0.02, 0.01, 0.1]), "b": np.array([-0.03, 0.0, 0.05])})
    obs = truth.observe(6, full_pose=full_pose)
    model = ErrorModel(chain, ["a", "b"], base0=truth.base, full_pose=full_pose)
    x = rng.normal(0, 5e-3, model.size)
    _, jac = model.residuals_and_jacobian(x, obs, 0.5 if full_pose else 0.0)
    assert np.allclose(jac, _numeric_jacobian(model, x, obs, 0.5 if full_pose else 0.0), atol=1e-6)


@pytest.mark.parametrize(
    "name,full_pose,expected",
    [("irb2000", False, 27), ("ur10e", False, 27), ("kr240_r2900", False, 27), ("irb120", False, 27),
     ("irb2000", True, 30), ("panda", False, 31)],
)
def test_identifiable_count(name: str, full_pose: bool, expected: int) -> None:
    """4 per revolute joint + 6 for the base - 3 for a position marker (27 for a 6R arm)."""
    model = ErrorModel(robots.load(name), ["m"], marker0={"m": np.array([0.03, 0.02, 0.05])}, full_pose=full_pose)
    assert structural_rank(model, list(range(model.size)), 1e-6) == expected


def test_noise_free_fit_is_exact_and_reports_dropped() -> None:
    chain = robots.load("irb120")
    truth = Truth(chain, seed=4)
    cal, val = truth.observe(60), truth.observe(100, seed=99)
    res = calibrate(chain, cal, val, marker0={"smr": np.array([0.03, -0.02, 0.08])})
    assert res.identifiability.rank == 27
    assert res.statistics["validation"]["after"].max < 1e-8
    assert res.statistics["validation"]["before"].mean > 1e-4
    dropped = {d.name: d for d in res.identifiability.dropped}
    assert len(dropped) == 45 - 27
    assert all(d.absorbed_by for d in dropped.values())
    report = res.report()
    assert report["identifiable"] == 27 and len(report["dropped"]) == 18
    assert {p["name"] for p in report["parameters"]}.isdisjoint(dropped)


@pytest.mark.parametrize("name", ["irb2000", "ur10e", "kr240_r2900"])
def test_noisy_fit_reaches_the_noise_floor(name: str) -> None:
    chain = robots.load(name)
    truth = Truth(chain, seed=2, scale=2.0)
    sigma = 20e-6
    cal = truth.observe(200, sigma=sigma)
    fresh = truth.observe(300, seed=5)
    res = calibrate(chain, cal, marker0={"smr": np.zeros(3)}, options=IdentifyOptions(default_sigma=sigma))
    err = np.linalg.norm(res.predict(fresh) - truth.true_positions(fresh), axis=1)
    rms = float(np.sqrt(np.mean(err**2)))
    # A fit of 27 parameters from 600 coordinates with sigma 20 um: prediction error ~ sigma*sqrt(27/600)*
    # a geometry factor; anything near sigma itself would mean a missing parameter.
    assert rms < 0.6 * sigma
    assert 0.5 < res.reduced_chi2 < 1.5
    before = np.linalg.norm(res.predict_before(fresh) - truth.true_positions(fresh), axis=1)
    assert np.sqrt(np.mean(before**2)) > 30 * rms


def test_standard_errors_match_the_scatter_of_repeated_fits() -> None:
    chain = robots.load("irb2000")
    truth = Truth(chain, seed=8)
    sigma = 30e-6
    clean = truth.observe(80)
    rng = np.random.default_rng(12)
    estimates, stds = [], None
    for _ in range(25):
        noisy = Observations(clean.pose, clean.q, clean.marker, clean.position + rng.normal(0, sigma, clean.position.shape))
        res = calibrate(chain, noisy, marker0={"smr": np.zeros(3)},
                        options=IdentifyOptions(default_sigma=sigma, check_data=False))
        estimates.append([p.value for p in res.parameters])
        stds = np.array([p.std for p in res.parameters])
    scatter = np.std(np.array(estimates), axis=0, ddof=1)
    ratio = scatter / stds
    assert stds is not None and np.all(stds > 0)
    # 25 repeats: the sample std is within ~30 % of the true one; allow for that.
    assert 0.6 < float(np.median(ratio)) < 1.4 and np.all(ratio < 2.0) and np.all(ratio > 0.4)


def test_full_pose_and_several_markers() -> None:
    chain = robots.load("ur10e")
    m1 = se3.transform(se3.exp3(np.array([0.1, 0.2, 0.3])), np.array([0.05, 0.0, 0.03]))
    truth = Truth(chain, seed=3, markers={"body": m1})
    cal = truth.observe(50, full_pose=True)
    res = calibrate(chain, cal)
    assert res.identifiability.rank == 30
    assert res.statistics["calibration"]["after"].max < 1e-8
    multi = Truth(chain, seed=3, markers={f"s{i}": np.array(v) for i, v in
                                          enumerate([[0.05, 0, 0.03], [-0.05, 0, 0.03], [0, 0.06, 0.04]])})
    res2 = calibrate(chain, multi.observe(40))
    assert res2.statistics["calibration"]["after"].max < 1e-8
    assert set(res2.per_marker) == {"s0", "s1", "s2"}


def test_robust_loss_resists_outliers() -> None:
    chain = robots.load("irb120")
    truth = Truth(chain, seed=6)
    sigma = 20e-6
    cal = truth.observe(120, sigma=sigma)
    bad = cal.position.copy()
    idx = np.arange(0, cal.rows, 10)
    bad[idx] += 3e-3
    dirty = Observations(cal.pose, cal.q, cal.marker, bad)
    fresh = truth.observe(200, seed=11)
    robust = calibrate(chain, dirty, options=IdentifyOptions(loss="soft_l1", default_sigma=sigma))
    # Plain least squares that keeps every pose is pulled off; the default (plain loss, outlier poses
    # flagged and the fit repeated without them) is not.
    plain = calibrate(chain, dirty, options=IdentifyOptions(default_sigma=sigma, refit_without_outliers=False))
    default = calibrate(chain, dirty, options=IdentifyOptions(default_sigma=sigma))
    err = lambda r: float(np.sqrt(np.mean(np.sum((r.predict(fresh) - truth.true_positions(fresh)) ** 2, 1))))  # noqa: E731
    assert err(robust) < 0.3 * err(plain)
    assert err(default) < 0.3 * err(plain)
    assert set(np.flatnonzero(robust.outliers)) >= set(idx)
    assert set(np.flatnonzero(default.outliers)) == set(idx)


def test_too_few_poses_is_refused() -> None:
    chain = robots.load("irb2000")
    truth = Truth(chain, seed=1)
    with pytest.raises(InsufficientData, match="identify only"):
        calibrate(chain, truth.observe(5))


def test_sphere_fit_and_registration() -> None:
    rng = np.random.default_rng(0)
    centre, radius = np.array([1.0, -0.5, 0.8]), 0.12
    d = rng.normal(size=(30, 3))
    pts = centre + radius * d / np.linalg.norm(d, axis=1, keepdims=True) + rng.normal(0, 10e-6, (30, 3))
    s = fit_sphere(pts)
    assert np.linalg.norm(s.centre - centre) < 20e-6 and abs(s.radius - radius) < 20e-6
    with pytest.raises(ValueError, match="coplanar"):
        fit_sphere(np.column_stack([rng.normal(size=(10, 2)), np.zeros(10)]))
    t = se3.transform(se3.exp3(np.array([0.3, -1.0, 2.0])), np.array([0.4, 2.0, -1.0]))
    src = rng.normal(size=(20, 3))
    dst = src @ t[:3, :3].T + t[:3, 3]
    assert np.allclose(register(src, dst), t, atol=1e-10)
    assert np.allclose(orthonormalised(linear_transform(src, dst)), t, atol=1e-10)


def test_random_q_respects_limits() -> None:
    chain = robots.load("kr240_r2900")
    q = random_q(chain, 100, np.random.default_rng(0))
    assert np.all(chain.within_limits(q))


def test_a_warm_started_level_reaches_the_cold_fit() -> None:
    """``calibrate(warm=simpler level)``: the same minimum; the before fit is taken over only when it
    moved the same base/marker parameters (a base-only fit's before fit left the marker at zero)."""
    from calsvc.core.identify import initial_base
    from calsvc.core.selection import fit_level

    chain = robots.load("irb2000")
    truth = Truth(chain, seed=4, markers={"smr": np.array([0.03, -0.02, 0.08])})
    obs = truth.observe(120, sigma=20e-6)
    opts = IdentifyOptions(default_sigma=20e-6)
    b0 = initial_base(chain, obs, {})
    nominal = fit_level("nominal", chain, obs, None, {}, b0, opts)
    offsets = fit_level("offsets", chain, obs, None, {}, b0, opts)
    for level, warm in (("frame", nominal), ("geometric", offsets)):
        cold = fit_level(level, chain, obs, None, {}, b0, opts)
        hot = fit_level(level, chain, obs, None, {}, b0, opts, warm=warm)
        assert [p.name for p in hot.parameters] == [p.name for p in cold.parameters]
        assert np.allclose(hot.x, cold.x, atol=1e-8)
        assert np.isclose(hot.statistics["calibration"]["after"].rms, cold.statistics["calibration"]["after"].rms,
                          rtol=1e-6)
    # Taken over where the free base/marker parameters match, fitted afresh where they do not.
    hot = fit_level("geometric", chain, obs, None, {}, b0, opts, warm=offsets)
    assert np.array_equal(hot.x_before, offsets.x_before)
    assert not np.allclose(fit_level("frame", chain, obs, None, {}, b0, opts, warm=nominal).x_before,
                           nominal.x_before)


@pytest.mark.parametrize("kind", ["revolute", "prismatic"])
@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (-1, 0, 0), (0, -1, 0), (0, 0, -1), (0.6, 0, 0.8)])
def test_stacked_joint_motion_matches_the_joint_transform(axis: tuple[float, ...], kind: str) -> None:
    """The evaluation's column-mixing shortcut for axis-aligned joints (and Rodrigues' formula for
    the others) gives ``t @ joint.motion(q)`` for every axis and sign."""
    from calsvc.core.chain import Joint
    from calsvc.core.errormodel import _times_motion

    rng = np.random.default_rng(3)
    joint = Joint("j", np.eye(4), np.array(axis, dtype=float), kind)  # type: ignore[arg-type]
    t = np.array([se3.exp6(rng.normal(0, 1, 6)) for _ in range(50)])
    q = rng.uniform(-3, 3, 50)
    stacked = np.ascontiguousarray(t[:, :3].transpose(1, 2, 0))  # (3, 4, R), as the evaluation keeps frames
    expected = (t @ joint.motion(q))[:, :3].transpose(1, 2, 0)
    assert np.allclose(_times_motion(stacked, joint, q), expected, atol=1e-13)
    assert np.allclose(_times_motion(stacked.copy(), joint, q, copy=False), expected, atol=1e-13)
