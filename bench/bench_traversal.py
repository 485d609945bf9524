"""Benchmark of the deformed-voxel traversal (nif_cl.rt.traverse) and the linearized ground
truth (nif_cl.rt.ground_truth) on the bundled Stanford bunny, twist pose.

Prints the device, then:

1. **BVH over the occupied deformed-voxel boxes** at R = 32, 64, 128 (twist 2.0 rad and
   2.2 rad alternating as "new poses" of the same grid):
   - ``build_ms``: ``Bvh.build`` from the boxes on the device (a fresh tree: centroid
     bounds read back, Morton codes, host sort, hierarchy, bounds); ``rebuild_ms``: the
     Traverser's tree rebuilt in place;
   - ``refit_ms``: ``Bvh.refit(sync=True, validate=False)`` with the boxes already on the
     device (exactly the refit ``Traverser.set_pose`` runs): the bottom-up bounds kernel and
     one wait, nothing else; ``refit_host_f32_ms``: the same from host float32 boxes
     (upload included);
   - ``pose_update_ms``: ``Traverser.pose_update_ms`` (corner upload, box kernel, refit,
     copy of the node array, one wait); ``set_pose_refit_ms``: ``Traverser.refit_ms``
     (the box kernel and the refit, as ``set_pose`` times them); ``set_pose_ms``: the whole
     ``set_pose`` call
     (host: deformation of the corners in float64, corner determinants for the inversion
     check; then the device part).
2. **Traversal + ground truth** of ``--rays`` (default 1 M) outside-in rays aimed at the
   deformed bounds (R = 32, twist 2.0): wall time of ``Traverser.traverse`` (host ray
   checks + upload + kernel + the stack-overflow check) and of ``GroundTruth.compute``
   (kernel + read-back + host albedo lookup), each and together, and their kernel times
   alone; ray generation (random numbers) is excluded.
3. **BVH share**: the traversal logs every BVH query it made (``record_queries`` = the most
   queries any ray made, so nothing is left out) and ``Traverser.replay_queries`` runs
   exactly those again; ``bvh_share = replay time / traversal kernel time`` (the
   traversal without logging), both summed over chunks of rays run alternately (the
   machine is shared: both sides see the same load), median over ``--repeat`` passes.
4. **Watertightness at scale**: ``--edge-rays`` (default 1 M) rays aimed exactly at deformed
   grid corners, points on voxel edges and on split face diagonals whose incident voxels
   are all occupied (solid voxelization, R = 32, twist 2.0), counted as a gap when their
   segments do not cover ``[t* - 0.05 h, t* + 0.05 h]`` around the target with one run of
   segments that follow each other exactly (``t1 == t0``); also every crossing into a face
   neighbour is checked for ``t1 == t0`` exactly, and a sample is compared with the float64
   brute force (``reference.traverse.brute_force_batch``) by the same coverage rule.
5. **Peers on the same rays as 2.**: ``TriangleTracer.intersect`` on the deformed bunny
   (56 k triangles, vertices forward-deformed) and, when ``import embreex`` works, embreex
   (Embree 4) in this run: one call from one thread and split over two Python threads;
   interleaved with traversal + ground truth in every repetition, ratios are medians of
   per-repetition ratios (the machine is shared and its speed drifts).

Writes JSON (``--out``, default bench/results/traversal.json, atomically).  Medians over
``--repeat`` runs after a warm-up; the machine may be shared, so compare numbers from one
run only.  The last three lines printed are ``refit_ms_r32=``, ``traversal_mrays_per_s=``
(traversal + ground truth, end to end, R = 32) and ``bvh_share=``.

    python bench/bench_traversal.py [--quick] [--out PATH] [--rays N] [--edge-rays N]
                                    [--repeat K] [--no-embree]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from nif_cl import data, runtime  # noqa: E402
from nif_cl.geometry import deform  # noqa: E402
from nif_cl.rt.bvh import Bvh  # noqa: E402
from nif_cl.geometry.grid import DeformedGrid  # noqa: E402
from nif_cl.rt.ground_truth import GroundTruth  # noqa: E402
from nif_cl.evaluation.images import atomic_path  # noqa: E402
from nif_cl.reference import traverse as rt  # noqa: E402
from nif_cl.rt.trace import TriangleTracer  # noqa: E402
from nif_cl.rt.traverse import Traverser  # noqa: E402
from nif_cl.geometry.voxelize import voxelize  # noqa: E402
from common import med, outside_in_rays  # noqa: E402

POSE_A = np.array([2.0])   # twist angle (rad across the cube)
POSE_B = np.array([2.2])   # the "new pose" for refits


def wall(fn):
    t0 = time.perf_counter()
    out = fn()
    return (time.perf_counter() - t0) * 1e3, out


# --------------------------------------------------------------------------- 1. BVH

def bench_bvh(bunny, fam, resolutions, repeat, q):
    out = {}
    for R in resolutions:
        mesh, _ = bunny.normalized(R)
        t_vox, vox = wall(lambda: voxelize(mesh, R))
        tr = Traverser(vox, queue=q)
        tr.set_pose(fam, POSE_A)
        set_pose, upd, trav_refit = [], [], []
        for i in range(repeat + 2):                       # 2 warm-up
            ms, _ = wall(lambda: tr.set_pose(fam, POSE_B if i % 2 == 0 else POSE_A))
            if i >= 2:
                set_pose.append(ms)
                upd.append(tr.pose_update_ms)
                trav_refit.append(tr.refit_ms)
        bvh = tr.bvh                          # the boxes of the last pose set are in place
        reps = max(repeat, 30)
        for _ in range(5):
            bvh.refit(sync=True, validate=False)
        refit = []
        for _ in range(reps):
            bvh.refit(sync=True, validate=False)
            refit.append(bvh.refit_ms)
        tr.set_pose(fam, POSE_A)
        lo_a, hi_a = bvh.lowers.get(), bvh.uppers.get()
        tr.set_pose(fam, POSE_B)
        lo_b, hi_b = bvh.lowers.get(), bvh.uppers.get()
        host = []
        for i in range(reps + 3):             # alternate two poses' host float32 boxes
            if i % 2:
                bvh.refit(lo_b, hi_b)
            else:
                bvh.refit(lo_a, hi_a)
            if i >= 3:
                host.append(bvh.refit_ms)
        build, rebuild = [], []
        Bvh.build(bvh.lowers, bvh.uppers, queue=q)        # warm-up
        for _ in range(repeat):
            ms, b = wall(lambda: Bvh.build(bvh.lowers, bvh.uppers, queue=q))
            build.append(ms)
            bvh.rebuild()
            rebuild.append(bvh.build_ms)
        r = dict(n_occupied=int(vox.n_occupied), nodes=int(bvh.num_nodes),
                 voxelize_s=t_vox / 1e3,
                 build_ms=med(build), rebuild_ms=med(rebuild),
                 refit_ms=med(refit), refit_min_ms=float(min(refit)),
                 refit_host_f32_ms=med(host),
                 pose_update_ms=med(upd), set_pose_ms=med(set_pose),
                 set_pose_refit_ms=med(trav_refit))
        out[str(R)] = r
        print(f"R={R}: {r['n_occupied']} occupied voxels; BVH build {r['build_ms']:.2f} ms "
              f"(rebuild {r['rebuild_ms']:.2f}), refit {r['refit_ms']:.3f} ms (min "
              f"{r['refit_min_ms']:.3f}; from host float32 boxes {r['refit_host_f32_ms']:.3f}); "
              f"Traverser pose update {r['pose_update_ms']:.2f} ms, whole set_pose "
              f"{r['set_pose_ms']:.2f} ms", flush=True)
    return out


# --------------------------------------------------------------------------- 2./3. throughput

def bench_throughput(bunny, fam, n_rays, repeat, seed, q, R=32):
    mesh, _ = bunny.normalized(R)
    vox = voxelize(mesh, R)
    grid = DeformedGrid(vox, fam, POSE_A)
    lo, hi = grid.lowers.min(axis=0), grid.uppers.max(axis=0)
    rng = np.random.default_rng(seed)
    o, d = outside_in_rays(lo, hi, n_rays, rng)
    # slots: the most segments of a pilot set, with room; overflowed rays are counted
    pilot = Traverser(vox, queue=q, max_segments=256).set_pose(fam, POSE_A)
    pc = pilot.traverse(o[:20000], d[:20000]).count
    S = int(max(32, 1 << int(np.ceil(np.log2(1.25 * pc.max())))))
    tr = Traverser(vox, queue=q, max_segments=S).set_pose(fam, POSE_A)
    gt = GroundTruth(vox, mesh, queue=q)
    gt.compute(tr.traverse(o[:2000], d[:2000]))           # warm-up: first enqueues compile
    seg = tr.traverse(o, d)                                  # warm-up at full size, statistics
    res = gt.compute(seg)
    count = seg.count
    nq = seg.n_queries
    stats = dict(max_segments=S, overflow_rays=int(seg.overflow.sum()),
                 guard_rays=int(seg.guard_hit.sum()), rays_with_segments=float((count > 0).mean()),
                 segments_mean=float(count.mean()), segments_max=int(count.max()),
                 steps_mean=float(seg.n_steps.mean()), queries_mean=float(nq.mean()),
                 queries_max=int(nq.max()), gt_hit_fraction=float(res.hit.mean()))
    del seg, res
    trav, trav_k, gtw, gt_k, alb = [], [], [], [], []
    for _ in range(repeat):
        ms, seg = wall(lambda: tr.traverse(o, d))
        trav.append(ms)
        trav_k.append(seg.timing["traverse_ms"])
        ms, res = wall(lambda: gt.compute(seg))
        gtw.append(ms)
        gt_k.append(res.timing["ground_truth_ms"])
        alb.append(res.timing.get("albedo_ms", 0.0))
        del seg, res
    # 3. the BVH share: log every query (qcap = the most any ray made, so none is left out)
    # and replay them.  Other jobs share the 2 cores and change the speed by up to 2x within
    # seconds, so the plain traversal, the logging traversal and the replay alternate on
    # chunks of rays (each a fraction of a second) and a pass's share is the ratio of the
    # summed times: both sides see the same load.  Median over passes.
    qcap = int(nq.max())
    chunk = max(10_000, n_rays // 10)
    rec, rep, plain, shares, shares_rec = [], [], [], [], []
    for _ in range(repeat):
        sp = sq = sr = 0.0
        for s0 in range(0, n_rays, chunk):
            sl = slice(s0, min(n_rays, s0 + chunk))
            sp += tr.traverse(o[sl], d[sl]).timing["traverse_ms"]
            segq = tr.traverse(o[sl], d[sl], record_queries=qcap)
            if int(segq.n_queries.max()) > qcap:
                raise RuntimeError("a ray made more BVH queries than in the warm-up run")
            sq += segq.timing["traverse_ms"]
            sr += tr.replay_queries(segq)
            del segq
        plain.append(sp)
        rec.append(sq)
        rep.append(sr)
        shares.append(sr / sp)
        shares_rec.append(sr / sq)
    n = n_rays
    t_tot = med([a + b for a, b in zip(trav, gtw)])
    out = dict(
        resolution=R, n_occupied=int(vox.n_occupied), rays=n, repeat=repeat, **stats,
        traverse_ms=med(trav), traverse_kernel_ms=med(trav_k),
        ground_truth_ms=med(gtw), ground_truth_kernel_ms=med(gt_k), albedo_ms=med(alb),
        traverse_plus_gt_ms=t_tot,
        traverse_plus_gt_mrays_s=n / (t_tot * 1e-3) / 1e6,
        traverse_plus_gt_kernels_mrays_s=n / (med([a + b for a, b in zip(trav_k, gt_k)])
                                              * 1e-3) / 1e6,
        traverse_mrays_s=n / (med(trav) * 1e-3) / 1e6,
        traverse_kernel_mrays_s=n / (med(trav_k) * 1e-3) / 1e6,
        ground_truth_mrays_s=n / (med(gtw) * 1e-3) / 1e6,
        traverse_plus_gt_best_mrays_s=n / (min(a + b for a, b in zip(trav, gtw)) * 1e-3) / 1e6,
        record_queries=qcap, share_chunk_rays=chunk,
        share_traverse_kernel_ms=med(plain), share_recording_kernel_ms=med(rec),
        replay_ms=med(rep), bvh_share=med(shares), bvh_share_passes=shares,
        bvh_share_vs_recording_traversal=med(shares_rec),
        all_ms=dict(traverse=trav, traverse_kernel=trav_k, ground_truth=gtw,
                    ground_truth_kernel=gt_k, share_traverse_kernel=plain,
                    share_recording_kernel=rec, share_replay=rep),
    )
    print(f"traversal R={R}, {n} outside-in rays, twist {POSE_A[0]} rad, {S} slots: "
          f"{stats['segments_mean']:.2f} segments/ray (max {stats['segments_max']}), "
          f"{stats['queries_mean']:.2f} BVH queries/ray (max {qcap}), {stats['steps_mean']:.2f} "
          f"steps/ray, overflow {stats['overflow_rays']}, GT hits {stats['gt_hit_fraction']:.3f}")
    print(f"  traverse {out['traverse_ms']:.0f} ms (kernel {out['traverse_kernel_ms']:.0f}) "
          f"= {out['traverse_mrays_s']:.3f} Mrays/s; ground truth {out['ground_truth_ms']:.0f} ms "
          f"(kernel {out['ground_truth_kernel_ms']:.0f}, albedo {out['albedo_ms']:.0f}) = "
          f"{out['ground_truth_mrays_s']:.3f} Mrays/s")
    print(f"  traverse + ground truth {out['traverse_plus_gt_mrays_s']:.3f} Mrays/s end to end "
          f"({out['traverse_plus_gt_kernels_mrays_s']:.3f} kernels only)")
    print(f"  traverse + ground truth best of {repeat}: "
          f"{out['traverse_plus_gt_best_mrays_s']:.3f} Mrays/s end to end")
    print(f"  BVH queries replayed {out['replay_ms']:.0f} ms of traversal kernel "
          f"{out['share_traverse_kernel_ms']:.0f} ms ({chunk}-ray chunks, alternating): share "
          f"{out['bvh_share']:.3f} (passes {', '.join(f'{x:.3f}' for x in shares)}; of the "
          f"logging traversal, {out['share_recording_kernel_ms']:.0f} ms: "
          f"{out['bvh_share_vs_recording_traversal']:.3f})", flush=True)
    def ours():
        ms, seg = wall(lambda: tr.traverse(o, d))
        ms2, _ = wall(lambda: gt.compute(seg))
        return ms + ms2

    return out, (mesh, o, d, ours)


# --------------------------------------------------------------------------- 4. watertight

def interior_targets(vox, X, n, rng):
    """``n`` points exactly on deformed grid corners, on voxel edges and on split face
    diagonals (thirds each) whose incident voxels are all occupied (so a ray through one
    is inside occupied voxels around it); ``X`` the deformed corners ``((R+1)^3, 3)``.
    Returns (points, kind 0/1/2)."""
    R = vox.resolution
    R1 = R + 1
    pad = np.zeros((R + 2,) * 3, bool)
    pad[1:-1, 1:-1, 1:-1] = vox.occupancy
    full = np.ones((R1,) * 3, bool)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                full &= pad[dx:dx + R1, dy:dy + R1, dz:dz + R1]
    full = full.ravel()
    cid = np.flatnonzero(full)
    if cid.size < 50:
        raise RuntimeError("the solid grid has too few interior corners")
    m = n // 3
    pts = [X[rng.choice(cid, m)]]
    kinds = [np.zeros(m, np.int8)]
    for kind, steps, count in ((1, (R1 * R1, R1, 1), m),                     # edges
                               (2, (R1 * R1 + R1, R1 * R1 + 1, R1 + 1), n - 2 * m)):  # diagonals
        got = []
        need = count
        while need > 0:
            a = rng.choice(cid, 2 * need + 64)
            b = a + np.asarray(steps)[rng.integers(0, 3, a.size)]
            ok = b < R1 ** 3
            ok[ok] = full[b[ok]]
            a, b = a[ok][:need], b[ok][:need]
            s = rng.uniform(0, 1, a.size)
            got.append(X[a] + s[:, None] * (X[b] - X[a]))
            need -= a.size
        pts.append(np.concatenate(got))
        kinds.append(np.full(count, kind, np.int8))
    return np.concatenate(pts), np.concatenate(kinds)


def coverage_gaps(count, t0, t1, target, delta, tol=None):
    """Per ray: True when its segments do NOT cover ``[target - delta, target + delta]``
    with one run of segments that follow each other.  ``t0, t1 (n, S)`` in ray order; slots
    past ``count`` ignored.  ``tol=None`` (the kernel's segments): "follow" means exactly,
    ``t0_{j+1} == t1_j``.  ``tol`` a number (the float64 brute force, which computes a
    shared face's crossing separately in each voxel): ``t0_{j+1} <= max_{i<=j} t1_i + tol``."""
    n, S = t0.shape
    valid = np.arange(S)[None, :] < count[:, None]
    with np.errstate(invalid="ignore"):
        end = t1 if tol is None else np.maximum.accumulate(np.where(valid, t1, -np.inf), axis=1)
        ca = valid & (t0 <= (target - delta)[:, None])
        cb = valid & (end >= (target + delta)[:, None])
        brk = np.zeros((n, S), bool)
        if tol is None:
            brk[:, 1:] = valid[:, 1:] & (t0[:, 1:] != t1[:, :-1])
        else:
            brk[:, 1:] = valid[:, 1:] & (t0[:, 1:] > end[:, :-1] + tol)
    run = np.cumsum(brk, axis=1)
    has = ca.any(axis=1) & cb.any(axis=1)
    a = S - 1 - np.argmax(ca[:, ::-1], axis=1)   # last slot starting before the window
    b = np.argmax(cb, axis=1)                     # first slot reaching past it
    rows = np.arange(n)
    return ~(has & (run[rows, a] == run[rows, b]))


def seam_breaks(count, voxel, exit_face, t0, t1, nbr):
    """(crossings into the face neighbour, how many of them do not start exactly where the
    previous segment ended)."""
    S = voxel.shape[1]
    valid = np.arange(S)[None, :] < count[:, None]
    pair = valid[:, 1:]
    v, f = voxel[:, :-1], exit_face[:, :-1].astype(np.int64)
    ok = pair & (f >= 0) & (v >= 0)
    nb = np.full(v.shape, -2, np.int64)
    nb[ok] = nbr[v[ok], f[ok] // 2]
    cross = ok & (voxel[:, 1:] == nb)
    return int(cross.sum()), int((cross & (t0[:, 1:] != t1[:, :-1])).sum())


def bench_watertight(bunny, fam, n_rays, seed, q, R=32, chunk=200_000, n_brute=2000):
    mesh, _ = bunny.normalized(R)
    vox = voxelize(mesh, R, solid=True)
    grid = DeformedGrid(vox, fam, POSE_A)
    rng = np.random.default_rng(seed + 17)
    p, kind = interior_targets(vox, grid.corners, n_rays, rng)
    d = rng.normal(size=p.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    T = 2.0
    o = p - T * d
    tr = Traverser(vox, queue=q, max_segments=128)
    tr.set_grids([grid])
    delta = 0.05 / R    # the incident voxels hold a ball of radius ~0.3 h around the target
    gaps = np.zeros(n_rays, bool)
    n_cross = n_break = overflow = guard = 0
    kernel_ms = 0.0
    seg_total = 0
    for s0 in range(0, n_rays, chunk):
        sl = slice(s0, min(n_rays, s0 + chunk))
        seg = tr.traverse(o[sl], d[sl])
        kernel_ms += seg.timing["traverse_ms"]
        overflow += int(seg.overflow.sum())
        guard += int(seg.guard_hit.sum())
        c = seg.count
        seg_total += int(c.sum())
        gaps[sl] = coverage_gaps(c, seg.t0, seg.t1, np.full(c.size, T, np.float32), delta)
        a, b = seam_breaks(c, seg.voxel, seg.exit_face, seg.t0, seg.t1, tr.face_neighbors)
        n_cross += a
        n_break += b
        del seg
    # a sample against the float64 brute force, by the same coverage rule
    sub = np.random.default_rng(seed + 18).choice(n_rays, min(n_brute, n_rays), replace=False)
    seg = tr.traverse(o[sub], d[sub])
    O, D = seg.origins.astype(np.float64), seg.directions.astype(np.float64)
    t_bf, ref = wall(lambda: rt.brute_force_batch(grid, O, D, 0.0, np.inf))
    Sb = max(1, max(len(r["t0"]) for r in ref))
    bt0 = np.full((sub.size, Sb), np.nan)
    bt1 = np.full((sub.size, Sb), np.nan)
    bc = np.zeros(sub.size, np.int64)
    for i, r in enumerate(ref):
        k = len(r["t0"])
        bc[i] = k
        bt0[i, :k] = r["t0"]
        bt1[i, :k] = r["t1"]
    # float64 t ~ 2: a shared face's crossing computed in both voxels (vertex orders differ)
    # agrees to ~1e-15; 1e-9 is generous and still 1e-6 of the window
    bf_gaps = coverage_gaps(bc, bt0, bt1, np.full(sub.size, T), delta, tol=1e-9)
    k_gaps = coverage_gaps(seg.count, seg.t0, seg.t1, np.full(sub.size, T, np.float32), delta)
    out = dict(resolution=R, solid=True, n_occupied=int(vox.n_occupied), rays=int(n_rays),
               targets={"corners": int((kind == 0).sum()), "edges": int((kind == 1).sum()),
                        "face_diagonals": int((kind == 2).sum())},
               window_half_width=delta, gap_rays=int(gaps.sum()),
               gap_rays_by_target={k: int(gaps[kind == i].sum())
                                   for i, k in enumerate(("corners", "edges", "face_diagonals"))},
               face_crossings=n_cross, face_crossing_breaks=n_break,
               overflow_rays=overflow, guard_rays=guard, segments_mean=seg_total / n_rays,
               traverse_kernel_ms=kernel_ms,
               brute_force_sample=dict(rays=int(sub.size), kernel_gap_rays=int(k_gaps.sum()),
                                       brute_force_gap_rays=int(bf_gaps.sum()),
                                       brute_force_s=t_bf / 1e3))
    print(f"watertight R={R} (solid, {out['n_occupied']} voxels), {n_rays} rays at corners/"
          f"edges/face diagonals: {out['gap_rays']} gap rays; {n_cross} face crossings, "
          f"{n_break} with t1 != t0; overflow {overflow}, guard {guard}; brute-force sample "
          f"{sub.size} rays: kernel {int(k_gaps.sum())} / float64 {int(bf_gaps.sum())} gaps",
          flush=True)
    return out


# --------------------------------------------------------------------------- 5. peers

def bench_peers(mesh, fam, o, d, repeat, q, ours, use_embree=True):
    """TriangleTracer and embreex on the rays of the throughput test, and ``ours()`` (one
    traversal + ground truth of the same rays, returning its wall ms), interleaved within
    each repetition so that every ratio compares runs made under the same machine load;
    ratios are medians of the per-repetition ratios."""
    V = np.asarray(fam.forward(mesh.vertices, POSE_A), np.float64)
    F = np.asarray(mesh.faces, np.int64)
    n = o.shape[0]
    tt = TriangleTracer(V, F, queue=q)
    tt.intersect(o[:1000], d[:1000])
    emb = {"available": False, "reason": "--no-embree"}
    sc = None
    if use_embree:
        try:
            import embreex
            from embreex import rtcore_scene as rtcs
            from embreex.mesh_construction import TriangleMesh
        except ImportError as exc:
            emb = {"available": False, "reason": f"embreex not installed ({exc})"}
        else:
            emb = {"available": True, "version": getattr(embreex, "__version__", "?")}
            sc = rtcs.EmbreeScene()
            TriangleMesh(sc, V[F].astype(np.float32))
            o32 = o.astype(np.float32)
            dn = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
            sc.run(o32[:1000], dn[:1000])                   # commits (builds) the scene
    half = n // 2
    mine, tot, dev, ms1, ms2 = [], [], [], [], []
    hits = prim = None
    with ThreadPoolExecutor(2) as ex:
        for _ in range(repeat):
            mine.append(ours())
            ms, hits = wall(lambda: tt.intersect(o, d))
            tot.append(ms)
            dev.append(tt.last_timings["device_ms"])
            if sc is not None:
                ms, prim = wall(lambda: sc.run(o32, dn))
                ms1.append(ms)
                ms, _ = wall(lambda: list(ex.map(lambda s: sc.run(o32[s], dn[s]),
                                                 [slice(0, half), slice(half, n)])))
                ms2.append(ms)
    res = dict(triangles=int(F.shape[0]), rays=int(n), tracer_intersect_ms=med(tot),
               tracer_intersect_mrays_s=n / (med(tot) * 1e-3) / 1e6,
               tracer_device_mrays_s=n / (med(dev) * 1e-3) / 1e6,
               tracer_hit_fraction=float((hits[1] >= 0).mean()),
               traverse_plus_gt_mrays_s=n / (med(mine) * 1e-3) / 1e6,
               ratio_traverse_plus_gt_vs_tracer=med([t / m for t, m in zip(tot, mine)]),
               all_ms=dict(traverse_plus_gt=mine, tracer=tot, embreex_1call=ms1,
                           embreex_2threads=ms2))
    print(f"TriangleTracer (deformed bunny, {F.shape[0]} triangles, same rays): "
          f"{res['tracer_intersect_mrays_s']:.3f} Mrays/s end to end "
          f"({res['tracer_device_mrays_s']:.3f} device part), hits {res['tracer_hit_fraction']:.3f}; "
          f"interleaved traversal+GT {res['traverse_plus_gt_mrays_s']:.3f} Mrays/s: ratio "
          f"traversal+GT/TriangleTracer {res['ratio_traverse_plus_gt_vs_tracer']:.3f}")
    if sc is not None:
        best = [min(a, b) for a, b in zip(ms1, ms2)]
        emb.update(intersect_mrays_s_1call=n / (med(ms1) * 1e-3) / 1e6,
                   intersect_mrays_s_2threads=n / (med(ms2) * 1e-3) / 1e6,
                   prim_agreement=float(np.mean(np.asarray(prim) == hits[1])),
                   ratio_tracer_vs_best=med([b / t for b, t in zip(best, tot)]),
                   ratio_traverse_plus_gt_vs_best=med([b / m for b, m in zip(best, mine)]))
        print(f"embreex {emb['version']} on the same rays: {emb['intersect_mrays_s_1call']:.3f} "
              f"Mrays/s (1 call), {emb['intersect_mrays_s_2threads']:.3f} (2 threads); same "
              f"primitive as TriangleTracer on {100 * emb['prim_agreement']:.2f} % of rays; "
              f"ratio TriangleTracer/embreex(best of the two) {emb['ratio_tracer_vs_best']:.3f}, "
              f"traversal+GT/embreex {emb['ratio_traverse_plus_gt_vs_best']:.3f}")
    else:
        print(f"embreex: {emb['reason']}")
    res["embreex"] = emb
    return res


# --------------------------------------------------------------------------- main

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rays", type=int, default=1_000_000)
    ap.add_argument("--edge-rays", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=str(HERE / "results" / "traversal.json"))
    ap.add_argument("--quick", action="store_true",
                    help="R = 32, 64 only, 100 k rays, 100 k edge rays, 2 repeats (< 30 s)")
    ap.add_argument("--no-embree", action="store_true")
    args = ap.parse_args(argv)
    resolutions = (32, 64, 128)
    if args.quick:
        args.rays = min(args.rays, 100_000)
        args.edge_rays = min(args.edge_rays, 100_000)
        args.repeat = min(args.repeat, 2)
        resolutions = (32, 64)
    if args.rays < 20_000 or args.edge_rays < 3:
        raise SystemExit("--rays must be >= 20000 and --edge-rays >= 3")
    t_start = time.perf_counter()
    load0 = os.getloadavg()
    q = runtime.default_queue()
    dev = runtime.device_name(q)
    print(f"device: {dev}")
    bunny = data.load("bunny")
    fam = deform.Twist()
    print(f"mesh: bunny, {bunny.n_faces} triangles; deformation: twist {POSE_A[0]} rad "
          f"(new pose {POSE_B[0]} rad)", flush=True)
    bvh = bench_bvh(bunny, fam, resolutions, args.repeat, q)
    thr, (mesh32, o, d, ours) = bench_throughput(bunny, fam, args.rays, args.repeat,
                                                 args.seed, q)
    peers = bench_peers(mesh32, fam, o, d, args.repeat, q, ours, use_embree=not args.no_embree)
    del o, d, ours
    wt = bench_watertight(bunny, fam, args.edge_rays, args.seed, q)
    targets = dict(refit_ms_r32_max=1.0, traversal_mrays_per_s_min=2.0, bvh_share_max=0.05)
    refit32 = bvh["32"]["refit_ms"]
    met = dict(refit=refit32 <= targets["refit_ms_r32_max"],
               traversal=thr["traverse_plus_gt_mrays_s"] >= targets["traversal_mrays_per_s_min"],
               bvh_share=thr["bvh_share"] <= targets["bvh_share_max"])
    result = dict(
        device=dev, device_info=runtime.info(q), platform=platform.platform(),
        python=sys.version.split()[0], mesh="bunny", triangles=int(bunny.n_faces),
        deformation=fam.to_json(), pose=POSE_A.tolist(), refit_pose=POSE_B.tolist(),
        args=vars(args), quick=bool(args.quick),
        bvh=bvh, throughput=thr, peers=peers, watertight=wt,
        headline=dict(
            refit_ms_r32=refit32,
            refit_ms_r32_includes=("Bvh.refit(sync=True, validate=False) of the Traverser's "
                                   "tree with the deformed-voxel boxes already on the device "
                                   "(written by the voxel_boxes kernel): the bottom-up bounds "
                                   "kernel plus one queue.finish(); no host work, no box "
                                   "computation, no upload; median after warm-up"),
            traversal_mrays_per_s=thr["traverse_plus_gt_mrays_s"],
            traversal_mrays_per_s_includes=("Traverser.traverse + GroundTruth.compute wall time "
                                            "(host ray checks and uploads, kernels, read-back of "
                                            "the ground truth, host albedo lookup) for "
                                            f"{thr['rays']} outside-in rays, R = 32; ray "
                                            "generation excluded; median"),
            bvh_share=thr["bvh_share"],
            bvh_share_definition=("replay_queries time (exactly the BVH queries the traversal "
                                  "made, all of them) / traversal kernel time without logging, "
                                  "summed over chunks of rays run alternately (so both see the "
                                  "same machine load); median over passes"),
            targets=targets, targets_met=met),
        load_average_start=load0, load_average_end=os.getloadavg(),
        wall_s=time.perf_counter() - t_start, time=time.strftime("%Y-%m-%d %H:%M:%S"))
    out = Path(args.out)
    with atomic_path(out) as tmp:
        tmp.write_text(json.dumps(result, indent=2))
    print(f"targets (2-core machine): refit <= 1 ms at R=32: {'met' if met['refit'] else 'NOT met'}; "
          f"traversal+GT >= 2 Mrays/s: {'met' if met['traversal'] else 'NOT met'}; BVH share "
          f"<= 5 %: {'met' if met['bvh_share'] else 'NOT met'}")
    print(f"wrote {out} ({result['wall_s']:.1f} s)")
    print(f"refit_ms_r32={refit32:.4f}")
    print(f"traversal_mrays_per_s={thr['traverse_plus_gt_mrays_s']:.4f}")
    print(f"bvh_share={thr['bvh_share']:.4f}")
    return result


if __name__ == "__main__":
    main()
