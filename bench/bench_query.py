"""Full-query speed of :meth:`nif_cl.model.Model.trace` / :meth:`~nif_cl.model.Model.occluded`
(the device-resident query engine, :mod:`nif_cl.model.query`) against the exact tracer of the
deforming mesh, per pose, on the bundled Stanford bunny under a twist.

For each resolution (``--resolutions``, default 32 and 16; preset ``"proposed"``, K = 1) the
model is trained for ``--train-steps`` (300) steps (batch 4096, pose distribution; the cost is
printed, not counted), and ``--rays`` (262144) outside-in rays aimed at the deformed grid's
bounds are traced.  Every contender runs on the same rays in the same run, alternating
(``--repeat`` rounds, medians), each round at one of two twist poses (2.0 and 1.9 rad), so
the per-pose work is included on both sides:

* ``Model.trace``: ``set_pose`` (deform the grid's corners, rebuild the voxel BVH) + trace;
* ``Model.occluded``: ``set_pose`` + occluded (first hit window, no shading);
* ``TriangleTracer``: deform the 56 k vertices on the host (``family.forward``, float64) +
  ``refit`` + ``intersect`` (the exact deformed mesh);
* ``host-window path``: ``set_pose`` + :func:`nif_cl.reference.query.query_windows`, the
  query path before the engine (traversal into segment slots, host windows,
  ``NeuralField.infer`` per window step, float64 reconstruction): checked to give the
  engine's answers (hit, material exactly, t and normals within 1e-12), timed for the
  before/after ratio;
* traversal alone: ``Traverser.traverse`` of the same rays (32 slots, one pass), and the BVH
  share: the time of replaying exactly the BVH queries that traversal made
  (``Traverser.replay_queries``) over the traversal's kernel time.

Then a profiled engine run (a sync after every stage, so slower) splits the engine's time
into traversal-advance, network (encoding + MLP) and decide, and the engine's iterations and
windows per ray.

Writes JSON (``--out``, default ``bench/results/query.json``, atomically), with the CPU model
and ISA.  The machine may be shared: compare figures of one run only.  The last lines are
``query_mrays_per_s=`` (R = 32, Model.trace incl. set_pose), ``query_vs_tracer=``
(Model.trace / TriangleTracer, rays/s), ``occluded_vs_trace=`` (Model.occluded /
Model.trace), ``traversal_mrays_per_s=`` and ``bvh_share=``.

    python bench/bench_query.py [--quick] [--rays N] [--repeat K] [--train-steps S]
                                [--resolutions 32,16] [--out PATH]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from nif_cl import data, runtime  # noqa: E402
from nif_cl.geometry import deform  # noqa: E402
from nif_cl.training.dataset import DatasetConfig  # noqa: E402
from nif_cl.geometry.grid import DeformedGrid  # noqa: E402
from nif_cl.evaluation.images import atomic_path  # noqa: E402
from nif_cl.model.model import Model, preset  # noqa: E402
from nif_cl.reference.query import query_windows  # noqa: E402
from nif_cl.rt.trace import TriangleTracer  # noqa: E402
from nif_cl.training.trainer import TrainConfig, train  # noqa: E402
from common import cpu_info, med, outside_in_rays, timed  # noqa: E402

POSES = (np.array([2.0]), np.array([1.9]))   # twist angles (rad across the cube)


def bench_resolution(bunny, fam, R, args, q):
    model = Model(bunny, fam, preset("proposed", resolution=R), queue=q, seed=0)
    grid = DeformedGrid(model.voxels, fam, POSES[0])
    lo, hi = grid.lowers.min(axis=0), grid.uppers.max(axis=0)
    o, d = outside_in_rays(lo, hi, args.rays, np.random.default_rng(args.seed))
    n = o.shape[0]
    rest_v = np.asarray(model.mesh.vertices, np.float64)
    faces = np.asarray(model.mesh.faces, np.int64)
    tracer = TriangleTracer(fam.forward(rest_v, POSES[0]), faces, queue=q)
    print(f"R={R}: {model.voxels.n_occupied} occupied voxels, {n} outside-in rays, twist "
          f"{POSES[0][0]}/{POSES[1][0]} rad", flush=True)
    t, _ = timed(lambda: train(model, TrainConfig(
        steps=args.train_steps, batch_size=4096, seed=0, validate_every=0, n_val_poses=0,
        progress=False, dataset=DatasetConfig(rays_per_chunk=16384, poses_per_chunk=16,
                                              refresh_every=0))))
    print(f"  trained {args.train_steps} steps (batch 4096) in {t:.1f} s", flush=True)
    cfg = model.config
    # warm-up: builds and first enqueues of every contender
    model.trace(o[:4096], d[:4096], POSES[1])
    model.occluded(o[:4096], d[:4096], POSES[0])
    tracer.intersect(o[:4096], d[:4096])

    def run_trace(P):
        model.set_pose(P)
        return model.trace(o, d, P)

    def run_occluded(P):
        model.set_pose(P)
        return model.occluded(o, d, P)

    def run_tracer(P):
        tracer.refit(fam.forward(rest_v, P))
        return tracer.intersect(o, d)

    def run_host(P):
        tr = model.set_pose(P)
        oo, dd, t0, t1 = model._rays(o, d, 0.0, np.inf)
        return query_windows(tr, model.field, model.K, cfg.distance_space, cfg.normal_space,
                             oo, dd, t0, t1)

    times = {"trace": [], "occluded": [], "tracer": [], "host_path": []}
    agree = []
    host_same = True
    for rep in range(args.repeat):
        P = POSES[rep % 2]
        model._pose = None        # the pose is set again, timed, as a new frame would
        s, res = timed(lambda: run_trace(P))
        times["trace"].append(s)
        model._pose = None
        s, occ = timed(lambda: run_occluded(P))
        times["occluded"].append(s)
        s, hits = timed(lambda: run_tracer(P))
        times["tracer"].append(s)
        agree.append(float((res["hit"] == (hits[1] >= 0)).mean()))
        if not np.array_equal(occ, res["hit"]):
            raise RuntimeError("Model.occluded disagrees with Model.trace's hits")
        if rep < args.host_repeat:
            model._pose = None
            s, hp = timed(lambda: run_host(P))
            times["host_path"].append(s)
            same = (np.array_equal(hp["hit"], res["hit"])
                    and np.array_equal(hp["material"], res["material"])
                    and np.abs(hp["t"][res["hit"]] - res["t"][res["hit"]]).max(initial=0) <= 1e-12
                    and np.abs(hp["normal"] - res["normal"]).max(initial=0) <= 1e-12)
            host_same = host_same and bool(same)
    stats = dict(model.last_query_stats)
    # traversal alone and its BVH share, same rays, pose 0
    tr = model.set_pose(POSES[0])
    oo, dd, t0, t1 = model._rays(o, d, 0.0, np.inf)
    tr.traverse(oo[:4096], dd[:4096], t0[:4096], t1[:4096], record_queries=8)
    trav_s, bvh_ms, trav_ms = [], [], []
    for _ in range(args.repeat):
        s, seg = timed(lambda: tr.traverse(oo, dd, t0, t1, record_queries=8))
        trav_s.append(s)
        trav_ms.append(seg.timing["traverse_ms"])
        bvh_ms.append(tr.replay_queries(seg))
    nq = seg.n_queries
    steps = seg.n_steps
    # profiled engine run: the stage split
    eng = model.query_engine()
    eng.run(oo, dd, t0, t1, shade=True, profile=True)
    prof = dict(eng.last_stats)
    out = dict(
        resolution=R, n_occupied=int(model.voxels.n_occupied), rays=int(n),
        train_steps=int(args.train_steps), train_s=t,
        trace_s=med(times["trace"]), occluded_s=med(times["occluded"]),
        tracer_s=med(times["tracer"]), host_path_s=med(times["host_path"]),
        query_mrays_s=n / med(times["trace"]) / 1e6,
        occluded_mrays_s=n / med(times["occluded"]) / 1e6,
        tracer_mrays_s=n / med(times["tracer"]) / 1e6,
        host_path_mrays_s=n / med(times["host_path"]) / 1e6 if times["host_path"] else None,
        query_vs_tracer=med(times["tracer"]) / med(times["trace"]),
        occluded_vs_trace=med(times["trace"]) / med(times["occluded"]),
        engine_vs_host_path=(med(times["host_path"]) / med(times["trace"])
                             if times["host_path"] else None),
        host_path_identical=host_same,
        hit_fraction=float(res["hit"].mean()), hit_agreement_vs_exact=float(np.mean(agree)),
        engine_stats=stats, engine_profile=prof,
        windows_per_ray=stats["windows"] / n,
        traversal_s=med(trav_s), traversal_kernel_ms=med(trav_ms),
        traversal_mrays_s=n / (med(trav_ms) / 1e3) / 1e6,
        bvh_replay_ms=med(bvh_ms), bvh_share=med(bvh_ms) / med(trav_ms),
        queries_per_ray=float(nq.mean()), steps_per_ray=float(steps.mean()),
        all_times_s=times)
    print(f"  Model.trace {out['query_mrays_s'] * 1e3:.0f} k rays/s | occluded "
          f"{out['occluded_mrays_s'] * 1e3:.0f} k | TriangleTracer (deform+refit+trace) "
          f"{out['tracer_mrays_s'] * 1e3:.0f} k | host-window path "
          f"{(out['host_path_mrays_s'] or 0) * 1e3:.0f} k (identical: {host_same})", flush=True)
    print(f"  ratios: trace/tracer {out['query_vs_tracer']:.3f}, occluded/trace "
          f"{out['occluded_vs_trace']:.3f}, engine/host path "
          f"{out['engine_vs_host_path'] or float('nan'):.2f}; windows/ray "
          f"{out['windows_per_ray']:.2f}, hit agreement with the exact mesh "
          f"{out['hit_agreement_vs_exact']:.4f}", flush=True)
    print(f"  engine stages (profiled run, {prof['total_s']:.2f} s): advance "
          f"{prof['advance_s']:.3f} s, network {prof['network_s']:.3f} s, decide "
          f"{prof['decide_s']:.3f} s; {prof['iterations']} iterations", flush=True)
    print(f"  traversal alone {out['traversal_mrays_s']:.3f} M rays/s "
          f"({out['queries_per_ray']:.2f} BVH queries, {out['steps_per_ray']:.2f} steps per "
          f"ray); BVH share {out['bvh_share']:.3f}", flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rays", type=int, default=262144)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--host-repeat", type=int, default=2,
                    help="rounds that also time the host-window path (slow)")
    ap.add_argument("--train-steps", type=int, default=300)
    ap.add_argument("--resolutions", default="32,16")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=str(HERE / "results" / "query.json"))
    ap.add_argument("--quick", action="store_true",
                    help="65536 rays, 2 rounds, R = 32 only, 100 training steps")
    args = ap.parse_args(argv)
    if args.quick:
        args.rays = min(args.rays, 65536)
        args.repeat = 2
        args.host_repeat = 1
        args.train_steps = min(args.train_steps, 100)
        args.resolutions = "32"
    res_list = [int(v) for v in str(args.resolutions).split(",") if v.strip()]
    if args.rays < 4096 or args.repeat < 1 or args.train_steps < 1 or not res_list:
        raise SystemExit("--rays must be >= 4096, --repeat and --train-steps >= 1")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    load0 = os.getloadavg()
    q = runtime.default_queue()
    dev = runtime.device_name(q)
    cpu = cpu_info()
    print(f"device: {dev}\ncpu: {cpu['model']} ({cpu['isa']}, {cpu['logical_cpus']} logical CPUs)")
    bunny = data.load("bunny")
    fam = deform.Twist()
    print(f"mesh: bunny, {bunny.n_faces} triangles; deformation: twist", flush=True)
    res = {str(R): bench_resolution(bunny, fam, R, args, q) for R in res_list}
    head = res[str(res_list[0])]
    result = dict(
        device=dev, device_info=runtime.info(q), cpu=cpu, platform=platform.platform(),
        python=sys.version.split()[0], mesh="bunny", triangles=int(bunny.n_faces),
        deformation=fam.to_json(), poses=[p.tolist() for p in POSES], args=vars(args),
        quick=bool(args.quick), results=res,
        headline=dict(
            resolution=int(res_list[0]),
            query_mrays_per_s=head["query_mrays_s"], query_vs_tracer=head["query_vs_tracer"],
            occluded_vs_trace=head["occluded_vs_trace"],
            traversal_mrays_per_s=head["traversal_mrays_s"], bvh_share=head["bvh_share"],
            engine_vs_host_path=head["engine_vs_host_path"],
            includes=("Model.trace wall time incl. set_pose (per-pose corner deformation + "
                      "voxel BVH rebuild), trained network, outside-in rays; TriangleTracer "
                      "incl. host vertex deformation + refit; medians over alternating poses")),
        load_average_start=load0, load_average_end=os.getloadavg(),
        wall_s=time.perf_counter() - t0, time=time.strftime("%Y-%m-%d %H:%M:%S"))
    with atomic_path(out) as tmp:
        tmp.write_text(json.dumps(result, indent=2))
    h = result["headline"]
    print(f"wrote {out} ({result['wall_s']:.1f} s; load average {load0[0]:.1f} -> "
          f"{result['load_average_end'][0]:.1f})")
    print(f"query_mrays_per_s={h['query_mrays_per_s']:.4f}")
    print(f"query_vs_tracer={h['query_vs_tracer']:.4f}")
    print(f"occluded_vs_trace={h['occluded_vs_trace']:.4f}")
    print(f"traversal_mrays_per_s={h['traversal_mrays_per_s']:.4f}")
    print(f"bvh_share={h['bvh_share']:.4f}")
    return result


if __name__ == "__main__":
    main()
