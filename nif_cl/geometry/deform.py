"""Parameterized deformations of the rest cube ``[0,1]^3`` into deformed (world) space.

Host-side, float64 NumPy, vectorized over points *and* over a batch of poses.  Every family
implements the :class:`Deformation` protocol (see ``CONVENTIONS.md``):

* ``theta`` is a 1-D array of the family's ``P`` parameters, or a ``(B, P)`` batch of poses;
* ``forward(x, theta)``: with a 1-D ``theta``, ``x`` is ``(..., 3)`` and so is the result;
  with a batch ``(B, P)``, ``x`` is ``(N, 3)`` (the same points for every pose) or
  ``(B, N, 3)`` (one set per pose) and the result is ``(B, N, 3)``;
* ``jacobian(x, theta)`` → ``(..., 3, 3)`` with ``J[..., i, j] = ∂y_i/∂x_j``;
* ``inverse(y, theta)`` → rest points: closed form where one exists, else damped Newton
  on the Jacobian; a failed inverse raises :class:`DeformationInverseError` (it names how
  many points failed and the worst residual) instead of returning garbage.

Choices made where the paper and DESIGN are silent (each family's docstring gives its
formula, axes, centre and parameter box):

* Every family's parameter defaults are its identity pose, so ``default_theta()`` equals
  ``identity_theta()`` for all built-ins.
* Maps are written as ``y = x + displacement`` so that the identity pose reproduces ``x``
  bit for bit (no ``c + (x - c)`` round-off) and small angles never divide by zero.
* A ``theta`` outside the parameter box is allowed by default (the stability sweeps drive
  poses past the box on purpose); ``strict=True`` raises :class:`ValueError` naming the
  parameter.  Wrong length and NaN/inf are always errors.
* Newton convergence test: ``‖f(x) − y‖∞ ≤ tol·(1 + ‖y‖∞)`` per point (absolute in cube
  units near the cube, relative far away).  Steps are capped at length 1 (a cube) and
  halved (backtracking, Armijo on ``‖f(x) − y‖²``) up to 40 times; a singular Jacobian falls
  back to a Cauchy (steepest descent) step.  Closed-form inverses ignore ``max_iter``.
* :class:`DeformationInverseError` is a :class:`ValueError` (a pose/point with no
  computable inverse is bad input for the caller).
"""
from __future__ import annotations

import abc
import math
import numbers
from dataclasses import dataclass
from typing import Optional

import numpy as np

__all__ = [
    "Parameter",
    "DeformationInverseError",
    "Deformation",
    "Identity",
    "Twist",
    "Bend",
    "Taper",
    "Stretch",
    "SineWave",
    "LinearBlendSkinning",
    "Compose",
    "deformation_from_json",
    "FAMILIES",
]

_AXIS_NAMES = ("x", "y", "z")
_CENTER = (0.5, 0.5, 0.5)

# Newton settings (documented in the module docstring).
_MAX_STEP = 1.0
_MAX_HALVINGS = 40
_ARMIJO = 1e-4


# --------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------
def _axis_index(axis, what="axis") -> int:
    if isinstance(axis, str):
        key = axis.strip().lower()
        if key in _AXIS_NAMES:
            return _AXIS_NAMES.index(key)
    elif isinstance(axis, numbers.Integral) and not isinstance(axis, bool) and 0 <= int(axis) <= 2:
        return int(axis)
    raise ValueError(f"{what} must be one of 'x', 'y', 'z' (or 0, 1, 2), got {axis!r}")


def _vec3(v, what) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be 3 finite numbers, got {v!r}") from exc
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be 3 finite numbers, got {v!r}")
    return a


def _positive(v, what) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be a positive finite number, got {v!r}") from exc
    if not (math.isfinite(f) and f > 0):
        raise ValueError(f"{what} must be a positive finite number, got {v!r}")
    return f


def _col(th: np.ndarray, k: int) -> np.ndarray:
    """Parameter ``k`` of a ``(B, P)`` batch as ``(B, 1)``, broadcasting against ``(B, N)``."""
    return th[:, k, None]


def _det3(J: np.ndarray) -> np.ndarray:
    return (
        J[..., 0, 0] * (J[..., 1, 1] * J[..., 2, 2] - J[..., 1, 2] * J[..., 2, 1])
        - J[..., 0, 1] * (J[..., 1, 0] * J[..., 2, 2] - J[..., 1, 2] * J[..., 2, 0])
        + J[..., 0, 2] * (J[..., 1, 0] * J[..., 2, 1] - J[..., 1, 1] * J[..., 2, 0])
    )


def _adj3(J: np.ndarray) -> np.ndarray:
    """Adjugate (transpose of the cofactor matrix): ``J @ adj(J) = det(J) I``."""
    A = np.empty_like(J)
    A[..., 0, 0] = J[..., 1, 1] * J[..., 2, 2] - J[..., 1, 2] * J[..., 2, 1]
    A[..., 0, 1] = J[..., 0, 2] * J[..., 2, 1] - J[..., 0, 1] * J[..., 2, 2]
    A[..., 0, 2] = J[..., 0, 1] * J[..., 1, 2] - J[..., 0, 2] * J[..., 1, 1]
    A[..., 1, 0] = J[..., 1, 2] * J[..., 2, 0] - J[..., 1, 0] * J[..., 2, 2]
    A[..., 1, 1] = J[..., 0, 0] * J[..., 2, 2] - J[..., 0, 2] * J[..., 2, 0]
    A[..., 1, 2] = J[..., 0, 2] * J[..., 1, 0] - J[..., 0, 0] * J[..., 1, 2]
    A[..., 2, 0] = J[..., 1, 0] * J[..., 2, 1] - J[..., 1, 1] * J[..., 2, 0]
    A[..., 2, 1] = J[..., 0, 1] * J[..., 2, 0] - J[..., 0, 0] * J[..., 2, 1]
    A[..., 2, 2] = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
    return A


