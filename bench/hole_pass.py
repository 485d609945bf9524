"""The render's hole pass (``render(..., hole_threshold=...)``): what it removes and adds.

For each trained model (``--model path.nif --mesh name``, repeatable) and each of
``--poses`` held-out poses (seeded), the model is rendered at ``--size``² once without the
pass (``hole_threshold=None``), once per threshold of ``--thresholds`` (without the
depth-guided stage) and once per ``--depth-thresholds`` entry (the threshold passes at
``--depth-after``, then the depth-guided stage at that threshold: ``hole_depth_threshold``);
every image is compared with the exact deformed mesh's (:func:`render_reference`):

* isolated holes per million reference-hit pixels (``metrics.isolated_holes``: the
  issue's speckle metric), false-hit and false-miss pixels;
* the filled pixels: how many, how many of them the exact mesh misses (new false hits),
  and the distance / normal error of the others against the exact mesh;
* the render's wall time against the plain render of the same pose (both after a warm-up).

Prints the device and CPU and writes JSON (``--out``).  Models: the ``table_deformed``
cache (``out/bench_models/*.nif``) or any model file with the mesh it was trained on.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import (camera_for, print_device, with_hit_threshold, with_parity_rule,  # noqa: E402
                    write_json)
from nif_cl import data, runtime  # noqa: E402
from nif_cl.evaluation import evaluate as ev  # noqa: E402
from nif_cl.evaluation import metrics, render  # noqa: E402
from nif_cl.model.model import Model  # noqa: E402


def angles(a, b):
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1)))


def measure(model, cam, theta, ref, key):
    thr, dthr = key
    t0 = time.perf_counter()
    img = render.render(model, cam, theta, hole_threshold=thr, hole_depth_threshold=dthr)
    wall = time.perf_counter() - t0
    f = img.filled
    good = f & ref.hit
    R = model.resolution
    return img, {
        "isolated_holes": int(metrics.isolated_holes(img.hit, ref.hit).sum()),
        "false_hits": int((img.hit & ~ref.hit).sum()),
        "false_misses": int((~img.hit & ref.hit).sum()),
        "filled": int(f.sum()), "filled_false_hits": int((f & ~ref.hit).sum()),
        "filled_distance_voxels": (np.abs(img.t[good] - ref.t[good]) * R).tolist(),
        "filled_normal_deg": angles(img.normal[good], ref.normal[good]).tolist(),
        "wall_s": wall}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", action="append", required=True, help="a model file")
    ap.add_argument("--mesh", action="append", required=True,
                    help="the mesh each --model was trained on (a bundled name or a path)")
    ap.add_argument("--poses", type=int, default=4)
    ap.add_argument("--size", type=int, default=384)
    ap.add_argument("--thresholds", default="0.2,0.1,0.05,0.02",
                    help="hole thresholds, each without the depth-guided stage")
    ap.add_argument("--depth-thresholds", default="",
                    help="depth-guided stage thresholds (render's hole_depth_threshold), each "
                         "after the threshold passes at --depth-after")
    ap.add_argument("--depth-after", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--parity", action="store_true",
                    help="turn the run-parity rule on (table_deformed does for recipes v3+)")
    ap.add_argument("--hit-threshold", type=float, default=None,
                    help="the models' ModelConfig.hit_threshold (the first pass's decision; "
                         "0.3: preset version 7); default: as stored")
    ap.add_argument("--out", default=str(HERE / "results" / "hole_pass.json"))
    args = ap.parse_args(argv)
    if len(args.model) != len(args.mesh):
        raise SystemExit("give one --mesh per --model")
    thresholds = [float(x) for x in args.thresholds.split(",") if x.strip()]
    depth_thresholds = [float(x) for x in args.depth_thresholds.split(",") if x.strip()]
    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    q = runtime.default_queue()
    dev, cpu = print_device(q)
    results = {"settings": vars(args), "device": dev, "cpu": cpu, "models": []}
    for path, mesh in zip(args.model, args.mesh):
        model = Model.load(path, queue=q, mesh=data.load(mesh))
        if args.parity:
            with_parity_rule(model)
        if args.hit_threshold is not None:
            with_hit_threshold(model, args.hit_threshold)
        fam = model.deformation
        rest_mesh, _ = ev.prepare_mesh(model)
        poses, _ = ev.sample_poses(fam, args.poses, np.random.default_rng(args.seed),
                                   voxels=model.voxels)
        keys = [(None, None)] + [(k, None) for k in thresholds] + \
            [(args.depth_after, k) for k in depth_thresholds]
        acc = {k: {"isolated_holes": 0, "false_hits": 0, "false_misses": 0, "filled": 0,
                   "filled_false_hits": 0, "filled_distance_voxels": [],
                   "filled_normal_deg": [], "wall_s": 0.0} for k in keys}
        n_ref = 0
        for th in poses:
            cam = camera_for(model.voxels, fam, np.stack([th]), args.size)
            ref = render.render_reference(rest_mesh, fam, th, cam, queue=q)
            n_ref += int(ref.hit.sum())
            for k in thresholds + depth_thresholds + [args.depth_after]:   # warm-up: each
                model.occluded(*[a[:64] for a in cam.rays(rows=(0, 1))], th,   # engine built
                               hit_threshold=k)
            for k in keys:
                _, m = measure(model, cam, th, ref, k)
                for name, v in m.items():
                    acc[k][name] += v
        rows = {}
        for k in keys:
            a = acc[k]
            dist, ang = np.asarray(a.pop("filled_distance_voxels")), \
                np.asarray(a.pop("filled_normal_deg"))
            a.update(isolated_holes_per_million=1e6 * a["isolated_holes"] / max(n_ref, 1),
                     false_hits_per_million=1e6 * a["false_hits"] / max(n_ref, 1),
                     filled_distance_voxels_median=float(np.median(dist)) if dist.size
                     else None,
                     filled_normal_deg_median=float(np.median(ang)) if ang.size else None,
                     time_ratio_vs_plain=a["wall_s"] / acc[(None, None)]["wall_s"])
            name = "none" if k[0] is None else f"{k[0]:g}"
            rows[name if k[1] is None else f"{name}+depth{k[1]:g}"] = a
        entry = {"model": str(path), "mesh": mesh, "poses": np.asarray(poses).tolist(),
                 "n_ref_hit_pixels": n_ref, "thresholds": rows}
        results["models"].append(entry)
        print(f"\n{path} ({mesh}; {args.poses} poses x {args.size}^2, {n_ref} reference hit "
              "pixels)")
        print("| hole threshold | holes / M | false-hit px | false-miss px | filled | filled "
              "but exact misses | filled: distance median (vox) | filled: normal median ° | "
              "render time vs plain |")
        print("|---|---|---|---|---|---|---|---|---|")
        for k, a in rows.items():
            fmt = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
            print(f"| {k} | {a['isolated_holes_per_million']:.0f} | {a['false_hits']} | "
                  f"{a['false_misses']} | {a['filled']} | {a['filled_false_hits']} | "
                  f"{fmt(a['filled_distance_voxels_median'], '.3f')} | "
                  f"{fmt(a['filled_normal_deg_median'], '.1f')} | "
                  f"{a['time_ratio_vs_plain']:.2f} |", flush=True)
        write_json(results, out_path)
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
