"""Identification: Levenberg-Marquardt on the identifiable parameters, with before/after figures.

``calibrate`` is what the CLI, the campaign engine and the benchmarks call. Steps:

1. start the instrument->base transform by rigid registration of the nominal predictions onto the
   measurements (the IRB120 paper's §2.3, done as a proper rigid fit);
2. find the identifiable parameters (pivoted QR of the scaled regressor) and refuse data that
   cannot identify what a well-spread pose set would;
3. "before": fit base and markers only, with the nominal kinematics (how the seeds measure the
   uncalibrated robot); "after": fit every identifiable parameter;
4. standard errors from the weighted Jacobian at the solution, scaled by the reduced chi-square;
   correlations; error statistics on the calibration and validation sets.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

from calsvc.core import se3
from calsvc.core.chain import SerialChain
from calsvc.core.errormodel import ErrorModel
from calsvc.core.frames import register
from calsvc.core.identifiability import Identifiability, analyse
from calsvc.core.observations import Observations
from calsvc.core.se3 import Array
from calsvc.core.stats import ErrorStats, error_stats, position_errors, robust_sigma
from calsvc.core.threads import single_blas_thread


class InsufficientData(ValueError):
    """The observations cannot identify the parameters a well-spread pose set would."""


@dataclass(frozen=True)
class IdentifyOptions:
    loss: Literal["linear", "soft_l1", "huber"] = "linear"
    robust_scale: float = 3.0
    """With a robust loss: residuals beyond this many sigma are down-weighted."""
    default_sigma: float = 50e-6
    """Position 1-sigma (m) for rows without their own uncertainty."""
    angular_sigma: float = 0.5e-3
    """Orientation 1-sigma (rad) for full-pose rows."""
    tol: float = 1e-6
    """Relative threshold on the pivoted-QR diagonal below which a parameter is not identifiable."""
    max_iterations: int = 100
    fit_base: bool = True
    fit_markers: bool = True
    fixed: tuple[str, ...] = ()
    """Parameter names (or prefixes ending in '.') held at their start value."""
    free: tuple[str, ...] | None = None
    """When given, only these parameters (or prefixes ending in '.') may be identified."""
    outlier_sigma: float = 5.0
    refit_without_outliers: bool = True
    """With a robust loss: fit again, plainly, without the observations the robust fit flagged."""
    check_data: bool = True
    condition_warning: float = 1e3


@dataclass
class ParameterEstimate:
    name: str
    value: float
    std: float
    unit: str


@dataclass
class Fit:
    x: Array
    iterations: int
    cost: float
    success: bool
    message: str


@dataclass
class CalibrationResult:
    model: ErrorModel
    x: Array
    x_before: Array
    identifiability: Identifiability
    parameters: list[ParameterEstimate]
    statistics: dict[str, dict[str, ErrorStats]]
    per_marker: dict[str, dict[str, ErrorStats]]
    correlations: list[tuple[str, str, float]]
    outliers: np.ndarray
    reduced_chi2: float
    iterations: int
    seconds: float
    warnings: list[str] = field(default_factory=list)

    @property
    def chain(self) -> SerialChain:
        return self.model.calibrated_chain(self.x)

    @property
    def base(self) -> Array:
        return self.model.base(self.x)

    @property
    def markers(self) -> dict[str, Array]:
        return {m: self.model.marker_pose(self.x, m) for m in self.model.markers}

    def predict(self, obs: Observations) -> Array:
        return self.model.predict(self.x, obs)[:, :3, 3]

    def predict_before(self, obs: Observations) -> Array:
        return self.model.predict(self.x_before, obs)[:, :3, 3]

    def report(self) -> dict[str, Any]:
        ident = self.identifiability
        return {
            "robot": self.model.chain.name,
            "tip": self.model.chain.tip_frame,
            "markers": {m: _pose_dict(t) for m, t in self.markers.items()},
            "base_in_measurement": _pose_dict(self.base),
            "parameters": [p.__dict__ for p in self.parameters],
            "identifiable": len(ident.kept),
            "candidates": len(ident.kept) + len(ident.dropped),
            "dropped": [
                {"name": d.name, "reason": d.reason,
                 "absorbed_by": [{"name": n, "coefficient": c} for n, c in d.absorbed_by]}
                for d in ident.dropped
            ],
            "condition_number": ident.condition,
            "correlations": [{"a": a, "b": b, "rho": r} for a, b, r in self.correlations],
            "statistics": {
                s: {phase: st.as_dict() for phase, st in v.items()} for s, v in self.statistics.items()
            },
            "per_marker": {
                m: {phase: st.as_dict() for phase, st in v.items()} for m, v in self.per_marker.items()
            },
            "outliers": int(np.sum(self.outliers)),
            "reduced_chi2": self.reduced_chi2,
            "iterations": self.iterations,
            "seconds": self.seconds,
            "warnings": self.warnings,
            "units": {"length": "m", "angle": "rad"},
        }


def _pose_dict(t: Array) -> dict[str, list[float]]:
    return {"xyz": [float(v) for v in t[:3, 3]], "quaternion": [float(v) for v in se3.matrix_to_quat(t[:3, :3])]}


def _matches(name: str, patterns: tuple[str, ...]) -> bool:
    return any(name == p or (p.endswith(".") and name.startswith(p)) for p in patterns)


class _Problem:
    """Weighted residuals and Jacobian for a subset of the parameters, with a one-entry cache."""

    def __init__(self, model: ErrorModel, obs: Observations, active: list[int], x0: Array,
                 options: IdentifyOptions, shared: dict[bytes, tuple[Array, Array]] | None = None) -> None:
        self.model, self.obs, self.active, self.x0 = model, obs, active, x0
        # Full-parameter evaluations shared between the problems of one calibration (the
        # identifiability probe and the fit start at the same point).
        self.shared = {} if shared is None else shared
        self.joints = any(not model.names[i].startswith(("base.", "marker.")) for i in active)
        sigma = obs.sigma if obs.sigma is not None else np.full(obs.rows, options.default_sigma)
        sigma = np.where(np.isfinite(sigma) & (sigma > 0), sigma, options.default_sigma)
        if obs.full_pose:
            w = np.column_stack([np.repeat(1.0 / sigma[:, None], 3, 1), np.full((obs.rows, 3),
                                 1.0 / options.angular_sigma)])
        else:
            w = np.repeat(1.0 / sigma[:, None], 3, 1)
        self.weights = w.reshape(-1)
        self.angular = 1.0 if obs.full_pose else 0.0
        self._key: bytes | None = None
        self._rkey: bytes | None = None
        self._r = self._j = np.empty(0)

    def full(self, z: Array) -> Array:
        x = self.x0.copy()
        x[self.active] = z
        return x

    def residuals(self, z: Array) -> Array:
        key = z.tobytes()
        if key != self._key and key != self._rkey:
            self._r = self.model.residuals(self.full(z), self.obs, self.angular) * self.weights
            self._rkey = key
        return self._r

    def jacobian(self, z: Array) -> Array:
        key = z.tobytes()
        if key != self._key:
            x = self.full(z)
            xkey = x.tobytes() + bytes([self.joints])
            if xkey not in self.shared:
                # One entry: a large data set's Jacobian is hundreds of MB; the probe and the fit
                # that starts at the same point share it, later points need their own anyway.
                self.shared.clear()
                self.shared[xkey] = self.model.residuals_and_jacobian(x, self.obs, self.angular, joints=self.joints)
            r, j = self.shared[xkey]
            self._r = r * self.weights
            self._j = j[:, self.active]  # a copy, weighted in place
            self._j *= self.weights[:, None]
            self._key = self._rkey = key
        return self._j


def _solve(problem: _Problem, options: IdentifyOptions) -> Fit:
    z0 = problem.x0[problem.active]
    if not problem.active:
        return Fit(problem.x0.copy(), 0, float(0.5 * np.sum(problem.residuals(z0) ** 2)), True, "nothing to fit")
    if options.loss == "linear":
        return _levenberg_marquardt(problem, z0, options.max_iterations)
    from scipy.optimize import least_squares  # robust losses only: scipy.optimize is slow to import

    sol = least_squares(
        problem.residuals, z0, jac=problem.jacobian, method="trf", loss=options.loss,
        f_scale=options.robust_scale, x_scale="jac", xtol=1e-10, ftol=1e-10, gtol=1e-10,
        max_nfev=options.max_iterations,
    )
    return Fit(problem.full(sol.x), int(sol.nfev), float(sol.cost), bool(sol.success), str(sol.message))


def _levenberg_marquardt(problem: _Problem, z: Array, max_iterations: int) -> Fit:
    """Levenberg-Marquardt with Jacobi column scaling and Nielsen's damping update.

    The problems here are mildly non-linear and small (tens of parameters), so a direct solve of
    the damped normal equations on unit-norm columns is accurate and needs few evaluations.
    """
    r = problem.residuals(z)
    cost = float(r @ r)
    jac = problem.jacobian(z)
    lam, nu = 1e-4, 2.0
    for iteration in range(1, max_iterations + 1):
        scale = np.linalg.norm(jac, axis=0)
        scale = np.where(scale > 0, scale, 1.0)
        # The normal equations of the unit-norm columns, without a scaled copy of the Jacobian.
        a = (jac.T @ jac) / np.outer(scale, scale)
        g = (jac.T @ r) / scale
        step = np.linalg.solve(a + lam * np.eye(len(g)), -g)
        predicted = float(step @ (lam * step - g))
        if predicted <= 1e-12 * cost:  # the model promises nothing more: at the minimum
            return Fit(problem.full(z), iteration, 0.5 * cost, True, "converged")
        trial = z + step / scale
        r_trial = problem.residuals(trial)
        cost_trial = float(r_trial @ r_trial)
        rho = (cost - cost_trial) / predicted
        if rho > 0:
            small_step = np.linalg.norm(step) <= 1e-10 * (1.0 + np.linalg.norm(z * scale))
            converged = cost - cost_trial <= 1e-12 * cost or small_step
            z, r, cost = trial, r_trial, cost_trial
            if converged:
                return Fit(problem.full(z), iteration, 0.5 * cost, True, "converged")
            jac = problem.jacobian(z)
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
        else:
            if lam > 1e12:
                return Fit(problem.full(z), iteration, 0.5 * cost, True, "no further decrease")
            lam *= nu
            nu *= 2.0
    # At the limit: a fit whose remaining Gauss-Newton step would lower chi-square by less than
    # 1e-3 (the parameters would move by a few hundredths of their standard errors) has converged.
    scale = np.linalg.norm(jac, axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    g = (jac.T @ r) / scale
    remaining = float(-g @ np.linalg.lstsq((jac.T @ jac) / np.outer(scale, scale), -g, rcond=None)[0])
    if remaining <= max(1e-3, 1e-9 * cost):
        return Fit(problem.full(z), max_iterations, 0.5 * cost, True, "converged (within tolerance at the limit)")
    return Fit(problem.full(z), max_iterations, 0.5 * cost, False, "iteration limit reached")


def _flag_outliers(model: ErrorModel, x: Array, obs: Observations, opts: IdentifyOptions) -> np.ndarray:
    """Observations whose error is far beyond the typical one (median + robust sigma)."""
    e_cal = position_errors(model.predict(x, obs)[:, :3, 3], obs.position)
    spread = robust_sigma(e_cal) + float(np.median(e_cal))
    flagged: np.ndarray = e_cal > opts.outlier_sigma * max(spread, 1e-12)
    return flagged


def initial_base(chain: SerialChain, obs: Observations, marker0: Mapping[str, Array]) -> Array:
    """Instrument->base start by rigid registration of nominal marker positions onto measurements."""
    tips = chain.fk(obs.q)
    start = {m: (np.asarray(marker0.get(m, np.zeros(3)), dtype=float).reshape(-1)[:3]
                 if np.asarray(marker0.get(m, np.zeros(3))).shape != (4, 4)
                 else np.asarray(marker0[m], dtype=float)[:3, 3]) for m in obs.markers}
    offsets = np.array([start[m] for m in obs.marker])
    nominal = np.einsum("rij,rj->ri", tips[:, :3, :3], offsets) + tips[:, :3, 3]
    return register(nominal, obs.position)


_RANK_CACHE: dict[bytes, int] = {}


def structural_rank(
    model: ErrorModel, candidates: list[int], tol: float, x: Array | None = None, seed: int = 7
) -> int:
    """The rank a generous random pose set reaches: what the data should be able to identify.

    Cached on everything it depends on (geometry, markers rounded to 0.1 mm, candidates, tolerance).
    """
    at = np.zeros(model.size) if x is None else x
    parts = [np.concatenate([j.placement.ravel() for j in model.chain.joints]), model.chain.tip.ravel(),
             np.round(at[6 + 6 * model.chain.dof:], 4), np.array(candidates, dtype=float),
             np.array([tol, seed, float(model.full_pose)])]
    key = b"".join(p.tobytes() for p in parts) + "\0".join([type(model).__name__, *model.markers]).encode()
    if key in _RANK_CACHE:
        return _RANK_CACHE[key]
    if len(_RANK_CACHE) > 64:
        _RANK_CACHE.clear()
    _RANK_CACHE[key] = rank = _structural_rank(model, candidates, tol, at, seed)
    return rank


def _structural_rank(model: ErrorModel, candidates: list[int], tol: float, at: Array, seed: int) -> int:
    rng = np.random.default_rng(seed)
    lo, hi = model.chain.lower, model.chain.upper
    lo, hi = np.maximum(lo, -np.pi), np.minimum(hi, np.pi)
    n_pose = 4 * model.chain.dof + 6
    q = rng.uniform(lo, hi, (n_pose, model.chain.dof))
    markers = list(model.markers)
    obs = Observations(
        pose=np.repeat(np.arange(n_pose), len(markers)), q=np.repeat(q, len(markers), axis=0),
        marker=tuple(markers * n_pose), position=np.zeros((n_pose * len(markers), 3)),
        quaternion=np.tile([0.0, 0, 0, 1], (n_pose * len(markers), 1)) if model.full_pose else None,
    )
    _, jac = model.residuals_and_jacobian(at, obs, 1.0 if model.full_pose else 0.0)
    return analyse(jac, model.names, tol, candidates).rank


@single_blas_thread
def calibrate(
    chain: SerialChain,
    observations: Observations,
    validation: Observations | None = None,
    marker0: Mapping[str, Array] | None = None,
    base0: Array | None = None,
    options: IdentifyOptions | None = None,
    model_factory: Callable[[Array], ErrorModel] | None = None,
) -> CalibrationResult:
    """Identify ``chain``'s real geometry, base and markers from ``observations``.

    ``model_factory(base0)`` builds a richer error model than the geometric one (e.g. with joint
    compliance, :func:`calsvc.core.compliance.calibrate_compliant`); the procedure is the same.
    """
    opts = options or IdentifyOptions()
    started = time.perf_counter()
    marker0 = dict(marker0 or {})
    obs = observations
    markers = obs.markers
    if validation is not None:
        extra = set(validation.markers) - set(markers)
        if extra:
            raise ValueError(f"validation markers not in the calibration set: {sorted(extra)}")
    b0 = initial_base(chain, obs, marker0) if base0 is None else np.asarray(base0, dtype=float)
    model = (ErrorModel(chain, markers, base0=b0, marker0=marker0, full_pose=obs.full_pose)
             if model_factory is None else model_factory(b0))
    x0 = np.zeros(model.size)
    candidates = [
        i for i, n in enumerate(model.names)
        if not _matches(n, opts.fixed)
        and (opts.free is None or _matches(n, opts.free))
        and (opts.fit_base or not n.startswith("base."))
        and (opts.fit_markers or not n.startswith("marker."))
    ]
    # Before: nominal kinematics, base and markers fitted (also the point where identifiability
    # is judged, so a marker that starts on the last joint axis does not hide that axis).
    frame_candidates = [i for i in candidates if model.names[i].startswith(("base.", "marker."))]
    frame_kept: list[int] = []
    if frame_candidates:
        frame_probe = _Problem(model, obs, frame_candidates, x0, opts)
        local = analyse(frame_probe.jacobian(x0[frame_candidates]), [model.names[i] for i in frame_candidates],
                        opts.tol)
        frame_kept = [frame_candidates[i] for i in local.kept]
        del frame_probe  # its Jacobian copies
    before = _solve(_Problem(model, obs, frame_kept, x0, opts), opts)
    shared: dict[bytes, tuple[Array, Array]] = {}
    probe = _Problem(model, obs, list(range(model.size)), before.x, opts, shared)
    ident = analyse(probe.jacobian(before.x), model.names, opts.tol, candidates)
    del probe  # its weighted copy of the full Jacobian
    warnings: list[str] = []
    if opts.check_data:
        needed = structural_rank(model, candidates, opts.tol, before.x)
        if ident.rank < needed:
            rows_per_pose = 6 if obs.full_pose else 3 * len(markers)
            min_poses = int(np.ceil(needed / rows_per_pose)) + 1
            raise InsufficientData(
                f"{obs.n_poses} poses identify only {ident.rank} of the {needed} identifiable parameters; "
                f"measure at least {max(min_poses, 2 * min_poses)} well-spread poses"
            )
    if ident.condition > opts.condition_warning:
        warnings.append(
            f"condition number {ident.condition:.3g}: the poses are poorly spread, some parameters are weakly "
            "determined (spread the joints over more of their range)"
        )
    after_problem = _Problem(model, obs, ident.kept, before.x, opts, shared)
    after = _solve(after_problem, opts)
    if not after.success:
        warnings.append(f"the solver stopped early: {after.message}")
    x = after.x
    outliers = _flag_outliers(model, x, obs, opts)
    if opts.loss != "linear" and opts.refit_without_outliers and np.any(outliers):
        # The robust loss finds the outliers but still leans on them a little; the plain fit of what
        # is left is the estimate (and its covariance the honest one).
        plain = replace(opts, loss="linear")
        after_problem = _Problem(model, obs.subset(~outliers), ident.kept, x, plain)
        after = _solve(after_problem, plain)
        x = after.x
    # Uncertainty.
    r = after_problem.residuals(x[ident.kept])
    jac = after_problem.jacobian(x[ident.kept])
    dof = max(r.size - len(ident.kept), 1)
    reduced = float(r @ r / dof)
    norms = np.linalg.norm(jac, axis=0)
    scale = np.where(norms > 0, norms, 1.0)
    normal = (jac.T @ jac) / np.outer(scale, scale)
    try:
        cov_s = np.linalg.inv(normal)
    except np.linalg.LinAlgError:
        cov_s = np.linalg.pinv(normal)
    cov = cov_s / np.outer(scale, scale) * reduced
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    kinds = model.kinds()
    parameters = [
        ParameterEstimate(model.names[i], float(x[i]), float(s), model.UNITS[kinds[i]])
        for i, s in zip(ident.kept, std, strict=True)
    ]
    d = np.sqrt(np.diag(cov_s))
    corr = cov_s / np.outer(d, d)
    correlations = [
        (model.names[ident.kept[a]], model.names[ident.kept[b]], float(corr[a, b]))
        for a in range(len(ident.kept)) for b in range(a + 1, len(ident.kept)) if abs(corr[a, b]) > 0.95
    ]
    correlations.sort(key=lambda t: -abs(t[2]))
    # Statistics.
    statistics: dict[str, dict[str, ErrorStats]] = {}
    per_marker: dict[str, dict[str, ErrorStats]] = {}
    sets = {"calibration": obs} | ({"validation": validation} if validation is not None else {})
    for label, data in sets.items():
        e_before = position_errors(model.predict(before.x, data)[:, :3, 3], data.position)
        e_after = position_errors(model.predict(x, data)[:, :3, 3], data.position)
        statistics[label] = {"before": error_stats(e_before), "after": error_stats(e_after)}
        names_arr = np.array(data.marker, dtype=object)
        for m in data.markers:
            sel = names_arr == m
            per_marker.setdefault(m, {})[f"{label}_before"] = error_stats(e_before[sel])
            per_marker[m][f"{label}_after"] = error_stats(e_after[sel])
    if np.any(outliers):
        warnings.append(f"{int(outliers.sum())} observations look like outliers (> {opts.outlier_sigma:g} x typical)")
    return CalibrationResult(
        model=model, x=x, x_before=before.x, identifiability=ident, parameters=parameters,
        statistics=statistics, per_marker=per_marker, correlations=correlations, outliers=outliers,
        reduced_chi2=reduced, iterations=after.iterations, seconds=time.perf_counter() - started,
        warnings=warnings,
    )
