"""Cost growth: full-query rays/s and bytes as the voxel resolution R grows (16 → 128), and as
the mesh grows from ~1 k to ~1 M triangles, beside the exact tracers.

    python bench/cost_growth.py [--quick] [--out bench/results/cost_growth.json]

* **R sweep** (bundled bunny, twist): the paper default network (L=2, N0=64, Fdim=3,
  T=2^16, W=64, H=3, F=3, K=1) at R = 16, 32, 64, 128 (``--quick``: 16, 32), each trained
  ``--steps`` steps (default 600: the occlusion head decides how many windows a ray
  queries, so an untrained network times a different loop -- measured: after 150 steps
  every model still said "miss" on about half the rays, hit accuracy 0.47-0.54, i.e. every
  window of every ray was queried).  Rays/s through
  :meth:`Model.trace` on ``--rays`` rays of one pose (median of ``--repeat`` after a
  warm-up); the mean number of segments per ray (first traversal call) explains the
  trend.  Bytes: :attr:`Model.nbytes` with the fixed 2^16 table, and what the same network
  would take with tables sized to the occupied voxels (:func:`nif_cl.training.autosize.config_nbytes`
  of the sized config; not trained).  The exact references' bytes and rays/s do not depend
  on R: one line each.
* **Mesh sweep** (an icosphere, subdivisions 3 → 8: 1 280 → 1 310 720 triangles; ``--quick``:
  3 → 5): for each mesh a model at R=32 with the default network trained ``--mesh-steps``
  steps (the training data's generation time grows with triangles per voxel: reported),
  its rays/s and bytes; :class:`~nif_cl.rt.trace.TriangleTracer` (build ms, ``intersect``
  rays/s, mesh + LBVH bytes) and embreex when importable (rays/s, resident-memory growth of
  the scene build) on the same rays of the same pose.  The neural query never touches the
  triangles, so its rays/s and bytes stay flat while the tracers' bytes grow linearly.

Writes JSON and ``cost_growth.png`` beside it.  The machine may be shared: compare numbers
from one run only.
"""
from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "bench"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from nif_cl.evaluation.images import atomic_path  # noqa: E402
from nif_cl import autosize as A  # noqa: E402
from nif_cl import data, runtime  # noqa: E402
from nif_cl.geometry import deform  # noqa: E402
from nif_cl.evaluation.evaluate import evaluate, sample_poses, sample_rays, write_json  # noqa: E402
from nif_cl.geometry.mesh import load_mesh  # noqa: E402
from nif_cl.model.model import Model  # noqa: E402
from nif_cl.training.trainer import train  # noqa: E402
from pareto import bench_references, time_trace  # noqa: E402

D = A.PAPER_DEFAULT


def one_model(mesh, deformation, R, steps, batch, n_rays, repeat, queue, theta=None,
              eval_rays=1024):
    t0 = time.perf_counter()
    rest, tf = mesh.normalized(R)
    from nif_cl.geometry.voxelize import voxelize

    tv = time.perf_counter()
    vox = voxelize(rest, R)
    voxelize_s = time.perf_counter() - tv
    cfg = A.knobs_to_config(D.replace(resolution=R), vox)
    model = Model(rest, deformation, cfg, queue=queue, seed=0, normalize=False, _voxels=vox,
                  _transform=tf)
    rep = train(model, A.default_train_config(steps=steps, batch_size=batch))
    if theta is None:
        theta = sample_poses(deformation, 1, 7, voxels=vox)[0][0]
    rng = np.random.default_rng(4321)
    o, d, _ = sample_rays(rest, deformation, theta, vox, n_rays, rng)
    rps, ts = time_trace(model, o, d, theta, repeat)
    seg = model.set_pose(theta).traverse(o, d)
    ev = evaluate(model, poses=np.asarray(theta)[None, :], n_rays=eval_rays, seed=1,
                  per_pose=False)
    sized = A.config_nbytes(A.knobs_to_config(D.replace(resolution=R, log2_hashmap_size=None),
                                              vox), rest.n_materials)
    row = {"resolution": R, "triangles": int(rest.n_faces), "n_occupied": int(vox.n_occupied),
           "rays_per_s": rps, "trace_times_s": ts,
           "mean_segments_first_call": float(np.minimum(seg.count, seg.max_segments).mean()),
           "nbytes": int(model.nbytes), "nbytes_breakdown": model.nbytes_breakdown(),
           "nbytes_sized_tables": int(sized),
           "train_steps": steps, "train_samples_per_s": float(rep.samples_per_s),
           "generate_s": float(rep.generate_s), "voxelize_s": voxelize_s,
           "vs_exact": {k: ev["vs_exact"].get(k) for k in ("hit_accuracy", "normal_deg",
                                                           "distance_mae_voxels")},
           "seconds": time.perf_counter() - t0}
    return row, model, rest, theta, o, d


