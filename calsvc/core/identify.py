"""Identification: Levenberg-Marquardt on the identifiable parameters, with before/after figures.

``calibrate`` is what the CLI, the campaign engine and the benchmarks call. Steps:

1. start the instrument->base transform by rigid registration of the nominal predictions onto the
   measurements (the IRB120 paper's §2.3, done as a proper rigid fit);
2. "before": fit base and markers only, with the nominal kinematics (how the seeds measure the
   uncalibrated robot); refuse degenerate data (markers that do not move with the robot, a before
   error no robot of this size can have);
3. find the identifiable parameters in the gauge order of :mod:`calsvc.core.identifiability`
   (base, markers, then joints), judged at the stated marker offsets (what ``design`` sees), and
   refuse data that cannot identify what a well-spread pose set would;
4. "after": the maximum a posteriori fit of every identifiable parameter: the priors of
   :mod:`calsvc.core.priors` are extra rows of the same Levenberg-Marquardt problem. Poses with a
   gross error (any of their markers) are flagged and the fit repeated without them; the noise is
   estimated from the residuals and the data weighted by it (so the priors weigh what they should);
   parameters whose information comes mostly from the prior are held at their nominal values;
5. posterior standard errors ``(J'WJ / s^2 + P)^-1``, each parameter's share of information from
   the data, correlations; error statistics (positions, and orientations for full poses) on the
   calibration and validation sets, both screened for outlier poses.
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
from calsvc.core.observations import Observations, distinct
from calsvc.core.priors import DEFAULT_GROUPS, Priors
from calsvc.core.se3 import Array
from calsvc.core.stats import ErrorStats, error_stats, median, position_errors, robust_sigma
from calsvc.core.threads import single_blas_thread


class InsufficientData(ValueError):
    """The observations cannot identify the parameters a well-spread pose set would."""


class DegenerateData(InsufficientData):
    """The observations cannot come from this robot moving this marker (refused, not fitted)."""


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
    """A pose is an outlier when one of its markers is off by more than this x (median + robust sigma)."""
    refit_without_outliers: bool = True
    """Fit again (plain loss) without the poses flagged as outliers, until no new one is flagged."""
    max_outlier_fraction: float = 0.25
    """More flagged poses than this share are not rejected (the model, not the data, is wrong): a warning."""
    check_data: bool = True
    condition_warning: float = 1e3
    priors: Priors | None = field(default_factory=Priors)
    """Prior sigma per parameter (:mod:`calsvc.core.priors`); None: maximum likelihood, no prior."""
    min_information: float = 0.5
    """Parameters with less than this share of their information from the data stay at nominal."""
    estimate_noise: bool = True
    """Weight the data by the noise estimated from the residuals (and scale the covariance by it)."""
    noise_warning: float = 3.0
    """Warn when the stated sigma is off by more than this factor (either way)."""
    min_motion: float = 0.1
    """Refuse data whose measured points spread less than this x the nominal model's marker motion."""
    max_before: float = 0.2
    """Refuse data whose before RMS exceeds this x the robot's size (sum of its link lengths)."""


@dataclass
class ParameterEstimate:
    name: str
    value: float
    std: float
    """Posterior standard deviation."""
    unit: str
    prior_std: float | None = None
    """Prior standard deviation (None: free)."""
    information: float = 1.0
    """Share of the parameter's information from the data: 1 - posterior variance / prior variance."""


@dataclass
class HeldParameter:
    """An identifiable parameter the data did not determine: left at its nominal value (not written)."""

    name: str
    unit: str
    prior_std: float
    information: float


