"""Inverse kinematics: damped least squares on the chain's forward kinematics.

- :func:`solve_position` brings a point fixed in the tip frame (a marker, or the tip origin) to a
  target position in the base frame. Orientation is left to the redundancy: the solution stays
  close to the seed, so the seed chooses the wrist attitude.
- :func:`solve_pose` brings a tool frame to a full target pose (position and orientation);
  :func:`solve_pose_from` tries several seeds in turn.
- :func:`solve_batch` / :func:`solve_multistart` solve many targets at once (damped least squares
  on stacked Jacobians) on any batched forward kinematics (:data:`Kinematics`), e.g.
  :func:`chain_kinematics`.

Steps are projected onto the joint limits, so a returned solution is always within them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from calsvc.core import se3
from calsvc.core.chain import SerialChain
from calsvc.core.se3 import Array
from calsvc.core.threads import single_blas_thread


@dataclass(frozen=True)
class IKResult:
    q: Array
    error: float
    """Distance (m) from the reached point to the target."""
    iterations: int
    converged: bool


def _cross(a: Array, b: Array) -> Array:
    """Row-wise a x b for (N, 3) arrays: np.cross's arithmetic, without its per-call overhead."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _axes(chain: SerialChain, frames: Array) -> tuple[Array, Array]:
    """Each joint's axis (N, 3) and origin (N, 3) in the base frame, from frames (N, 4, 4)."""
    axes = np.array([frames[j, :3, :3] @ joint.axis for j, joint in enumerate(chain.joints)])
    return axes, frames[:, :3, 3]


def point_jacobian(chain: SerialChain, q: Array, offset: Array | None = None) -> tuple[Array, Array]:
    """The point's position (3,) and its position Jacobian (3, N) at joint values q (N,)."""
    frames, tip = chain.frames(np.asarray(q, dtype=float)[None, :])
    local = np.zeros(3) if offset is None else np.asarray(offset, dtype=float)
    p: Array = tip[0, :3, :3] @ local + tip[0, :3, 3]
    axes, origins = _axes(chain, frames[0])
    jac: Array = np.where(chain.revolute[:, None], _cross(axes, p - origins), axes).T.copy()
    return p, jac


def solve_position(
    chain: SerialChain,
    target: Array,
    seed: Array,
    offset: Array | None = None,
    lower: Array | None = None,
    upper: Array | None = None,
    tol: float = 1e-7,
    damping: float = 0.05,
    max_iterations: int = 200,
) -> IKResult:
    """Joint values within [lower, upper] (default: the chain's limits) placing the point at target."""
    lo = chain.lower if lower is None else np.asarray(lower, dtype=float)
    hi = chain.upper if upper is None else np.asarray(upper, dtype=float)
    goal = np.asarray(target, dtype=float).reshape(3)
    q: Array = np.clip(np.asarray(seed, dtype=float).reshape(chain.dof), lo, hi)
    lam2 = damping**2
    error = np.inf
    for iteration in range(1, max_iterations + 1):
        p, jac = point_jacobian(chain, q, offset)
        residual = goal - p
        error = float(np.linalg.norm(residual))
        if error < tol:
            return IKResult(q, error, iteration, True)
        # Damping scaled to the residual: large steps far away, Gauss-Newton near the solution.
        lam = lam2 * min(1.0, error)
        step = jac.T @ np.linalg.solve(jac @ jac.T + lam * np.eye(3), residual)
        q = np.clip(q + step, lo, hi)
    p, _ = point_jacobian(chain, q, offset)
    error = float(np.linalg.norm(goal - p))
    return IKResult(q, error, max_iterations, error < tol)


def solve_many(
    chain: SerialChain,
    targets: Array,
    seeds: Array,
    offset: Array | None = None,
    lower: Array | None = None,
    upper: Array | None = None,
    tol: float = 1e-7,
) -> list[IKResult]:
    """One solve per target; each target tries its own seed, then the others, keeping the best."""
    seeds_arr = np.atleast_2d(np.asarray(seeds, dtype=float))
    out: list[IKResult] = []
    for i, target in enumerate(np.atleast_2d(np.asarray(targets, dtype=float))):
        order = [i % len(seeds_arr)] + [k for k in range(len(seeds_arr)) if k != i % len(seeds_arr)]
        best: IKResult | None = None
        for k in order:
            result = solve_position(chain, target, seeds_arr[k], offset, lower, upper, tol)
            if best is None or result.error < best.error:
                best = result
            if result.converged:
                break
        assert best is not None
        out.append(best)
    return out