def chart(path, res, device):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(12, 9))
    rs = res["resolution_sweep"]
    R = [r["resolution"] for r in rs]
    ref = res["resolution_references"]
    a = ax[0, 0]
    a.plot(R, [r["rays_per_s"] for r in rs], "-o", label="nif_cl Model.trace")
    for name, v in ref.items():
        if v.get("available", True):
            a.axhline(v["rays_per_s"], ls="--", c="gray" if name == "TriangleTracer" else "k",
                      label=f"{name} (exact mesh)")
    a.set_xscale("log", base=2)
    a.set_yscale("log")
    a.set_xlabel("voxel resolution R")
    a.set_ylabel("rays/s")
    a.set_title(f"rays/s vs R ({res['resolution_scene']}, {ref['TriangleTracer']['triangles']} "
                "triangles)", fontsize=9)
    a2 = a.twinx()
    a2.plot(R, [r["mean_segments_first_call"] for r in rs], ":", c="tab:orange")
    a2.set_ylabel("mean segments per ray (dotted)", color="tab:orange")
    a.legend(fontsize=7)
    a = ax[0, 1]
    a.plot(R, [r["nbytes"] for r in rs], "-o", label="model, T=2^16")
    a.plot(R, [r["nbytes_sized_tables"] for r in rs], "-s", label="model, tables sized")
    for name, v in ref.items():
        if v.get("available", True):
            a.axhline(v["nbytes"], ls="--", c="gray" if name == "TriangleTracer" else "k",
                      label=f"{name} mesh+BVH" if name == "TriangleTracer"
                      else f"{name} ({v.get('nbytes_how', 'bytes')})")
    a.set_xscale("log", base=2)
    a.set_yscale("log")
    a.set_xlabel("voxel resolution R")
    a.set_ylabel("bytes")
    a.legend(fontsize=7)
    a.set_title("bytes vs R", fontsize=9)
    ms = res["mesh_sweep"]
    T = [m["triangles"] for m in ms]
    a = ax[1, 0]
    a.plot(T, [m["neural"]["rays_per_s"] for m in ms], "-o", label="nif_cl Model.trace (R=32)")
    a.plot(T, [m["TriangleTracer"]["rays_per_s"] for m in ms], "-s", label="TriangleTracer")
    if all(m.get("embreex", {}).get("available") for m in ms):
        a.plot(T, [m["embreex"]["rays_per_s"] for m in ms], "-^", label="embreex")
    a.set_xscale("log")
    a.set_yscale("log")
    a.set_xlabel("triangles (icosphere)")
    a.set_ylabel("rays/s")
    a.legend(fontsize=7)
    a.set_title("rays/s vs triangle count", fontsize=9)
    a = ax[1, 1]
    a.plot(T, [m["neural"]["nbytes"] for m in ms], "-o", label="nif_cl model (R=32, T=2^16)")
    a.plot(T, [m["TriangleTracer"]["nbytes"] for m in ms], "-s", label="TriangleTracer mesh+BVH")
    if all(m.get("embreex", {}).get("available") for m in ms):
        a.plot(T, [m["embreex"]["nbytes"] for m in ms], "-^", label="embreex (RSS growth)")
    a.set_xscale("log")
    a.set_yscale("log")
    a.set_xlabel("triangles (icosphere)")
    a.set_ylabel("bytes")
    a.legend(fontsize=7)
    a.set_title("bytes vs triangle count", fontsize=9)
    fig.suptitle(f"cost growth, {device[:100]}", fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def main(argv=None):
    import trimesh

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--scene", default="bunny")
    ap.add_argument("--resolutions", default=None, help="comma-separated (default 16,32,64,128)")
    ap.add_argument("--subdivisions", default=None, help="icosphere levels (default 3..8)")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--mesh-steps", type=int, default=None)
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--rays", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "cost_growth.json"))
    ap.add_argument("--chart-only", action="store_true",
                    help="redraw cost_growth.png from the JSON at --out")
    a = ap.parse_args(argv)
    if a.chart_only:
        import json

        res = json.loads(Path(a.out).read_text())
        chart(Path(a.out).with_name("cost_growth.png"), res, res["device"])
        return
    q = a.quick
    Rs = [int(v) for v in (a.resolutions or ("16,32" if q else "16,32,64,128")).split(",")]
    subs = [int(v) for v in (a.subdivisions or ("3,4,5" if q else "3,4,5,6,7,8")).split(",")]
    steps = a.steps or (30 if q else 600)
    mesh_steps = a.mesh_steps or (30 if q else 600)
    n_rays = a.rays or (4096 if q else 16384)
    queue = runtime.get_queue(None)
    dev = runtime.device_name(queue)
    print(f"device: {dev}")
    t_all = time.perf_counter()
    twist = deform.Twist()

    mesh = data.load(a.scene)
    rsweep, ref_R = [], None
    theta = None
    for R in Rs:
        row, model, rest, theta, o, d = one_model(mesh, twist, R, steps, a.batch, n_rays,
                                                  a.repeat, queue, theta)
        rsweep.append(row)
        print(f"R={R:4d} occupied {row['n_occupied']:7d}  {row['rays_per_s']:9.0f} rays/s  "
              f"{row['mean_segments_first_call']:.1f} seg/ray  {row['nbytes']:>9d} B "
              f"(sized {row['nbytes_sized_tables']:>9d} B)  hit "
              f"{row['vs_exact']['hit_accuracy']:.3f}  ({row['seconds']:.0f} s)", flush=True)
        if ref_R is None:
            ref_R, _ = bench_references(rest, twist, theta, o, d, a.repeat, queue)
        del model

    msweep = []
    for s in subs:
        t0 = time.perf_counter()
        tm = trimesh.creation.icosphere(subdivisions=s)
        m = load_mesh(tm, name=f"icosphere{s}")
        row, model, rest, th, o, d = one_model(m, twist, 32, mesh_steps, a.batch, n_rays,
                                               a.repeat, queue, None)
        refs, _ = bench_references(rest, twist, th, o, d, a.repeat, queue)
        from nif_cl.rt.trace import TriangleTracer

        V = np.asarray(twist.forward(rest.vertices, th), np.float64)
        tb = time.perf_counter()
        TriangleTracer(V, rest.faces, queue=queue)
        refs["TriangleTracer"]["build_ms"] = (time.perf_counter() - tb) * 1e3
        ent = {"subdivisions": s, "triangles": int(m.n_faces), "neural": row, **refs,
               "seconds": time.perf_counter() - t0}
        msweep.append(ent)
        emb = refs.get("embreex", {})
        print(f"{m.n_faces:8d} tris: neural {row['rays_per_s']:9.0f} rays/s {row['nbytes']:>9d} B"
              f" (data gen {row['generate_s']:.1f} s) | TriangleTracer "
              f"{refs['TriangleTracer']['rays_per_s']:9.0f} rays/s "
              f"{refs['TriangleTracer']['nbytes']:>10d} B build "
              f"{refs['TriangleTracer']['build_ms']:.0f} ms | embreex "
              f"{emb.get('rays_per_s', float('nan')):9.0f} rays/s "
              f"{emb.get('nbytes', 0):>10d} B  ({ent['seconds']:.0f} s)", flush=True)
        del model
    res = {"device": dev, "device_info": runtime.info(queue), "platform": platform.platform(),
           "quick": q, "resolution_scene": a.scene, "resolution_sweep": rsweep,
           "resolution_references": ref_R, "resolution_pose": list(map(float, theta)),
           "mesh_sweep": msweep, "steps": steps, "mesh_steps": mesh_steps, "rays": n_rays,
           "repeat": a.repeat, "wall_s": time.perf_counter() - t_all,
           "time": time.strftime("%Y-%m-%d %H:%M:%S")}
    n = [m["neural"]["rays_per_s"] for m in msweep]
    t = [m["TriangleTracer"]["rays_per_s"] for m in msweep]
    res["flatness"] = {
        "neural_rays_per_s_max_over_min": max(n) / min(n),
        "tracer_rays_per_s_max_over_min": max(t) / min(t),
        "triangles_max_over_min": msweep[-1]["triangles"] / msweep[0]["triangles"],
        "neural_bytes_max_over_min": max(m["neural"]["nbytes"] for m in msweep) /
        min(m["neural"]["nbytes"] for m in msweep),
        "tracer_bytes_max_over_min": msweep[-1]["TriangleTracer"]["nbytes"] /
        msweep[0]["TriangleTracer"]["nbytes"]}
    print("flatness: " + ", ".join(f"{k}={v:.2f}" for k, v in res["flatness"].items()))
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(res, out)
    chart(out.with_name("cost_growth.png"), res, dev)
    print(f"wrote {out} and cost_growth.png ({res['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