@dataclass
class NoiseEstimate:
    """The noise the residuals show against the stated one (per row kind)."""

    stated_sigma: float
    """Position 1-sigma stated (m; the median of the rows' own sigmas when given)."""
    sigma: float
    """Position 1-sigma the residuals show (m)."""
    stated_angular_sigma: float | None = None
    angular_sigma: float | None = None

    @property
    def ratio(self) -> float:
        return self.sigma / self.stated_sigma

    def as_dict(self) -> dict[str, float | None]:
        return {"stated_sigma": self.stated_sigma, "sigma": self.sigma, "ratio": self.ratio,
                "stated_angular_sigma": self.stated_angular_sigma, "angular_sigma": self.angular_sigma,
                "angular_ratio": (self.angular_sigma / self.stated_angular_sigma
                                  if self.angular_sigma is not None and self.stated_angular_sigma else None)}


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
    held: list[HeldParameter] = field(default_factory=list)
    noise: NoiseEstimate | None = None
    orientation: dict[str, dict[str, ErrorStats]] = field(default_factory=dict)
    """Orientation error (rad) before/after per set, for full-pose observations."""
    validation_outliers: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    """Rows of the validation set in poses flagged as outliers (left out of its statistics)."""
    priors: Priors | None = None
    observations_pose: tuple[np.ndarray, np.ndarray] = field(
        default_factory=lambda: (np.zeros(0, dtype=int), np.zeros(0, dtype=int)))
    """Pose id per row of the calibration and validation sets (to name outlier poses)."""
    before_candidates: tuple[str, ...] = ()
    """The base and marker parameters the before fit could move (a later fit may take it over)."""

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
            "held_at_nominal": [h.__dict__ | {"reason": "the data did not determine it (information mostly from "
                                              "the prior): left at the nominal value, not written"}
                                for h in self.held],
            "priors": None if self.priors is None else self.priors.as_dict(),
            "noise": None if self.noise is None else self.noise.as_dict(),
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
            "orientation_statistics": {
                s: {phase: st.as_dict() for phase, st in v.items()} for s, v in self.orientation.items()
            },
            "outliers": int(np.sum(self.outliers)),
            "outlier_poses": {"calibration": _pose_ids(self.outliers, self.observations_pose[0]),
                              "validation": _pose_ids(self.validation_outliers, self.observations_pose[1])},
            "reduced_chi2": self.reduced_chi2,
            "iterations": self.iterations,
            "seconds": self.seconds,
            "warnings": self.warnings,
            "units": {"length": "m", "angle": "rad"},
        }


def _pose_ids(mask: np.ndarray, pose: np.ndarray) -> list[int]:
    if mask.size == 0 or mask.size != pose.size:
        return []
    return [int(p) for p in distinct(pose[mask])]


def _pose_dict(t: Array) -> dict[str, list[float]]:
    return {"xyz": [float(v) for v in t[:3, 3]], "quaternion": [float(v) for v in se3.matrix_to_quat(t[:3, :3])]}


def _matches(name: str, patterns: tuple[str, ...]) -> bool:
    return any(name == p or (p.endswith(".") and name.startswith(p)) for p in patterns)