@dataclass(frozen=True)
class PoseIKResult:
    q: Array
    position_error: float
    """m"""
    rotation_error: float
    """rad"""
    iterations: int
    converged: bool


def tool_jacobian(chain: SerialChain, q: Array, tool: Array) -> tuple[Array, Array]:
    """Tool pose (4, 4) and its geometric Jacobian (6, N): rows (linear velocity of the tool point, angular)."""
    frames, tip = chain.frames(np.asarray(q, dtype=float)[None, :])
    pose: Array = tip[0] @ tool
    p = pose[:3, 3]
    axes, origins = _axes(chain, frames[0])
    revolute = chain.revolute[:, None]
    jac = np.zeros((6, chain.dof))
    jac[:3] = np.where(revolute, _cross(axes, p - origins), axes).T
    jac[3:] = np.where(revolute, axes, 0.0).T
    return pose, jac


def pose_error(current: Array, target: Array) -> Array:
    """(dp, dw) in the base frame taking ``current`` to ``target``: dp = t_target - t, exp(dw) R = R_target."""
    dp = target[:3, 3] - current[:3, 3]
    dw = se3.log3(target[:3, :3] @ current[:3, :3].T)
    result: Array = np.concatenate([dp, dw])
    return result


def solve_pose(
    chain: SerialChain,
    target: Array,
    seed: Array,
    tool: Array | None = None,
    lower: Array | None = None,
    upper: Array | None = None,
    tol: float = 1e-9,
    rot_tol: float = 1e-9,
    length_scale: float = 0.5,
    damping: float = 0.05,
    max_iterations: int = 200,
) -> PoseIKResult:
    """Joint values within the limits putting the tool frame at ``target`` (4, 4), from ``seed``.

    Rotation residuals are weighted by ``length_scale`` (m per rad) so both parts count alike.
    """
    lo = chain.lower if lower is None else np.asarray(lower, dtype=float)
    hi = chain.upper if upper is None else np.asarray(upper, dtype=float)
    t_tool = np.eye(4) if tool is None else np.asarray(tool, dtype=float)
    q: Array = np.clip(np.asarray(seed, dtype=float).reshape(chain.dof), lo, hi)
    weight = np.array([1.0, 1.0, 1.0, length_scale, length_scale, length_scale])
    e = np.full(6, np.inf)
    history: list[float] = []
    for iteration in range(1, max_iterations + 1):
        pose, jac = tool_jacobian(chain, q, t_tool)
        e = pose_error(pose, target)
        if np.linalg.norm(e[:3]) < tol and np.linalg.norm(e[3:]) < rot_tol:
            return PoseIKResult(q, float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:])), iteration, True)
        jw = jac * weight[:, None]
        ew = e * weight
        history.append(float(np.linalg.norm(ew)))
        # Near a solution the steps are Gauss-Newton steps and the error falls fast; one that has
        # stopped falling is held off by a joint limit or out of reach: give up early.
        if len(history) > 12 and history[-1] > 0.5 * history[-11]:
            break
        lam = damping**2 * min(1.0, float(np.linalg.norm(ew)))
        step = jw.T @ np.linalg.solve(jw @ jw.T + lam * np.eye(6), ew)
        q = np.clip(q + step, lo, hi)
    pose, _ = tool_jacobian(chain, q, t_tool)
    e = pose_error(pose, target)
    pe, re = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
    return PoseIKResult(q, pe, re, len(history), pe < tol and re < rot_tol)


def solve_pose_from(chain: SerialChain, target: Array, seeds: list[Array] | tuple[Array, ...], *,
                    lower: Array | None = None, upper: Array | None = None, tol: float = 1e-9,
                    rot_tol: float = 1e-9) -> PoseIKResult | None:
    """The first converged :func:`solve_pose` solution from the seeds in order, or None."""
    for seed in seeds:
        result = solve_pose(chain, target, seed, lower=lower, upper=upper, tol=tol, rot_tol=rot_tol)
        if result.converged:
            return result
    return None


# --- batched inverse kinematics ------------------------------------------------------------------

Kinematics = Callable[[Array], tuple[Array, Array]]
"""Joint values (B, N) -> tool poses (B, 4, 4) and geometric Jacobians (B, 6, N) in the base frame.

Jacobian rows are the tool point's linear velocity and the angular velocity. Any model fits
(a chain with a tool, a model with non-geometric terms): :func:`solve_batch` only calls it."""


