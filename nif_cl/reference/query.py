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

``parity=True`` (K = 1): the run-parity rule of :mod:`nif_cl.rt.parity` after the threshold
rule, in the engine's order: a window whose segment enters from an empty cell starts a run
(label kept, candidate forgotten); a window below the threshold whose reconstructed hit lies
in ``(tmin, tmax)`` and whose ``p(hit)`` (float32) beats the run's best becomes its
candidate; a window whose segment leaves into an empty cell of the other label decides the
ray with the run's candidate, any exit into an empty cell ends the run.

``albedo_field`` (a second field with the same window inputs, ``ModelConfig.albedo_field``):
a hit's albedo is that field's answer for the hit's window (``infer`` on the same rows).
"""
from __future__ import annotations

import numpy as np

from ..rt.windows import Windows, deformed_normals

__all__ = ["query_windows"]


def query_windows(traverser, field, K, distance_space, normal_space, origins, directions,
                  tmin, tmax, shade=True, hit_threshold=0.5, parity=False,
                  albedo_field=None):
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
    if parity:
        if K != 1:
            raise ValueError(f"the parity rule needs K = 1 windows, got K = {K}")
        from ..rt.parity import cell_labels, segment_labels

        lab = cell_labels(traverser.voxels.occupancy)
        run_lab = np.full(n, -1, np.int64)
        best = np.full(n, -1.0, np.float32)
        cand = {"t": np.full(n, np.inf), "normal": np.zeros((n, 3)),
                "albedo": np.zeros((n, 3)), "material": np.full(n, -1, np.int32)}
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
            if shade and albedo_field is not None:
                r = dict(r, albedo=albedo_field.infer(pts, pv, flags)["albedo"])
            # the float32 probability against the float32 threshold, as the kernel compares
            p32 = np.asarray(r["hit_probability"], np.float32)
            hw = p32 > np.float32(hit_threshold)
            hr = rays[hw]
            active[hr] = False

            def rebuild(sel):
                """(t, ok, normals or None) of the windows ``rays[sel]``."""
                sub = Windows.from_segments(seg, rays[sel], w * K, K)
                rec = sub.reconstruct(r["distance"][sel], distance_space)
                ok = (rec.t > t0[rays[sel]]) & (rec.t < t1[rays[sel]])
                nd = (deformed_normals(r["normal"][sel], rec, normal_space, vc, occupied, R)
                      if shade else None)
                return rec.t, ok, nd

            if hw.any():
                t_h, ok, nd = rebuild(hw)
                g = hr[ok]
                out["hit"][g] = True
                out["t"][g] = t_h[ok]
                if shade:
                    out["normal"][g] = nd[ok]
                    out["albedo"][g] = r["albedo"][hw][ok]
                    out["material"][g] = r["material"][hw][ok]
            if parity:
                lw = ~hw
                rl = rays[lw]
                vox = np.asarray(seg.voxel)[rl, w]
                lin, lout = segment_labels(lab, occupied[vox],
                                           np.asarray(seg.entry_face)[rl, w],
                                           np.asarray(seg.exit_face)[rl, w])
                st = lin >= 0
                run_lab[rl[st]] = lin[st]
                best[rl[st]] = -1.0
                better = np.zeros(rays.size, bool)
                better[lw] = p32[lw] > best[rl]
                if better.any():
                    t_c, ok, nd = rebuild(better)
                    cr = rays[better][ok]
                    best[cr] = p32[better][ok]
                    cand["t"][cr] = t_c[ok]
                    if shade:
                        cand["normal"][cr] = nd[ok]
                        cand["albedo"][cr] = r["albedo"][better][ok]
                        cand["material"][cr] = r["material"][better][ok]
                end = lout >= 0
                fire = end & (run_lab[rl] >= 0) & (run_lab[rl] != lout) & (best[rl] >= 0)
                fr = rl[fire]
                out["hit"][fr] = True
                out["t"][fr] = cand["t"][fr]
                if shade:
                    for k in ("normal", "albedo", "material"):
                        out[k][fr] = cand[k][fr]
                active[fr] = False
                run_lab[rl[end & ~fire]] = -1
            rays = rays[active[rays] & (nwin[rays] > w + 1)]
            w += 1
        more = active & seg.overflow
        if not more.any():
            break
        seg = traverser.traverse(o, d, t0, np.where(active, t1, t0), resume=seg)
    return out
