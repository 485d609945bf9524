"""The deformation protocol and what every family shares: :class:`Parameter`, the
:class:`Deformation` base (batching, parameter checks, JSON, the damped Newton inverse
and its :class:`DeformationInverseError`), the family registry :data:`FAMILIES` and
:func:`deformation_from_json`.  The package docstring (:mod:`nif_cl.geometry.deform`)
states the protocol and the choices made."""
from __future__ import annotations

import abc
import math
import numbers
from dataclasses import dataclass
from typing import Optional

import numpy as np

__all__ = ["Parameter", "DeformationInverseError", "Deformation", "deformation_from_json", "FAMILIES"]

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
