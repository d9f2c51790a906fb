"""Cyclic joint errors: the model's Jacobian and its reduction to the compliant/geometric models."""

from __future__ import annotations

import numpy as np
import pytest

from calsvc import robots
from calsvc.core.compliance import CompliantErrorModel, GravityTorques
from calsvc.core.cyclic import CyclicErrorModel, cyclic_error, cyclic_names
from calsvc.core.errormodel import ErrorModel
from tests.simdata import Truth

MARKER = np.array([0.02, -0.03, 0.15])


def test_cyclic_jacobian_matches_finite_differences() -> None:
    chain = robots.load("irb2000")
    truth = Truth(chain, markers={"smr": MARKER})
    obs = truth.observe(6)
    model = CyclicErrorModel(chain, ["smr"], base0=truth.base, marker0={"smr": MARKER},
                             torques=GravityTorques(chain, payload=30.0))
    n_geo = ErrorModel(chain, ["smr"]).size
    assert model.size == n_geo + 6 + 6 * 4  # one compliance + four cyclic terms per revolute joint
    assert model.names[-4:] == cyclic_names("joint6")
    x = np.random.default_rng(1).normal(0, 1e-3, model.size)
    x[n_geo : n_geo + 6] = 1e-6
    _, jac = model.residuals_and_jacobian(x, obs)
    for i in [0, 9, 25, n_geo, n_geo + 3, *range(model.size - 24, model.size, 5), model.size - 1]:
        h = 1e-8 if n_geo <= i < n_geo + 6 else 1e-7  # 1e-10 is at the rounding noise of the residuals
        dx = np.zeros(model.size)
        dx[i] = h
        num = (model.residuals(x + dx, obs) - model.residuals(x - dx, obs)) / (2 * h)
        assert np.allclose(jac[:, i], num, atol=1e-6 * max(1.0, np.abs(num).max())), model.names[i]


def test_zero_cyclic_terms_are_the_compliant_model() -> None:
    chain = robots.load("ur10e")
    truth = Truth(chain)
    obs = truth.observe(5)
    torques = GravityTorques(chain, payload=5.0)
    comp = CompliantErrorModel(chain, ["smr"], base0=truth.base, torques=torques)
    cyc = CyclicErrorModel(chain, ["smr"], base0=truth.base, torques=torques)
    x = np.random.default_rng(3).normal(0, 1e-3, comp.size)
    assert cyc.names[: comp.size] == comp.names
    padded = np.concatenate([x, np.zeros(cyc.size - comp.size)])
    assert np.allclose(cyc.predict(padded, obs), comp.predict(x, obs), atol=1e-15)


def test_cyclic_error_is_the_joint_output_shift() -> None:
    """A 1x term a*sin(q + phi) written linearly moves the joint output by exactly that amount."""
    chain = robots.load("irb2000")
    truth = Truth(chain)
    obs = truth.observe(8)
    model = CyclicErrorModel(chain, ["smr"], base0=truth.base, compliant=(), cyclic=("joint3",))
    a, phi = 2e-3, 0.7
    x = np.zeros(model.size)
    coef = {"a1c": a * np.sin(phi), "a1s": a * np.cos(phi), "a2c": 0.0, "a2s": 0.0}
    for name, value in coef.items():
        x[model.names.index(f"joint3.{name}")] = value
    q3 = obs.q[:, 2]
    assert np.allclose(cyclic_error(coef, q3), a * np.sin(q3 + phi))
    shifted = obs.q.copy()
    shifted[:, 2] += a * np.sin(q3 + phi)
    geo = ErrorModel(chain, ["smr"], base0=truth.base)
    expect = geo.predict(np.zeros(geo.size), type(obs)(obs.pose, shifted, obs.marker, obs.position))
    assert np.allclose(model.predict(x, obs), expect, atol=1e-14)
    assert model.cyclic_terms(x)["joint3"] == pytest.approx(coef)


def test_cyclic_joints_must_be_revolute_and_known() -> None:
    chain = robots.load("irb2000")
    with pytest.raises(ValueError, match="revolute"):
        CyclicErrorModel(chain, ["smr"], compliant=(), cyclic=("elbow",))
    with pytest.raises(ValueError, match="expected a<k>c"):
        cyclic_error({"phase": 1.0}, np.zeros(3))
