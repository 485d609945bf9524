"""The run-parity rule on and off, on the same trained models, poses and rays (issue 10).

    python bench/parity_rule.py --model out/ablation/cosine+grazing+mid.nif --scene default \\
        --model out/bench_models/bunny_twist_proposed_<hash>.nif --scene bunny --poses 8,4

``ModelConfig.parity_rule`` (docs/design.md §13) is a query-time rule, so each trained model
is measured twice with ``bench/ablation_accuracy.py``'s ``measure`` (held-out poses and
rays from the evaluation seed, against the exact deformed mesh, plus a 384² render for
isolated holes and wrong-surface pixels): once without the rule and once with it.  Writes
``bench/results/parity_rule_measure.json`` (``--out``).  The models of the committed run:
the ``cosine+grazing+mid`` row of the ablation (default scene, twist) and the
``table_deformed --recipe v3`` bunny/twist ``proposed`` model (1000 steps, midpoints).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import ablation_accuracy as A  # noqa: E402
from common import cpu_info, write_json  # noqa: E402
from nif_cl import data, runtime  # noqa: E402
from nif_cl.evaluation import evaluate as ev  # noqa: E402
from nif_cl.model.model import Model  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", action="append", required=True)
    ap.add_argument("--scene", action="append", required=True)
    ap.add_argument("--poses", default="8", help="held-out poses per model (comma list)")
    ap.add_argument("--rays", type=int, default=8192)
    ap.add_argument("--image", type=int, default=384)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(HERE / "results" / "parity_rule_measure.json"))
    args = ap.parse_args(argv)
    if len(args.model) != len(args.scene):
        raise SystemExit("give one --scene per --model")
    poses_n = [int(x) for x in args.poses.split(",")]
    poses_n += [poses_n[-1]] * (len(args.model) - len(poses_n))
    q = runtime.default_queue()
    res = {"device": runtime.device_name(q), "cpu": cpu_info(), "rows": {}}
    print(f"device: {res['device']}", flush=True)
    for path, scene, npose in zip(args.model, args.scene, poses_n):
        model = Model.load(path, queue=q, mesh=data.load(scene))
        fam = model.deformation
        rng = np.random.default_rng(args.seed + 1000)
        poses, _ = ev.sample_poses(fam, npose, rng, voxels=model.voxels)
        rays = [ev.sample_rays(model.mesh, fam, th, model.voxels, args.rays, rng)
                for th in poses]
        refs, cam, img_ref = A.references(model, model.mesh, poses, rays, args.image, q)
        base = model.config
        for par in (False, True):
            model.config = dataclasses.replace(base, parity_rule=par)
            m, lin = A.measure(model, poses, rays, refs, cam, img_ref)
            key = f"{scene}:{Path(path).stem} parity={par}"
            res["rows"][key] = {"model": m, "linearized_alone": lin}
            print(f"{key}: normal {m['normal_deg']:.2f} deg, distance "
                  f"{m['distance_mae_voxels']:.3f} vox, hit {m['hit_accuracy']:.4f}, false miss "
                  f"{m['false_miss_rate']:.4f}, wrong surface {m['wrong_surface_rate']:.4f}, "
                  f"holes/M {m['isolated_holes_per_million']:.0f}, wrong-surface pixels/M "
                  f"{m['image_wrong_surface_per_million']:.0f}", flush=True)
        model.config = base
    write_json(res, Path(args.out))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