def _newton_step(J: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Step ``dx`` solving ``J dx = -r`` for ``(..., 3, 3)`` / ``(..., 3)``.

    Where ``J`` is (numerically) singular the Cauchy step of the linearized least-squares
    problem is used instead: ``dx = -a g`` with ``g = Jᵀ r`` and ``a = |g|² / |J g|²``.
    """
    det = _det3(J)
    scale = np.maximum(np.abs(J).max(axis=(-2, -1)), 1e-300) ** 3
    ok = np.isfinite(det) & (np.abs(det) > 1e-13 * scale)
    safe_det = np.where(ok, det, 1.0)
    dx = -np.einsum("...ij,...j->...i", _adj3(J), r) / safe_det[..., None]
    if not ok.all():
        g = np.einsum("...ji,...j->...i", J, r)
        Jg = np.einsum("...ij,...j->...i", J, g)
        den = (Jg * Jg).sum(-1)
        a = np.where(den > 0, (g * g).sum(-1) / np.where(den > 0, den, 1.0), 0.0)
        dx = np.where(ok[..., None], dx, -a[..., None] * g)
    return dx


def _sinc_m1(t):
    """``sin(t)/t - 1`` without cancellation (series for small ``|t|``)."""
    t = np.asarray(t, dtype=np.float64)
    small = np.abs(t) < 1e-2
    ts = np.where(small, 1.0, t)
    t2 = t * t
    series = t2 * (-1.0 / 6.0 + t2 * (1.0 / 120.0 - t2 / 5040.0))
    return np.where(small, series, np.sin(ts) / ts - 1.0)


def _one_minus_cos_over_t(t):
    """``(1 - cos t)/t`` (→ 0 as ``t`` → 0, series for small ``|t|``)."""
    t = np.asarray(t, dtype=np.float64)
    small = np.abs(t) < 1e-2
    ts = np.where(small, 1.0, t)
    t2 = t * t
    series = t * (0.5 + t2 * (-1.0 / 24.0 + t2 / 720.0))
    s = np.sin(0.5 * ts)
    return np.where(small, series, 2.0 * s * s / ts)


def _cos_m1(t):
    """``cos t - 1 = -2 sin²(t/2)`` without cancellation."""
    s = np.sin(0.5 * t)
    return -2.0 * s * s


def _rodrigues(axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rotation matrices about unit ``axes (nb, 3)`` by ``angles (B, nb)`` → ``(B, nb, 3, 3)``."""
    c = np.cos(angles)[..., None, None]
    s = np.sin(angles)[..., None, None]
    a = axes[None]
    K = np.zeros(a.shape[:-1] + (3, 3))
    K[..., 0, 1] = -a[..., 2]
    K[..., 0, 2] = a[..., 1]
    K[..., 1, 0] = a[..., 2]
    K[..., 1, 2] = -a[..., 0]
    K[..., 2, 0] = -a[..., 1]
    K[..., 2, 1] = a[..., 0]
    aa = a[..., :, None] * a[..., None, :]
    return c * np.eye(3) + s * K + (1.0 - c) * aa


# --------------------------------------------------------------------------------------
# protocol
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Parameter:
    """One pose parameter: its ``name`` and the box ``[low, high]`` poses are sampled from,
    with ``default`` inside the box."""

    name: str
    low: float
    high: float
    default: float

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Parameter name must be a non-empty string, got {self.name!r}")
        for field in ("low", "high", "default"):
            v = getattr(self, field)
            if not isinstance(v, numbers.Real) or not math.isfinite(v):
                raise ValueError(f"Parameter {self.name!r}: {field} must be finite, got {v!r}")
            object.__setattr__(self, field, float(v))
        if not (self.low <= self.default <= self.high):
            raise ValueError(
                f"Parameter {self.name!r}: need low <= default <= high, got "
                f"low={self.low}, default={self.default}, high={self.high}"
            )


class DeformationInverseError(ValueError):
    """The inverse deformation could not be computed for some points.

    Attributes: ``n_failed``, ``n_total`` (points), ``worst_residual`` (largest
    ``‖f(x) − y‖∞`` among the failed points; ``inf`` where no candidate exists at all).
    """

    def __init__(self, message, n_failed=0, n_total=0, worst_residual=float("nan")):
        super().__init__(message)
        self.n_failed = int(n_failed)
        self.n_total = int(n_total)
        self.worst_residual = float(worst_residual)


FAMILIES: dict = {}


def _register(cls):
    FAMILIES[cls.name] = cls
    return cls


class Deformation(abc.ABC):
    """A parameterized map ``y = f(x; θ)`` from the rest cube to deformed space.

    Subclasses set ``name``, build ``self._parameters`` in ``__init__`` and implement the
    batched kernels ``_forward``, ``_jacobian``, ``_inverse``, which receive points
    ``(B, N, 3)`` (possibly a read-only broadcast view: never write into it) and a
    validated ``(B, P)`` theta.  The public methods validate and reshape.
    """

    name: str = ""
    _parameters: tuple = ()

    # ---- parameters -------------------------------------------------------------------
    @property
    def parameters(self) -> tuple:
        return self._parameters

    @property
    def P(self) -> int:
        return len(self._parameters)

    @property
    def parameter_names(self) -> tuple:
        return tuple(p.name for p in self._parameters)

    @property
    def lows(self) -> np.ndarray:
        return np.array([p.low for p in self._parameters], dtype=np.float64)

    @property
    def highs(self) -> np.ndarray:
        return np.array([p.high for p in self._parameters], dtype=np.float64)

    def default_theta(self) -> np.ndarray:
        """The parameters' defaults, ``(P,)`` (the identity pose for every built-in)."""
        return np.array([p.default for p in self._parameters], dtype=np.float64)

    def identity_theta(self) -> Optional[np.ndarray]:
        """The pose that is the identity map, or ``None`` when the family has none."""
        return None

    def sample(self, n, rng) -> np.ndarray:
        """``(n, P)`` poses drawn uniformly from the parameter box.

        ``rng`` is a ``numpy.random.Generator`` or an integer seed (required: every random
        pose set should be reproducible)."""
        if isinstance(rng, numbers.Integral) and not isinstance(rng, bool):
            rng = np.random.default_rng(int(rng))
        if not isinstance(rng, np.random.Generator):
            raise TypeError(
                f"sample() needs a numpy.random.Generator or an integer seed, got {rng!r}"
            )
        if not isinstance(n, numbers.Integral) or isinstance(n, bool) or n < 0:
            raise ValueError(f"sample(): n must be a non-negative integer, got {n!r}")
        return rng.uniform(self.lows, self.highs, size=(int(n), self.P))

    def interpolate(self, keyframes, t, mode: str = "linear") -> np.ndarray:
        """Poses at times ``t`` between ``keyframes (K, P)`` placed at uniform times
        ``k/(K-1)`` in ``[0, 1]``.

        ``t`` is a scalar (result ``(P,)``) or an array (result ``t.shape + (P,)``), every
        value in ``[0, 1]``.  ``mode="linear"`` (default) is piecewise linear;
        ``mode="catmull-rom"`` is the uniform Catmull-Rom spline through the keyframes, the
        missing end neighbours extrapolated linearly (``2 p0 − p1``), so ``K = 2`` gives the
        straight line.  Catmull-Rom may overshoot the parameter box between keyframes; it is
        not clipped (validate with ``strict=True`` where that matters).  One keyframe gives
        a constant pose.
        """
        kf = np.asarray(keyframes, dtype=np.float64)
        if kf.ndim != 2 or kf.shape[1] != self.P or kf.shape[0] < 1:
            raise ValueError(
                f"{self.name}: keyframes must be (K, {self.P}) with K >= 1, got shape {kf.shape}"
            )
        if not np.all(np.isfinite(kf)):
            k, j = np.argwhere(~np.isfinite(kf))[0]
            raise ValueError(
                f"{self.name}: keyframe {k} parameter {self.parameter_names[j]!r} is {kf[k, j]}"
            )
        tt = np.asarray(t, dtype=np.float64)
        if not np.all(np.isfinite(tt)) or np.any(tt < 0.0) or np.any(tt > 1.0):
            raise ValueError(f"{self.name}: interpolate() needs t in [0, 1], got {t!r}")
        if mode not in ("linear", "catmull-rom"):
            raise ValueError(f"interpolate(): mode must be 'linear' or 'catmull-rom', got {mode!r}")
        K = kf.shape[0]
        if K == 1:
            return np.broadcast_to(kf[0], tt.shape + (self.P,)).copy()
        u = tt * (K - 1)
        i = np.clip(np.floor(u), 0, K - 2).astype(np.int64)
        f = (u - i)[..., None]
        if mode == "linear":
            return (1.0 - f) * kf[i] + f * kf[i + 1]
        ext = np.concatenate([2.0 * kf[:1] - kf[1:2], kf, 2.0 * kf[-1:] - kf[-2:-1]], axis=0)
        p0, p1, p2, p3 = ext[i], ext[i + 1], ext[i + 2], ext[i + 3]
        f2 = f * f
        f3 = f2 * f
        return 0.5 * (
            2.0 * p1
            + (p2 - p0) * f
            + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * f2
            + (3.0 * p1 - p0 - 3.0 * p2 + p3) * f3
        )

    # ---- validation -------------------------------------------------------------------
    def validate_theta(self, theta, strict: bool = False):
        """Check a pose or batch; return ``(theta (B, P) float64, batched: bool)``.

        Raises ``ValueError`` (naming the parameter) on a wrong length, a non-finite value,
        or, with ``strict=True``, a value outside the parameter box."""
        try:
            th = np.asarray(theta, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{self.name}: theta must be numeric, got {theta!r}") from exc
        names = ", ".join(self.parameter_names) or "none"
        if th.ndim not in (1, 2):
            raise ValueError(
                f"{self.name}: theta must be (P,) or (B, P) with P={self.P} ({names}); "
                f"got shape {th.shape}"
            )
        if th.shape[-1] != self.P:
            raise ValueError(
                f"{self.name}: theta has {th.shape[-1]} values per pose but the family has "
                f"{self.P} parameter(s) ({names})"
            )
        batched = th.ndim == 2
        th2 = th if batched else th[None]
        bad = ~np.isfinite(th2)
        if bad.any():
            b, k = np.argwhere(bad)[0]
            where = f" (pose {b})" if batched else ""
            raise ValueError(
                f"{self.name}: parameter {self.parameter_names[k]!r} is {th2[b, k]}{where}; "
                f"theta must be finite"
            )
        if strict and self.P:
            out = (th2 < self.lows) | (th2 > self.highs)
            if out.any():
                b, k = np.argwhere(out)[0]
                p = self._parameters[k]
                where = f" (pose {b})" if batched else ""
                raise ValueError(
                    f"{self.name}: parameter {p.name!r} = {float(th2[b, k])!r}{where} is "
                    f"outside its box [{p.low}, {p.high}] (strict=True)"
                )
        self._check_theta(th2)
        return th2, batched

    def _check_theta(self, th: np.ndarray) -> None:
        """Family hook: raise ``ValueError`` for poses where the map is undefined."""

    @staticmethod
    def _points(x, what, B, batched):
        try:
            a = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{what} must be a numeric array of 3-vectors") from exc
        if a.ndim < 1 or a.shape[-1] != 3:
            raise ValueError(f"{what} must have shape (..., 3), got {a.shape}")
        bad = ~np.all(np.isfinite(a), axis=-1)
        if bad.any():
            first = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(
                f"{what} has {int(bad.sum())} non-finite point(s), the first at index {first}"
            )
        if not batched:
            return a.reshape(1, -1, 3), a.shape
        if a.ndim == 2:
            return np.broadcast_to(a[None], (B,) + a.shape), (B,) + a.shape
        if a.ndim == 3 and a.shape[0] == B:
            return a, a.shape
        raise ValueError(
            f"with a batch of {B} poses, {what} must be (N, 3) (shared) or ({B}, N, 3); "
            f"got {a.shape}"
        )

    # ---- public API -------------------------------------------------------------------
    def forward(self, x, theta, *, strict: bool = False) -> np.ndarray:
        """Deformed points ``y = f(x; θ)`` (shapes: module docstring)."""
        th, batched = self.validate_theta(theta, strict)
        xb, shape = self._points(x, "x", th.shape[0], batched)
        return self._forward(xb, th).reshape(shape)

    def jacobian(self, x, theta, *, strict: bool = False) -> np.ndarray:
        """``J[..., i, j] = ∂y_i/∂x_j``, shape ``x-result-shape[:-1] + (3, 3)``."""
        th, batched = self.validate_theta(theta, strict)
        xb, shape = self._points(x, "x", th.shape[0], batched)
        return self._jacobian(xb, th).reshape(shape[:-1] + (3, 3))

    def det_jacobian(self, x, theta, *, strict: bool = False) -> np.ndarray:
        """``det J`` at each point, shape ``x-result-shape[:-1]``."""
        return _det3(self.jacobian(x, theta, strict=strict))

    def is_inverted(self, x, theta, *, strict: bool = False) -> np.ndarray:
        """Boolean mask: the map folds (``det J <= 0``) at the point."""
        return self.det_jacobian(x, theta, strict=strict) <= 0.0

    def inverse(self, y, theta, tol: float = 1e-10, max_iter: int = 50, *,
                strict: bool = False) -> np.ndarray:
        """Rest points ``x`` with ``f(x; θ) = y``; raises :class:`DeformationInverseError`
        where no inverse is found to ``‖f(x) − y‖∞ ≤ tol·(1 + ‖y‖∞)``."""
        tol = _positive(tol, "tol")
        if not isinstance(max_iter, numbers.Integral) or isinstance(max_iter, bool) or max_iter < 0:
            raise ValueError(f"max_iter must be a non-negative integer, got {max_iter!r}")
        th, batched = self.validate_theta(theta, strict)
        yb, shape = self._points(y, "y", th.shape[0], batched)
        return self._inverse(yb, th, tol, int(max_iter)).reshape(shape)

    # ---- kernels ----------------------------------------------------------------------
    @abc.abstractmethod
    def _forward(self, x: np.ndarray, th: np.ndarray) -> np.ndarray: ...

    @abc.abstractmethod
    def _jacobian(self, x: np.ndarray, th: np.ndarray) -> np.ndarray: ...

    @abc.abstractmethod
    def _inverse(self, y: np.ndarray, th: np.ndarray, tol: float, max_iter: int) -> np.ndarray: ...

    # ---- shared numerics --------------------------------------------------------------
    @staticmethod
    def _threshold(y, tol):
        return tol * (1.0 + np.abs(y).max(axis=-1))

    def _raise_failed(self, failed, resid, how):
        n = int(failed.sum())
        worst = float(np.max(resid[failed])) if n else float("nan")
        raise DeformationInverseError(
            f"{self.name}: inverse failed for {n} of {failed.size} point(s) ({how}); "
            f"worst residual |f(x) - y| = {worst:.3g}",
            n_failed=n, n_total=failed.size, worst_residual=worst,
        )

    def _verify(self, x, y, th, tol, how="closed form"):
        """Raise unless ``f(x) = y`` to the inverse tolerance (for closed forms that can
        lose validity or precision)."""
        resid = np.abs(self._forward(x, th) - y).max(axis=-1)
        resid = np.where(np.isfinite(resid), resid, np.inf)
        failed = ~(resid <= self._threshold(y, tol))
        if failed.any():
            self._raise_failed(failed, resid, how)
        return x

    def _newton(self, y, th, x0, tol, max_iter):
        """Damped Newton for ``f(x; θ) = y`` from ``x0`` (all ``(B, N, 3)``)."""
        B, N = y.shape[:2]
        x = np.array(np.broadcast_to(x0, (B, N, 3)), dtype=np.float64)
        thr = self._threshold(y, tol)
        r = self._forward(x, th) - y
        rn = np.abs(r).max(axis=-1)
        rn = np.where(np.isfinite(rn), rn, np.inf)
        stuck = np.zeros((B, N), dtype=bool)
        for _ in range(max_iter):
            bi, ni = np.nonzero((rn > thr) & ~stuck)
            if bi.size == 0:
                break
            xa = x[bi, ni][:, None, :]
            ya = y[bi, ni][:, None, :]
            ra = r[bi, ni][:, None, :]
            tha = th[bi]
            dx = _newton_step(self._jacobian(xa, tha), ra)
            dx = np.where(np.isfinite(dx), dx, 0.0)
            length = np.abs(dx).max(axis=-1, keepdims=True)
            dx = dx * np.minimum(1.0, _MAX_STEP / np.maximum(length, 1e-300))
            r2 = (ra * ra).sum(-1)[:, 0]
            alpha = np.ones(bi.size)
            done = np.zeros(bi.size, dtype=bool)
            xnew = xa.copy()
            rnew = ra.copy()
            for _h in range(_MAX_HALVINGS):
                p = np.nonzero(~done)[0]
                if p.size == 0:
                    break
                xt = xa[p] + alpha[p, None, None] * dx[p]
                rt = self._forward(xt, tha[p]) - ya[p]
                rt2 = (rt * rt).sum(-1)[:, 0]
                ok = np.isfinite(rt2) & (rt2 <= (1.0 - _ARMIJO * alpha[p]) * r2[p])
                acc = p[ok]
                xnew[acc] = xt[ok]
                rnew[acc] = rt[ok]
                done[acc] = True
                alpha[p[~ok]] *= 0.5
            x[bi, ni] = xnew[:, 0]
            r[bi, ni] = rnew[:, 0]
            rn[bi, ni] = np.abs(rnew[:, 0]).max(axis=-1)
            stuck[bi[~done], ni[~done]] = True
        failed = ~(rn <= thr)
        if failed.any():
            self._raise_failed(failed, rn, f"Newton did not converge in {max_iter} iterations")
        return x

    # ---- serialization ----------------------------------------------------------------
    def _args(self) -> dict:
        return {}

    def to_json(self) -> dict:
        """``{"family": name, "args": {constructor arguments}}``, JSON-serializable."""
        return {"family": self.name, "args": self._args()}

    @classmethod
    def _from_args(cls, args: dict):
        return cls(**args)

    @staticmethod
    def from_json(d: dict) -> "Deformation":
        return deformation_from_json(d)

    def __repr__(self):
        args = ", ".join(f"{k}={v!r}" for k, v in self._args().items())
        return f"{type(self).__name__}({args})"


def deformation_from_json(d) -> Deformation:
    """Rebuild a deformation from :meth:`Deformation.to_json` output."""
    if not isinstance(d, dict) or "family" not in d:
        raise ValueError(f"a deformation JSON must be a dict with a 'family' key, got {d!r}")
    fam = d["family"]
    if fam not in FAMILIES:
        raise ValueError(
            f"unknown deformation family {fam!r}; known: {', '.join(sorted(FAMILIES))}"
        )
    args = d.get("args", {})
    if not isinstance(args, dict):
        raise ValueError(f"deformation JSON 'args' must be a dict, got {args!r}")
    return FAMILIES[fam]._from_args(args)


# --------------------------------------------------------------------------------------
# families
# --------------------------------------------------------------------------------------
@_register
class Identity(Deformation):
    """``y = x`` (``P = 0``; ``theta`` is an empty array, e.g. ``np.zeros(0)``)."""

    name = "identity"

    def __init__(self):
        self._parameters = ()

    def identity_theta(self):
        return np.zeros(0)

    def _forward(self, x, th):
        return np.array(x, dtype=np.float64)

    def _jacobian(self, x, th):
        return np.array(np.broadcast_to(np.eye(3), x.shape[:-1] + (3, 3)))

    def _inverse(self, y, th, tol, max_iter):
        return np.array(y, dtype=np.float64)


class _AxisFamily(Deformation):
    """Shared constructor bits: a main axis ``a`` and the other two ``(p, q)`` in cyclic
    order, so ``(e_p, e_q, e_a)`` is right-handed."""

    def _set_axis(self, axis, center):
        self.axis = _axis_index(axis)
        self.p = (self.axis + 1) % 3
        self.q = (self.axis + 2) % 3
        self.center = _vec3(center, "center")


@_register
class Twist(_AxisFamily):
    """Twist about the line through ``center`` parallel to ``axis``.

    ``y = c + R_axis(φ)(x − c)`` with ``φ(x) = θ·(x_a − c_a)``: the parameter
    ``angle`` = θ is the twist rate in radians per unit length, i.e. the total twist across
    the unit cube (the two faces ``x_a = c_a ± ½`` turn by ``±θ/2``).  The rotation is
    right-handed about ``+axis``.  Box: ``θ ∈ [−2·max_angle, 2·max_angle]``, so
    ``max_angle`` (default π) is the largest rotation any point of the cube undergoes and
    the default box reaches ±360° total across the object.  ``det J = 1`` everywhere; the
    inverse is closed form (rotate by ``−φ(y)``, since ``y_a = x_a``).  Identity: θ = 0.
    """

    name = "twist"

    def __init__(self, axis="z", center=_CENTER, max_angle=math.pi):
        self._set_axis(axis, center)
        self.max_angle = _positive(max_angle, "max_angle")
        self._parameters = (Parameter("angle", -2 * self.max_angle, 2 * self.max_angle, 0.0),)

    def identity_theta(self):
        return np.zeros(1)

    def _args(self):
        return {"axis": _AXIS_NAMES[self.axis], "center": self.center.tolist(),
                "max_angle": self.max_angle}

    def _parts(self, x, th):
        a, p, q, c = self.axis, self.p, self.q, self.center
        ang = _col(th, 0)
        phi = ang * (x[..., a] - c[a])
        return ang, phi, x[..., p] - c[p], x[..., q] - c[q]

    def _forward(self, x, th):
        _, phi, u, v = self._parts(x, th)
        s, cm1 = np.sin(phi), _cos_m1(phi)
        y = np.array(x, dtype=np.float64)
        y[..., self.p] = x[..., self.p] + cm1 * u - s * v
        y[..., self.q] = x[..., self.q] + s * u + cm1 * v
        return y

    def _jacobian(self, x, th):
        ang, phi, u, v = self._parts(x, th)
        s, c = np.sin(phi), np.cos(phi)
        a, p, q = self.axis, self.p, self.q
        J = np.zeros(phi.shape + (3, 3))
        J[..., p, p] = c
        J[..., p, q] = -s
        J[..., q, p] = s
        J[..., q, q] = c
        J[..., a, a] = 1.0
        J[..., p, a] = -ang * (s * u + c * v)
        J[..., q, a] = ang * (c * u - s * v)
        return J

    def _inverse(self, y, th, tol, max_iter):
        _, phi, u, v = self._parts(y, th)  # y_a = x_a, so φ(y) = φ(x)
        s, cm1 = np.sin(phi), _cos_m1(phi)
        x = np.array(y, dtype=np.float64)
        x[..., self.p] = y[..., self.p] + cm1 * u + s * v
        x[..., self.q] = y[..., self.q] - s * u + cm1 * v
        return x


@_register
class Bend(_AxisFamily):
    """Barr bend of the bar along ``axis`` (a) into a circular arc curving toward
    ``+direction`` (b); the third axis is unchanged.

    With curvature ``κ = θ/length`` (``angle`` = θ: the angle the bar turns through
    across ``length`` units along the axis; default ``length = 1``, the cube), offsets
    ``s = x_a − c_a`` along the bar and ``d = x_b − c_b`` toward the bend, and ``t = κ s``::

        y_a = c_a + sin(t)/κ − d·sin t        y_b = c_b + (1 − cos t)/κ + d·cos t

    i.e. the centre line ``d = 0`` becomes the arc of radius ``1/κ`` about the centre of
    curvature ``c + e_b/κ`` with arc length preserved, and the faces ``x_a = c_a ± length/2``
    turn by ``±θ/2``.  Written with ``sin(t)/t`` and ``(1 − cos t)/t`` (series for
    ``|t| < 0.01``), so θ = 0 is exactly the identity and small angles never divide by zero.
    The bend is not clamped: the whole line is bent, so the map is smooth everywhere.
    ``det J = 1 − κ d``: points farther than the radius ``1/κ`` on the inner side fold; the
    unit cube (``|d| ≤ ½``) stays fold-free for θ < 2 rad ≈ 115°, and a 180° bend folds the
    inner ``(½ − 1/π)`` of the cube (thin objects fare better; the deformed grid reports
    inverted voxels).  Box: ``θ ∈ [0, max_angle]`` (default π = 180°); negative angles bend
    toward ``−b`` (allowed unless ``strict``).  Inverse: closed form
    (``t = atan2(κ Y_a, 1 − κ Y_b)``, ``s = t/κ``, ``d = Y_b cos t − Y_a sin t + s (1 −
    cos t)/t`` with ``Y = y − c``) giving the preimage on the unfolded branch, verified by
    a forward evaluation.  Identity: θ = 0.
    """

    name = "bend"

    def __init__(self, axis="z", direction="x", center=_CENTER, max_angle=math.pi, length=1.0):
        self._set_axis(axis, center)
        self.direction = _axis_index(direction, "direction")
        if self.direction == self.axis:
            raise ValueError("Bend: direction must differ from axis")
        self.max_angle = _positive(max_angle, "max_angle")
        self.length = _positive(length, "length")
        self._parameters = (Parameter("angle", 0.0, self.max_angle, 0.0),)

    def identity_theta(self):
        return np.zeros(1)

    def _args(self):
        return {"axis": _AXIS_NAMES[self.axis], "direction": _AXIS_NAMES[self.direction],
                "center": self.center.tolist(), "max_angle": self.max_angle,
                "length": self.length}

    def _forward(self, x, th):
        a, b, c = self.axis, self.direction, self.center
        k = _col(th, 0) / self.length
        s = x[..., a] - c[a]
        d = x[..., b] - c[b]
        t = k * s
        y = np.array(x, dtype=np.float64)
        y[..., a] = x[..., a] + s * _sinc_m1(t) - d * np.sin(t)
        y[..., b] = x[..., b] + s * _one_minus_cos_over_t(t) + d * _cos_m1(t)
        return y

    def _jacobian(self, x, th):
        a, b, c = self.axis, self.direction, self.center
        k = _col(th, 0) / self.length
        s = x[..., a] - c[a]
        d = x[..., b] - c[b]
        t = k * s
        st, ct = np.sin(t), np.cos(t)
        g = 1.0 - k * d
        w = 3 - a - b
        J = np.zeros(t.shape + (3, 3))
        J[..., a, a] = g * ct
        J[..., a, b] = -st
        J[..., b, a] = g * st
        J[..., b, b] = ct
        J[..., w, w] = 1.0
        return J

    def _inverse(self, y, th, tol, max_iter):
        a, b, c = self.axis, self.direction, self.center
        k = np.broadcast_to(_col(th, 0) / self.length, y.shape[:-1])
        Ya = y[..., a] - c[a]
        Yb = y[..., b] - c[b]
        flat = np.abs(k) < 1e-200
        ks = np.where(flat, 1.0, k)
        t = np.where(flat, 0.0, np.arctan2(k * Ya, 1.0 - k * Yb))
        s = np.where(flat, Ya, t / ks)
        d = Yb * np.cos(t) - Ya * np.sin(t) + s * _one_minus_cos_over_t(t)
        x = np.array(y, dtype=np.float64)
        x[..., a] = c[a] + s
        x[..., b] = c[b] + d
        return self._verify(x, y, th, tol)


@_register
class Taper(_AxisFamily):
    """Linear taper of the cross-section along ``axis``.

    ``y_a = x_a``, ``y_⊥ = c_⊥ + σ(x_a)·(x_⊥ − c_⊥)`` for the two other axes, with scale
    ``σ(x_a) = 1 + k·(x_a − c_a)``: the parameter ``amount`` = k is the scale gradient per
    unit length, so the cube's faces ``x_a = c_a ± ½`` are scaled by ``1 ± k/2``.  Box:
    ``k ∈ [−max_amount, max_amount]``, default ``max_amount = 1.5`` (scales 0.25…1.75);
    ``max_amount < 2`` is required so the scale stays positive across the cube.
    ``det J = σ²``: driven past zero scale (``|k| > 2``, ``strict=False``) the cross-section
    collapses on the plane ``σ = 0`` (``det J = 0`` there, which ``is_inverted`` reports)
    and is turned by 180° beyond it, where det J is positive again: ``is_inverted`` flags
    only the plane itself, so do not rely on it to detect a taper through zero (use
    ``strict=True`` to keep poses in the box).
    Inverse: closed form ``x_⊥ = c_⊥ + (y_⊥ − c_⊥)/σ(y_a)``; ``σ(y_a) = 0`` raises
    :class:`DeformationInverseError`.  Identity: k = 0.
    """

    name = "taper"

    def __init__(self, axis="z", center=_CENTER, max_amount=1.5):
        self._set_axis(axis, center)
        self.max_amount = _positive(max_amount, "max_amount")
        if self.max_amount >= 2.0:
            raise ValueError(
                f"Taper: max_amount must be < 2 so the scale 1 ± k/2 stays positive across the "
                f"cube, got {max_amount!r}"
            )
        self._parameters = (Parameter("amount", -self.max_amount, self.max_amount, 0.0),)

    def identity_theta(self):
        return np.zeros(1)

    def _args(self):
        return {"axis": _AXIS_NAMES[self.axis], "center": self.center.tolist(),
                "max_amount": self.max_amount}

    def _forward(self, x, th):
        a, c = self.axis, self.center
        km = _col(th, 0) * (x[..., a] - c[a])  # σ − 1
        y = np.array(x, dtype=np.float64)
        for j in (self.p, self.q):
            y[..., j] = x[..., j] + km * (x[..., j] - c[j])
        return y

    def _jacobian(self, x, th):
        a, c = self.axis, self.center
        k = _col(th, 0)
        sig = 1.0 + k * (x[..., a] - c[a])
        J = np.zeros(sig.shape + (3, 3))
        J[..., a, a] = 1.0
        for j in (self.p, self.q):
            J[..., j, j] = sig
            J[..., j, a] = k * (x[..., j] - c[j])
        return J

    def _inverse(self, y, th, tol, max_iter):
        a, c = self.axis, self.center
        sig = np.broadcast_to(1.0 + _col(th, 0) * (y[..., a] - c[a]), y.shape[:-1])
        zero = sig == 0.0
        if zero.any():
            self._raise_failed(zero, np.full(zero.shape, np.inf),
                               "the cross-section scale is zero there: no preimage")
        x = np.array(y, dtype=np.float64)
        for j in (self.p, self.q):
            x[..., j] = c[j] + (y[..., j] - c[j]) / sig
        return x


@_register
class Stretch(_AxisFamily):
    """Scale by ``scale`` = s along ``axis`` about ``center``.

    ``y_a = c_a + s·(x_a − c_a)``; with ``volume_preserving=True`` the two other axes are
    scaled by ``1/√s`` about the centre (squash and stretch, ``det J = 1``), otherwise they
    are unchanged (``det J = s``).  Box: ``s ∈ [min_scale, max_scale]``, default
    ``[0.5, 2]``.  Outside the box (``strict=False``) a negative s mirrors the axis
    (``det J < 0``: inverted); volume-preserving stretch needs ``s > 0`` (``ValueError``).
    Inverse: closed form; ``s = 0`` raises :class:`DeformationInverseError`.  Identity:
    s = 1.
    """

    name = "stretch"

    def __init__(self, axis="z", center=_CENTER, volume_preserving=False, min_scale=0.5,
                 max_scale=2.0):
        self._set_axis(axis, center)
        self.volume_preserving = bool(volume_preserving)
        self.min_scale = _positive(min_scale, "min_scale")
        self.max_scale = _positive(max_scale, "max_scale")
        if not self.min_scale <= 1.0 <= self.max_scale:
            raise ValueError(
                f"Stretch: need min_scale <= 1 <= max_scale (1 is the identity), got "
                f"[{min_scale}, {max_scale}]"
            )
        self._parameters = (Parameter("scale", self.min_scale, self.max_scale, 1.0),)

    def identity_theta(self):
        return np.ones(1)

    def _args(self):
        return {"axis": _AXIS_NAMES[self.axis], "center": self.center.tolist(),
                "volume_preserving": self.volume_preserving, "min_scale": self.min_scale,
                "max_scale": self.max_scale}

    def _check_theta(self, th):
        if self.volume_preserving and np.any(th[:, 0] <= 0):
            b = int(np.argmax(th[:, 0] <= 0))
            raise ValueError(
                f"stretch: parameter 'scale' = {float(th[b, 0])!r} (pose {b}) must be > 0 for a "
                f"volume-preserving stretch (the cross-section scales by 1/sqrt(scale))"
            )

    def _factors(self, th):
        s = _col(th, 0)
        perp = 1.0 / np.sqrt(s) if self.volume_preserving else np.ones_like(s)
        return s, perp

    def _forward(self, x, th):
        s, perp = self._factors(th)
        c = self.center
        y = np.array(x, dtype=np.float64)
        y[..., self.axis] = x[..., self.axis] + (s - 1.0) * (x[..., self.axis] - c[self.axis])
        if self.volume_preserving:
            for j in (self.p, self.q):
                y[..., j] = x[..., j] + (perp - 1.0) * (x[..., j] - c[j])
        return y

    def _jacobian(self, x, th):
        s, perp = self._factors(th)
        shape = x.shape[:-1]
        J = np.zeros(shape + (3, 3))
        J[..., self.axis, self.axis] = np.broadcast_to(s, shape)
        for j in (self.p, self.q):
            J[..., j, j] = np.broadcast_to(perp, shape)
        return J

    def _inverse(self, y, th, tol, max_iter):
        s, perp = self._factors(th)
        if np.any(s == 0.0):
            zero = np.broadcast_to(s == 0.0, y.shape[:-1])
            self._raise_failed(zero, np.full(zero.shape, np.inf),
                               "scale is zero: the map is not invertible")
        c = self.center
        x = np.array(y, dtype=np.float64)
        a = self.axis
        x[..., a] = c[a] + (y[..., a] - c[a]) / s
        if self.volume_preserving:
            for j in (self.p, self.q):
                x[..., j] = c[j] + (y[..., j] - c[j]) / perp
        return x


@_register
class SineWave(Deformation):
    """Sine-wave morph: ``y = x + A·sin(2π f x_d + φ)·e_b``.

    ``axis`` = b is the displacement direction, ``drive_axis`` = d the coordinate that
    drives it (absolute coordinate, not relative to a centre), ``frequency`` f in cycles per
    unit length (default 1).  Parameters: ``amplitude`` A ∈ [0, max_amplitude] (default
    0.1) and ``phase`` φ ∈ [−π, π] (a negative amplitude is the same as φ + π).
    ``J = I + A 2πf cos(·) e_b e_dᵀ``.  With ``drive_axis != axis`` (default: displacement
    along x driven by z) this is a shear: ``det J = 1``, and the inverse is closed form since
    the driving coordinate is unchanged (``x_b = y_b − A sin(2πf y_d + φ)``).  With
    ``drive_axis == axis`` (a compression wave) ``det J = 1 + A 2πf cos(·)``: it folds where
    ``A·2πf > 1`` (not in the default box: 0.1·2π ≈ 0.63), and the inverse is damped Newton
    from ``x0 = y``.  Identity: A = 0 (any phase; ``identity_theta`` uses φ = 0).
    """

    name = "sine_wave"

    def __init__(self, axis="x", drive_axis="z", frequency=1.0, max_amplitude=0.1):
        self.axis = _axis_index(axis)
        self.drive_axis = _axis_index(drive_axis, "drive_axis")
        self.frequency = _positive(frequency, "frequency")
        self.max_amplitude = _positive(max_amplitude, "max_amplitude")
        self._parameters = (
            Parameter("amplitude", 0.0, self.max_amplitude, 0.0),
            Parameter("phase", -math.pi, math.pi, 0.0),
        )

    def identity_theta(self):
        return np.zeros(2)

    def _args(self):
        return {"axis": _AXIS_NAMES[self.axis], "drive_axis": _AXIS_NAMES[self.drive_axis],
                "frequency": self.frequency, "max_amplitude": self.max_amplitude}

    def _arg(self, x, th):
        return 2.0 * math.pi * self.frequency * x[..., self.drive_axis] + _col(th, 1)

    def _forward(self, x, th):
        y = np.array(x, dtype=np.float64)
        y[..., self.axis] = x[..., self.axis] + _col(th, 0) * np.sin(self._arg(x, th))
        return y

    def _jacobian(self, x, th):
        arg = self._arg(x, th)
        J = np.array(np.broadcast_to(np.eye(3), arg.shape + (3, 3)))
        J[..., self.axis, self.drive_axis] += (
            _col(th, 0) * (2.0 * math.pi * self.frequency) * np.cos(arg)
        )
        return J

    def _inverse(self, y, th, tol, max_iter):
        if self.axis != self.drive_axis:
            x = np.array(y, dtype=np.float64)
            x[..., self.axis] = y[..., self.axis] - _col(th, 0) * np.sin(self._arg(y, th))
            return x
        return self._newton(y, th, y, tol, max_iter)


_BBW_CACHE: dict = {}  # (heads, tails, resolution) -> lattice weights; bbw is ~1 s


@_register
class LinearBlendSkinning(Deformation):
    """Linear blend skinning over a small bone hierarchy.

    Bones are rest-space segments ``heads[b] → tails[b]`` with ``parents[b] < b`` (−1 for a
    root).  Bone b has one joint at its head, rotating by the parameter ``joint{b}`` (radians,
    box ``±max_angle``, default 60°) about the fixed rest-space unit ``axes[b]``; forward
    kinematics composes in rest space: ``T_b = T_parent ∘ Rot(heads[b], axes[b], θ_b)``, i.e.
    ``R_b = R_p Q_b`` and ``t_b = R_p (h_b − Q_b h_b) + t_p``.
    Default: a chain of 3 equal bones along z through the cube's centre
    ((½,½,0)→(½,½,⅓)→(½,½,⅔)→(½,½,1)), each joint about the x axis (the chain bends in the
    y–z plane; the root joint at z = 0 turns the whole object).

    ``y = Σ_b w_b(x)(R_b x + t_b)`` and ``J = Σ_b w_b R_b + Σ_b (R_b x + t_b) ⊗ ∇w_b``.

    Weights (``weights=``):

    * ``"distance"`` (default): ``w_b = softmax_b(−dist(x, bone_b)² / (2σ²))`` with
      ``σ = falloff`` (default 0.25 cube units): smooth (C¹: the squared distance to a
      segment is C¹), positive, summing to one, largest on the nearest bone; for a straight
      chain the blend across a joint depends only on the distance along the chain.

    Why these defaults (measured on a 21³ grid of the cube × a 5×5 grid of the two inner
    joint angles): a cube-filling object is about as thick (1) as the whole chain is long,
    so sharp weights or large angles collapse the inner side of a joint.  σ = 0.25 with
    ±60° never folds there (min det J 0.08); σ = 0.3 with ±90° just folds (min det −0.008);
    σ = 0.1 with ±90° folds badly (over 100 random poses, 2.5 % of random cube points are
    inverted and 71 % of the poses fold somewhere).
    Pass ``max_angle=math.pi / 2`` for the ±90° box with thin objects.
    * ``"bbw"``: libigl's bounded biharmonic weights (``igl.bbw``, partition of unity) on a
      regular lattice of ``bbw_resolution³`` points over ``[0,1]³`` split into 6 tetrahedra
      per cell; the lattice must have vertices exactly on every bone (default 13: steps of
      1/12 hit ½, ⅓ and ⅔).  Between lattice points the weights are interpolated
      trilinearly (then renormalized), and clamped to the boundary outside the cube, so the
      map is continuous but its Jacobian jumps across lattice cell faces.  The weights are
      1 along each bone up to its joint, i.e. sharper than the distance weights: on the
      default chain they fold the cube from about ±60° (min det J −0.09), not at ±45°
      (min det 0.08).  Computed once per (bones, resolution) and cached (~1 s at 13³).

    At zero angles every bone is the identity, so the map is the identity.  Large angles
    fold the inner side of a joint (LBS collapse); ``is_inverted`` finds it.
    Inverse: damped Newton from the dominant-bone guess (for each bone b the candidate
    ``R_bᵀ(y − t_b)``, choosing the bone with the largest own weight at its candidate).
    """

    name = "lbs"

    def __init__(self, heads=None, tails=None, parents=None, axes=None, max_angle=math.pi / 3,
                 falloff=0.25, weights="distance", bbw_resolution=13):
        if heads is None and tails is None:
            heads = [[0.5, 0.5, 0.0], [0.5, 0.5, 1.0 / 3.0], [0.5, 0.5, 2.0 / 3.0]]
            tails = [[0.5, 0.5, 1.0 / 3.0], [0.5, 0.5, 2.0 / 3.0], [0.5, 0.5, 1.0]]
        if heads is None or tails is None:
            raise ValueError("LinearBlendSkinning: give both heads and tails (or neither)")
        self.heads = np.array(heads, dtype=np.float64)
        self.tails = np.array(tails, dtype=np.float64)
        if self.heads.ndim != 2 or self.heads.shape[1] != 3 or self.heads.shape[0] < 1:
            raise ValueError(f"LinearBlendSkinning: heads must be (nb, 3), got {self.heads.shape}")
        nb = self.heads.shape[0]
        if self.tails.shape != (nb, 3):
            raise ValueError(
                f"LinearBlendSkinning: tails must be ({nb}, 3), got {self.tails.shape}")
        if not (np.all(np.isfinite(self.heads)) and np.all(np.isfinite(self.tails))):
            raise ValueError("LinearBlendSkinning: bone heads/tails must be finite")
        self.edges = self.tails - self.heads
        self.len2 = (self.edges ** 2).sum(-1)
        if np.any(self.len2 <= 1e-18):
            raise ValueError(
                f"LinearBlendSkinning: bone {int(np.argmax(self.len2 <= 1e-18))} has zero length")
        if parents is None:
            parents = [-1] + list(range(nb - 1))
        self.parents = [int(p) for p in parents]
        if len(self.parents) != nb:
            raise ValueError(f"LinearBlendSkinning: parents must have {nb} entries")
        for b, p in enumerate(self.parents):
            if not -1 <= p < b:
                raise ValueError(
                    f"LinearBlendSkinning: parents[{b}] = {p}; each parent must come before "
                    f"its child (or be -1)")
        if axes is None:
            axes = [[1.0, 0.0, 0.0]] * nb
        ax = np.array(axes, dtype=np.float64)
        if ax.shape != (nb, 3) or not np.all(np.isfinite(ax)):
            raise ValueError(f"LinearBlendSkinning: axes must be ({nb}, 3) finite, got {ax.shape}")
        n = np.linalg.norm(ax, axis=1)
        if np.any(n < 1e-12):
            raise ValueError("LinearBlendSkinning: joint axes must be non-zero")
        self.axes = ax / n[:, None]
        self.max_angle = _positive(max_angle, "max_angle")
        self.falloff = _positive(falloff, "falloff")
        if weights not in ("distance", "bbw"):
            raise ValueError(
                f"LinearBlendSkinning: weights must be 'distance' or 'bbw', got {weights!r}")
        self.weights = weights
        self.bbw_resolution = int(bbw_resolution)
        self._lattice_w = None
        if weights == "bbw":
            key = (self.heads.tobytes(), self.tails.tobytes(), self.bbw_resolution)
            if key not in _BBW_CACHE:
                _BBW_CACHE[key] = self._compute_bbw()
            self._lattice_w = _BBW_CACHE[key]
        self._parameters = tuple(
            Parameter(f"joint{b}", -self.max_angle, self.max_angle, 0.0) for b in range(nb)
        )

    @property
    def n_bones(self) -> int:
        return self.heads.shape[0]

    def identity_theta(self):
        return np.zeros(self.n_bones)

    def _args(self):
        return {"heads": self.heads.tolist(), "tails": self.tails.tolist(),
                "parents": list(self.parents), "axes": self.axes.tolist(),
                "max_angle": self.max_angle, "falloff": self.falloff,
                "weights": self.weights, "bbw_resolution": self.bbw_resolution}

    # ---- bounded biharmonic weights on a lattice --------------------------------------
    def _compute_bbw(self):
        import igl

        n = self.bbw_resolution
        if n < 3:
            raise ValueError(f"LinearBlendSkinning: bbw_resolution must be >= 3, got {n}")
        g = np.arange(n, dtype=np.float64) / (n - 1)
        V = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
        V = np.ascontiguousarray(V)
        idx = np.arange(n ** 3, dtype=np.int64).reshape(n, n, n)
        c = [idx[i:n - 1 + i, j:n - 1 + j, k:n - 1 + k].ravel()
             for k in (0, 1) for j in (0, 1) for i in (0, 1)]  # corner dx + 2dy + 4dz
        # Kuhn split of each cell into 6 tetrahedra along the 0→7 diagonal (consistent
        # across neighbouring cells, so the mesh is conforming).
        tets = []
        for path in ((1, 3), (1, 5), (2, 3), (2, 6), (4, 5), (4, 6)):
            tets.append(np.stack([c[0], c[path[0]], c[path[1]], c[7]], axis=1))
        T = np.concatenate(tets, axis=0)
        e = V[T[:, 1:]] - V[T[:, :1]]
        neg = np.einsum("ij,ij->i", e[:, 0], np.cross(e[:, 1], e[:, 2])) < 0
        T[neg] = T[neg][:, [0, 2, 1, 3]]  # orient every tetrahedron positively
        T = np.ascontiguousarray(T, dtype=np.int64)
        nb = self.n_bones
        C = np.ascontiguousarray(np.concatenate([self.heads, self.tails], axis=0))
        BE = np.ascontiguousarray(np.stack([np.arange(nb), np.arange(nb) + nb], axis=1),
                                  dtype=np.int64)
        empty = np.zeros((0, 0), dtype=np.int64)
        try:
            b, bc = igl.boundary_conditions(V, T, C, np.zeros(0, dtype=np.int64), BE, empty, empty)
        except Exception as exc:  # libigl throws on bones with no lattice vertex on them
            raise ValueError(
                f"LinearBlendSkinning(weights='bbw'): libigl boundary_conditions failed "
                f"({exc}); the lattice (bbw_resolution={n}) needs vertices exactly on every bone"
            ) from exc
        bc = np.asarray(bc, dtype=np.float64)
        if bc.shape[1] != nb or np.any(bc.max(axis=0) < 1.0):
            raise ValueError(
                f"LinearBlendSkinning(weights='bbw'): some bone has no lattice vertex on it "
                f"(bbw_resolution={n}); choose a resolution whose lattice hits every bone")
        W = igl.bbw(V, T, np.ascontiguousarray(b, dtype=np.int64), np.ascontiguousarray(bc),
                    partition_unity=True)
        W = np.clip(np.asarray(W, dtype=np.float64), 0.0, None)
        s = W.sum(axis=1, keepdims=True)
        if not np.all(np.isfinite(W)) or np.any(s <= 0):
            raise ValueError(
                "LinearBlendSkinning(weights='bbw'): igl.bbw returned unusable weights")
        return (W / s).reshape(n, n, n, nb)

    # ---- weights ----------------------------------------------------------------------
    def _weights_distance(self, x):
        rel = x[..., None, :] - self.heads  # (..., nb, 3)
        s = np.clip((rel * self.edges).sum(-1) / self.len2, 0.0, 1.0)
        off = rel - s[..., None] * self.edges  # x − closest point on the bone
        inv = 1.0 / (self.falloff * self.falloff)
        logit = -0.5 * inv * (off * off).sum(-1)
        logit = logit - logit.max(axis=-1, keepdims=True)
        w = np.exp(logit)
        w /= w.sum(axis=-1, keepdims=True)
        gl = -inv * off  # ∇ logit_b
        gw = w[..., None] * (gl - (w[..., None] * gl).sum(axis=-2, keepdims=True))
        return w, gw

    def _weights_bbw(self, x):
        L = self._lattice_w
        n = L.shape[0]
        inside = (x >= 0.0) & (x <= 1.0)
        u = np.clip(x, 0.0, 1.0) * (n - 1)
        i = np.clip(np.floor(u), 0, n - 2).astype(np.int64)
        f = u - i
        w = 0.0
        gw = np.zeros(x.shape[:-1] + (L.shape[-1], 3))
        for dz in (0, 1):
            for dy in (0, 1):
                for dx in (0, 1):
                    fx = f[..., 0] if dx else 1.0 - f[..., 0]
                    fy = f[..., 1] if dy else 1.0 - f[..., 1]
                    fz = f[..., 2] if dz else 1.0 - f[..., 2]
                    Wc = L[i[..., 0] + dx, i[..., 1] + dy, i[..., 2] + dz]  # (..., nb)
                    w = w + (fx * fy * fz)[..., None] * Wc
                    sx = 1.0 if dx else -1.0
                    sy = 1.0 if dy else -1.0
                    sz = 1.0 if dz else -1.0
                    gw[..., 0] += (sx * fy * fz)[..., None] * Wc
                    gw[..., 1] += (fx * sy * fz)[..., None] * Wc
                    gw[..., 2] += (fx * fy * sz)[..., None] * Wc
        gw *= (n - 1) * inside[..., None, :]
        # renormalize (the lattice rows sum to one, so this only removes round-off); the
        # quotient rule keeps the gradient consistent.
        S = w.sum(axis=-1, keepdims=True)
        gS = gw.sum(axis=-2, keepdims=True)
        w = w / S
        gw = (gw - w[..., None] * gS) / S[..., None]
        return w, gw

    def _weights(self, x):
        """Weights ``(..., nb)`` and their gradients ``(..., nb, 3)`` at rest points."""
        if x.ndim == 3 and x.shape[0] > 1 and x.strides[0] == 0:  # shared points
            w, gw = self._weights(x[:1])
            return (np.broadcast_to(w, x.shape[:-1] + w.shape[-1:]),
                    np.broadcast_to(gw, x.shape[:-1] + gw.shape[-2:]))
        if self.weights == "bbw":
            return self._weights_bbw(x)
        return self._weights_distance(x)

    def bone_weights(self, x) -> np.ndarray:
        """Skinning weights ``(..., nb)`` at rest points ``x (..., 3)``."""
        xb, shape = self._points(x, "x", 1, False)
        return np.array(self._weights(xb[0])[0]).reshape(shape[:-1] + (self.n_bones,))

    # ---- kinematics -------------------------------------------------------------------
    def bone_transforms(self, th):
        """Per-pose bone transforms ``R (B, nb, 3, 3)``, ``t (B, nb, 3)`` for ``th (B, nb)``."""
        Q = _rodrigues(self.axes, th)
        B, nb = th.shape
        R = np.empty((B, nb, 3, 3))
        t = np.empty((B, nb, 3))
        for b in range(nb):
            h = self.heads[b]
            local_t = h - Q[:, b] @ h
            p = self.parents[b]
            if p < 0:
                R[:, b] = Q[:, b]
                t[:, b] = local_t
            else:
                R[:, b] = R[:, p] @ Q[:, b]
                t[:, b] = np.einsum("bij,bj->bi", R[:, p], local_t) + t[:, p]
        return R, t

    def _forward(self, x, th):
        R, t = self.bone_transforms(th)
        w, _ = self._weights(x)
        X = np.einsum("bkij,bnj->bnki", R, x) + t[:, None]
        return np.einsum("bnk,bnki->bni", w, X)

    def _jacobian(self, x, th):
        R, t = self.bone_transforms(th)
        w, gw = self._weights(x)
        X = np.einsum("bkij,bnj->bnki", R, x) + t[:, None]
        return np.einsum("bnk,bkij->bnij", w, R) + np.einsum("bnki,bnkj->bnij", X, gw)

    def _inverse(self, y, th, tol, max_iter):
        R, t = self.bone_transforms(th)
        B, N = y.shape[:2]
        nb = self.n_bones
        cand = np.einsum("bkji,bnkj->bnki", R, y[:, :, None, :] - t[:, None])  # (B,N,nb,3)
        w, _ = self._weights(cand.reshape(B, N * nb, 3))
        own = np.einsum("bnkk->bnk", w.reshape(B, N, nb, nb))
        best = np.argmax(own, axis=-1)
        x0 = np.take_along_axis(cand, best[..., None, None], axis=2)[:, :, 0]
        return self._newton(y, th, x0, tol, max_iter)


@_register
class Compose(Deformation):
    """``Compose(d1, d2, ...)``: apply ``d1``, then ``d2``, … (``y = d2(d1(x))``).

    Parameters are concatenated in order, renamed ``"{family}{i}.{name}"`` (``i`` the
    position, e.g. ``twist0.angle``, ``bend1.angle``).  Jacobian by the chain rule
    (``J = J_2(d1(x)) · J_1(x)``); the inverse applies the components' inverses in reverse
    order (each with its own check).  Identity pose: the components' identity poses, or
    ``None`` if one has none.
    """

    name = "compose"

    def __init__(self, *deformations):
        if len(deformations) == 1 and isinstance(deformations[0], (list, tuple)):
            deformations = tuple(deformations[0])
        if not deformations:
            raise ValueError("Compose needs at least one deformation")
        for i, d in enumerate(deformations):
            if not isinstance(d, Deformation):
                raise ValueError(f"Compose: argument {i} is not a Deformation ({d!r})")
        self.deformations = tuple(deformations)
        params, self._slices, o = [], [], 0
        for i, d in enumerate(self.deformations):
            for p in d.parameters:
                params.append(Parameter(f"{d.name}{i}.{p.name}", p.low, p.high, p.default))
            self._slices.append(slice(o, o + d.P))
            o += d.P
        self._parameters = tuple(params)

    def identity_theta(self):
        parts = [d.identity_theta() for d in self.deformations]
        if any(p is None for p in parts):
            return None
        return np.concatenate([np.asarray(p, dtype=np.float64) for p in parts])

    def _args(self):
        return {"deformations": [d.to_json() for d in self.deformations]}

    @classmethod
    def _from_args(cls, args):
        return cls(*[deformation_from_json(d) for d in args.get("deformations", [])])

    def _check_theta(self, th):
        for d, sl in zip(self.deformations, self._slices):
            d._check_theta(th[:, sl])

    def _forward(self, x, th):
        for d, sl in zip(self.deformations, self._slices):
            x = d._forward(x, th[:, sl])
        return x

    def _jacobian(self, x, th):
        J = None
        for d, sl in zip(self.deformations, self._slices):
            Jd = d._jacobian(x, th[:, sl])
            J = Jd if J is None else Jd @ J
            x = d._forward(x, th[:, sl])
        return J

    def _inverse(self, y, th, tol, max_iter):
        for d, sl in reversed(list(zip(self.deformations, self._slices))):
            y = d._inverse(y, th[:, sl], tol, max_iter)
        return y
