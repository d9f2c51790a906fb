"""Joint compliance with the geometry: torques, Jacobian, identification against a known truth."""

from __future__ import annotations

import numpy as np
import pytest

from calsvc import robots
from calsvc.core.compliance import COMPLIANCE_UNIT, CompliantErrorModel, GravityTorques, calibrate_compliant
from calsvc.core.errormodel import ErrorModel
from calsvc.core.identify import IdentifyOptions, calibrate
from calsvc.core.observations import Observations
from calsvc.sim.cells import idealised, preset
from calsvc.sim.world import World
from tests.simdata import Truth, random_q

MARKER = np.array([0.0, 0.0, 0.4])


def test_torques_match_the_simulated_world() -> None:
    world = World(preset("kr240"))
    torques = GravityTorques(world.truth, payload=150.0)
    q = random_q(world.nominal, 5, np.random.default_rng(0))
    for qi in q:
        assert np.allclose(torques(qi[None])[0], world._gravity.torques(qi), rtol=1e-9, atol=1e-9)  # type: ignore[union-attr]
    # Gravity about the (nominally vertical) first axis is zero; on the shoulder it is large.
    tau = GravityTorques(world.nominal, payload=150.0)(q)
    assert np.abs(tau[:, 0]).max() < 1e-9 and np.abs(tau[:, 1]).max() > 1000


def test_compliant_jacobian_matches_finite_differences() -> None:
    chain = robots.load("kr240_r2900")
    truth = Truth(chain, markers={"tcp": MARKER})
    obs = truth.observe(5)
    model = CompliantErrorModel(chain, ["tcp"], base0=truth.base, marker0={"tcp": MARKER},
                                torques=GravityTorques(chain, payload=150.0), compliant=("joint2", "joint3", "joint5"))
    assert model.names[-3:] == ["joint2.c", "joint3.c", "joint5.c"]
    x = np.random.default_rng(1).normal(0, 1e-3, model.size)
    x[-3:] = [2e-6, -1e-6, 3e-6]
    _, jac = model.residuals_and_jacobian(x, obs)
    for i in [0, 10, 20, model.size - 3, model.size - 2, model.size - 1]:
        h = 1e-7 if i < model.geometric_size else 1e-10
        dx = np.zeros(model.size)
        dx[i] = h
        num = (model.residuals(x + dx, obs) - model.residuals(x - dx, obs)) / (2 * h)
        assert np.allclose(jac[:, i], num, atol=1e-6 * max(1.0, np.abs(num).max()))


def test_zero_compliance_is_the_geometric_model() -> None:
    chain = robots.load("irb2000")
    truth = Truth(chain)
    obs = truth.observe(4)
    geo = ErrorModel(chain, ["smr"], base0=truth.base)
    comp = CompliantErrorModel(chain, ["smr"], base0=truth.base, torques=GravityTorques(chain, payload=20.0))
    x = np.random.default_rng(2).normal(0, 1e-3, geo.size)
    assert comp.names[: geo.size] == geo.names
    assert np.allclose(comp.predict(np.concatenate([x, np.zeros(comp.size - geo.size)]), obs), geo.predict(x, obs))
    with pytest.raises(ValueError):
        CompliantErrorModel(chain, ["smr"], torques=GravityTorques(chain), compliant=("elbow",))


def test_compliance_identified_with_the_geometry() -> None:
    # The compliance model on a cell whose only non-geometric error is compliance.
    world = World(idealised(preset("kr240", seed=3), keep=("compliance", "repeatability", "encoder_resolution")))
    rng = np.random.default_rng(5)

    def collect(n: int) -> tuple[Observations, np.ndarray]:
        enc, pos, true = [], [], []
        for qi in random_q(world.nominal, n, rng, 0.15):
            world.move_joints(qi)
            enc.append(world.encoder_joints())
            pos.append(world.measure("at960", "tcp")[0])
            true.append(world.true_measurement("at960", "tcp")[:3, 3])
        return Observations.from_arrays(np.array(enc), np.array(pos), ["tcp"]), np.array(true)

    cal, _ = collect(120)
    val, val_true = collect(150)
    m0 = {"tcp": world.nominal_markers["tcp"][:3, 3]}
    opts = IdentifyOptions(default_sigma=15e-6)
    geo = calibrate(world.nominal, cal, val, m0, options=opts)
    comp = calibrate_compliant(world.nominal, cal, GravityTorques(world.nominal, payload=world.config.payload),
                               val, m0, options=opts)

    def rms(p: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum((p - val_true) ** 2, axis=1))))

    assert rms(comp.predict(val)) < 0.5 * rms(geo.predict(val))
    est = {p.name: p for p in comp.parameters}
    c = world.config.errors.compliance
    for joint in ("joint2", "joint3"):  # the joints carrying the payload's torque are well determined
        p = est[f"{joint}.c"]
        assert p.unit == COMPLIANCE_UNIT
        assert abs(p.value - c) < max(4 * p.std, 0.15 * c)
    assert "joint1.c" not in est  # no gravity torque about a vertical axis: not identifiable


def test_the_structural_rank_cache_tells_compliant_models_apart_by_their_torques() -> None:
    """With no payload the 1 kg links leave two compliance columns unseen (rank 47), a 30 kg payload
    shows them (49): a rank cached for one must not be returned for the other (it once made a
    zero-payload cyclic fit after a payload one refuse 50 good poses)."""
    from calsvc.core.cyclic import CyclicErrorModel
    from calsvc.core.identify import _RANK_CACHE, structural_rank

    chain = robots.load("irb2000")
    ranks = {}
    for payload in (30.0, 0.0, 30.0):
        model = CyclicErrorModel(chain, ["smr"], torques=GravityTorques(chain, payload=payload))
        ranks.setdefault(payload, []).append(structural_rank(model, list(range(model.size)), 1e-6))
    assert ranks == {30.0: [49, 49], 0.0: [47]}
    _RANK_CACHE.clear()
    model = CyclicErrorModel(chain, ["smr"], torques=GravityTorques(chain))
    assert structural_rank(model, list(range(model.size)), 1e-6) == 47  # computed afresh: the same


def test_the_structural_rank_cache_tells_models_apart_by_their_nominal_marker() -> None:
    """A marker on the flange axis leaves the last joint's rotation unseen; one off the axis does
    not: a rank cached for one must not be returned for the other (the cache once keyed on the
    marker's name and fitted offset only, so the order tests ran in changed a rank)."""
    from calsvc.core.identify import _RANK_CACHE, structural_rank

    chain = robots.load("irb2000")
    on_axis = ErrorModel(chain, ["smr"])
    off_axis = ErrorModel(chain, ["smr"], marker0={"smr": np.array([0.03, -0.02, 0.08])})
    first = [structural_rank(m, list(range(m.size)), 1e-6) for m in (off_axis, on_axis)]
    _RANK_CACHE.clear()
    fresh = [structural_rank(m, list(range(m.size)), 1e-6) for m in (on_axis, off_axis)][::-1]
    assert first == fresh and first[0] > first[1]
