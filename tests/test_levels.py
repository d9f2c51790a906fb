"""Model levels and their choice by cross-validation, against simulated worlds with known truth.

The worlds are calsvc.sim's (their errors are drawn as perturbed placements, gravity deflection
and reducer transmission errors, never through calsvc.core.errormodel).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from calsvc.core.compliance import GravityTorques
from calsvc.core.identify import IdentifyOptions
from calsvc.core.selection import LEVELS, LevelScore, choose, fit_level, pose_folds, select_model
from calsvc.sim.world import World
from tests.worlddata import GEOMETRY, QUIET, collect, nominal_markers, rms, world_config

SIGMA = 10e-6
PAYLOAD = 30.0
# The errors of each level's world: the level itself and everything below it.
WORLDS = {
    "frame": dict(QUIET, marker_error=0.5e-3),
    "offsets": dict(QUIET, marker_error=0.5e-3, joint_offset=1e-3),
    "geometric": dict(QUIET, **GEOMETRY),
    "compliance": dict(QUIET, **GEOMETRY, compliance=2e-6),
    "cyclic": dict(QUIET, **GEOMETRY, compliance=2e-6, cyclic_1x=2e-4, cyclic_2x=2e-4),
}


@cache
def _world(level: str, poses: int = 80) -> tuple[World, object, object, object, object]:
    world = World(world_config("motta", seed=2, noise=SIGMA, payload=PAYLOAD, **WORLDS[level]))
    cal, _ = collect(world, poses, 1)
    fresh, fresh_true = collect(world, 200, 2)
    return world, cal, fresh, fresh_true, GravityTorques(world.nominal, payload=PAYLOAD)


@pytest.mark.parametrize("level", list(WORLDS))
def test_each_level_reaches_the_floor_of_its_own_world_and_the_level_below_does_not(level: str) -> None:
    world, cal, fresh, fresh_true, torques = _world(level)
    opts = IdentifyOptions(default_sigma=SIGMA)
    below = LEVELS[LEVELS.index(level) - 1]
    fits = {lv: fit_level(lv, world.nominal, cal, marker0=nominal_markers(world), options=opts, torques=torques)
            for lv in (below, level)}
    held = {lv: rms(r.predict(fresh), fresh_true) for lv, r in fits.items()}  # type: ignore[arg-type]
    # The right model is noise-limited (80 poses of 10 um noise: a few um); the one below is not.
    assert held[level] < 1.5 * SIGMA, held
    assert held[below] > 10 * held[level], held


def test_cyclic_level_identifies_the_reducers_amplitude_and_phase() -> None:
    world, cal, _, _, torques = _world("cyclic")
    res = fit_level("cyclic", world.nominal, cal, marker0=nominal_markers(world),
                    options=IdentifyOptions(default_sigma=SIGMA), torques=torques)
    est = {p.name: p for p in res.parameters}
    held = {h.name: h for h in res.held}
    tr = world.transmission
    checked = 0
    for j in (1, 2):  # joint2, joint3: big lever arms, mostly well determined
        name = world.nominal.joints[j].name
        truth = {"a1c": tr.a1[j] * np.sin(tr.phi1[j]), "a1s": tr.a1[j] * np.cos(tr.phi1[j]),
                 "a2c": tr.a2[j] * np.sin(tr.phi2[j]), "a2s": tr.a2[j] * np.cos(tr.phi2[j])}
        for leaf, value in truth.items():
            if f"{name}.{leaf}" in held:  # the data did not determine it (joint3's 1x cosine here, looking
                h = held[f"{name}.{leaf}"]  # like its offset over its range): nominal, within the prior
                assert h.information < 0.5 and abs(value) < 2 * h.prior_std, (h, value)
                continue
            p = est[f"{name}.{leaf}"]
            assert p.unit == "rad"
            assert abs(p.value - value) < max(5 * p.std, 10e-6), (p.name, p.value, value, p.std)
            checked += 1
    assert checked >= 7


def test_auto_picks_the_level_of_the_world() -> None:
    for level in ("geometric", "cyclic"):
        world, cal, _, _, torques = _world(level)
        sel = select_model(world.nominal, cal, marker0=nominal_markers(world),
                           options=IdentifyOptions(default_sigma=SIGMA), torques=torques)
        assert sel.chosen == level, [(s.level, s.cv_rms, s.cv_se) for s in sel.scores]
        assert [s.level for s in sel.scores] == list(LEVELS)
        assert len(sel.result.parameters) == sel.score(level).parameters
        assert sel.calibration_helped and not any("beats the nominal" in w for w in sel.warnings)


def test_twenty_noisy_poses_do_not_get_the_full_model() -> None:
    """Mocap-like 0.5 mm noise on 20 poses of a robot with ~1 mm geometric errors: the richest levels
    (compliance, cyclic: 26-38 parameters) follow the noise; CV keeps to a geometric level."""
    world = World(world_config("motta", seed=4, noise=0.5e-3, payload=PAYLOAD, **{
        **QUIET, "translation": 0.2e-3, "rotation": 0.2e-3, "joint_offset": 0.5e-3, "marker_error": 0.5e-3}))
    cal, _ = collect(world, 20, 3)
    fresh, fresh_true = collect(world, 200, 4)
    sel = select_model(world.nominal, cal, marker0=nominal_markers(world),
                       options=IdentifyOptions(default_sigma=0.5e-3), torques=GravityTorques(world.nominal, payload=PAYLOAD))
    assert sel.chosen not in ("compliance", "cyclic"), [(s.level, s.cv_rms, s.cv_se) for s in sel.scores]
    # The truth agrees: the choice beats the nominal model and the full one on fresh poses.
    truth = {s.level: rms(s.result.predict(fresh), fresh_true) for s in sel.scores if s.result is not None}
    assert truth[sel.chosen] < truth["nominal"] and truth[sel.chosen] < truth["cyclic"], truth
    assert any("fewer than 3 poses per parameter" in w for w in sel.warnings)


def test_linearised_folds_match_refitting_each_fold() -> None:
    """The CV estimate (a Gauss-Newton step from the all-pose fit) against real refits of each fold."""
    world, cal, _, _, torques = _world("compliance", poses=40)
    opts = IdentifyOptions(default_sigma=SIGMA)
    m0 = nominal_markers(world)
    sel = select_model(world.nominal, cal, marker0=m0, options=opts, torques=torques,
                       levels=("geometric", "compliance"), folds=4)
    fold = pose_folds(cal.pose, 4)  # type: ignore[attr-defined]
    for level in ("geometric", "compliance"):
        refit = []
        for f in range(4):
            train, held = cal.subset(fold != f), cal.subset(fold == f)  # type: ignore[attr-defined]
            r = fit_level(level, world.nominal, train, marker0=m0, options=opts, torques=torques)
            refit.append(rms(r.predict(held), held.position))
        estimate = sel.score(level).fold_rms
        np.testing.assert_allclose(estimate, refit, rtol=0.1)


def test_folds_split_by_pose_and_the_one_standard_error_rule() -> None:
    pose = np.repeat(np.arange(23), 3)
    fold = pose_folds(pose, 5, seed=1)
    for p in range(23):
        assert len(set(fold[pose == p])) == 1  # every row of a pose in one fold
    sizes = np.bincount(fold[::3])
    assert sizes.max() - sizes.min() <= 1 and len(sizes) == 5

    def s(level: str, cv: float, se: float) -> LevelScore:
        return LevelScore(level, 1, cv, se, [], 0.0)

    # Best is cyclic (1.00 +- 0.05); geometric is within one s.e.: the simpler one wins.
    assert choose([s("nominal", 3.0, 0.1), s("geometric", 1.04, 0.05), s("cyclic", 1.0, 0.05)]) == "geometric"
    assert choose([s("nominal", 3.0, 0.1), s("geometric", 1.06, 0.05), s("cyclic", 1.0, 0.05)]) == "cyclic"
    assert choose([s("nominal", 1.0, 0.1), s("geometric", 0.95, 0.02)]) == "geometric"
    assert choose([s("nominal", 1.0, 0.1), s("geometric", 0.99, 0.02), s("cyclic", float("inf"), float("inf"))]) \
        == "nominal"


def test_nominal_is_returned_and_said_when_nothing_helps() -> None:
    """A robot exactly at its nominal, markers known, big noise: no level beats base-only in CV."""
    world = World(world_config("motta", seed=6, noise=1e-3, **QUIET))
    cal, _ = collect(world, 25, 5)
    sel = select_model(world.nominal, cal, marker0=nominal_markers(world),
                       options=IdentifyOptions(default_sigma=1e-3), levels=("nominal", "frame", "offsets", "geometric"))
    assert sel.chosen == "nominal", [(s.level, s.cv_rms, s.cv_se) for s in sel.scores]
    assert not sel.calibration_helped
    assert any("no model level beats the nominal model" in w for w in sel.warnings)
    assert sel.result.identifiability.kept_names == [f"base.{c}" for c in ("tx", "ty", "tz", "rx", "ry", "rz")]


def test_warnings_for_few_poses_and_a_validation_that_got_worse() -> None:
    from types import SimpleNamespace

    from calsvc.core.selection import Selection, selection_warnings
    from calsvc.core.stats import ErrorStats

    def stats(rms_value: float) -> ErrorStats:
        return ErrorStats(rms_value, rms_value, rms_value, 0.0, 10)

    worse = SimpleNamespace(statistics={"validation": {"before": stats(1e-3), "after": stats(1.2e-3)}})
    scores = [LevelScore("nominal", 6, 2e-3, 1e-4, [], 0.0), LevelScore("geometric", 27, 1e-3, 1e-4, [], 0.0,
                                                                         worse)]  # type: ignore[arg-type]
    obs = type("O", (), {"n_poses": 40})()
    text = " | ".join(selection_warnings(Selection("geometric", scores, 5, 0.0), obs, None))  # type: ignore[arg-type]
    assert "40 poses for 27 parameters" in text
    assert "validation RMS after calibration (1.200 mm) is worse than before (1.000 mm)" in text
    assert "beats the nominal" not in text
    obs.n_poses = 81  # type: ignore[attr-defined]
    better = SimpleNamespace(statistics={"validation": {"before": stats(1e-3), "after": stats(0.2e-3)}})
    scores[1].result = better  # type: ignore[assignment]
    assert selection_warnings(Selection("geometric", scores, 5, 0.0), obs, None) == []  # type: ignore[arg-type]


MOCAP = 0.5e-3


def _mocap_selection(seed: int, **errors: float) -> tuple[object, dict[str, float]]:
    """400 poses of 0.5 mm noise on geometric errors plus ``errors``; CV over the three richest levels."""
    world = World(world_config("motta", seed=seed, noise=MOCAP, payload=PAYLOAD, **dict(QUIET, **GEOMETRY, **errors)))
    cal, _ = collect(world, 400, seed + 10)
    fresh, fresh_true = collect(world, 200, seed + 20)
    sel = select_model(world.nominal, cal, marker0=nominal_markers(world), options=IdentifyOptions(default_sigma=MOCAP),
                       torques=GravityTorques(world.nominal, payload=PAYLOAD), levels=("geometric", "compliance", "cyclic"))
    truth = {s.level: rms(s.result.predict(fresh), fresh_true) for s in sel.scores if s.result is not None}
    return sel, truth


def test_the_paired_standard_error_takes_a_richer_level_that_the_unpaired_one_would_drop() -> None:
    """0.3 mrad reducer errors under 0.5 mm mocap noise: the cyclic level is truly 40 % better; its CV
    RMS beats compliance's by less than either level's own (fold-spread) standard error -- the noise
    of each pose, common to both -- but by several standard errors of the per-pose paired difference."""
    sel, truth = _mocap_selection(1, compliance=1e-6, cyclic_1x=3e-4, cyclic_2x=3e-4)
    comp, cyc = sel.score("compliance"), sel.score("cyclic")  # type: ignore[attr-defined]
    detail = [(s.level, s.cv_rms, s.cv_se, s.paired_se) for s in sel.scores]  # type: ignore[attr-defined]
    assert truth["cyclic"] < 0.7 * truth["compliance"], truth
    assert cyc.cv_rms < comp.cv_rms, detail
    assert comp.cv_rms - cyc.cv_rms < cyc.cv_se, detail  # the unpaired rule would keep compliance
    assert comp.cv_rms - cyc.cv_rms > 2 * comp.paired_se, detail
    assert cyc.paired_se == 0.0
    assert sel.chosen == "cyclic", detail  # type: ignore[attr-defined]


@pytest.mark.parametrize(("errors", "level"), [
    ({"compliance": 1e-6}, "compliance"),  # no reducer errors: cyclic is not better
    ({}, "geometric"),  # nothing but geometry: neither is
])
def test_the_paired_rule_keeps_the_simpler_level_when_the_richer_one_is_not_better(
        errors: dict[str, float], level: str) -> None:
    sel, truth = _mocap_selection(1, **errors)
    detail = [(s.level, s.cv_rms, s.cv_se, s.paired_se) for s in sel.scores]  # type: ignore[attr-defined]
    assert sel.chosen == level, detail  # type: ignore[attr-defined]
    richer = LEVELS[LEVELS.index(level) + 1:]
    assert all(truth[level] <= truth[r] for r in richer), truth  # the truth agrees: richer is not better


def test_paired_standard_error_cancels_what_two_levels_share() -> None:
    from calsvc.core.selection import paired_se

    rng = np.random.default_rng(0)
    shared = rng.chisquare(3, 500) * 0.25e-6  # each pose's noise, common to both levels (m^2)
    b = shared + rng.normal(0, 1e-9, 500) ** 2
    a = b + 4e-9 + rng.normal(0, 1e-9, 500)  # a is worse by 4e-9 m^2 per pose, give or take 1e-9
    rows = 500
    rms_a, rms_b = np.sqrt(a.sum() / rows), np.sqrt(b.sum() / rows)
    se = paired_se(a, b, rows)
    expected = 1e-9 / np.sqrt(500) / (rms_a + rms_b)  # the difference's own spread, nothing of the shared part
    assert se == pytest.approx(expected, rel=0.15)
    unpaired = np.std(a, ddof=1) / np.sqrt(500) / (2 * rms_a)  # one level's own spread, in RMS units
    assert unpaired > 100 * se
    assert rms_a - rms_b > 10 * se
    assert paired_se(a[:1], b[:1], 1) == float("inf")

    def s(level: str, sq: np.ndarray) -> LevelScore:
        return LevelScore(level, 1, float(np.sqrt(sq.sum() / rows)), float(unpaired), [], 0.0, pose_sq=sq)

    scores = [s("geometric", a), s("cyclic", b)]
    scores[0].paired_se, scores[1].paired_se = se, 0.0
    assert choose(scores) == "cyclic"  # paired: a is clearly worse
    scores[0].paired_se = float("nan")  # not compared: the best level's own s.e. decides
    assert choose(scores) == "geometric"


def test_an_instrument_scale_error_is_fitted_away_and_stays_against_the_truth() -> None:
    """A 100 ppm scale of everything the instrument reports: the geometric level absorbs it into the
    lengths (its fit reaches the noise) yet predicts the *scaled* world, off the truth by s x |p| --
    the floor of every level in benchmarks/realism.py's issue world, which no robot data can see."""
    scale = 100e-6
    world = World(world_config("motta", seed=3, noise=SIGMA, **dict(QUIET, **GEOMETRY, scale_ppm=scale * 1e6)))
    cal, _ = collect(world, 60, 7)
    fresh, fresh_true = collect(world, 200, 8)
    fit = fit_level("geometric", world.nominal, cal, marker0=nominal_markers(world),
                    options=IdentifyOptions(default_sigma=SIGMA))
    predicted = fit.predict(fresh)
    assert rms(predicted, fresh.position) < 1.2 * np.sqrt(3) * SIGMA  # the measurements: to their 3-D noise
    bias = scale * float(np.sqrt(np.mean(np.sum(fresh_true**2, axis=1))))
    assert bias > 10 * SIGMA
    assert rms(predicted, fresh_true) == pytest.approx(bias, rel=0.1)  # the truth: off by the scale


