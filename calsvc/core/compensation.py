"""Compensation: turning an identified model into targets a real controller can use.

- :func:`corrected_joints` — joint targets from inverse kinematics on the *calibrated* model: send
  them as joint moves and the real robot puts its tool where it is wanted (with joint compliance
  or cyclic joint errors in the model, the command is the IK solution minus the joint error it
  will suffer: ``CompensationModel.deflection``, e.g. :meth:`calsvc.core.calibrated.CalibratedModel.joint_error`);
- :func:`filtered_targets` — for controllers that take Cartesian targets and solve them with
  their own (nominal) model: the pose to send so that the real robot arrives at the desired one.
  Fixed-point iteration ``target' <- target' + (desired - calibrated_fk(nominal_ik(target')))``
  (rotations composed on the left);
- :func:`apply_region_offsets` — the non-parametric method's per-region TCP offsets applied to a
  program's points.

Targets are tool poses (P, 4, 4) or tool positions (P, 3) in the robot base frame; use
:func:`to_base` for targets given in the instrument's (measurement) frame. Position targets leave
the orientation to the IK seed (the solution stays near it).

Inverse kinematics (position and full pose) is :mod:`calsvc.core.ik`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from calsvc.core import ik, se3
from calsvc.core.chain import SerialChain
from calsvc.core.ik import pose_error, solve_pose
from calsvc.core.se3 import Array


@dataclass(frozen=True)
class CompensationModel:
    """What compensation needs: the real robot (as identified) and what the controller believes."""

    calibrated: SerialChain
    nominal: SerialChain
    tool: Array = field(default_factory=lambda: np.eye(4))
    """Identified tip -> tool transform (e.g. the identified marker/TCP)."""
    nominal_tool: Array | None = None
    """The controller's tip -> tool transform; default: ``tool``."""
    base_in_measurement: Array = field(default_factory=lambda: np.eye(4))
    """The robot base in the instrument frame (to take targets given in the measurement frame)."""
    deflection: Callable[[Array], Array] | None = None
    """Joint deflections (P, N) at commanded joints (P, N), e.g. a compliant calibration's
    ``lambda q: model.deflection(x, q)``: the real joints are ``q + deflection(q)``."""

    def real_tool(self, q: Array) -> Array:
        """Where the real robot puts the tool (4, 4) when commanded to joints q (N,)."""
        q = np.asarray(q, dtype=float)
        if self.deflection is not None:
            q = q + self.deflection(q[None, :])[0]
        result: Array = self.calibrated.fk(q) @ self.tool
        return result

    def command_for(self, q_real: Array, iterations: int = 5) -> Array:
        """The commanded joints whose deflected values are ``q_real`` (fixed point; deflections are small)."""
        q_real = np.asarray(q_real, dtype=float)
        if self.deflection is None:
            return q_real
        q = q_real.copy()
        for _ in range(iterations):
            q = q_real - self.deflection(q[None, :])[0]
        return q

    @property
    def controller_tool(self) -> Array:
        return self.tool if self.nominal_tool is None else self.nominal_tool


@dataclass(frozen=True)
class Compensated:
    q: Array
    """(P, N) joint values: on the calibrated model (corrected joints) or the nominal one (filtered)."""
    targets: Array
    """(P, 4, 4) or (P, 3): what to send (filtered targets) or the desired ones (corrected joints)."""
    residual: Array
    """(P,) predicted position error (m) at the desired targets after compensation."""
    converged: np.ndarray


def to_base(model: CompensationModel, targets: Array, frame: str = "base") -> Array:
    """Targets (P, 4, 4) or (P, 3) given in ``frame`` ('base' or 'measurement') expressed in the base frame."""
    t = np.asarray(targets, dtype=float)
    if frame == "base":
        return t
    if frame != "measurement":
        raise ValueError(f"frame must be 'base' or 'measurement', not {frame!r}")
    inv = se3.inverse(model.base_in_measurement)
    if t.ndim == 2:
        result: Array = t @ inv[:3, :3].T + inv[:3, 3]
        return result
    out: Array = inv @ t
    return out


def _seed_list(chain: SerialChain, seeds: Array | None) -> Array:
    if seeds is None:
        mid = 0.5 * (np.maximum(chain.lower, -np.pi) + np.minimum(chain.upper, np.pi))
        return mid[None, :]
    return np.atleast_2d(np.asarray(seeds, dtype=float))


def _ik(chain: SerialChain, target: Array, seeds: Array, tool: Array) -> tuple[Array, float, bool]:
    """Best IK over the seeds: (q, position error, converged)."""
    best: tuple[Array, float, bool] | None = None
    for seed in seeds:
        if target.shape == (3,):
            r = ik.solve_position(chain, target, seed, offset=tool[:3, 3], tol=1e-9)
            cand = (r.q, r.error, r.converged)
        else:
            pr = solve_pose(chain, target, seed, tool)
            cand = (pr.q, pr.position_error + 0.5 * pr.rotation_error, pr.converged)
        if best is None or cand[1] < best[1]:
            best = cand
        if cand[2]:
            break
    assert best is not None
    return best


