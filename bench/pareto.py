"""Speed against accuracy: a sweep of the model's knobs, charted as accuracy against
full-query rays/s and against model bytes, with the Pareto front and the exact references.

    python bench/pareto.py [--quick] [--scene bunny] [--deformation twist] [--steps 600]
                           [--out bench/results/pareto.json]

Design (one-at-a-time around the paper default R=32, K=1, L=2, N0=64, Fdim=3, T=2^16, W=64,
H=3, F=3, plus a small and a large combination; ``--quick``: three configs, 60 steps; the
default of 600 steps because the paper default on the bunny at R=32 only starts to predict
hits after ~300 steps of batch 4096 -- measured: held-out hit accuracy 0.53 (= all-miss) at
step 200, 0.64 at 300, 0.87 at 400):
every config is the ``proposed`` preset, trained with the same settings (``--steps`` of
batch ``--batch``, :func:`nif_cl.training.autosize.default_train_config`, seed 0) on the pose
distribution of ``--deformation``, and evaluated with :func:`nif_cl.evaluation.evaluate.evaluate`
against the **exact deformed mesh** on held-out poses (``--eval-poses`` × ``--eval-rays``).
Distance errors are in voxels of R=32 of the mesh (``distance_voxels_ref``: each model's
rest-cube error taken to mesh units, divided by one R=32 voxel), so models of different
R are compared on one length.

Speed is full-query rays/s through the public :meth:`Model.trace` (traversal of the deformed
voxels + windows + encoding + MLP + reconstruction), on ``--speed-rays`` rays of one held-out
pose (the evaluation's ray mix: outside-in, secondary, interior), median of ``--repeat``
timed calls after a warm-up call.  Bytes: :attr:`Model.nbytes` (float32 parameters +
occupancy bits).

Exact references on the same charts, as zero-error points, on the same rays of the same
pose (the default config's frame): :class:`nif_cl.rt.trace.TriangleTracer` over the deformed
mesh (``intersect``; bytes: float32 vertices + int32 triangles + its LBVH), and embreex when
importable (``EmbreeScene.run``, one call; bytes: the measured growth of the process's
resident memory while the scene is built and committed, which holds Embree's copy of the
triangles and its BVH).  The PyTorch peer (``bench/peers/torch_nif.py``'s hash grid and
MLP, shaped like the default config's network: 2 points × 42 features + 1 flag → 64×3 →
heads) is timed on network inference only, beside :meth:`NeuralField.infer` on the same
batch: samples/s, not rays/s, so it is noted on the chart rather than plotted.

The Pareto front (configs not dominated: no other config has both lower-or-equal error and
higher-or-equal speed, one strictly) is computed among the neural configs for each of the
four (error, cost) pairs, and listed in the JSON with its numbers.  Writes one JSON and two
PNGs (``pareto_speed.png``, ``pareto_bytes.png``) beside it.  The machine may be shared:
compare numbers from one run only.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "bench" / "peers"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from nif_cl.evaluation.images import atomic_path  # noqa: E402
from nif_cl import autosize as A  # noqa: E402
from nif_cl import data, runtime  # noqa: E402
from nif_cl.geometry import deform  # noqa: E402
from nif_cl.evaluation.evaluate import evaluate, sample_rays, write_json  # noqa: E402
from nif_cl.model.model import Model  # noqa: E402

D = A.PAPER_DEFAULT


def designs(quick: bool):
    """(name, Knobs) of the sweep."""
    if quick:
        return [("default", D),
                ("small", A.DEFAULT_START),
                ("F=0", D.replace(n_frequencies=0))]
    out = [("default", D)]
    for name, kw in (("R=16", dict(resolution=16)), ("R=48", dict(resolution=48)),
                     ("K=2", dict(segments_per_query=2)),
                     ("L=1", dict(n_levels=1)), ("L=4", dict(n_levels=4)),
                     ("Fdim=2", dict(n_features_per_level=2)),
                     ("T=2^12", dict(log2_hashmap_size=12)),
                     ("T=2^18", dict(log2_hashmap_size=18)),
                     ("T=sized", dict(log2_hashmap_size=None, table=0)),
                     ("W=32", dict(width=32)), ("W=128", dict(width=128)),
                     ("H=2", dict(hidden_layers=2)), ("H=4", dict(hidden_layers=4)),
                     ("F=0", dict(n_frequencies=0)), ("F=1", dict(n_frequencies=1))):
        out.append((name, D.replace(**kw)))
    out.append(("small", A.DEFAULT_START))
    out.append(("large", D.replace(resolution=48, n_levels=3, n_features_per_level=4,
                                   width=128, log2_hashmap_size=18)))
    return out


def pareto_front(err, cost, higher_is_better):
    """Indices of the points not dominated (lower error and better cost)."""
    err = np.asarray(err, float)
    c = np.asarray(cost, float) * (-1.0 if higher_is_better else 1.0)   # lower is better
    ok = np.isfinite(err) & np.isfinite(c)
    idx = []
    for i in np.flatnonzero(ok):
        dom = ok & (err <= err[i]) & (c <= c[i]) & ((err < err[i]) | (c < c[i]))
        if not dom.any():
            idx.append(int(i))
    return sorted(idx, key=lambda i: c[i])


def fronts(rows):
    """Pareto-front indices of ``rows`` for the four (error, cost) pairs."""
    front = {}
    for ekey in ("normal_deg", "distance_voxels_ref"):
        err = [r["vs_exact"][ekey] if r["vs_exact"][ekey] is not None else np.nan
               for r in rows]
        front[f"{ekey}_vs_rays_per_s"] = pareto_front(err, [r["rays_per_s"] for r in rows],
                                                      True)
        front[f"{ekey}_vs_nbytes"] = pareto_front(err, [r["nbytes"] for r in rows], False)
    return front


def draw(out, res):
    rows, refs, peer, dev = res["configs"], res["references"], res["torch_peer"], res["device"]
    front = fronts(rows)
    title = (f"{res['scene']} under {res['deformation']}: {len(rows)} configs, "
             f"{res['steps']} steps each; held-out poses, exact deformed mesh")
    chart(out.with_name("pareto_speed.png"), rows, refs, peer, front, "rays_per_s",
          "full query rays/s (Model.trace)", True, dev, title)
    chart(out.with_name("pareto_bytes.png"), rows, refs, peer, front, "nbytes",
          "bytes (model; references: mesh + BVH)", True, dev, title)


def time_trace(model, o, d, theta, repeat, tmin=0.0):
    model.trace(o[:512], d[:512], theta, tmin=tmin)   # warm-up: builds, first-enqueue compiles
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        model.trace(o, d, theta, tmin=tmin)
        ts.append(time.perf_counter() - t0)
    return float(o.shape[0] / np.median(ts)), ts


def rss_bytes():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return None


def bench_references(rest, deformation, theta, o, d, repeat, queue):
    from nif_cl.rt.trace import TriangleTracer

    V = np.asarray(deformation.forward(rest.vertices, theta), np.float64)
    F = np.asarray(rest.faces, np.int64)
    out = {}
    tr = TriangleTracer(V, F, queue=queue)
    tr.intersect(o[:512], d[:512])
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        t, tri, _ = tr.intersect(o, d)
        ts.append(time.perf_counter() - t0)
    mesh_b = int(V.shape[0] * 12 + F.shape[0] * 12)
    out["TriangleTracer"] = {"rays_per_s": float(o.shape[0] / np.median(ts)), "times_s": ts,
                             "nbytes": mesh_b + int(tr.bvh.nbytes), "mesh_bytes": mesh_b,
                             "bvh_bytes": int(tr.bvh.nbytes),
                             "hit_fraction": float(np.isfinite(t).mean()),
                             "triangles": int(F.shape[0])}
    try:
        from embreex import rtcore_scene as rtcs
        from embreex.mesh_construction import TriangleMesh
    except ImportError as exc:
        out["embreex"] = {"available": False, "reason": str(exc)}
        return out, tri
    import embreex

    tri32 = np.ascontiguousarray(V[F], np.float32)
    o32 = np.ascontiguousarray(o, np.float32)
    d32 = np.ascontiguousarray(d / np.linalg.norm(d, axis=1, keepdims=True), np.float32)
    r0 = rss_bytes()
    sc = rtcs.EmbreeScene()
    TriangleMesh(sc, tri32)
    sc.run(o32[:1], d32[:1])                 # commits (builds) the scene
    r1 = rss_bytes()
    ts = []
    prim = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        prim = sc.run(o32, d32)
        ts.append(time.perf_counter() - t0)
    out["embreex"] = {"available": True, "version": getattr(embreex, "__version__", "?"),
                      "rays_per_s": float(o.shape[0] / np.median(ts)), "times_s": ts,
                      "nbytes": int(r1 - r0) if r0 and r1 and r1 > r0 else int(tri32.nbytes),
                      "nbytes_how": "RSS growth of the scene build" if r0 and r1 and r1 > r0
                      else "triangle soup (RSS growth not measurable)",
                      "soup_bytes": int(tri32.nbytes),
                      "prim_agreement_with_TriangleTracer": float(np.mean(np.asarray(prim) ==
                                                                          tri))}
    return out, tri


def bench_peer(model, batch, repeat):
    """Network-only inference samples/s: the PyTorch peer shaped like ``model``'s field, and
    ``NeuralField.infer`` on the same batch."""
    fc = model.field_config
    enc = fc.encoding
    net = fc.resolved_network()
    rng = np.random.default_rng(3)
    P, K = fc.n_points, fc.n_flags
    pts = rng.random((batch, P, 3)).astype(np.float32)
    pv = np.ones((batch, P), np.uint8)
    flags = np.ones((batch, K), np.uint8)
    model.field.infer(pts[:256], pv[:256], flags[:256])
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        model.field.infer(pts, pv, flags)
        ts.append(time.perf_counter() - t0)
    res = {"batch": batch, "nif_cl_infer_samples_per_s": float(batch / np.median(ts)),
           "network": f"{P} points x {enc.n_features_per_point} features + {K} flags -> "
                      f"{net.width}x{net.hidden_layers} -> {net.n_out}"}
    try:
        import torch
        from torch_nif import TorchNIF
    except ImportError as exc:
        res["torch"] = None
        res["torch_reason"] = str(exc)
        return res

    class Peer(TorchNIF):
        def __init__(self):
            super().__init__(n_frequencies=enc.n_frequencies, width=net.width,
                             hidden=net.hidden_layers, n_out=net.n_out,
                             n_levels=enc.n_levels, base_resolution=enc.base_resolution,
                             growth=enc.per_level_scale, n_features=enc.n_features_per_level,
                             log2_table=enc.log2_hashmap_size)
            layers, w_in = [], net.n_in
            for _ in range(net.hidden_layers):
                layers += [torch.nn.Linear(w_in, net.width, bias=False), torch.nn.ReLU()]
                w_in = net.width
            layers.append(torch.nn.Linear(w_in, net.n_out, bias=False))
            self.mlp = torch.nn.Sequential(*layers)

        def forward(self, x, fl):
            n = x.shape[0]
            p = self.encode_points(x.reshape(-1, 3)).reshape(-1, 3)
            feats = self.grid(p).reshape(n, -1)
            return self.mlp(torch.cat([feats, fl], 1))

    torch.manual_seed(0)
    peer = Peer()
    xt = torch.from_numpy(pts)
    ft = torch.from_numpy(flags.astype(np.float32))
    with torch.inference_mode():
        peer(xt[:256], ft[:256])
        ts = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            peer(xt, ft)
            ts.append(time.perf_counter() - t0)
    res.update(torch=torch.__version__, torch_threads=torch.get_num_threads(),
               torch_infer_samples_per_s=float(batch / np.median(ts)))
    res["ratio_nif_cl_vs_torch"] = res["nif_cl_infer_samples_per_s"] / \
        res["torch_infer_samples_per_s"]
    return res


def chart(path, rows, refs, peer, front, xkey, xlabel, log_x, device, title):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2))
    for ax, ekey, elabel in zip(axes, ("normal_deg", "distance_voxels_ref"),
                                ("normal error vs exact mesh (deg)",
                                 "distance error vs exact mesh (voxels of R=32)")):
        x = np.array([r[xkey] for r in rows], float)
        y = np.array([r["vs_exact"][ekey] if r["vs_exact"][ekey] is not None else np.nan
                      for r in rows], float)
        ax.scatter(x, y, c="tab:blue", s=22, zorder=3, label="nif_cl configs")
        for r, xi, yi in zip(rows, x, y):
            ax.annotate(r["name"], (xi, yi), fontsize=7, xytext=(3, 3),
                        textcoords="offset points")
        f = front[f"{ekey}_vs_{xkey}"]
        ax.plot(x[f], y[f], "-o", c="tab:red", ms=7, mfc="none", zorder=4,
                label="Pareto front")
        for name, ref in refs.items():
            if ref.get("available", True) and xkey in ref:
                ax.scatter([ref[xkey]], [0.0], marker="*", s=160, zorder=5,
                           label=f"{name} (exact): {ref[xkey]:.3g}")
        if log_x:
            ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(elabel)
        top = float(np.max(y[np.isfinite(y)])) if np.isfinite(y).any() else 1.0
        ax.set_ylim(bottom=-0.03 * top)
        n_nan = int((~np.isfinite(y)).sum())
        if n_nan:
            ax.text(0.01, 0.99, f"{n_nan} config(s) predicted no hit in common with the "
                    "reference: no error to plot (see JSON)", transform=ax.transAxes,
                    fontsize=7, va="top")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    note = ""
    if peer and peer.get("torch_infer_samples_per_s"):
        note = (f"network only, default config: nif_cl {peer['nif_cl_infer_samples_per_s']:.3g} "
                f"samples/s, PyTorch peer {peer['torch_infer_samples_per_s']:.3g} samples/s "
                f"(ratio {peer['ratio_nif_cl_vs_torch']:.2f})")
    fig.suptitle(f"{title}\n{device[:90]}\n{note}", fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--scene", default="bunny")
    ap.add_argument("--deformation", default="twist")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--eval-poses", type=int, default=None)
    ap.add_argument("--eval-rays", type=int, default=None)
    ap.add_argument("--speed-rays", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--only", default=None, help="comma-separated design names")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "pareto.json"))
    ap.add_argument("--chart-only", action="store_true",
                    help="redraw the PNGs from the JSON at --out")
    a = ap.parse_args(argv)
    if a.chart_only:
        draw(Path(a.out), json.loads(Path(a.out).read_text()))
        return
    q = a.quick
    steps = a.steps or (60 if q else 600)
    eval_poses = a.eval_poses or (1 if q else 2)
    eval_rays = a.eval_rays or (1024 if q else 2048)
    speed_rays = a.speed_rays or (4096 if q else 16384)
    queue = runtime.get_queue(None)
    dev = runtime.device_name(queue)
    print(f"device: {dev}")
    t_all = time.perf_counter()
    mesh = data.load(a.scene)
    fam = {"skinning": "lbs", "wave": "sine_wave"}.get(a.deformation, a.deformation)
    deformation = deform.FAMILIES[fam]()
    scene = A._Scene(mesh, 32)
    tcfg = A.default_train_config(steps=steps, batch_size=a.batch)
    todo = designs(q)
    if a.only:
        keep = set(a.only.split(","))
        todo = [t for t in todo if t[0] in keep]
    rows = []
    speed_sets = {}
    peer, refs = None, {}
    for name, k in todo:
        t0 = time.perf_counter()
        rest, tf, vox = scene.at(k.resolution)
        cfg = A.knobs_to_config(k, vox)
        model = Model(rest, deformation, cfg, queue=queue, seed=0, normalize=False,
                      _voxels=vox, _transform=tf)
        from nif_cl.training.trainer import train

        rep = train(model, tcfg)
        ev = evaluate(model, poses=eval_poses, n_rays=eval_rays, seed=0, per_pose=False)
        ex = dict(ev["vs_exact"])
        dm = ex.get("distance_mae")
        ex["distance_voxels_ref"] = float(tf.length_to_mesh(dm) / scene.ref_voxel_mesh) \
            if dm is not None and np.isfinite(dm) else None
        theta = np.asarray(ev["poses"][0], np.float64)
        if k.resolution not in speed_sets:
            rng = np.random.default_rng(12345)
            o, d, _ = sample_rays(rest, deformation, theta, vox, speed_rays, rng)
            speed_sets[k.resolution] = (o, d, theta)
        o, d, _th = speed_sets[k.resolution]
        rps, ts = time_trace(model, o, d, _th, a.repeat)
        row = {"name": name, "knobs": k.to_dict(), "summary": k.short(),
               "log2_hashmap_size": int(model.field_config.encoding.log2_hashmap_size),
               "nbytes": int(model.nbytes), "nbytes_breakdown": model.nbytes_breakdown(),
               "rays_per_s": rps, "trace_times_s": ts,
               "vs_exact": {kk: ex.get(kk) for kk in ("normal_deg", "distance_voxels_ref",
                                                       "distance_mae_voxels", "hit_accuracy",
                                                       "false_hit_rate", "false_miss_rate",
                                                       "material_accuracy", "n_both_hit")},
               "vs_linearized": {kk: ev["vs_linearized"].get(kk) for kk in
                                 ("normal_deg", "distance_mae_voxels", "hit_accuracy")},
               "linearized_vs_exact": {kk: ev["linearized_vs_exact"].get(kk) for kk in
                                       ("normal_deg", "distance_mae_voxels", "hit_accuracy")},
               "train_samples_per_s": float(rep.samples_per_s),
               "recoveries": len(rep.recoveries), "seconds": time.perf_counter() - t0}
        rows.append(row)
        nd = ex.get("normal_deg")
        dv = ex["distance_voxels_ref"]
        print(f"{name:9s} {k.short():44s} {row['nbytes']:>9d} B  {rps:9.0f} rays/s  normal "
              f"{nd if nd is None else round(nd, 2)} deg  dist "
              f"{dv if dv is None else round(dv, 3)} vox  hit "
              f"{ex.get('hit_accuracy'):.3f}  ({row['seconds']:.0f} s)", flush=True)
        if name == "default":
            peer = bench_peer(model, 16384 if not q else 4096, a.repeat)
            refs, _ = bench_references(rest, deformation, _th, o, d, a.repeat, queue)
            refs["TriangleTracer"]["note"] = "same rays and pose as the R=32 configs"
        del model
    for name, r in refs.items():
        if r.get("available", True):
            print(f"{name:14s} exact  {r['nbytes']:>9d} B  {r['rays_per_s']:9.0f} rays/s")
    if peer:
        print(f"network only (default config, batch {peer['batch']}): nif_cl "
              f"{peer['nif_cl_infer_samples_per_s']:.0f} samples/s, torch "
              f"{peer.get('torch_infer_samples_per_s', float('nan')):.0f} samples/s")
    front = fronts(rows)
    front_named = {k: [{"name": rows[i]["name"], "summary": rows[i]["summary"],
                        "error": rows[i]["vs_exact"][k.split("_vs_")[0]],
                        "rays_per_s": rows[i]["rays_per_s"], "nbytes": rows[i]["nbytes"]}
                       for i in v] for k, v in front.items()}
    for k, v in front_named.items():
        print(f"front {k}: " + "; ".join(f"{p['name']} ({p['error']:.3g}, "
                                          f"{p['rays_per_s']:.0f} rays/s, {p['nbytes']} B)"
                                          for p in v))
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    res = {"device": dev, "device_info": runtime.info(queue), "platform": platform.platform(),
           "scene": a.scene, "triangles": int(mesh.n_faces), "deformation": a.deformation,
           "quick": q, "steps": steps, "batch": a.batch, "eval_poses": eval_poses,
           "eval_rays": eval_rays, "speed_rays": speed_rays, "repeat": a.repeat,
           "configs": rows, "references": refs, "torch_peer": peer,
           "pareto_front": front_named, "wall_s": time.perf_counter() - t_all,
           "time": time.strftime("%Y-%m-%d %H:%M:%S")}
    write_json(res, out)
    draw(out, res)
    print(f"wrote {out} and pareto_speed.png, pareto_bytes.png ({res['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