@pytest.mark.parametrize("outlier", [False, True])
def test_scores_from_the_fits_own_jacobian_equal_a_fresh_evaluation(outlier: bool) -> None:
    """Each level is scored with the Jacobian its fit ended on (no second evaluation); with an outlier
    pose every level is scored afresh on the poses no fit rejected. Both equal scoring from scratch."""
    from dataclasses import replace

    from calsvc.core.selection import _rms_error, linearised_cv_errors

    world, cal, _, _, torques = _world("compliance", poses=40)
    opts = IdentifyOptions(default_sigma=SIGMA)
    if outlier:
        position = cal.position.copy()  # type: ignore[attr-defined]
        position[cal.pose == cal.pose[0]] += 3e-3  # type: ignore[attr-defined]
        cal = replace(cal, position=position)  # type: ignore[type-var]
    sel = select_model(world.nominal, cal, marker0=nominal_markers(world), options=opts, torques=torques,
                       levels=("frame", "geometric", "compliance"))
    rejected = np.zeros(cal.rows, dtype=bool)  # type: ignore[attr-defined]
    for s in sel.scores:
        assert s.result is not None
        rejected |= s.result.outliers
    assert rejected.any() == outlier
    clean = cal.subset(~rejected) if outlier else cal  # type: ignore[attr-defined]
    fold = pose_folds(cal.pose, 5)[~rejected]  # type: ignore[attr-defined]
    for s in sel.scores:
        assert s.result is not None
        sq = linearised_cv_errors(s.result, clean, fold, opts)
        np.testing.assert_allclose(s.cv_rms, np.sqrt(np.mean(sq)), rtol=1e-12)
        np.testing.assert_allclose(s.fit_rms, _rms_error(s.result, clean), rtol=1e-12)
