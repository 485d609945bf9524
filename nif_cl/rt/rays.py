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
* :func:`advance_far_origins` — the far-origin rule: the kernels work in float32, whose
  rounding of ``o + t d`` grows with ``|o|`` (a ray from 1000 units away sees a third of a
  voxel of slack, one from 10^4 units misses everything).  A ray whose origin is farther than
  :data:`FAR_ORIGIN_DIAGONALS` box diagonals from the box of what it can hit starts instead
  at its entry into that box padded by one diagonal, in float64; the shift is added back to
  its answers' ``t``.  Nothing occupied lies before the entry, so the answer is the same
  ray's; near rays are not touched (bit-identical results).  ``Model.trace``/``occluded``
  and ``Traverser.traverse`` (hence the linearized ground truth) use it.
"""
from __future__ import annotations

import numpy as np

__all__ = ["validate_rays", "check_interval", "prepare_rays", "unit_directions",
           "padded_box", "slab_entry", "advance_far_origins", "FAR_ORIGIN_DIAGONALS"]

#: a ray whose origin is farther than this many box diagonals from the box of what it can
#: hit (padded by one diagonal) is advanced to its entry into that padded box
FAR_ORIGIN_DIAGONALS = 4.0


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


def unit_directions(d, ss=None):
    """Unit float64 directions ``d / np.linalg.norm(d)`` of validated ``(n, 3)`` directions,
    for the float64 host paths (Model, the twins, the far-origin rule).  ``ss``: the squared
    lengths :func:`validate_rays` returned; None (lengths that may over- or underflow) scales
    each row by its largest component first.  (:func:`prepare_rays` keeps its own form, the
    kernels' float32 directions, bit for bit as before.)"""
    d = np.asarray(d, dtype=np.float64)
    if ss is None:
        d = d / np.abs(d).max(axis=1)[:, None]
    return d / np.linalg.norm(d, axis=1)[:, None]


def padded_box(lo, hi):
    """The box ``[lo, hi]`` (``(3,)`` or ``(n, 3)``) padded by one diagonal on every side:
    ``(plo, phi, centre, diagonal)``."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    if lo.ndim == 1:
        diag = float(np.linalg.norm(hi - lo)) + 1e-12
        return lo - diag, hi + diag, 0.5 * (lo + hi), diag
    diag = np.linalg.norm(hi - lo, axis=1) + 1e-12
    return lo - diag[:, None], hi + diag[:, None], 0.5 * (lo + hi), diag


def slab_entry(plo, phi, o, d):
    """``(t_near, t_far)`` of rays ``o + t d`` through the box ``[plo, phi]`` (float64;
    ``t_near > t_far``: the box is missed)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        ta, tb = (plo - o) * inv, (phi - o) * inv
    ta = np.where(np.isnan(ta), -np.inf, ta)      # parallel to a slab and on its plane
    tb = np.where(np.isnan(tb), -np.inf, tb)
    return np.minimum(ta, tb).max(axis=1), np.maximum(ta, tb).min(axis=1)


def advance_far_origins(o, d, t0, t1, lo, hi, far_diagonals=FAR_ORIGIN_DIAGONALS,
                        unit=True):
    """The far-origin rule (module docstring) for float64 rays ``o, d (n, 3)`` with
    intervals ``t0, t1`` (scalars or ``(n,)``) and the box ``[lo, hi]`` of what they can hit
    (``(3,)``, or ``(n, 3)`` one per ray).  ``unit``: ``d`` is unit already; otherwise the far
    rays' directions are normalized here (``t`` is then along the unit direction, as the
    kernels count it).  Returns ``(o, t0, t1, shift)``: the advanced origins ``o + s d``,
    the intervals ``(max(t0 - s, 0), max(t1 - s, ...))`` and ``s (n,)``; or the inputs and
    ``None`` when no ray is far, or when a far ray is not a valid ray (NaN, zero direction:
    :func:`validate_rays` then reports it on the caller's rays)."""
    plo, phi, c, diag = padded_box(lo, hi)
    with np.errstate(invalid="ignore", over="ignore"):
        oc = o - c
        far = np.einsum("ij,ij->i", oc, oc) > ((0.5 + far_diagonals) * diag) ** 2
    if not far.any():
        return o, t0, t1, None
    if np.ndim(diag):
        plo, phi = plo[far], phi[far]
    df = d[far]
    if not unit:
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            df = unit_directions(df)
        if not (np.isfinite(df).all() and np.isfinite(o[far]).all()):
            return o, t0, t1, None
    near_t = slab_entry(plo, phi, o[far], df)[0]
    s = np.where(np.isfinite(near_t) & (near_t > 0.0), near_t, 0.0)
    shift = np.zeros(o.shape[0])
    shift[far] = s
    o = np.array(o, dtype=np.float64)
    o[far] = o[far] + s[:, None] * df
    t0 = np.maximum(np.broadcast_to(t0, shift.shape) - shift, 0.0)
    t1 = np.maximum(np.broadcast_to(t1, shift.shape) - shift, t0)   # ends before: empty
    return o, t0, t1, shift
