"""What the separate albedo field (``ModelConfig.albedo_field``, preset version 4) costs at
query time: ``Model.trace`` of a version-4 model against the same model without the field
(version 2: the same main field, bit for bit, trained with the same seeds) and against the
exact tracer of the deforming mesh, on the bundled default scene (textured) under a twist.

Both models are trained for ``--train-steps`` (300) steps of batch 4096 (the cost is
printed, not counted; the main fields come out identical, checked).  ``--rays`` (262144)
outside-in rays aimed at the deformed grid's bounds; every contender runs on the same rays
in the same run, alternating (``--repeat`` rounds, medians), each round at one of two twist
poses, the per-pose work included:

* ``v2 trace``: ``set_pose`` + ``Model.trace`` of the version-2 model;
* ``v4 trace``: the same with the albedo field (asked once per hit ray);
* ``v4 occluded``: ``set_pose`` + ``Model.occluded`` (never asks the albedo field);
* ``v5 trace``: the version-4 model with float16 hash tables (preset version 5,
  ``Model.with_table_dtype``: the same training, the tables read as float16);
* ``TriangleTracer``: deform the mesh's vertices on the host + ``refit`` + ``intersect``.

The hits, t and normals of v2 and v4 are checked identical (only the albedo differs).
Writes JSON (``--out``, default ``bench/results/albedo_field_speed.json``, atomically) with
the CPU model and ISA; prints ``v4_vs_v2_trace=`` and ``v4_trace_vs_tracer=`` (rays/s ratios).

    python bench/bench_albedo_field.py [--rays N] [--repeat K] [--train-steps S]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from common import med, outside_in_rays, print_device, timed, write_json  # noqa: E402
from nif_cl import data, runtime  # noqa: E402
from nif_cl.geometry import deform  # noqa: E402
from nif_cl.geometry.grid import DeformedGrid  # noqa: E402
from nif_cl.model.model import Model, preset  # noqa: E402
from nif_cl.rt.trace import TriangleTracer  # noqa: E402
from nif_cl.training.dataset import DatasetConfig  # noqa: E402
from nif_cl.training.trainer import TrainConfig, train  # noqa: E402

POSES = (np.array([2.0]), np.array([1.9]))   # twist angles (rad across the cube)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="default")
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--rays", type=int, default=262144)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--train-steps", type=int, default=300)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=str(HERE / "results" / "albedo_field_speed.json"))
    args = ap.parse_args(argv)
    out_path = Path(args.out)
    if not out_path.parent.is_dir() or (out_path.exists() and not out_path.is_file()):
        raise SystemExit(f"cannot write {out_path}")
    q = runtime.default_queue()
    dev, cpu = print_device(q)
    fam = deform.Twist()
    mesh = data.load(args.scene)
    R = int(args.resolution)
    models = {}
    for v in (2, 4):
        m = Model(mesh, fam, preset("proposed", v, resolution=R), queue=q, seed=0)
        t, _ = timed(lambda: train(m, TrainConfig(
            steps=args.train_steps, batch_size=4096, seed=0, validate_every=0, n_val_poses=0,
            progress=False, dataset=DatasetConfig(rays_per_chunk=16384, poses_per_chunk=16,
                                                  refresh_every=0))))
        print(f"version {v}: {m.nbytes / 1024:.0f} KiB, trained {args.train_steps} steps in "
              f"{t:.1f} s", flush=True)
        models[v] = m
    same_main = bool(np.array_equal(models[2].field.get_params(),
                                    models[4].field.get_params()))
    if not same_main:
        raise RuntimeError("the version-4 main field differs from version 2's")
    models[5] = models[4].with_table_dtype("float16")
    print(f"version 5 (version 4's, float16 tables): {models[5].nbytes / 1024:.0f} KiB",
          flush=True)
    grid = DeformedGrid(models[2].voxels, fam, POSES[0])
    lo, hi = grid.lowers.min(axis=0), grid.uppers.max(axis=0)
    o, d = outside_in_rays(lo, hi, args.rays, np.random.default_rng(args.seed))
    n = o.shape[0]
    rest_v = np.asarray(models[2].mesh.vertices, np.float64)
    tracer = TriangleTracer(fam.forward(rest_v, POSES[0]),
                            np.asarray(models[2].mesh.faces, np.int64), queue=q)
    for m in models.values():           # warm-up: builds and first enqueues
        m.trace(o[:4096], d[:4096], POSES[1])
        m.occluded(o[:4096], d[:4096], POSES[0])
    tracer.intersect(o[:4096], d[:4096])

    def run(m, P, occluded=False):
        m._pose = None                  # the pose is set again, timed, as a new frame would
        return m.occluded(o, d, P) if occluded else m.trace(o, d, P)

    def run_tracer(P):
        tracer.refit(fam.forward(rest_v, P))
        return tracer.intersect(o, d)

    times = {"v2_trace": [], "v4_trace": [], "v4_occluded": [], "v5_trace": [], "tracer": []}
    identical = True
    for rep in range(args.repeat):
        P = POSES[rep % 2]
        s, a = timed(lambda: run(models[2], P))
        times["v2_trace"].append(s)
        s, b = timed(lambda: run(models[4], P))
        times["v4_trace"].append(s)
        s, occ = timed(lambda: run(models[4], P, occluded=True))
        times["v4_occluded"].append(s)
        s, c = timed(lambda: run(models[5], P))
        times["v5_trace"].append(s)
        s, _ = timed(lambda: run_tracer(P))
        times["tracer"].append(s)
        identical = identical and all(np.array_equal(a[k], b[k]) for k in
                                      ("hit", "t", "normal", "material")) \
            and bool(np.array_equal(occ, b["hit"]))
    if not identical:
        raise RuntimeError("version 4's hits, t, normals or materials differ from version 2's")
    rps = {k: n / med(v) for k, v in times.items()}
    # version 5 answers as version 4 up to the tables' float16 rounding
    v5_same_hit = float(np.mean(c["hit"] == b["hit"]))
    both = c["hit"] & b["hit"]
    v5_t = float(np.max(np.abs(c["t"][both] - b["t"][both]))) if both.any() else 0.0
    res = {
        "benchmark": "albedo_field_speed", "device": dev, "cpu": cpu,
        "settings": vars(args), "rays": int(n),
        "hit_fraction": float(b["hit"].mean()),
        "bytes": {"v2": int(models[2].nbytes), "v4": int(models[4].nbytes),
                  "v5": int(models[5].nbytes),
                  "v4_breakdown": models[4].nbytes_breakdown()},
        "rays_per_s": rps,
        "v4_vs_v2_trace": rps["v4_trace"] / rps["v2_trace"],
        "v4_trace_vs_tracer": rps["v4_trace"] / rps["tracer"],
        "v2_trace_vs_tracer": rps["v2_trace"] / rps["tracer"],
        "v4_occluded_vs_trace": rps["v4_occluded"] / rps["v4_trace"],
        "v5_vs_v4_trace": rps["v5_trace"] / rps["v4_trace"],
        "v5_trace_vs_tracer": rps["v5_trace"] / rps["tracer"],
        "v5_hit_agreement_with_v4": v5_same_hit, "v5_max_t_difference_vs_v4": v5_t,
        "identical_geometry": identical, "all_times_s": times,
    }
    print(f"rays/s: v2 trace {rps['v2_trace'] / 1e3:.0f} k | v4 trace "
          f"{rps['v4_trace'] / 1e3:.0f} k | v4 occluded {rps['v4_occluded'] / 1e3:.0f} k | "
          f"v5 trace {rps['v5_trace'] / 1e3:.0f} k | "
          f"TriangleTracer (deform+refit+trace) {rps['tracer'] / 1e3:.0f} k; hits "
          f"{res['hit_fraction']:.3f} of the rays; v2 / v4 answers identical but the albedo: "
          f"{identical}", flush=True)
    print(f"v4_vs_v2_trace={res['v4_vs_v2_trace']:.3f}")
    print(f"v4_trace_vs_tracer={res['v4_trace_vs_tracer']:.3f}")
    print(f"v5_vs_v4_trace={res['v5_vs_v4_trace']:.3f} (hit agreement {v5_same_hit:.5f}, "
          f"max |t difference| {v5_t:.3g})")
    write_json(res, out_path)
    print(f"wrote {out_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
