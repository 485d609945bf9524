"""Where a trained model's false misses and bad normals come from (issue 10: diagnose before
tuning).

    python bench/diagnose_accuracy.py --model out/ablation/cosine.nif --scene default

On held-out poses and rays (the same sampling as ``bench/ablation_accuracy.py``) it walks
every ray's windows of K segments (a wide traversal, so no ray overflows), asks the network
for every window (not only until the first ``p(hit) > 0.5``) and the linearized ground truth
for every window, and reports:

* the false misses against the exact mesh, split into those the linearization itself
  misses (not the network's fault) and the network's; for the network's: the ray kind
  (outside-in / secondary / interior), ``p(hit)`` in the ground truth's hit window, the
  largest ``p(hit)`` of any window, where the hit lies along its window (fraction of the
  window's length), the grazing angle (between the ray and the exact normal) and the
  window index;
* calibration: for every window up to a ray's hit window, ``p(hit)`` against whether that
  window holds the first hit (a reliability table in 10 bins);
* the normal error by grazing angle and by hit position in the window.

Prints the tables and writes ``bench/results/diagnose_accuracy.json`` (``--out``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from common import cpu_info, write_json  # noqa: E402
from nif_cl import data, runtime  # noqa: E402
from nif_cl.evaluation import evaluate as ev  # noqa: E402
from nif_cl.model.model import Model  # noqa: E402
from nif_cl.rt.ground_truth import GroundTruth  # noqa: E402
from nif_cl.rt.trace import trace_reference  # noqa: E402
from nif_cl.rt.traverse import Traverser  # noqa: E402
from nif_cl.rt.windows import Windows  # noqa: E402

KINDS = ("outside_in", "secondary", "interior")


def hist(x, edges):
    c, _ = np.histogram(np.asarray(x, np.float64), bins=edges)
    return {f"[{a:g},{b:g})": int(v) for a, b, v in zip(edges[:-1], edges[1:], c)}


def walk(model, trav, gt, o, d, th):
    """Per ray: p(hit) of every window, the ground truth's first hit window and its t, the
    window start/end t, for the model's K."""
    K = model.K
    oo, dd, t0, t1 = model._rays(o, d, 0.0, np.inf)
    trav.set_pose(model.deformation, th)
    seg = trav.traverse(oo, dd, t0, t1)
    n = oo.shape[0]
    cnt = np.minimum(seg.count.astype(np.int64), seg.max_segments)
    nwin = -(-cnt // K)
    W = int(nwin.max()) if n else 0
    p = np.full((n, W), np.nan)
    gt_w = np.full(n, -1)
    gt_t = np.full(n, np.inf)
    w_t0 = np.full((n, W), np.nan)
    w_t1 = np.full((n, W), np.nan)
    for w in range(W):
        rays = np.flatnonzero(nwin > w)
        wnd = Windows.from_segments(seg, rays, w * K, K)
        r = model.field.infer(*wnd.inputs())
        p[rays, w] = r["hit_probability"]
        g = gt.compute(seg, np.full(n, w * K, np.int32), K, albedo=False)
        new = rays[g.hit[rays] & (gt_w[rays] < 0)]
        gt_w[new] = w
        gt_t[new] = g.t[new]
        s0 = seg.t0[rays, w * K]
        last = np.minimum(cnt[rays], (w + 1) * K) - 1
        w_t0[rays, w] = s0
        w_t1[rays, w] = seg.t1[rays, last]
    return p, gt_w, gt_t, w_t0, w_t1, oo, dd


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--scene", default="default")
    ap.add_argument("--poses", type=int, default=4)
    ap.add_argument("--rays", type=int, default=8192)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(HERE / "results" / "diagnose_accuracy.json"))
    args = ap.parse_args(argv)
    q = runtime.default_queue()
    print(f"device: {runtime.device_name(q)}", flush=True)
    model = Model.load(args.model, queue=q)
    model.attach_mesh(data.load(args.scene))
    rest, fam = model.mesh, model.deformation
    trav = Traverser(model.voxels, q, max_segments=256)
    gt = GroundTruth(model.voxels, rest, q)
    rng = np.random.default_rng(args.seed + 1000)
    poses, _ = ev.sample_poses(fam, args.poses, rng, voxels=model.voxels)
    rays = [ev.sample_rays(rest, fam, th, model.voxels, args.rays, rng) for th in poses]
    acc = {k: [] for k in ("kind", "ex_hit", "pred_hit", "lin_hit", "p_gt", "p_max", "frac",
                           "graze", "gt_w", "ang", "p_all", "lab_all")}
    thr = model.config.hit_threshold
    for th, (o, d, kind) in zip(poses, rays):
        p, gt_w, gt_t, w_t0, w_t1, oo, dd = walk(model, trav, gt, o, d, th)
        pred = model.trace(o, d, th)
        ex = trace_reference(rest, fam, th, o, d, queue=q)
        n = o.shape[0]
        idx = np.arange(n)
        has = gt_w >= 0
        p_gt = np.where(has, p[idx, np.maximum(gt_w, 0)], np.nan)
        p_max = np.nanmax(np.where(np.isnan(p), -1.0, p), axis=1) if p.shape[1] else np.full(n, -1.0)
        a = w_t0[idx, np.maximum(gt_w, 0)]
        b = w_t1[idx, np.maximum(gt_w, 0)]
        frac = np.where(has, (gt_t - a) / np.maximum(b - a, 1e-30), np.nan)
        du = dd / np.linalg.norm(dd, axis=1, keepdims=True)
        graze = np.degrees(np.arcsin(np.clip(np.abs((du * ex.normal).sum(1)), 0, 1)))
        both = pred["hit"] & ex.hit
        ang = np.full(n, np.nan)
        pn = pred["normal"][both]
        en = ex.normal[both]
        ang[both] = np.degrees(np.arctan2(np.linalg.norm(np.cross(pn, en), axis=1),
                                          (pn * en).sum(1)))
        # calibration: windows up to the first-hit window (rays with a hit) or all windows
        for w in range(p.shape[1]):
            sel = ~np.isnan(p[:, w]) & ((gt_w < 0) | (w <= gt_w))
            acc["p_all"].append(p[sel, w])
            acc["lab_all"].append((gt_w[sel] == w).astype(np.float64))
        for k, v in (("kind", kind), ("ex_hit", ex.hit), ("pred_hit", pred["hit"]),
                     ("lin_hit", has), ("p_gt", p_gt), ("p_max", p_max), ("frac", frac),
                     ("graze", graze), ("gt_w", gt_w), ("ang", ang)):
            acc[k].append(np.asarray(v))
    A = {k: np.concatenate(v) for k, v in acc.items()}
    fm = A["ex_hit"] & ~A["pred_hit"]
    fm_lin = fm & ~A["lin_hit"]
    fm_net = fm & A["lin_hit"]
    n_hit = int(A["ex_hit"].sum())
    res = {"model": str(args.model), "device": runtime.device_name(q), "cpu": cpu_info(),
           "hit_threshold": thr, "n_rays": int(A["ex_hit"].size), "n_exact_hits": n_hit,
           "false_misses": int(fm.sum()), "false_misses_linearization": int(fm_lin.sum()),
           "false_misses_network": int(fm_net.sum())}
    pb = [0, 0.1, 0.2, 0.3, 0.4, 0.5, 1.0001]
    res["network_false_misses"] = {
        "by_kind": {KINDS[k]: int((fm_net & (A["kind"] == k)).sum()) for k in range(3)},
        "hit_rays_by_kind": {KINDS[k]: int((A["ex_hit"] & (A["kind"] == k)).sum())
                             for k in range(3)},
        "p_in_gt_window": hist(A["p_gt"][fm_net], pb),
        "p_max_any_window": hist(A["p_max"][fm_net], pb + [2]),
        "hit_position_in_window": hist(A["frac"][fm_net], [0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0001]),
        "hit_position_all_hits": hist(A["frac"][A["ex_hit"] & A["lin_hit"]],
                                      [0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0001]),
        "grazing_deg": hist(A["graze"][fm_net], [0, 2, 5, 10, 20, 45, 90.001]),
        "grazing_deg_all_hits": hist(A["graze"][A["ex_hit"]], [0, 2, 5, 10, 20, 45, 90.001]),
        "gt_window_index": hist(A["gt_w"][fm_net], [0, 1, 2, 3, 5, 10, 1000]),
    }
    p_all, lab = np.concatenate(acc["p_all"]), np.concatenate(acc["lab_all"])
    edges = np.linspace(0, 1, 11)
    cal = []
    for a, b in zip(edges[:-1], edges[1:]):
        sel = (p_all >= a) & (p_all < b if b < 1 else p_all <= b)
        cal.append({"p": f"[{a:.1f},{b:.1f})", "windows": int(sel.sum()),
                    "hit_fraction": float(lab[sel].mean()) if sel.any() else None})
    res["calibration"] = cal
    ok = ~np.isnan(A["ang"])
    res["normal_error_by_grazing"] = {
        f"[{a:g},{b:g})": (float(np.mean(A["ang"][ok & (A["graze"] >= a) & (A["graze"] < b)]))
                           if (ok & (A["graze"] >= a) & (A["graze"] < b)).any() else None)
        for a, b in ((0, 5), (5, 10), (10, 20), (20, 45), (45, 90.001))}
    res["normal_error_by_hit_position"] = {
        f"[{a:g},{b:g})": (float(np.mean(A["ang"][ok & (A["frac"] >= a) & (A["frac"] < b)]))
                           if (ok & (A["frac"] >= a) & (A["frac"] < b)).any() else None)
        for a, b in ((0, 0.05), (0.05, 0.5), (0.5, 0.95), (0.95, 1.0001))}
    print(f"rays {res['n_rays']}, exact hits {n_hit}, false misses {res['false_misses']} "
          f"({res['false_misses'] / max(n_hit, 1):.4f}): linearization {int(fm_lin.sum())}, "
          f"network {int(fm_net.sum())}")
    for k, v in res["network_false_misses"].items():
        print(f"  {k}: {v}")
    print("calibration (p bin: windows, first-hit fraction):")
    for c in cal:
        print(f"  {c['p']}: {c['windows']}, {c['hit_fraction']}")
    print(f"normal error by grazing angle: {res['normal_error_by_grazing']}")
    print(f"normal error by hit position in window: {res['normal_error_by_hit_position']}")
    write_json(res, Path(args.out))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
