"""Rays in, checked once: the one validation every query of nif_cl shares.

* :func:`validate_rays` — shapes ``(n, 3)``, finite origins within float32 range, nonzero
  finite directions; a violation raises ``ValueError`` naming how many rays and the first
  index.  ``Model.trace``/``occluded``, ``TriangleTracer``, ``Traverser``, ``Bvh`` queries and
  the float64 traversal twin all call it.
* :func:`check_interval` — the ray-interval rule (``tmin`` finite, ``tmax`` not NaN nor below
  ``tmin``; ``tmin == tmax`` is an empty interval, a miss).
* :func:`prepare_rays` — validated rays converted for the kernels: unit float32 directions
  (normalized in float64, a direction so small that its squared length would underflow is
  first scaled by its largest component), float32 origins and intervals with their strides.
"""
from __future__ import annotations

import numpy as np

__all__ = ["validate_rays", "check_interval", "prepare_rays"]


def validate_rays(origins, directions):
    """The checks of the module docstring.  Returns ``(o, d, ss, o32)``: origins and
    directions as float64 ``(n, 3)`` arrays (directions as given, not normalized), the
    directions' squared lengths when they are all finite and far from underflow (else
    ``None``; :func:`prepare_rays` reuses them), and the origins rounded to float32."""
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    if o.ndim != 2 or o.shape[1] != 3:
        raise ValueError(f"origins must have shape (n, 3), got {o.shape}")
    if d.shape != o.shape:
        raise ValueError(f"directions must have the shape of origins {o.shape}, got {d.shape}")
    n = o.shape[0]
    with np.errstate(over="ignore", invalid="ignore"):
        o32 = np.ascontiguousarray(o, dtype=np.float32)
    if not np.isfinite(o32).all():                       # fast global check first
        idx = np.flatnonzero(~np.isfinite(o32).all(axis=1))
        raise ValueError(f"{idx.size} ray origin(s) are NaN, infinite or beyond float32 range; "
                         f"first at index {int(idx[0])}: {o[idx[0]].tolist()}")
    with np.errstate(invalid="ignore", over="ignore", under="ignore"):
        ss = np.einsum("ij,ij->i", d, d) if n else np.zeros(0)
        # fast path: every squared length finite and far from underflow
        good = bool(n == 0 or (np.isfinite(ss).all() and ss.min() > 1e-200))
    if not good:
        m = np.abs(d).max(axis=1)
        bad_d = ~np.isfinite(d).all(axis=1) | (m == 0)
        if bad_d.any():
            idx = np.flatnonzero(bad_d)
            raise ValueError(f"{idx.size} ray direction(s) are zero or non-finite (zero, NaN "
                             f"or infinite); first at index {int(idx[0])}: "
                             f"{d[idx[0]].tolist()}")
    return o, d, (ss if good else None), o32


def prepare_rays(origins, directions, tmin=0.0, tmax=np.inf):
    """Validate and convert rays for the kernels.

    Returns ``(origins32 (n,3), directions32 (n,3) unit, tmin32, tmin_stride, tmax32,
    tmax_stride)`` (module docstring).  ``tmin``/``tmax`` are scalars or ``(n,)`` arrays, NaN
    rejected, rounded to float32; a ray with an empty interval (``tmin >= tmax``) simply
    misses.
    """
    o, d, ss, o32 = validate_rays(origins, directions)
    n = o.shape[0]
    with np.errstate(invalid="ignore", over="ignore", under="ignore"):
        if ss is not None:
            d1 = d / np.sqrt(ss)[:, None]
        else:
            m = np.abs(d).max(axis=1)
            d1 = d / m[:, None]                         # scale first: no underflow
            d1 /= np.sqrt(np.einsum("ij,ij->i", d1, d1))[:, None]
    d32 = np.ascontiguousarray(d1, dtype=np.float32)
    tmin32, smin = _interval_arg(tmin, n, "tmin")
    tmax32, smax = _interval_arg(tmax, n, "tmax")
    return o32, d32, tmin32, smin, tmax32, smax


def check_interval(tmin, tmax, n):
    """The ray-interval rule of every query (``Model.trace``/``occluded``,
    ``TriangleTracer``; CONVENTIONS): ``tmin`` finite, ``tmax`` not NaN nor below ``tmin``
    (``tmin == tmax``: an empty interval, a miss), each a scalar or one value per ray of
    ``n``.  Returns float64 scalars or ``(n,)`` arrays; a violation raises ``ValueError``
    naming how many rays and the first index."""
    t0 = np.asarray(tmin, dtype=np.float64)
    t1 = np.asarray(tmax, dtype=np.float64)
    for name, a in (("tmin", t0), ("tmax", t1)):
        if a.ndim != 0 and a.shape != (n,):
            raise ValueError(f"{name} must be a scalar or have shape ({n},) (one per ray), "
                             f"got shape {a.shape}")
    if t0.ndim == 0 and not np.isfinite(t0):
        raise ValueError(f"tmin is {'NaN' if np.isnan(t0) else 'infinite'} ({float(t0)}): "
                         "tmin must be finite")
    if t1.ndim == 0 and np.isnan(t1):
        raise ValueError("tmax is NaN")
    if t0.ndim == 0 and t1.ndim == 0:
        if t1 < t0:
            raise ValueError(f"tmax {float(t1)} is below tmin {float(t0)} (for all {n} rays)")
        return t0, t1
    bad = ~np.isfinite(t0) if t0.ndim else np.zeros(n, bool)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise ValueError(f"{idx.size} ray(s) have a tmin that is NaN or infinite (tmin must "
                         f"be finite); first at index {int(idx[0])}")
    with np.errstate(invalid="ignore"):
        bad = np.broadcast_to(np.isnan(t1) | (t1 < t0), (n,))
    if bad.any():
        idx = np.flatnonzero(bad)
        raise ValueError(f"{idx.size} ray(s) have a tmax that is NaN or below tmin; first at "
                         f"index {int(idx[0])}")
    return t0, t1


def _interval_arg(v, n, name):
    a = np.asarray(v, dtype=np.float64)
    if a.ndim == 0:
        if np.isnan(a):
            raise ValueError(f"{name} is NaN")
        return np.array([a], dtype=np.float32), 0
    if a.shape != (n,):
        raise ValueError(f"{name} must be a scalar or shape ({n},), got {a.shape}")
    bad = np.isnan(a)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise ValueError(f"{idx.size} {name} value(s) are NaN; first at index {int(idx[0])}")
    if n == 0:
        return np.zeros(1, dtype=np.float32), 0
    return np.ascontiguousarray(a, dtype=np.float32), 1
