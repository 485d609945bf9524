"""Float64 twin of ``cl/query.cl`` (the query engine, :class:`nif_cl.model.query.QueryEngine`):
the host-window query path.

The rays are traversed into segment slots (:meth:`nif_cl.rt.traverse.Traverser.traverse`, whose
own twin is :mod:`nif_cl.reference.traverse`), grouped into windows of ``K`` segments
(:meth:`nif_cl.rt.windows.Windows.from_segments`: the twin of ``query_advance``), the network
is asked window step by window step through its host API (``field.infer``), and a window
with ``p(hit) > 0.5`` decides its ray: :meth:`~nif_cl.rt.windows.Windows.reconstruct` and
:func:`~nif_cl.rt.windows.deformed_normals` in float64 (the twin of ``query_decide``), kept when
``tmin < t < tmax``.  Rays whose segments run out of slots are resumed; decided rays get an
empty interval.  This is the path ``Model.trace`` took before the engine, without its
overlap of host and device work.
"""
from __future__ import annotations

import numpy as np

from ..rt.windows import Windows, deformed_normals

__all__ = ["query_windows"]


def query_windows(traverser, field, K, distance_space, normal_space, origins, directions,
                  tmin, tmax, shade=True, hit_threshold=0.5):
    """Closest hits (``shade``: with normal, albedo, material) of unit-direction rays in the
    traverser's one pose, by the host-window path (module docstring).  Returns the arrays of
    :meth:`nif_cl.model.query.QueryEngine.run` plus ``guard (n,) bool`` (rays the traversal's step
    guard stopped in some pass)."""
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    n = o.shape[0]
    t0 = np.broadcast_to(np.asarray(tmin, dtype=np.float64), (n,)).copy()
    t1 = np.broadcast_to(np.asarray(tmax, dtype=np.float64), (n,)).copy()
    out = {"hit": np.zeros(n, bool), "t": np.full(n, np.inf), "guard": np.zeros(n, bool)}
    if shade:
        out.update(normal=np.zeros((n, 3)), albedo=np.zeros((n, 3)),
                   material=np.full(n, -1, np.int32))
    vc = traverser.voxel_corners.get().reshape(traverser.n_occupied, 8, 3).astype(np.float64)
    occupied = np.asarray(traverser.voxels.occupied)
    R = int(traverser.resolution)
    active = np.ones(n, bool)
    seg = traverser.traverse(o, d, t0, t1)
    while True:
        out["guard"] |= seg.guard_hit
        nwin = -(-np.minimum(seg.count.astype(np.int64), seg.max_segments) // K)
        rays = np.flatnonzero(active & (nwin > 0))
        w = 0
        while rays.size:
            wnd = Windows.from_segments(seg, rays, w * K, K)
            pts, pv, flags = wnd.inputs()
            r = field.infer(pts, pv, flags)
            # the float32 probability against the float32 threshold, as the kernel compares
            hw = np.asarray(r["hit_probability"], np.float32) > np.float32(hit_threshold)
            hr = rays[hw]
            active[hr] = False
            if hw.any():
                sub = Windows.from_segments(seg, hr, w * K, K)
                rec = sub.reconstruct(r["distance"][hw], distance_space)
                ok = (rec.t > t0[hr]) & (rec.t < t1[hr])
                g = hr[ok]
                out["hit"][g] = True
                out["t"][g] = rec.t[ok]
                if shade:
                    nd = deformed_normals(r["normal"][hw], rec, normal_space, vc, occupied, R)
                    out["normal"][g] = nd[ok]
                    out["albedo"][g] = r["albedo"][hw][ok]
                    out["material"][g] = r["material"][hw][ok]
            rays = rays[active[rays] & (nwin[rays] > w + 1)]
            w += 1
        more = active & seg.overflow
        if not more.any():
            break
        seg = traverser.traverse(o, d, t0, np.where(active, t1, t0), resume=seg)
    return out