class _Problem:
    """Weighted residuals and Jacobian for a subset of the parameters (data rows, then prior rows).

    ``prior_sigma`` (per model parameter, inf = free) adds a row ``x_i / sigma_i`` per active
    parameter with a prior; ``noise`` divides the data weights by the noise scale (position,
    angle) the residuals showed. One-entry cache, plus full evaluations shared between problems.
    """

    def __init__(self, model: ErrorModel, obs: Observations, active: list[int], x0: Array,
                 options: IdentifyOptions, shared: dict[bytes, tuple[Array, Array]] | None = None,
                 prior_sigma: Array | None = None, noise: tuple[float, float] = (1.0, 1.0),
                 needed: list[int] | None = None) -> None:
        self.model, self.obs, self.active, self.x0 = model, obs, active, x0
        # Full-parameter evaluations shared between the problems of one calibration (the
        # identifiability probe and the fit start at the same point).
        self.shared = {} if shared is None else shared
        # The joint columns are evaluated only when a parameter that is used (``needed``, default
        # the active ones) is a joint's: base and marker fits leave them zero.
        self.joints = any(not model.names[i].startswith(("base.", "marker.")) for i in
                          (active if needed is None else needed))
        sigma = obs.sigma if obs.sigma is not None else np.full(obs.rows, options.default_sigma)
        sigma = np.where(np.isfinite(sigma) & (sigma > 0), sigma, options.default_sigma)
        self.stated_sigma = median(sigma) if sigma.size else options.default_sigma
        if obs.full_pose:
            w = np.column_stack([np.repeat(1.0 / sigma[:, None], 3, 1), np.full((obs.rows, 3),
                                 1.0 / options.angular_sigma)])
            kind = np.tile([0, 0, 0, 1, 1, 1], obs.rows)
        else:
            w = np.repeat(1.0 / sigma[:, None], 3, 1)
            kind = np.zeros(3 * obs.rows, dtype=int)
        self.stated_weights = w.reshape(-1)
        self.angular_rows = kind == 1
        self.noise = noise
        self.weights = self.stated_weights / np.where(self.angular_rows, noise[1], noise[0])
        self.n_data = self.weights.size
        ps = np.full(len(active), np.inf) if prior_sigma is None else np.asarray(prior_sigma, dtype=float)[active]
        self.prior_w = np.where(np.isfinite(ps), 1.0 / ps, 0.0)
        self.prior_rows = np.flatnonzero(self.prior_w > 0)
        self.angular = 1.0 if obs.full_pose else 0.0
        self._key: bytes | None = None
        self._rkey: bytes | None = None
        self._r = self._j = np.empty(0)

    def full(self, z: Array) -> Array:
        x = self.x0.copy()
        x[self.active] = z
        return x

    def _with_prior(self, r: Array, z: Array) -> Array:
        if not self.prior_rows.size:
            return r
        return np.concatenate([r, self.prior_w[self.prior_rows] * z[self.prior_rows]])

    def residuals(self, z: Array) -> Array:
        key = z.tobytes()
        if key != self._key and key != self._rkey:
            r = self.model.residuals(self.full(z), self.obs, self.angular) * self.weights
            self._r = self._with_prior(r, z)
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
            self._r = self._with_prior(r * self.weights, z)
            # The active columns, weighted, then the prior rows: one array, written in place.
            p = self.prior_rows.size
            jac: Array = np.empty((self.n_data + p, len(self.active)))
            data = jac[: self.n_data]
            data[...] = np.take(j, self.active, axis=1)  # take's own out= path is ten times slower
            data *= self.weights[:, None]
            if p:
                jac[self.n_data :] = 0.0
                jac[self.n_data + np.arange(p), self.prior_rows] = self.prior_w[self.prior_rows]
            self._j = jac
            self._key = self._rkey = key
        return self._j

    def data_residuals(self, z: Array) -> Array:
        """Data rows weighted by the stated sigmas (no noise scale, no prior rows)."""
        r: Array = self.residuals(z)[: self.n_data] / self.weights * self.stated_weights
        return r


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
    jac = problem.jacobian(z)  # first: it evaluates the residuals too, which residuals() then reuses
    r = problem.residuals(z)
    cost = float(r @ r)
    # Start nearly Gauss-Newton: the fits start close (registration, warm starts) and the scaled
    # normal matrix's weak directions (prior-held parameters, eigenvalues well below 1e-4) would be
    # damped into many small steps by a larger start (the cyclic level took 7 iterations, now 3).
    lam, nu = 1e-8, 2.0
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


def _row_errors(model: ErrorModel, x: Array, obs: Observations) -> tuple[Array, Array | None]:
    """Per row: position error (m) and, for full poses, orientation error (rad)."""
    poses = model.predict(x, obs)
    e = position_errors(poses[:, :3, 3], obs.position)
    if obs.quaternion is None:
        return e, None
    rm = se3.quat_to_matrix(obs.quaternion)
    angle: Array = np.linalg.norm(se3.log3(np.swapaxes(rm, -1, -2) @ poses[:, :3, :3]), axis=-1)
    return e, angle


def _far(values: Array, factor: float) -> np.ndarray:
    spread = robust_sigma(values) + median(values)
    far: np.ndarray = values > factor * max(spread, 1e-12)
    return far


def _flag_outliers(model: ErrorModel, x: Array, obs: Observations, opts: IdentifyOptions,
                   errors: tuple[Array, Array | None] | None = None) -> np.ndarray:
    """Rows of the poses where any marker is far beyond the typical error (median + robust sigma):
    a pose with one bad marker is flagged whole (its joint reading or its timing is suspect).
    ``errors``: :func:`_row_errors` at ``x``, if known."""
    e, angle = _row_errors(model, x, obs) if errors is None else errors
    rows = _far(e, opts.outlier_sigma)
    if angle is not None:
        rows |= _far(angle, opts.outlier_sigma)
    flagged: np.ndarray = np.isin(obs.pose, distinct(obs.pose[rows]))
    return flagged