def chain_kinematics(chain: SerialChain, tool: Array | None = None) -> Kinematics:
    """Batched forward kinematics and Jacobian of ``chain`` with ``tool`` (tip -> tool, 4 x 4).

    Everything is held component-major, one contiguous length-B row per component: the rotation
    as ``col[k, i]`` = R[i, k] (3, 3, B), so a fixed rotation is one (3, 3) x (3, 3B) product (or a
    relabelling of columns for a signed permutation), a joint turning about a coordinate axis
    (every DH-derived chain) mixes two columns, other axes use Rodrigues' formula. The Jacobian is
    built as (6, N, B) and returned as its (B, 6, N) view. A batch of 10,000 joint vectors costs
    a few milliseconds.
    """
    t_tool = chain.tip @ (np.eye(4) if tool is None else np.asarray(tool, dtype=float))
    steps: list[_Step] = []
    for joint in chain.joints:
        steps += [_move(joint.placement[:3, 3]), _turn(joint.placement[:3, :3]), _joint_step(joint.axis, joint.kind)]
    steps += [_move(t_tool[:3, 3]), _turn(t_tool[:3, :3])]
    n = chain.dof
    revolute = np.array([j.kind == "revolute" for j in chain.joints])

    def kinematics(q: Array) -> tuple[Array, Array]:
        qt = np.asarray(q, dtype=float).reshape(-1, n).T
        b = qt.shape[1]
        state = _State(b, n, qt)
        for step in steps:
            step(state)
        col, pos = state.col, state.pos
        pose = np.zeros((b, 4, 4))
        pose[:, :3, :3] = col.transpose(2, 1, 0)
        pose[:, :3, 3] = pos.T
        pose[:, 3, 3] = 1.0
        ax, ay, az = state.axes
        # axis x (tool point - joint origin) for revolute joints, written out per component.
        lx, ly, lz = pos[0] - state.origins[0], pos[1] - state.origins[1], pos[2] - state.origins[2]
        jt = np.zeros((6, n, b))
        jt[0], jt[1], jt[2] = ay * lz - az * ly, az * lx - ax * lz, ax * ly - ay * lx
        jt[3:] = state.axes
        if not revolute.all():
            jt[:3, ~revolute] = state.axes[:, ~revolute]
            jt[3:, ~revolute] = 0.0
        return pose, jt.transpose(2, 0, 1)

    return kinematics


class _State:
    """The running transform of :func:`chain_kinematics`, component-major (see there)."""

    def __init__(self, b: int, n: int, qt: Array) -> None:
        self.col = np.zeros((3, 3, b))
        self.col[0, 0] = self.col[1, 1] = self.col[2, 2] = 1.0
        self.pos = np.zeros((3, b))
        self.axes = np.empty((3, n, b))
        self.origins = np.empty((3, n, b))
        self.qt = qt
        self.joint = 0


_Step = Callable[[_State], None]


def _move(offset: Array) -> _Step:
    """pos += R offset (the placement's translation, in the current frame)."""
    terms = [(i, float(offset[i])) for i in range(3) if abs(offset[i]) > 1e-15]
    vector = np.asarray(offset, dtype=float).copy()

    def step(s: _State) -> None:
        if len(terms) == 3:
            s.pos = s.pos + (vector @ s.col.reshape(3, -1)).reshape(s.pos.shape)
        else:
            for i, v in terms:
                s.pos = s.pos + v * s.col[i]

    return step


def _turn(rotation: Array) -> _Step:
    """R = R rotation: nothing for the identity, a relabelling of columns for a signed permutation
    (DH twists of +-90 deg, to 1e-15), else one small matrix product."""
    r = np.asarray(rotation, dtype=float)
    a = np.abs(r)
    if np.allclose(r, np.eye(3), rtol=0.0, atol=1e-15):
        return lambda s: None
    if np.all((a < 1e-15) | (np.abs(a - 1.0) < 1e-15)):
        perm = np.argmax(a, axis=0)
        signs = np.sign(r[perm, np.arange(3)])

        def relabel(s: _State) -> None:
            s.col = s.col[perm] * signs[:, None, None] if np.any(signs < 0) else s.col[perm]

        return relabel
    r_t = r.T.copy()

    def product(s: _State) -> None:
        s.col = (r_t @ s.col.reshape(3, -1)).reshape(s.col.shape)

    return product