def corrected_joints(model: CompensationModel, targets: Array, seeds: Array | None = None) -> Compensated:
    """Joint targets from IK on the calibrated model for desired tool poses/positions (base frame).

    Each target is solved from ``seeds`` (one per target, or a few shared), and from the previous
    target's solution first, so a program's path keeps its configuration.
    """
    t = np.asarray(targets, dtype=float)
    seeds_arr = _seed_list(model.calibrated, seeds)
    n = t.shape[0]
    q_out = np.zeros((n, model.calibrated.dof))
    residual = np.zeros(n)
    ok = np.zeros(n, dtype=bool)
    previous: Array | None = None
    for i in range(n):
        own = seeds_arr[i] if len(seeds_arr) == n else None
        tries = [s for s in (own, previous) if s is not None] + list(seeds_arr if len(seeds_arr) != n else [])
        q, _, conv = _ik(model.calibrated, t[i], np.array(tries), model.tool)
        previous = q
        q = model.command_for(q)
        # The command for a deflecting joint differs from the IK solution: it too must be in range.
        q_out[i], ok[i] = q, conv and bool(model.calibrated.within_limits(q))
        reached = model.real_tool(q)
        residual[i] = float(np.linalg.norm(reached[:3, 3] - (t[i] if t[i].shape == (3,) else t[i][:3, 3])))
    return Compensated(q_out, t, residual, ok)


def filtered_targets(
    model: CompensationModel, desired: Array, seeds: Array | None = None, iterations: int = 10, tol: float = 1e-8,
) -> Compensated:
    """The Cartesian targets to send to the nominal controller so the real robot reaches ``desired``.

    Returns the filtered targets, the joint values the controller's nominal IK gives for them (what
    the robot will do), and the remaining predicted error (m) of the real robot at the desired point.
    """
    d = np.asarray(desired, dtype=float)
    seeds_arr = _seed_list(model.nominal, seeds)
    n = d.shape[0]
    sent = d.copy()
    q_out = np.zeros((n, model.nominal.dof))
    residual = np.zeros(n)
    ok = np.zeros(n, dtype=bool)
    ctool = model.controller_tool
    previous: Array | None = None
    for i in range(n):
        own = seeds_arr[i] if len(seeds_arr) == n else None
        tries = np.array([s for s in (own, previous) if s is not None]
                         + list(seeds_arr if len(seeds_arr) != n else []))
        target = d[i].copy()
        q = tries[0]
        err = np.inf
        for _ in range(iterations):
            q, _, _ = _ik(model.nominal, target, np.vstack([q[None, :], tries]), ctool)
            reached = model.real_tool(q)
            if d[i].shape == (3,):
                delta = d[i] - reached[:3, 3]
                target = target + delta
                err = float(np.linalg.norm(delta))
            else:
                e = pose_error(reached, d[i])
                target = target.copy()
                target[:3, 3] += e[:3]
                target[:3, :3] = se3.exp3(e[3:]) @ target[:3, :3]
                err = float(np.linalg.norm(e[:3]) + 0.5 * np.linalg.norm(e[3:]))
            if err < tol:
                break
        q, _, _ = _ik(model.nominal, target, np.vstack([q[None, :], tries]), ctool)
        reached = model.real_tool(q)
        want = d[i] if d[i].shape == (3,) else d[i][:3, 3]
        residual[i] = float(np.linalg.norm(reached[:3, 3] - want))
        ok[i] = residual[i] < max(tol, 1e-6)
        sent[i], q_out[i] = target, q
        previous = q
    return Compensated(q_out, sent, residual, ok)


def apply_region_offsets(targets: Array, offsets: Array) -> Array:
    """Program points moved by their region's TCP offset.

    ``offsets`` (P, 3) are in the tool frame of each target (what the non-parametric method
    identifies: the average error the robot makes there). Moving the TCP definition by the offset
    is the same as commanding the target moved by ``-R offset`` with the original TCP; for
    position targets (P, 3) the offsets must already be in the base frame.
    """
    t = np.asarray(targets, dtype=float)
    off = np.asarray(offsets, dtype=float)
    if t.ndim == 2:
        result: Array = t - off
        return result
    out = t.copy()
    out[:, :3, 3] -= np.einsum("pij,pj->pi", t[:, :3, :3], off)
    return out


def offset_tcp(tcp: Array, offset: Array) -> Array:
    """The TCP (tip -> tool, 4 x 4) moved by a region offset given in the tool frame."""
    out = np.asarray(tcp, dtype=float).copy()
    out[:3, 3] += out[:3, :3] @ np.asarray(offset, dtype=float)
    return out
