"""Model levels and their choice by cross-validation.

Levels, from the simplest (each contains the one before):

- ``nominal``    the nominal kinematics, only the instrument->base transform fitted;
- ``frame``      + the markers' offsets on the tool;
- ``offsets``    + the joints' zero offsets;
- ``geometric``  every identifiable geometric parameter (:mod:`calsvc.core.errormodel`);
- ``compliance`` + one compliance per revolute joint under gravity and payload
  (:mod:`calsvc.core.compliance`);
- ``cyclic``     + cyclic joint errors once and twice per revolution (:mod:`calsvc.core.cyclic`).

:func:`select_model` fits every level on all the poses with :func:`calsvc.core.identify.calibrate`
and scores it by k-fold cross-validation split by pose (every row of a pose in the same fold).
The folds are not refitted from scratch: each fold's fit is the Gauss-Newton step from the
all-pose solution on the other folds' rows, with the fit's own data weights (stated sigma x the
noise scale it estimated) and prior rows (the MAP fit): the linearised k-fold estimate, exact
for a linear model and within 10 % of refitting each fold in the tests. The chosen level is the
simplest whose CV RMS exceeds the best one's by at most one standard error (the
one-standard-error rule), that standard error being the one of the *paired* difference: every
level is scored on the same poses in the same folds, so each pose's held-out error of a level is
compared with the best level's on that pose. The noise of a pose is common to both and cancels;
an unpaired standard error (the spread of either level's own fold RMS) is dominated by it and,
with mocap-like noise, keeps a simpler level that is clearly worse. When the choice is
``nominal``, calibration did not help and the result says so.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from calsvc.core.chain import SerialChain
from calsvc.core.compliance import CompliantErrorModel
from calsvc.core.cyclic import CyclicErrorModel
from calsvc.core.errormodel import ErrorModel
from calsvc.core.identify import CalibrationResult, IdentifyOptions, InsufficientData, calibrate, initial_base
from calsvc.core.levels import DESCRIPTIONS, GEOMETRIC_LEVELS, LEVELS
from calsvc.core.observations import Observations, distinct
from calsvc.core.priors import DEFAULT_GROUPS
from calsvc.core.se3 import Array
from calsvc.core.threads import single_blas_thread


def _matches(name: str, patterns: Sequence[str]) -> bool:
    return any(name == p or (p.endswith(".") and name.startswith(p)) for p in patterns)


def level_model_factory(
    level: str, chain: SerialChain, observations: Observations, marker0: Mapping[str, Array],
    torques: Callable[[Array], Array] | None,
) -> Callable[[Array], ErrorModel]:
    """``base0 -> model`` for a level (the geometric model for the first four)."""
    markers = observations.markers
    full = observations.full_pose
    starts = dict(marker0)
    if level in GEOMETRIC_LEVELS:
        return lambda b0: ErrorModel(chain, markers, base0=b0, marker0=starts, full_pose=full)
    if level == "compliance":
        if torques is None:
            raise ValueError("the compliance level needs gravity torques")
        return lambda b0: CompliantErrorModel(chain, markers, base0=b0, marker0=starts, full_pose=full,
                                              torques=torques)
    if level == "cyclic":
        comp = None if torques is not None else ()
        return lambda b0: CyclicErrorModel(chain, markers, base0=b0, marker0=starts, full_pose=full,
                                           torques=torques, compliant=comp)
    raise ValueError(f"unknown model level {level!r}; levels: {', '.join(LEVELS)}")


def level_free(level: str, names: Sequence[str], chain: SerialChain, free: tuple[str, ...] | None
               ) -> tuple[str, ...] | None:
    """The parameter names a level may identify (intersected with the user's ``free``), None for all."""
    patterns: tuple[str, ...] | None
    if level == "nominal":
        patterns = ("base.",)
    elif level == "frame":
        patterns = ("base.", "marker.")
    elif level == "offsets":
        patterns = ("base.", "marker.", *(f"{j.name}.q0" for j in chain.joints))
    else:
        patterns = None
    if patterns is None and free is None:
        return None
    allowed = [n for n in names if (patterns is None or _matches(n, patterns)) and (free is None or _matches(n, free))]
    return tuple(allowed)


LEVEL_PRIORS: dict[str, float] = {g: DEFAULT_GROUPS[g] for g in ("compliance", "cyclic")}
"""Prior 1-sigma of the non-geometric groups (defaults and their sources: :mod:`calsvc.core.priors`)."""


def level_options(options: IdentifyOptions) -> IdentifyOptions:
    """The options with the non-geometric groups' default priors added where a custom ``Priors`` lacks them."""
    priors = options.priors
    if priors is None:
        return options
    for group, sigma in LEVEL_PRIORS.items():
        if group not in priors.groups:
            priors = priors.with_group(group, sigma)
    return replace(options, priors=priors)


def fit_level(
    level: str, chain: SerialChain, observations: Observations, validation: Observations | None = None,
    marker0: Mapping[str, Array] | None = None, base0: Array | None = None,
    options: IdentifyOptions | None = None, torques: Callable[[Array], Array] | None = None,
    warm: CalibrationResult | None = None, linearisation: dict[str, Array] | None = None,
) -> CalibrationResult:
    """:func:`calibrate` at one model level (``warm``: a simpler level's fit to start from;
    ``linearisation``: see :func:`calibrate`)."""
    opts = level_options(options or IdentifyOptions())
    starts = dict(marker0 or {})
    factory = level_model_factory(level, chain, observations, starts, torques)
    names = factory(np.eye(4)).names
    free = level_free(level, names, chain, opts.free)
    return calibrate(chain, observations, validation, marker0=starts, base0=base0,
                     options=replace(opts, free=free), model_factory=factory, warm=warm, linearisation=linearisation)


@dataclass
class LevelScore:
    level: str
    parameters: int
    cv_rms: float
    """Cross-validated held-out RMS position error (m); inf when the level could not be fitted."""
    cv_se: float
    """Its own standard error (m): the spread of the per-fold RMS over sqrt(folds)."""
    fold_rms: list[float]
    fit_rms: float
    """RMS position error (m) of the all-pose fit on its own poses."""
    result: CalibrationResult | None = None
    note: str = ""
    pose_sq: Array | None = None
    """Per pose, the sum of its rows' held-out squared errors (m^2): the paired comparison's data."""
    paired_se: float = float("nan")
    """Standard error (m) of ``cv_rms`` minus the best level's, from the per-pose paired differences
    (same poses, same folds); 0 for the best; nan when not compared."""

    def as_dict(self) -> dict[str, Any]:
        finite = bool(np.isfinite(self.cv_rms))
        paired = self.paired_se if finite and np.isfinite(self.paired_se) else None
        return {"level": self.level, "description": DESCRIPTIONS[self.level], "parameters": self.parameters,
                "cv_rms": self.cv_rms if finite else None, "cv_se": self.cv_se if finite else None,
                "paired_se": paired, "fit_rms": self.fit_rms if np.isfinite(self.fit_rms) else None,
                "note": self.note}


@dataclass
class Selection:
    chosen: str
    scores: list[LevelScore]
    folds: int
    seconds: float
    warnings: list[str] = field(default_factory=list)

    @property
    def result(self) -> CalibrationResult:
        for s in self.scores:
            if s.level == self.chosen and s.result is not None:
                return s.result
        raise LookupError(f"no fit for level {self.chosen!r}")

    @property
    def calibration_helped(self) -> bool:
        return self.chosen != "nominal"

    def score(self, level: str) -> LevelScore:
        for s in self.scores:
            if s.level == level:
                return s
        raise KeyError(level)

    def report(self) -> dict[str, Any]:
        return {"chosen": self.chosen, "folds": self.folds, "rule": "simplest level whose cross-validated RMS "
                "exceeds the best one's by at most one standard error of their paired per-pose difference",
                "calibration_helped": self.calibration_helped,
                "levels": [s.as_dict() for s in self.scores], "seconds": self.seconds}


def pose_folds(pose: np.ndarray, folds: int, seed: int = 0) -> np.ndarray:
    """A fold index per row: poses shuffled (seeded) and dealt into ``folds`` groups."""
    ids = distinct(pose)
    if folds < 2:
        raise ValueError("cross-validation needs at least 2 folds")
    k = min(folds, len(ids))
    order = np.random.default_rng(seed).permutation(len(ids))
    fold_of = np.empty(len(ids), dtype=int)
    fold_of[order] = np.arange(len(ids)) % k
    lookup = dict(zip(ids.tolist(), fold_of.tolist(), strict=True))
    return np.array([lookup[p] for p in pose.tolist()])


def _weights(obs: Observations, options: IdentifyOptions) -> Array:
    """Row weights (1/sigma) as :func:`calibrate` applies them, one per residual component."""
    sigma = obs.sigma if obs.sigma is not None else np.full(obs.rows, options.default_sigma)
    sigma = np.where(np.isfinite(sigma) & (sigma > 0), sigma, options.default_sigma)
    if obs.full_pose:
        w = np.column_stack([np.repeat(1.0 / sigma[:, None], 3, 1), np.full((obs.rows, 3), 1.0 / options.angular_sigma)])
    else:
        w = np.repeat(1.0 / sigma[:, None], 3, 1)
    result: Array = w.reshape(-1)
    return result


def _fit_weights(result: CalibrationResult, obs: Observations, options: IdentifyOptions) -> Array:
    """The data weights of the fit: 1 / (stated sigma x the noise scale the fit estimated)."""
    w = _weights(obs, options)
    noise = result.noise
    if noise is None:
        return w
    pos = noise.ratio if noise.stated_sigma > 0 else 1.0
    ang = (noise.angular_sigma / noise.stated_angular_sigma
           if noise.angular_sigma is not None and noise.stated_angular_sigma else 1.0)
    scale = np.tile(np.r_[np.full(3, pos), np.full(3, ang)], obs.rows) if obs.full_pose else np.full(w.size, pos)
    result_w: Array = w / scale
    return result_w


def _prior_precision(result: CalibrationResult, active: list[int]) -> Array:
    """1 / prior sigma^2 of the active parameters (0 for free ones): the MAP fit's prior rows."""
    model = result.model
    if result.priors is None:
        return np.zeros(len(active))
    sigma = np.asarray(result.priors.sigmas(model.names, model.prior_groups(), model.kinds()), dtype=float)[active]
    out: Array = np.where(np.isfinite(sigma), 1.0 / np.where(np.isfinite(sigma), sigma, 1.0) ** 2, 0.0)
    return out


def linearised_cv_errors(
    result: CalibrationResult, obs: Observations, fold: np.ndarray, options: IdentifyOptions,
    linearisation: Mapping[str, Array] | None = None,
) -> Array:
    """Held-out squared position error (m^2) of every row, its fold predicted by the Gauss-Newton refit on the others.

    ``fold`` is each row's fold index (rows of one pose share it). The refit starts at the
    all-pose solution and moves the parameters the fit identified, with the fit's own weights:
    its data weights (stated sigma x estimated noise scale) and its prior rows (MAP). A fold whose
    refit is singular or not finite gets ``inf`` on its rows. ``linearisation``: the fit's own
    residuals and Jacobian at its solution on ``obs`` (:func:`calibrate`'s), else evaluated here.
    """
    model, x = result.model, result.x
    index = {n: i for i, n in enumerate(model.names)}
    active = [index[p.name] for p in result.parameters]
    angular = 1.0 if obs.full_pose else 0.0
    if linearisation:
        r, jac = linearisation["r"], linearisation["jac"]
    else:
        r, jac = model.residuals_and_jacobian(x, obs, angular)
    per_row = 6 if obs.full_pose else 3
    w = _fit_weights(result, obs, options)
    rw = r * w
    jw = jac[:, active] * w[:, None]
    prior = _prior_precision(result, active)
    scale = np.sqrt(np.sum(jw**2, axis=0) + prior)
    scale = np.where(scale > 0, scale, 1.0)
    js = jw / scale
    ps = prior / scale**2  # the prior's precision in the scaled parameters
    pg = prior * x[active] / scale  # and its gradient at the solution
    row_of = np.repeat(np.arange(obs.rows), per_row)
    position = np.tile(np.arange(per_row) < 3, obs.rows)
    a_all = js.T @ js + np.diag(ps)
    g_all = js.T @ rw + pg
    out = np.full(obs.rows, np.inf)
    for f in distinct(fold):
        held = fold[row_of] == f
        a = a_all - js[held].T @ js[held]
        g = g_all - js[held].T @ rw[held]
        try:
            step = np.linalg.solve(a, -g)
        except np.linalg.LinAlgError:
            step = np.linalg.lstsq(a, -g, rcond=None)[0]
        if not np.all(np.isfinite(step)):
            continue
        # Held-out position errors after the step, unweighted (metres).
        sel = held & position
        e = r[sel] + jac[np.ix_(sel, active)] @ (step / scale)
        out[fold == f] = np.sum(e.reshape(-1, 3) ** 2, axis=1)
    return out


def linearised_cv(
    result: CalibrationResult, obs: Observations, fold: np.ndarray, options: IdentifyOptions,
) -> list[float]:
    """Held-out RMS position error (m) per fold (:func:`linearised_cv_errors` pooled by fold)."""
    sq = linearised_cv_errors(result, obs, fold, options)
    return [float(np.sqrt(np.mean(sq[fold == f]))) for f in distinct(fold)]


def pose_sums(sq: Array, pose: np.ndarray) -> Array:
    """Per pose (in sorted pose order), the sum of its rows' squared errors."""
    inverse = np.unique(pose, return_inverse=True)[1]
    out: Array = np.asarray(np.bincount(inverse.ravel(), weights=sq), dtype=float)
    return out


def paired_se(a: Array, b: Array, rows: int) -> float:
    """Standard error (m) of the CV RMS difference of two levels scored on the same poses and folds.

    ``a``, ``b``: per-pose sums of held-out squared errors (m^2) of the two levels; ``rows`` the
    rows they are pooled over. The MSE difference is sum(a - b) / rows; its standard error is
    that of a sum of independent per-pose differences, sqrt(n) std(a - b) / rows; divided by
    RMS_a + RMS_b it is the standard error of RMS_a - RMS_b (first order). Pairing removes what
    the levels share -- each pose's noise -- which dominates either level's own spread.
    """
    n = len(a)
    if n < 2 or not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return float("inf")
    d = a - b
    se_mse = float(np.sqrt(n) * np.std(d, ddof=1) / rows)
    total = float(np.sqrt(np.sum(a) / rows) + np.sqrt(np.sum(b) / rows))
    return se_mse / total if total > 0 else 0.0


def _rms_error(result: CalibrationResult, obs: Observations) -> float:
    e = result.predict(obs) - obs.position
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


def choose(scores: Sequence[LevelScore]) -> str:
    """The simplest level (in the order given) not worse than the best CV RMS by more than one standard error.

    With per-pose errors on every finite level (``pose_sq``, as :func:`select_model` scores them),
    the standard error is that of the paired per-pose difference from the best level
    (:func:`paired_se`, stored on each score); otherwise the best level's own ``cv_se``.
    """
    finite = [s for s in scores if np.isfinite(s.cv_rms)]
    if not finite:
        raise InsufficientData("no model level could be fitted to these poses")
    best = min(finite, key=lambda s: s.cv_rms)
    paired = all(s.pose_sq is not None and np.isfinite(s.paired_se) for s in finite)
    for s in scores:
        if not np.isfinite(s.cv_rms):
            continue
        margin = s.paired_se if paired else best.cv_se
        if s.cv_rms - best.cv_rms <= margin:
            return s.level
    return best.level


def _pair_with_best(scores: Sequence[LevelScore], rows: int) -> None:
    """Set every finite score's ``paired_se`` against the best one's per-pose errors."""
    finite = [s for s in scores if np.isfinite(s.cv_rms) and s.pose_sq is not None]
    if not finite:
        return
    best = min(finite, key=lambda s: s.cv_rms)
    assert best.pose_sq is not None
    for s in finite:
        assert s.pose_sq is not None
        s.paired_se = 0.0 if s is best else paired_se(s.pose_sq, best.pose_sq, rows)


def _remembered(torques: Callable[[Array], Array] | None) -> Callable[[Array], Array] | None:
    """``torques`` computed once per joint array: every compliant level asks for the same poses'."""
    if torques is None:
        return None
    seen: dict[bytes, Array] = {}

    def cached(q: Array) -> Array:
        q = np.asarray(q, dtype=float)
        key = q.tobytes() + str(q.shape).encode()
        if key not in seen:
            if len(seen) > 8:
                seen.clear()
            seen[key] = np.asarray(torques(q), dtype=float)
        return seen[key].copy()

    return cached


@single_blas_thread
def select_model(
    chain: SerialChain,
    observations: Observations,
    validation: Observations | None = None,
    marker0: Mapping[str, Array] | None = None,
    base0: Array | None = None,
    options: IdentifyOptions | None = None,
    torques: Callable[[Array], Array] | None = None,
    levels: Sequence[str] = LEVELS,
    folds: int = 5,
    seed: int = 0,
) -> Selection:
    """Fit every level, score each by k-fold CV (by pose), choose by the one-standard-error rule.

    Without ``torques`` the compliance level is skipped and the cyclic level has no compliance.
    Levels beyond ``frame`` that the poses cannot identify are reported and skipped.
    """
    started = time.perf_counter()
    opts = options or IdentifyOptions()
    unknown = [lv for lv in levels if lv not in LEVELS]
    if unknown or not levels:
        raise ValueError(f"unknown model levels {unknown}; levels: {', '.join(LEVELS)}")
    ordered = [lv for lv in LEVELS if lv in levels]
    obs = observations
    if base0 is None:  # one registration for every level
        base0 = initial_base(chain, obs, dict(marker0 or {}))
    fold = pose_folds(obs.pose, folds, seed)
    k = len(distinct(fold))
    torques = _remembered(torques)
    fits: dict[str, CalibrationResult] = {}
    notes: dict[str, str] = {}
    # Each level scored on every pose right after its fit, with the fit's own final Jacobian (no
    # second evaluation, none kept): what the scoring below uses when no fit left out an outlier.
    early: dict[str, tuple[Array, float]] = {}
    for level in ordered:
        if level == "compliance" and torques is None:
            notes[level] = "skipped: no gravity model"
            continue
        try:
            # Each level starts from the previous one's fit (the same minimum in fewer iterations).
            warm = fits[list(fits)[-1]] if fits else None
            final: dict[str, Array] = {}
            fits[level] = fitted = fit_level(level, chain, obs, validation, marker0, base0, opts, torques, warm, final)
        except InsufficientData as exc:
            if level in ("nominal", "frame"):
                raise
            notes[level] = f"not identifiable from these poses ({exc})"
            continue
        if final and not fitted.outliers.any():
            per_row = 6 if obs.full_pose else 3
            position = final["r"].reshape(obs.rows, per_row)[:, :3]
            early[level] = (linearised_cv_errors(fitted, obs, fold, opts, final),
                            float(np.sqrt(np.mean(np.sum(position**2, axis=1)))))
        del final
    # Score every level on the same rows: those no fit calls an outlier.
    outlier = np.zeros(obs.rows, dtype=bool)
    for each in fits.values():
        if each.outliers.shape == (obs.rows,):
            outlier |= each.outliers
    clean = obs.subset(~outlier) if outlier.any() and (~outlier).sum() > 0 else obs
    clean_fold = fold[~outlier] if clean is not obs else fold
    scores: list[LevelScore] = []
    for level in ordered:
        fit = fits.get(level)
        if fit is None:
            scores.append(LevelScore(level, 0, float("inf"), float("inf"), [], float("nan"), None, notes[level]))
            continue
        if clean is obs and level in early:
            sq, fit_rms = early[level]
        else:
            sq, fit_rms = linearised_cv_errors(fit, clean, clean_fold, opts), _rms_error(fit, clean)
        per_fold = [float(np.sqrt(np.mean(sq[clean_fold == f]))) for f in distinct(clean_fold)]
        arr = np.array(per_fold)
        finite = bool(np.all(np.isfinite(arr)))
        if finite:
            cv = float(np.sqrt(np.mean(sq)))
            se = float(np.std(arr, ddof=1) / np.sqrt(len(arr))) if len(arr) > 1 else 0.0
        else:
            cv = se = float("inf")
        scores.append(LevelScore(level, len(fit.parameters), cv, se, per_fold, fit_rms, fit,
                                 notes.get(level, ""), pose_sums(sq, clean.pose) if finite else None))
    _pair_with_best(scores, clean.rows)
    chosen = choose(scores)
    selection = Selection(chosen, scores, k, time.perf_counter() - started)
    selection.warnings.extend(selection_warnings(selection, obs, validation))
    return selection


def selection_warnings(selection: Selection, obs: Observations, validation: Observations | None) -> list[str]:
    """What a user must hear about the choice: no gain over nominal, few poses, validation worse."""
    out: list[str] = []
    chosen = selection.score(selection.chosen)
    if selection.chosen == "nominal" and len(selection.scores) > 1:
        nominal = chosen.cv_rms
        out.append(f"no model level beats the nominal model in cross-validation (nominal {nominal * 1e3:.3f} mm "
                   "held-out RMS): calibration did not help; returning the nominal model with the fitted base")
    n_poses = obs.n_poses
    if n_poses < 3 * chosen.parameters:
        out.append(f"{n_poses} poses for {chosen.parameters} parameters (fewer than 3 poses per parameter): "
                   "the fit may follow the noise; measure more poses")
    fit = chosen.result
    if fit is not None and "validation" in fit.statistics:
        st = fit.statistics["validation"]
        if st["after"].rms > st["before"].rms:
            out.append(f"validation RMS after calibration ({st['after'].rms * 1e3:.3f} mm) is worse than before "
                       f"({st['before'].rms * 1e3:.3f} mm): the model does not generalise to the validation poses")
    return out


def identify(
    level: str,
    chain: SerialChain,
    observations: Observations,
    validation: Observations | None = None,
    marker0: Mapping[str, Array] | None = None,
    base0: Array | None = None,
    options: IdentifyOptions | None = None,
    torques: Callable[[Array], Array] | None = None,
    folds: int = 5,
) -> tuple[CalibrationResult, Selection | None]:
    """One level's calibration, or (``level='auto'``) the level chosen by :func:`select_model`.

    With ``auto`` the selection's warnings are added to the result's.
    """
    if level == "auto":
        selection = select_model(chain, observations, validation, marker0, base0=base0, options=options,
                                 torques=torques, folds=folds)
        result = selection.result
        result.warnings.extend(w for w in selection.warnings if w not in result.warnings)
        return result, selection
    return fit_level(level, chain, observations, validation, marker0, base0, options=options, torques=torques), None