def _joint_step(axis: Array, kind: str) -> _Step:
    """Record the joint's origin and axis, then turn (revolute) or slide (prismatic) by q."""
    axis = np.asarray(axis, dtype=float)
    big = int(np.argmax(np.abs(axis)))
    aligned = abs(abs(axis[big]) - 1.0) < 1e-12
    sign = float(np.sign(axis[big]))
    ci, cj = (big + 1) % 3, (big + 2) % 3
    k_t, kk_t = se3.skew(axis).T.copy(), (se3.skew(axis) @ se3.skew(axis)).T.copy()

    def step(s: _State) -> None:
        j = s.joint
        s.joint += 1
        s.origins[:, j] = s.pos
        ax = sign * s.col[big] if aligned else (axis @ s.col.reshape(3, -1)).reshape(s.pos.shape)
        s.axes[:, j] = ax
        q = s.qt[j]
        if kind != "revolute":
            s.pos = s.pos + q * ax
        elif aligned:
            # About +-e_big the other two columns, in cyclic order, turn: ci' = c ci + s cj,
            # cj' = c cj - s ci (s negated for -e_big).
            sn, cs = sign * np.sin(q), np.cos(q)
            a, b = s.col[ci].copy(), s.col[cj]  # s.col is this state's own array
            s.col[ci] = cs * a + sn * b
            s.col[cj] = cs * b - sn * a
        else:
            flat = s.col.reshape(3, -1)
            s.col = (s.col + np.sin(q) * (k_t @ flat).reshape(s.col.shape)
                     + (1.0 - np.cos(q)) * (kk_t @ flat).reshape(s.col.shape))

    return step


@dataclass(frozen=True)
class BatchIKResult:
    q: Array
    """(P, N) joint values, within the limits."""
    position_error: Array
    """(P,) m"""
    rotation_error: Array
    """(P,) rad (zero for position targets)"""
    iterations: np.ndarray
    converged: np.ndarray
    seed_index: np.ndarray
    """(P,) which seed the answer came from (0: the first / the target's own)."""


@single_blas_thread
def solve_batch(
    kinematics: Kinematics,
    targets: Array,
    seeds: Array,
    lower: Array,
    upper: Array,
    tol: float = 1e-9,
    rot_tol: float = 1e-9,
    length_scale: float = 0.5,
    damping: float = 0.05,
    max_iterations: int = 100,
    patience: int = 10,
) -> BatchIKResult:
    """Damped least squares for every target at once: position targets (P, 3) or poses (P, 4, 4).

    ``seeds`` is (P, N), one start per target. Each iteration evaluates ``kinematics`` on the
    targets still running and solves their 3 x 3 (or 6 x 6) damped systems as one stack; a target
    stops when it converges or stops improving (held off by a limit or out of reach): when its
    error is above half of what it was ``patience`` iterations before.
    """
    t = np.asarray(targets, dtype=float)
    full = t.ndim == 3
    lo, hi = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    q = np.clip(np.array(seeds, dtype=float), lo, hi)
    p_count = q.shape[0]
    m = 6 if full else 3
    weight = np.array([1.0, 1.0, 1.0, length_scale, length_scale, length_scale])[:m]
    pe = np.full(p_count, np.inf)
    re = np.zeros(p_count)
    iterations = np.zeros(p_count, dtype=int)
    converged = np.zeros(p_count, dtype=bool)
    # The rows still running, compacted: their target index, joints, targets and last patience + 1
    # weighted errors (a ring buffer; slot (it + 1) % slots holds the error of patience iterations before).
    active = np.arange(p_count)
    qa, ta = q.copy(), t
    slots = int(patience) + 1
    history = np.full((p_count, slots), np.inf)
    def iterate(qc: Array, tc: Array, hc: Array, it: int) -> tuple[Array, Array, np.ndarray, np.ndarray, Array]:
        """One iteration on a chunk of rows: position and rotation errors, converged, finished,
        and the joints after the step (the finished rows' unchanged); ``hc`` is updated."""
        pose, jac = kinematics(qc)
        if full:
            e = np.concatenate([tc[:, :3, 3] - pose[:, :3, 3],
                                se3.log3(tc[:, :3, :3] @ pose[:, :3, :3].transpose(0, 2, 1))], axis=1)
        else:
            e = tc - pose[:, :3, 3]
        pe_c = np.linalg.norm(e[:, :3], axis=1)
        re_c = np.linalg.norm(e[:, 3:], axis=1) if full else np.zeros(qc.shape[0])
        done = (pe_c < tol) & (re_c < rot_tol)
        ew = e * weight
        norm = np.linalg.norm(ew, axis=1)
        hc[:, it % slots] = norm
        stalled = (it > slots) & (norm > 0.5 * hc[:, (it + 1) % slots])
        finish = done | stalled | (it > max_iterations)
        go: slice | np.ndarray = slice(None) if not finish.any() else np.flatnonzero(~finish)
        moved = qc.copy()
        if not isinstance(go, np.ndarray) or go.size:
            # Component-major (m, N, B) weighted Jacobian: chain_kinematics' own layout (a free transpose).
            jw = jac.transpose(1, 2, 0)[:m][:, :, go] * weight[:, None, None]
            ewt, lam = ew[go].T, damping**2 * np.minimum(1.0, norm[go])
            qg = qc[go]
            step = _dls_step(jw, ewt, lam)
            # A joint at a limit that the step pushes further out is held there and the step taken
            # with the other joints (an active set), instead of losing that part of the step.
            blocked = ((qg <= lo) & (step < 0)) | ((qg >= hi) & (step > 0))
            rows = np.flatnonzero(blocked.any(axis=1))
            if rows.size:
                free = ~blocked[rows]
                step[rows] = _dls_step(jw[:, :, rows] * free.T[None], ewt[:, rows], lam[rows]) * free
            moved[go] = np.clip(qg + step, lo, hi)
        return pe_c, re_c, done, finish, moved

    for it in range(1, max_iterations + 2):
        # In chunks whose stacks stay in cache (about twice as fast per row as 10,000 at once).
        parts = [iterate(qa[s:s + CHUNK], ta[s:s + CHUNK], history[s:s + CHUNK], it)
                 for s in range(0, active.size, CHUNK)]
        pe_a, re_a, done, finish, moved = (parts[0] if len(parts) == 1 else
                                           tuple(np.concatenate(x) for x in zip(*parts, strict=True)))
        if finish.any():
            rows = active[finish]
            q[rows], pe[rows], re[rows] = qa[finish], pe_a[finish], re_a[finish]
            iterations[rows], converged[rows] = it, done[finish]
            keep = ~finish
            active, moved, ta, history = active[keep], moved[keep], ta[keep], history[keep]
            if active.size == 0:
                break
        qa = moved
    return BatchIKResult(q, pe, re, iterations, converged, np.zeros(p_count, dtype=int))