def _check_motion(model: ErrorModel, x: Array, obs: Observations, opts: IdentifyOptions) -> None:
    """Refuse points that do not move with the robot, and before errors no robot of this size has."""
    predicted = model.predict(x, obs)[:, :3, 3]
    spread_measured = float(np.sqrt(np.mean(np.sum((obs.position - obs.position.mean(0)) ** 2, axis=1))))
    spread_nominal = float(np.sqrt(np.mean(np.sum((predicted - predicted.mean(0)) ** 2, axis=1))))
    if spread_nominal > 0 and spread_measured < opts.min_motion * spread_nominal:
        raise DegenerateData(
            f"the measured points spread over {spread_measured * 1e3:.3g} mm (RMS about their centre) while the "
            f"robot moved its markers over {spread_nominal * 1e3:.3g} mm: the instrument is not measuring this "
            "robot's markers (wrong instrument, marker or world?)"
        )
    chain = model.chain
    size = sum(float(np.linalg.norm(j.placement[:3, 3])) for j in chain.joints) + float(
        np.linalg.norm(chain.tip[:3, 3]))
    size += max((float(np.linalg.norm(t[:3, 3])) for t in model.marker_start.values()), default=0.0)
    e = position_errors(predicted, obs.position)
    before = float(np.sqrt(np.mean(e**2)))
    if size > 0 and before > opts.max_before * size:
        raise DegenerateData(
            f"the error before calibration is {before * 1e3:.4g} mm RMS on a robot of {size * 1e3:.4g} mm "
            "(sum of its link lengths): physically implausible, the measurements do not come from this "
            "robot model (wrong robot, joint order or units?)"
        )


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

    Cached on everything it depends on (geometry, the base and markers (their nominal poses and
    offsets) rounded to 0.1 mm, candidates, tolerance, and the model's joint-output terms at those
    poses: a compliant model's gravity torques).
    """
    at = np.zeros(model.size) if x is None else x
    obs = _structural_observations(model, seed)
    marker0 = [np.asarray(model.marker0.get(m, np.zeros(3)), dtype=float).ravel() for m in model.markers]
    parts = [np.concatenate([j.placement.ravel() for j in model.chain.joints]), model.chain.tip.ravel(),
             np.round(at[6 + 6 * model.chain.dof:], 4), np.array(candidates, dtype=float),
             np.array([tol, seed, float(model.full_pose)]), np.round(model.base0.ravel(), 4),
             *(np.round(m0, 4) for m0 in marker0)]
    key = (b"".join(p.tobytes() for p in parts) + "\0".join([type(model).__name__, *model.markers]).encode()
           + model.terms_key(obs.q))
    if key in _RANK_CACHE:
        return _RANK_CACHE[key]
    if len(_RANK_CACHE) > 64:
        _RANK_CACHE.clear()
    _, jac = model.residuals_and_jacobian(at, obs, 1.0 if model.full_pose else 0.0)
    _RANK_CACHE[key] = rank = analyse(jac, model.names, tol, candidates).rank
    return rank


def _structural_observations(model: ErrorModel, seed: int) -> Observations:
    """4N + 6 random poses (seeded) over the joint ranges (within +-pi), every marker seen in each."""
    rng = np.random.default_rng(seed)
    lo, hi = model.chain.lower, model.chain.upper
    lo, hi = np.maximum(lo, -np.pi), np.minimum(hi, np.pi)
    n_pose = 4 * model.chain.dof + 6
    q = rng.uniform(lo, hi, (n_pose, model.chain.dof))
    markers = list(model.markers)
    return Observations(
        pose=np.repeat(np.arange(n_pose), len(markers)), q=np.repeat(q, len(markers), axis=0),
        marker=tuple(markers * n_pose), position=np.zeros((n_pose * len(markers), 3)),
        quaternion=np.tile([0.0, 0, 0, 1], (n_pose * len(markers), 1)) if model.full_pose else None,
    )


@single_blas_thread
def calibrate(
    chain: SerialChain,
    observations: Observations,
    validation: Observations | None = None,
    marker0: Mapping[str, Array] | None = None,
    base0: Array | None = None,
    options: IdentifyOptions | None = None,
    model_factory: Callable[[Array], ErrorModel] | None = None,
    warm: CalibrationResult | None = None,
    linearisation: dict[str, Array] | None = None,
) -> CalibrationResult:
    """Identify ``chain``'s real geometry, base and markers from ``observations``.

    ``model_factory(base0)`` builds a richer error model than the geometric one (e.g. with joint
    compliance, :func:`calsvc.core.compliance.calibrate_compliant`); the procedure is the same.

    ``warm``: an earlier calibration of the same observations from the same base start and
    marker offsets (e.g. the previous, simpler model level). Its "before" fit is reused (it
    depends only on the nominal kinematics) and the after fit starts from its parameter values,
    matched by name: the same minimum in fewer iterations.

    ``linearisation``: a dict that receives the fit's unweighted residuals ``r`` and Jacobian
    ``jac`` (at least its fitted parameters' columns) at the result's ``x`` on all of
    ``observations``, when the final fit
    used all of them (no outlier left out) and evaluated them there anyway (its covariance);
    left empty otherwise. The model selection scores each level with it instead of evaluating
    the Jacobian again.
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
    frame_names = tuple(model.names[i] for i in frame_candidates)
    reuse = warm is not None and warm.before_candidates == frame_names and _same_start(warm.model, model)
    frame_kept: list[int] = []
    before_shared: dict[bytes, tuple[Array, Array]] = {}  # the frame probe's evaluation at x0, for the before fit
    if frame_candidates and not reuse:
        frame_probe = _Problem(model, obs, frame_candidates, x0, opts, before_shared)
        local = analyse(frame_probe.jacobian(x0[frame_candidates]), [model.names[i] for i in frame_candidates],
                        opts.tol)
        frame_kept = [frame_candidates[i] for i in local.kept]
        del frame_probe  # its Jacobian copies
    before = _before_fit(model, obs, frame_kept, x0, opts, warm if reuse else None, before_shared)
    del before_shared
    prior_sigma = _prior_sigma(model, opts.priors)
    x_struct = _structure_point(model, before.x, prior_sigma)
    shared: dict[bytes, tuple[Array, Array]] = {}
    probe = _Problem(model, obs, list(range(model.size)), x_struct, opts, shared, needed=candidates)
    ident = analyse(probe.jacobian(x_struct), model.names, opts.tol, candidates)
    del probe  # its weighted copy of the full Jacobian
    warnings: list[str] = []
    if opts.check_data:
        needed = structural_rank(model, candidates, opts.tol, x_struct)
        if ident.rank < needed:
            rows_per_pose = 6 if obs.full_pose else 3 * len(markers)
            min_poses = int(np.ceil(needed / rows_per_pose)) + 1
            raise InsufficientData(
                f"{obs.n_poses} poses identify only {ident.rank} of the {needed} identifiable parameters; "
                f"measure at least {max(min_poses, 2 * min_poses)} well-spread poses"
            )
        if not reuse:  # a reused before fit passed this check in the level it came from
            _check_motion(model, before.x, obs, opts)
    if ident.condition > opts.condition_warning:
        warnings.append(
            f"condition number {ident.condition:.3g}: the poses are poorly spread, some parameters are weakly "
            "determined (spread the joints over more of their range)"
        )
    active = list(ident.kept)
    # A warm fit that fitted only base and markers (a simpler level) starts no nearer than the
    # before fit, which fitted those same parameters on these data: start from it instead.
    richer = warm is not None and any(not p.name.startswith(("base.", "marker.")) for p in warm.parameters)
    start = _warm_start(model, before.x, active, warm if warm is not None and richer and _same_start(warm.model, model)
                        else None)
    after_problem = _Problem(model, obs, active, start, opts, shared if start is before.x else None, prior_sigma)
    after = _solve(after_problem, opts)
    if not after.success:
        warnings.append(f"the solver stopped early: {after.message}")
    x = after.x
    plain = replace(opts, loss="linear")
    # Outliers, per pose: flag, fit again without them (plain loss), until no new pose is flagged.
    # Per-row errors by (parameters, rows): the outlier screen and the statistics ask for the same ones.
    # The entry holds its rows, so no other object can take their id while it is kept.
    row_errors: dict[tuple[bytes, int], tuple[Observations, tuple[Array, Array | None]]] = {}

    def errors_at(at: Array, data: Observations) -> tuple[Array, Array | None]:
        key = (at.tobytes(), id(data))
        if key not in row_errors:
            row_errors[key] = (data, _row_errors(model, at, data))
        return row_errors[key][1]

    outliers = _flag_outliers(model, x, obs, opts, errors_at(x, obs))
    rejected = np.zeros(obs.rows, dtype=bool)
    fit_set = obs
    for _ in range(3 if opts.refit_without_outliers else 0):
        if not np.any(outliers & ~rejected):
            break
        total = rejected | outliers
        n_out = len(distinct(obs.pose[total]))
        if n_out > opts.max_outlier_fraction * obs.n_poses:
            warnings.append(
                f"{n_out} of {obs.n_poses} poses disagree with the model by more than {opts.outlier_sigma:g} x "
                "the typical error: too many to be outliers, none more rejected (does the model fit the data?)")
            break
        rejected = total
        fit_set = obs.subset(~rejected)
        after_problem = _Problem(model, fit_set, active, x, plain, prior_sigma=prior_sigma)
        after = _solve(after_problem, plain)
        x = after.x
        outliers = _flag_outliers(model, x, obs, opts, errors_at(x, obs))
    if opts.refit_without_outliers:
        outliers = rejected
    # Noise: the residuals' sigma weighs the data against the priors (a few fixed-point steps).
    noise = (1.0, 1.0)
    fit_opts = plain if fit_set is not obs or opts.loss == "linear" else opts
    if opts.estimate_noise:
        for _ in range(4):
            estimate = _noise_scales(after_problem, x[active], robust=fit_opts.loss != "linear")
            if max(abs(np.log(estimate[0] / noise[0])), abs(np.log(estimate[1] / noise[1]))) < 0.05:
                break
            noise = estimate
            after_problem = _Problem(model, fit_set, active, x, fit_opts, prior_sigma=prior_sigma, noise=noise)
            if not after_problem.prior_rows.size:
                break  # the noise scale does not move a fit without priors
            after = _solve(after_problem, fit_opts)
            x = after.x
    # Parameters the data did not determine stay at nominal (not written).
    cov, share = _posterior(after_problem, x[active])
    held: list[HeldParameter] = []
    low = [k for k, i in enumerate(active) if share[k] < opts.min_information]
    kinds = model.kinds()
    if low:
        held = [HeldParameter(model.names[active[k]], model.UNITS[kinds[active[k]]], float(prior_sigma[active[k]]),
                              float(share[k])) for k in low]
        x = x.copy()
        x[[active[k] for k in low]] = 0.0
        active = [i for k, i in enumerate(active) if k not in set(low)]
        after_problem = _Problem(model, fit_set, active, x, fit_opts, prior_sigma=prior_sigma, noise=noise)
        after = _solve(after_problem, fit_opts)
        x = after.x
        cov, share = _posterior(after_problem, x[active])
    if linearisation is not None and after_problem.obs is obs:
        final = after_problem.shared.get(x.tobytes() + bytes([after_problem.joints]))
        if final is not None:
            linearisation["r"], linearisation["jac"] = final
    # Uncertainty.
    r = after_problem.data_residuals(x[active])
    dof = max(r.size - float(np.sum(share)), 1.0)
    reduced = float(r @ r / dof)
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    parameters = [
        ParameterEstimate(model.names[i], float(x[i]), float(sd), model.UNITS[kinds[i]],
                          None if not np.isfinite(prior_sigma[i]) else float(prior_sigma[i]), float(sh))
        for i, sd, sh in zip(active, std, share, strict=True)
    ]
    d = np.where(std > 0, std, 1.0)
    corr = cov / np.outer(d, d)
    correlations = [
        (model.names[active[a]], model.names[active[b]], float(corr[a, b]))
        for a in range(len(active)) for b in range(a + 1, len(active)) if abs(corr[a, b]) > 0.95
    ]
    correlations.sort(key=lambda t: -abs(t[2]))
    noise_estimate = _noise_estimate(after_problem, x[active], opts, robust=fit_opts.loss != "linear")
    if noise_estimate.ratio > opts.noise_warning or noise_estimate.ratio < 1.0 / opts.noise_warning:
        warnings.append(
            f"the stated position sigma {noise_estimate.stated_sigma * 1e6:.3g} um is off: the residuals show "
            f"{noise_estimate.sigma * 1e6:.3g} um ({noise_estimate.ratio:.2g} x; reduced chi-square {reduced:.3g}); "
            "the data are weighted by the estimate (state --sigma or unmodelled errors?)")
    ang = noise_estimate.angular_sigma
    if ang is not None and noise_estimate.stated_angular_sigma:
        ratio = ang / noise_estimate.stated_angular_sigma
        if ratio > opts.noise_warning or ratio < 1.0 / opts.noise_warning:
            warnings.append(
                f"the stated angular sigma {noise_estimate.stated_angular_sigma * 1e3:.3g} mrad is off: the residuals "
                f"show {ang * 1e3:.3g} mrad ({ratio:.2g} x)")
    # Statistics, on the poses not flagged as outliers (validation screened the same way).
    val_outliers = np.zeros(0, dtype=bool)
    if validation is not None:
        val_outliers = _flag_outliers(model, x, validation, opts, errors_at(x, validation))
        if len(distinct(validation.pose[val_outliers])) > opts.max_outlier_fraction * validation.n_poses:
            warnings.append(f"{len(distinct(validation.pose[val_outliers]))} of {validation.n_poses} validation "
                            "poses disagree with the calibrated model: too many to be outliers, all kept")
            val_outliers = np.zeros(validation.rows, dtype=bool)
    statistics: dict[str, dict[str, ErrorStats]] = {}
    orientation: dict[str, dict[str, ErrorStats]] = {}
    per_marker: dict[str, dict[str, ErrorStats]] = {}
    sets = {"calibration": (obs, rejected)} | (
        {"validation": (validation, val_outliers)} if validation is not None else {})
    for label, (data, mask) in sets.items():
        data = data.subset(~mask) if np.any(mask) else data
        e_before, a_before = errors_at(before.x, data)
        e_after, a_after = errors_at(x, data)
        statistics[label] = {"before": error_stats(e_before), "after": error_stats(e_after)}
        if a_before is not None and a_after is not None:
            orientation[label] = {"before": error_stats(a_before), "after": error_stats(a_after)}
        names_arr = np.array(data.marker, dtype=object)
        for m in data.markers:
            sel = names_arr == m
            per_marker.setdefault(m, {})[f"{label}_before"] = error_stats(e_before[sel])
            per_marker[m][f"{label}_after"] = error_stats(e_after[sel])
    if np.any(outliers):
        warnings.append(
            f"{len(distinct(obs.pose[outliers]))} calibration poses look like outliers (a marker > "
            f"{opts.outlier_sigma:g} x the typical error): left out of the fit and the statistics")
    if np.any(val_outliers):
        warnings.append(f"{len(distinct(validation.pose[val_outliers]))} validation poses look like "  # type: ignore[union-attr]
                        "outliers: left out of the validation statistics")
    if held:
        warnings.append(f"{len(held)} identifiable parameters were not determined by the data (most of their "
                        "information is the prior's) and stay at nominal: " + ", ".join(h.name for h in held))
    return CalibrationResult(
        model=model, x=x, x_before=before.x, identifiability=ident, parameters=parameters,
        statistics=statistics, per_marker=per_marker, correlations=correlations, outliers=outliers,
        reduced_chi2=reduced, iterations=after.iterations, seconds=time.perf_counter() - started,
        warnings=warnings, held=held, noise=noise_estimate, orientation=orientation,
        validation_outliers=val_outliers, priors=opts.priors,
        observations_pose=(obs.pose, validation.pose if validation is not None else np.zeros(0, dtype=int)),
        before_candidates=frame_names,
    )


def _same_start(a: ErrorModel, b: ErrorModel) -> bool:
    """Whether two models predict alike at zero parameters (same chain, base start, markers)."""
    return (a.chain is b.chain and list(a.markers) == list(b.markers) and a.full_pose == b.full_pose
            and np.array_equal(a.base0, b.base0)
            and all(np.array_equal(a.marker_start[m], b.marker_start[m]) for m in a.markers))


def _by_name(model: ErrorModel, x: Array, names: list[str], values: Array) -> Array:
    """``x`` with the parameters named in ``names`` set to ``values`` (names the model lacks skipped)."""
    index = {n: i for i, n in enumerate(model.names)}
    out = x.copy()
    for n, v in zip(names, values, strict=True):
        if n in index:
            out[index[n]] = v
    return out


def _before_fit(model: ErrorModel, obs: Observations, frame_kept: list[int], x0: Array, opts: IdentifyOptions,
                warm: CalibrationResult | None, shared: dict[bytes, tuple[Array, Array]] | None = None) -> Fit:
    """Base and markers fitted with the nominal kinematics (taken over from ``warm`` when given)."""
    if warm is None:
        return _solve(_Problem(model, obs, frame_kept, x0, opts, shared), opts)
    names = [n for n in warm.model.names if n.startswith(("base.", "marker."))]
    index = {n: i for i, n in enumerate(warm.model.names)}
    x = _by_name(model, x0, names, warm.x_before[[index[n] for n in names]])
    return Fit(x, 0, float("nan"), True, "taken over from the previous fit")


def _warm_start(model: ErrorModel, before: Array, active: list[int], warm: CalibrationResult | None) -> Array:
    """The after fit's start: the before fit, with the active parameters ``warm`` fitted set to its values."""
    if warm is None:
        return before
    names = [model.names[i] for i in active]
    known = {n: i for i, n in enumerate(warm.model.names)}
    picked = [n for n in names if n in known]
    if not picked:
        return before
    return _by_name(model, before, picked, warm.x[[known[n] for n in picked]])


def _prior_sigma(model: ErrorModel, priors: Priors | None) -> Array:
    if priors is None:
        return np.full(model.size, np.inf)
    return priors.sigmas(model.names, model.prior_groups(), model.kinds())


def _structure_point(model: ErrorModel, x: Array, prior_sigma: Array) -> Array:
    """Where identifiability is judged: the fitted base, each marker at its stated offset when the fit
    put it within its tolerance (at most 5 mm; what ``design`` sees), else where the fit put it (the
    stated offset was wrong, and the real lever arm decides what the data can see)."""
    out = x.copy()
    groups = model.prior_groups()
    for sl in model.marker_slices.values():
        idx = range(sl.start, sl.stop)
        lengths = [i for i in idx if groups[i] == "marker-lengths"]
        tol = min([float(prior_sigma[i]) for i in lengths] + [DEFAULT_GROUPS["marker-lengths"]])
        if float(np.linalg.norm(x[lengths])) <= tol:
            out[sl] = 0.0
    return out


def _posterior(problem: _Problem, z: Array) -> tuple[Array, Array]:
    """Posterior covariance of the active parameters and each one's share of information from the data."""
    jac = problem.jacobian(z)[: problem.n_data]
    prior = problem.prior_w**2
    info = jac.T @ jac + np.diag(prior)
    scale = np.sqrt(np.diag(info))
    scale = np.where(scale > 0, scale, 1.0)
    scaled = info / np.outer(scale, scale)
    try:
        cov_s = np.linalg.inv(scaled)
    except np.linalg.LinAlgError:
        cov_s = np.linalg.pinv(scaled)
    cov: Array = cov_s / np.outer(scale, scale)
    share: Array = np.clip(1.0 - np.diag(cov) * prior, 0.0, 1.0)
    return cov, share


def _noise_scales(problem: _Problem, z: Array, robust: bool = False) -> tuple[float, float]:
    """(position, angle) noise scale: sqrt of each row kind's chi-square per degree of freedom
    (``robust``: from the median absolute residual, for fits that keep outliers under a robust loss)."""
    _, share = _posterior(problem, z)
    r = problem.data_residuals(z)
    p_eff = float(np.sum(share))
    out = []
    for rows in (~problem.angular_rows, problem.angular_rows):
        m = int(np.sum(rows))
        if m == 0:
            out.append(1.0)
            continue
        dof = max(m - p_eff * m / r.size, 1.0)
        rms = robust_sigma(r[rows]) * float(np.sqrt(m / dof)) if robust else float(np.sqrt(np.sum(r[rows] ** 2) / dof))
        out.append(max(rms, 1e-6))
    return out[0], out[1]


def _noise_estimate(problem: _Problem, z: Array, opts: IdentifyOptions, robust: bool) -> NoiseEstimate:
    pos, ang = _noise_scales(problem, z, robust)
    full = bool(np.any(problem.angular_rows))
    return NoiseEstimate(problem.stated_sigma, problem.stated_sigma * pos,
                         opts.angular_sigma if full else None, opts.angular_sigma * ang if full else None)
