"""A 17-material "robot part" (issue 10's multi-material row): material accuracy on held-out
poses, with the linearization alone beside it.

The part is procedural (trimesh primitives, one material and one flat colour each, placed
deterministically): base plate, 4 bolts, turntable, shoulder, upper arm, elbow, forearm,
wrist joint, wrist block, 2 fingers, 2 finger pads, a sensor dome — overlapping closed
solids, not a boolean union, as CAD exports often are.  Each ``--versions`` entry trains
``proposed`` of that preset version under ``--deformation`` (default skinning) at the
quickstart's recipe and budget (cosine decay, 35 % secondary rays, 2000 × 8192) and is
evaluated on ``--poses`` held-out poses × ``--rays`` rays against the exact deformed mesh
(:func:`nif_cl.evaluation.evaluate.evaluate`); prints the device and writes JSON.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import make_family, print_device, write_json  # noqa: E402
from nif_cl import runtime  # noqa: E402
from nif_cl.evaluation import evaluate as ev  # noqa: E402
from nif_cl.model.model import Model, preset  # noqa: E402
from nif_cl.training.dataset import DatasetConfig  # noqa: E402
from nif_cl.training.trainer import TrainConfig, train  # noqa: E402


def robot_part(max_edge=None):
    """The 17-part mesh (``nif_cl.Mesh``, 17 materials named after the parts).  ``max_edge``
    (part units; the part is 1.7 tall): every part subdivided until no edge is longer
    (``trimesh.Trimesh.subdivide_to_size``; ``None``: the primitives as built, 1100
    triangles)."""
    import trimesh

    from nif_cl.geometry.mesh import load_mesh

    parts = []

    def box(name, size, at):
        parts.append((name, trimesh.creation.box(extents=size,
                                                 transform=trimesh.transformations
                                                 .translation_matrix(at))))

    def cyl(name, r, h, at, axis="z"):
        m = trimesh.creation.cylinder(radius=r, height=h, sections=24)
        if axis == "x":
            m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
        elif axis == "y":
            m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        m.apply_translation(at)
        parts.append((name, m))

    box("base", (0.8, 0.8, 0.08), (0, 0, 0.04))
    for i, (x, y) in enumerate(((-0.3, -0.3), (0.3, -0.3), (-0.3, 0.3), (0.3, 0.3))):
        cyl(f"bolt{i}", 0.04, 0.06, (x, y, 0.09))
    cyl("turntable", 0.22, 0.10, (0, 0, 0.13))
    box("shoulder", (0.26, 0.26, 0.22), (0, 0, 0.29))
    box("upper_arm", (0.14, 0.14, 0.50), (0, 0, 0.64))
    cyl("elbow", 0.10, 0.22, (0, 0, 0.92), axis="x")
    box("forearm", (0.12, 0.12, 0.42), (0, 0, 1.15))
    cyl("wrist_joint", 0.08, 0.16, (0, 0, 1.38), axis="y")
    box("wrist", (0.20, 0.12, 0.10), (0, 0, 1.47))
    box("finger_l", (0.04, 0.08, 0.20), (-0.07, 0, 1.61))
    box("finger_r", (0.04, 0.08, 0.20), (0.07, 0, 1.61))
    box("pad_l", (0.02, 0.07, 0.08), (-0.04, 0, 1.66))
    box("pad_r", (0.02, 0.07, 0.08), (0.04, 0, 1.66))
    sph = trimesh.creation.icosphere(subdivisions=2, radius=0.06)
    sph.apply_translation((0.0, 0.10, 1.15))
    parts.append(("sensor", sph))
    assert len(parts) == 17
    rng = np.random.default_rng(17)
    scene = trimesh.Scene()
    for name, m in parts:
        if max_edge is not None:
            v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, float(max_edge),
                                                    max_iter=20)
            m = trimesh.Trimesh(v, f, process=False)
        rgb = rng.uniform(0.15, 0.95, 3)
        m.visual.vertex_colors = np.append(np.round(rgb * 255), 255).astype(np.uint8)
        scene.add_geometry(m, geom_name=name)
    return load_mesh(scene, name="robot_part")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--versions", default="6")
    ap.add_argument("--deformation", default="skinning")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=8192)
    ap.add_argument("--poses", type=int, default=6)
    ap.add_argument("--rays", type=int, default=4096)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--priority", action="append", default=[], metavar="TASK=P",
                    help="a task priority on top of the preset's (FieldConfig.with_task_priority), "
                         "e.g. material=3; repeatable; the row is named after it")
    ap.add_argument("--max-edge", type=float, default=None,
                    help="subdivide every part until no edge is longer (part units, 1.7 tall; "
                         "default: the 1100-triangle primitives)")
    ap.add_argument("--out", default=str(HERE / "results" / "multi_material.json"))
    args = ap.parse_args(argv)
    q = runtime.default_queue()
    dev, cpu = print_device(q)
    mesh = robot_part(args.max_edge)
    fam = make_family(args.deformation)
    print(f"robot part: {mesh.n_faces} triangles, {mesh.n_materials} materials", flush=True)
    out = {"settings": vars(args), "device": dev, "cpu": cpu, "n_faces": int(mesh.n_faces),
           "n_materials": int(mesh.n_materials), "rows": {}}
    keys = ("normal_deg", "distance_mae_voxels", "hit_accuracy", "false_miss_rate",
            "false_hit_rate", "material_accuracy")
    for v in [int(x) for x in args.versions.split(",") if x.strip()]:
        cfg = preset("proposed", version=v, resolution=32)
        tag = ""
        for item in args.priority:
            task, _, p = item.partition("=")
            cfg = dataclasses.replace(cfg, field=cfg.field.with_task_priority(task, float(p)))
            tag += f"+{task[:3]}{float(p):g}"
        model = Model(mesh, fam, cfg, queue=q, seed=args.seed)
        t0 = time.perf_counter()
        train(model, TrainConfig(steps=args.steps, batch_size=args.batch, seed=args.seed,
                                 lr_schedule="cosine", progress=False,
                                 dataset=DatasetConfig(outside_fraction=0.45,
                                                       secondary_fraction=0.35,
                                                       interior_fraction=0.2)))
        train_s = time.perf_counter() - t0
        res = ev.evaluate(model, poses=args.poses, n_rays=args.rays, seed=args.seed,
                          per_pose=False)
        row = {"vs_exact": {k: res["vs_exact"][k] for k in keys},
               "linearized_vs_exact": {k: res["linearized_vs_exact"][k] for k in keys},
               "model_bytes": int(model.nbytes), "train_s": train_s}
        out["rows"][f"version{v}{tag}"] = row
        e, lin = row["vs_exact"], row["linearized_vs_exact"]
        print(f"version {v}{tag}: " + ", ".join(f"{k} {e[k]:.4g}" for k in keys)
              + " | linearization alone: " + ", ".join(f"{k} {lin[k]:.4g}" for k in keys)
              + f" | {model.nbytes / 1e3:.0f} KB, train {train_s:.0f} s", flush=True)
        write_json(out, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