@single_blas_thread
def solve_multistart(
    kinematics: Kinematics,
    targets: Array,
    seeds: Array,
    lower: Array,
    upper: Array,
    own: Array | None = None,
    sample: int = 256,
    pairs: int = 20_000,
    neighbours: int = 4,
    per_round: int = 4,
    own_is_near: bool = False,
    **options: float,
) -> BatchIKResult:
    """:func:`solve_batch` from each target's ``own`` seed (P, N) if given (else the first shared
    seed; ``own`` (P, K, N): K starts per target in order of preference, NaN rows for none, the
    first tried first, the others next, all at once); then, for the targets not yet converged,
    from the solutions of their ``neighbours``
    nearest converged targets, then from the other shared ``seeds`` (S, N), then from the nearest
    converged targets once more. Several starts of one target run at once as (target, start) pairs
    (at most ``pairs`` rows per batch); per target the first converged answer is kept, else the one
    with the lowest error. "Nearest" compares positions, and for pose targets also orientations
    (:data:`NEAR_SCALE` metres per radian). A start near a solution (a neighbour's, the nearest
    sample target's) is given :data:`PATIENCE` iterations to halve its error, a shared start
    :data:`FAR_PATIENCE`, a target's own seed :data:`OWN_PATIENCE` (:data:`PATIENCE` with
    ``own_is_near``: computed starts near a solution, not the user's choice of configuration).

    Without ``own`` and with more than ``2 * sample`` targets, a sample of them is solved first and
    every target starts from its nearest solved sample target's joints."""
    t = np.asarray(targets, dtype=float)
    shared = np.atleast_2d(np.asarray(seeds, dtype=float))
    settings = (sample, pairs, neighbours, per_round)
    n_t = t.shape[0]
    if own is None and n_t > 2 * sample:
        # Many unseeded targets: solve an evenly spaced sample from every shared start, then start
        # each target from the solution of its nearest solved sample target (a few iterations
        # instead of a long walk from a distant start, and neighbours share a configuration).
        picked = np.unique(np.linspace(0, n_t - 1, sample).astype(int))
        first = _multistart(kinematics, t[picked], shared, lower, upper, None, FAR_PATIENCE, settings, options)
        if first.converged.any():
            pool = picked[first.converged]
            points = _points(t, NEAR_SCALE)
            near = np.searchsorted(picked, _nearest(points, pool, np.arange(n_t)))
            res = _multistart(kinematics, t, shared, lower, upper, first.q[near], PATIENCE, settings, options)
            # Report the start configuration the answer descends from: the sample's, or a shared one.
            origin = np.where(res.seed_index == 0, first.seed_index[near], res.seed_index - 1)
            return replace(res, seed_index=origin)
    patience = FAR_PATIENCE if own is None else PATIENCE if own_is_near else OWN_PATIENCE
    return _multistart(kinematics, t, shared, lower, upper, own, patience, settings, options)


