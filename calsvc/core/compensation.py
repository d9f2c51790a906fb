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

from calsvc.core import closedform, ik, se3
from calsvc.core.chain import SerialChain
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
    kinematics: ik.Kinematics | None = None
    """The real robot's tool poses (B, 4, 4) and Jacobians (B, 6, N) at real joint values (B, N),
    e.g. a model with non-geometric terms; default: ``calibrated`` with ``tool``."""

    def real_kinematics(self) -> ik.Kinematics:
        """Batched tool pose and Jacobian of the real robot at real joint values (see ``kinematics``)."""
        return self.kinematics if self.kinematics is not None else ik.chain_kinematics(self.calibrated, self.tool)

    def real_tools(self, q: Array) -> Array:
        """Where the real robot puts the tool (P, 4, 4) when commanded to joints q (P, N)."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        if self.deflection is not None:
            q = q + self.deflection(q)
        return self.real_kinematics()(q)[0]

    def commands_for(self, q_real: Array) -> Array:
        """Commanded joints (P, N) whose deflected values are ``q_real`` (P, N)."""
        q_real = np.atleast_2d(np.asarray(q_real, dtype=float))
        if self.deflection is None:
            return q_real
        q = q_real.copy()
        for _ in range(5):
            q = q_real - self.deflection(q)
        return q

    def real_tool(self, q: Array) -> Array:
        """Where the real robot puts the tool (4, 4) when commanded to joints q (N,)."""
        result: Array = self.real_tools(np.asarray(q, dtype=float)[None, :])[0]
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
    seed_index: np.ndarray | None = None
    """(P,) which start each IK answer came from: 0 is the target's own seed (or, unseeded, the
    closed-form start or the first shared start configuration); higher values are other start
    configurations, then nearest solved targets."""
    closed_form: bool = False
    """Unseeded pose targets started from the closed-form solution nearest the middle of the joint
    ranges, then from the other ones (:func:`closed_form_starts`)."""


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


def _seeds(chain: SerialChain, seeds: Array | None, n: int) -> tuple[Array | None, Array]:
    """(one seed per target or None, shared start configurations tried for the rest)."""
    spread = ik.spread_seeds(chain.lower, chain.upper)
    if seeds is None:
        return None, spread
    arr = np.atleast_2d(np.asarray(seeds, dtype=float))
    if len(arr) == n:
        return arr, spread
    return None, np.vstack([arr, spread])


def closed_form_starts(chain: SerialChain, tool: Array, targets: Array, lower: Array, upper: Array
                       ) -> Array | None:
    """Start joints (P, 8, N) for tool poses (P, 4, 4): the closed-form solutions of ``chain``
    with ``tool`` (:mod:`calsvc.core.closedform`: an arm with a spherical wrist) within the
    limits, the one nearest the middle of the joint ranges (the first shared start) first, NaN
    rows after the last; where none is inside, first the nearest within :data:`START_MARGIN`,
    clipped, else that middle. None for position targets or a chain of another structure."""
    structure = closedform.arm(chain, tool) if targets.ndim == 3 else None
    if structure is None:
        return None
    ref = ik.spread_seeds(lower, upper, 1)[0]
    solved = closedform.solutions(structure, targets, slack=START_SLACK)
    starts = closedform.ordered_within(solved, ref, lower, upper)
    none = ~np.all(np.isfinite(starts[:, 0]), axis=1)
    # Where none is inside, the ideal arm's solution may be just outside a limit while the real
    # arm's is inside: taken within a margin and clipped, it is still the start nearest that one.
    if none.any():
        near, near_ok = closedform.nearest_within(solved[none], ref, lower - START_MARGIN, upper + START_MARGIN)
        starts[none, 0] = np.where(near_ok[:, None], np.clip(near, lower, upper), ref)
    return starts


START_SLACK = 0.01
"""How far beyond the ideal arm's reach (a fraction of it) a target still gets its stretched arm
as the start (the real arm reaches a little further or less far)."""

SEED_RADIUS = 0.5
"""rad: a seeded pose target starts from the closed-form solution nearest its seed when that is
this close to the seed on every joint (the seed's configuration), else from the seed."""

START_MARGIN = 0.05
"""rad: how far outside a limit an ideal arm's solution may be and still give the start (a
calibrated arm is within about a hundredth of a radian of its ideal one)."""


def _solve(kin: ik.Kinematics, chain: SerialChain, targets: Array, own: Array | None, shared: Array,
           near: bool = False) -> ik.BatchIKResult:
    if targets.ndim == 2:
        return ik.solve_multistart(kin, targets, shared, chain.lower, chain.upper, own=own, own_is_near=near,
                                   tol=1e-9)
    return ik.solve_multistart(kin, targets, shared, chain.lower, chain.upper, own=own, own_is_near=near,
                               tol=1e-9, rot_tol=1e-9)


def _position(t: Array) -> Array:
    out: Array = t[:, :3, 3] if t.ndim == 3 else t
    return out


def corrected_joints(model: CompensationModel, targets: Array, seeds: Array | None = None) -> Compensated:
    """Joint targets from IK on the calibrated model for desired tool poses/positions (base frame).

    All targets are solved at once (:func:`calsvc.core.ik.solve_multistart`): from ``seeds`` (one
    per target: the configuration to stay in), else from a few shared start configurations, then
    from the solution of the nearest solved target. ``Compensated.seed_index`` says which start
    each answer came from (0: the target's own seed, or the first shared one).
    """
    t = np.asarray(targets, dtype=float)
    n = t.shape[0]
    own, shared = _seeds(model.calibrated, seeds, n)
    # The nominal arm's closed form is a few steps from the calibrated one's solution.
    lower, upper = model.calibrated.lower, model.calibrated.upper
    closed: Array | None = None
    if own is None:
        own = closed = closed_form_starts(model.nominal, model.tool, t, lower, upper)
    else:
        own = seed_starts(model.nominal, model.tool, t, own, lower, upper)
    res = _solve(model.real_kinematics(), model.calibrated, t, own, shared, near=closed is not None)
    if model.deflection is None:  # the solver's last evaluation was the real robot at these joints
        q, residual = res.q, res.position_error
    else:
        q = model.commands_for(res.q)
        residual = np.linalg.norm(model.real_tools(q)[:, :3, 3] - _position(t), axis=1)
    # The command for a deflecting joint differs from the IK solution: it too must be in range.
    ok = res.converged & model.calibrated.within_limits(q)
    return Compensated(q, t, residual, ok, res.seed_index, closed is not None)


def seed_starts(chain: SerialChain, tool: Array, targets: Array, seeds: Array, lower: Array, upper: Array) -> Array:
    """Per target (P, N): the closed-form solution of ``chain`` with ``tool`` in the seed's branch
    where it is the seed's configuration (within :data:`SEED_RADIUS` of it on every joint, inside
    the limits), else the seed; the seeds for position targets or a chain of another structure."""
    structure = closedform.arm(chain, tool) if targets.ndim == 3 else None
    if structure is None:
        return seeds
    near = closedform.solution_near(structure, targets, seeds, slack=START_SLACK)
    start, inside = closedform.nearest_within(near[:, None, :], seeds, lower, upper)
    close = inside & np.all(np.abs(start - seeds) < SEED_RADIUS, axis=1)
    result: Array = np.where(close[:, None], start, seeds)
    return result


def filtered_targets(
    model: CompensationModel, desired: Array, seeds: Array | None = None, iterations: int = 10, tol: float = 1e-8,
) -> Compensated:
    """The Cartesian targets to send to the nominal controller so the real robot reaches ``desired``.

    Returns the filtered targets, the joint values the controller's nominal IK gives for them (what
    the robot will do), and the remaining predicted error (m) of the real robot at the desired point.
    Every target is iterated at once; one stops when its error is below ``tol``.
    """
    d = np.asarray(desired, dtype=float)
    n = d.shape[0]
    own, shared = _seeds(model.nominal, seeds, n)
    closed: Array | None = None
    if own is None:
        own = closed = closed_form_starts(model.nominal, model.controller_tool, d, model.nominal.lower,
                                          model.nominal.upper)
    else:
        own = seed_starts(model.nominal, model.controller_tool, d, own, model.nominal.lower, model.nominal.upper)
    nominal_kin = ik.chain_kinematics(model.nominal, model.controller_tool)
    sent = d.copy()
    first = _solve(nominal_kin, model.nominal, sent, own, shared, near=closed is not None)
    q, seed_index = first.q, first.seed_index
    active = np.arange(n)
    for _ in range(iterations):
        if active.size == 0:
            break
        reached = model.real_tools(q[active])
        want = d[active]
        if d.ndim == 2:
            delta = want - reached[:, :3, 3]
            sent[active] = sent[active] + delta
            err = np.linalg.norm(delta, axis=1)
        else:
            dp = want[:, :3, 3] - reached[:, :3, 3]
            dw = se3.log3(want[:, :3, :3] @ reached[:, :3, :3].transpose(0, 2, 1))
            step = sent[active].copy()
            step[:, :3, 3] += dp
            step[:, :3, :3] = se3.exp3(dw) @ step[:, :3, :3]
            sent[active] = step
            err = np.linalg.norm(dp, axis=1) + 0.5 * np.linalg.norm(dw, axis=1)
        active = active[err >= tol]
        if active.size == 0:
            break
        again = _solve(nominal_kin, model.nominal, sent[active], q[active], shared)
        q[active] = again.q
    final = _solve(nominal_kin, model.nominal, sent, q, shared)
    q = final.q
    residual = np.linalg.norm(model.real_tools(q)[:, :3, 3] - _position(d), axis=1)
    ok = residual < max(tol, 1e-6)
    return Compensated(q, sent, residual, ok, seed_index, closed is not None)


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