CHUNK = 2048
"""Rows per evaluation in :func:`solve_batch`."""

PATIENCE = 5
"""Iterations a start near a solution is given to halve its error before the next start is tried:
from there converging starts halve it every iteration or two; one that has not is held off by a
limit or heads for another configuration."""

FAR_PATIENCE = 6
"""The same for the shared start configurations: far from a solution the first steps gain less
(10,000 unseeded IRB120 poses: 5 loses 7 targets that 6 solves; 10 costs a third more evaluations)."""

OWN_PATIENCE = 10
"""The same for a target's own seed: it chooses the configuration, so it is given more room."""


def _multistart(kinematics: Kinematics, t: Array, shared: Array, lower: Array, upper: Array, own: Array | None,
                patience: int, settings: tuple[int, int, int, int], options: dict[str, float]) -> BatchIKResult:
    """:func:`solve_multistart` without the sampling, the first start given ``patience``."""
    _, pairs, neighbours, per_round = settings
    n_t = t.shape[0]
    own_arr = None if own is None else np.asarray(own, dtype=float)
    alternatives = own_arr[:, 1:] if own_arr is not None and own_arr.ndim == 3 else None
    if own_arr is not None and own_arr.ndim == 3:
        own_arr = own_arr[:, 0]
    first_start = own_arr if own_arr is not None else np.broadcast_to(shared[0], (n_t, shared.shape[1]))
    rest = shared if own is not None else shared[1:]
    offset = 1 if own is not None else 0  # seed_index of rest[k] is k + 1
    res = solve_batch(kinematics, t, first_start, lower, upper, **options, patience=patience)  # type: ignore[arg-type]
    best = replace(res, seed_index=np.zeros(n_t, dtype=int))
    todo = np.flatnonzero(~best.converged)
    near_options = {**options, "patience": PATIENCE}
    far_options = {**options, "patience": FAR_PATIENCE}
    if alternatives is not None and todo.size:
        # The target's other own starts (NaN rows: none), all at once as (target, start) pairs.
        valid = np.all(np.isfinite(alternatives[todo]), axis=2)
        owner, which = np.nonzero(valid)
        if owner.size:
            sub = solve_batch(kinematics, t[todo[owner]], alternatives[todo[owner], which], lower, upper,
                              **options, patience=patience)  # type: ignore[arg-type]
            rows = _first_of_each(sub, owner)
            ids = todo[owner[rows]]
            best = _merge(best, ids, sub, rows, len(rest) + offset + 2 + which[rows])
            todo = np.flatnonzero(~best.converged)
    # From the solutions of the nearest solved targets (a few at once): neighbours share a
    # configuration, and a start that close converges in a few iterations.
    points = _points(t, NEAR_SCALE)
    best, todo = _from_neighbours(kinematics, t, points, best, todo, lower, upper, neighbours,
                                  len(rest) + offset, near_options)
    # The other shared starts, several at once for the targets left: (target, start) pairs in one
    # batch, at most ``pairs`` rows, keeping per target the first start that converges (or the best).
    k = 0
    while todo.size and k < len(rest):
        # A few targets left: all the remaining starts at once (one short batch instead of several
        # rounds, each as long as its slowest row).
        per = len(rest) - k if todo.size * (len(rest) - k) <= ALL_AT_ONCE else per_round
        group = max(1, min(len(rest) - k, pairs // max(todo.size, 1), per))
        starts = rest[k:k + group]
        rep_t = np.repeat(todo, group)
        sub = solve_batch(kinematics, t[rep_t], np.tile(starts, (todo.size, 1)), lower, upper,
                          **far_options)  # type: ignore[arg-type]
        pick, rows = _first_converged(sub, todo.size, group)
        best = _merge(best, todo, sub, rows, k + offset + pick)
        todo = np.flatnonzero(~best.converged)
        k += group
    # Then from the nearest solved targets once more (the solved set grew).
    best, todo = _from_neighbours(kinematics, t, points, best, todo, lower, upper, neighbours,
                                  len(rest) + offset + 1, near_options)
    return best


def _dls_step(jw: Array, ew: Array, lam: Array) -> Array:
    """Damped least-squares steps J^T (J J^T + lam I)^-1 e, (B, N), for component-major Jacobians
    ``jw`` (m, N, B) and errors ``ew`` (m, B). Large stacks form and solve the m x m systems
    across the stack (several times faster than a stacked LAPACK solve); small ones, where the
    count of numpy calls is what costs, in a few stacked calls."""
    m, _, b = jw.shape
    if b < SMALL_STACK:
        j = jw.transpose(2, 0, 1)
        a = j @ j.transpose(0, 2, 1)
        a[:, np.arange(m), np.arange(m)] += lam[:, None]
        small: Array = (j.transpose(0, 2, 1) @ np.linalg.solve(a, ew.T[:, :, None]))[:, :, 0]
        return small
    a = np.empty((m, m, b))
    for i in range(m):
        for k in range(i, m):
            a[i, k] = a[k, i] = np.einsum("nb,nb->b", jw[i], jw[k])
        a[i, i] += lam
    out: Array = np.einsum("mnb,mb->bn", jw, _spd_solve(a, ew))
    return out


SMALL_STACK = 512
"""Below this many rows :func:`_dls_step` uses stacked LAPACK solves (measured crossover)."""


def _spd_solve(a: Array, b: Array) -> Array:
    """x (m, B) with a x = b for symmetric positive definite stacks a (m, m, B), b (m, B):
    Gaussian elimination without pivoting (stable for these matrices), vectorised over the stack."""
    a, x = a.copy(), b.copy()
    m = a.shape[0]
    for j in range(m - 1):
        # The damping keeps the pivots positive; the floor only stops a division by zero.
        factor = a[j + 1:, j] / np.maximum(a[j, j], 1e-300)
        a[j + 1:, j + 1:] -= factor[:, None] * a[j, j + 1:][None]
        x[j + 1:] -= factor * x[j]
    for j in reversed(range(m)):
        if j + 1 < m:
            x[j] -= np.einsum("kb,kb->b", a[j, j + 1:], x[j + 1:])
        x[j] /= np.maximum(a[j, j], 1e-300)
    return x


NEAR_SCALE = 0.25
"""Metres per radian when comparing pose targets for nearness (half the solver's weight: a start
whose position is near converges more often than one whose orientation is; measured on 10,000
IRB120 poses)."""

ALL_AT_ONCE = 1024
"""(target, start) rows below which the shared starts left are tried in one batch, not per_round
at a time."""

POOL = 2048
"""At most this many solved targets are searched for a target's nearest neighbours."""


def _first_of_each(sub: BatchIKResult, owner: np.ndarray) -> np.ndarray:
    """Rows of ``sub``, one per distinct ``owner`` (sorted): its first converged row, else its best."""
    score = np.where(sub.converged, 0.0, 1.0 + sub.position_error + sub.rotation_error)
    order = np.lexsort((np.arange(owner.size), score, owner))
    first: np.ndarray = order[np.unique(owner[order], return_index=True)[1]]
    return first


def _first_converged(sub: BatchIKResult, count: int, group: int) -> tuple[np.ndarray, np.ndarray]:
    """Per target of ``count`` x ``group`` (target, start) rows: the first converged start, else the
    best one (its index in the group, and its row)."""
    score = np.where(sub.converged, 0.0, 1.0 + sub.position_error + sub.rotation_error).reshape(count, group)
    pick = np.argmin(score, axis=1)  # argmin takes the first of ties
    return pick, np.arange(count) * group + pick


def _from_neighbours(kinematics: Kinematics, t: Array, points: Array, best: BatchIKResult, todo: np.ndarray,
                     lower: Array, upper: Array, neighbours: int, index: int, options: dict[str, float]
                     ) -> tuple[BatchIKResult, np.ndarray]:
    """``todo`` solved again from the solutions of their ``neighbours`` nearest solved targets."""
    pool = np.flatnonzero(best.converged)
    if todo.size == 0 or pool.size == 0:
        return best, todo
    if pool.size > POOL:  # an evenly spaced subset: near enough, and the search stays cheap
        pool = pool[np.linspace(0, pool.size - 1, POOL).astype(int)]
    near = _nearest_k(points, pool, todo, min(neighbours, pool.size))
    # The nearest neighbour first (most targets converge from it), then the others for the targets
    # left: the same answers as all at once (rows are independent), without solving the others'
    # starts for targets the nearest one already solved.
    left = np.arange(todo.size)  # rows of ``near`` not yet converged
    for first, last in ((0, 1), (1, near.shape[1])):
        if left.size == 0 or first >= last:
            break
        ids, group = todo[left], last - first
        sub = solve_batch(kinematics, t[np.repeat(ids, group)], best.q[near[left, first:last].reshape(-1)],
                          lower, upper, **options)  # type: ignore[arg-type]
        _, rows = _first_converged(sub, ids.size, group)
        best = _merge(best, ids, sub, rows, np.full(ids.size, index))
        left = left[~best.converged[ids]]
    return best, np.flatnonzero(~best.converged)


def _merge(best: BatchIKResult, todo: np.ndarray, sub: BatchIKResult, rows: np.ndarray, index: np.ndarray
           ) -> BatchIKResult:
    """``best`` with targets ``todo`` replaced by ``sub``'s ``rows`` where those are better."""
    better = sub.converged[rows] | (sub.position_error[rows] + sub.rotation_error[rows]
                                    < best.position_error[todo] + best.rotation_error[todo])
    idx, rows, index = todo[better], rows[better], index[better]
    return BatchIKResult(
        _put(best.q, idx, sub.q[rows]), _put(best.position_error, idx, sub.position_error[rows]),
        _put(best.rotation_error, idx, sub.rotation_error[rows]), _put(best.iterations, idx, sub.iterations[rows]),
        _put(best.converged, idx, sub.converged[rows]), _put(best.seed_index, idx, index),
    )


def spread_seeds(lower: Array, upper: Array, count: int = 24) -> Array:
    """``count`` start configurations: the middle of the range (capped at +-pi), the middle +-1/4 of
    the span, then a fixed quasi-random spread (the same every run)."""
    lo, hi = np.maximum(lower, -np.pi), np.minimum(upper, np.pi)
    mid, span = 0.5 * (lo + hi), hi - lo
    out = [mid, mid + 0.25 * span, mid - 0.25 * span]
    n = len(mid)
    # Halton-like: golden-ratio multiples per joint, shifted per joint.
    phi = (np.sqrt(5.0) - 1.0) / 2.0
    for k in range(1, max(count - 2, 1)):
        frac = np.mod(k * phi * (1.0 + np.arange(n) * np.sqrt(2.0)) + 0.5, 1.0)
        out.append(lo + (0.1 + 0.8 * frac) * span)
    return np.array(out[:count])


def _points(targets: Array, length_scale: float = 0.5) -> Array:
    """Feature vectors whose Euclidean distance compares targets: the position, and for poses also
    the rotation matrix scaled so that a small turn by theta counts as ``length_scale * theta``."""
    if targets.ndim == 2:
        return targets
    rot = targets[:, :3, :3].reshape(-1, 9) * (length_scale / np.sqrt(2.0))
    out: Array = np.concatenate([targets[:, :3, 3], rot], axis=1)
    return out


def _nearest_k(points: Array, pool: np.ndarray, query: np.ndarray, k: int, chunk: int = 512) -> np.ndarray:
    """For each ``query`` index the ``pool`` indices of its ``k`` nearest points, nearest first (Q, k)."""
    out = np.empty((query.size, k), dtype=int)
    ref = points[pool]
    ref2 = np.sum(ref**2, axis=1)
    for s in range(0, query.size, chunk):
        d = ref2[None, :] - 2.0 * points[query[s:s + chunk]] @ ref.T
        rows = np.arange(d.shape[0])
        for j in range(k):  # k argmins: several times faster than an argpartition for small k
            nearest = np.argmin(d, axis=1)
            out[s:s + chunk, j] = pool[nearest]
            d[rows, nearest] = np.inf
    return out


def _nearest(points: Array, pool: np.ndarray, query: np.ndarray, chunk: int = 256) -> np.ndarray:
    """For each ``query`` index the ``pool`` index of the nearest point (brute force in chunks)."""
    out = np.empty(query.size, dtype=int)
    ref = points[pool]
    ref2 = np.sum(ref**2, axis=1)
    for s in range(0, query.size, chunk):
        d = ref2[None, :] - 2.0 * points[query[s:s + chunk]] @ ref.T
        out[s:s + chunk] = pool[np.argmin(d, axis=1)]
    return out


def _put(arr: np.ndarray, idx: np.ndarray, values: np.ndarray) -> np.ndarray:
    out = arr.copy()
    out[idx] = values
    return out
