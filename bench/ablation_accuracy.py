"""Accuracy ablation (issue 10): one row per change, same seeds, same held-out poses.

    python bench/ablation_accuracy.py                       # every row, quickstart budget
    python bench/ablation_accuracy.py --rows baseline,cosine --steps 600   # a subset

Each row trains the ``proposed`` preset on one scene and deformation (default: the bundled
``default`` scene under ``twist``, R = 32, 2000 steps x 8192 rays, the quickstart budget)
with one change, then measures it against the exact deformed mesh on held-out poses
(``evaluate.sample_poses`` / ``sample_rays`` with the evaluation seed, so every row sees the
same poses and rays):

* per ray: normal error mean and p95 (degrees), distance MAE (voxels), hit accuracy, false
  miss / false hit rates, albedo PSNR, material accuracy (``metrics.compare``), and the same
  figures of the linearized ground truth alone (what the network is trained towards);
* per image: a ``--image`` square render of one held-out pose against the exact mesh:
  isolated holes per million hit pixels and the normal error p95
  (``metrics.image_metrics``) of the plain render (``hole_threshold=None``), and the
  isolated holes and false-hit pixels of the same render with the hole pass
  (``render(..., hole_threshold=DEFAULT_HOLE_THRESHOLD)``);
* model bytes, query rays/s on the evaluation rays, training wall time.

Writes ``bench/results/ablation_accuracy.json`` (``--out``) and prints a markdown table.
Rows (``--rows``):

* ``baseline``: the preset as it is;
* ``cosine``: cosine learning-rate decay to 0 over the run (``OptimizerConfig.schedule``);
* ``K2``: windows of 2 segments (``segments_per_query=2``);
* ``grazing``: more secondary rays in training (``secondary_fraction`` 0.2 -> 0.35, outside-in
  0.6 -> 0.45);
* ``cosine+K2``, ``cosine+grazing``: combinations;
* ``L4T15``: 4 hash levels (N0 64, scale 2) with 2^15 entries each (the same table bytes as
  the default 2 levels x 2^16), for the texture detail of the default scene;
* ``lr2x``: twice the learning rate (with ``cosine``: ``cosine+lr2x``);
* ``tangent``, ``tangent50``: 30 % / 50 % of the outside-in training rays made grazing
  (``DatasetConfig.grazing_fraction``: through a surface point within 10° of its tangent
  plane), after ``bench/diagnose_accuracy.py`` found most false misses on such rays;
* ``inside``: half the interior training rays start just inside the surface
  (``DatasetConfig.inside_fraction``; interior rays are ~4x more often false misses).
* ``hard``, ``hard25``: 10 % / 25 % of each batch drawn from a buffer of hard examples
  (``TrainConfig.hard_fraction``: the top 5 % of every pool by hit and normal error under
  the network of the moment);
* ``ema``: the parameters replaced at the end by their moving average
  (``TrainConfig.ema_decay`` 0.99).
* ``mid``: the encoding also sees each segment's midpoint (``FieldConfig.midpoints``: 3
  points per window instead of 2, n_in 127 instead of 85).
* ``alb2``, ``alb3``, ``alb4``: the albedo task's priority in the uncertainty weighting
  (``LossConfig.task_priorities[3]``) 2, 3, 4 instead of 1: at the learned ``s_i`` its
  weight is ``p / (2 L)``, and with ``p = 1`` the checker texture is not learned.
* ``afield``: a separate albedo field (``ModelConfig.albedo_field`` =
  ``DEFAULT_ALBEDO_FIELD``, preset version 4's; with ``cosine`` its learning rate decays
  too): the main field is the row without it, bit for bit, and the albedo comes from the
  second field.
* ``f16``: float16 hash tables (``EncodingConfig.table_dtype``; in both fields with
  ``afield``, preset version 5): trained exactly as the row without it, queried with the
  tables rounded to float16; half the table bytes.
* ``T15``: the main field's tables at 2^15 entries instead of 2^16 (with ``afield``: about
  the default model's bytes in all).
* ``Fd4``: the main field's hash grid with 4 features per entry instead of 3 (with
  ``afield+f16``: 1549 KB, under the default's 1645 KB).
* ``prior``: the distance prior (``FieldConfig.prior_resolution = R``): the rest mesh's
  clamped signed distance on a dense ``(R+1)^3`` grid, read at each encoded point as one
  more input column (``nif_cl.nn.prior``).
* ``occ2``, ``occ1.5``, ...: the occlusion task's priority in the uncertainty weighting
  (``LossConfig.task_priorities[0]``) instead of 1; ``nrm2``, ...: the normal task's
  (``task_priorities[2]``).

``--thresholds 0.5,0.4,...``: each trained model is also measured with those hit-decision
thresholds (``ModelConfig.hit_threshold``; the references are computed once), reported as
``<row>@<threshold>``.  ``--save DIR`` keeps each trained model (``DIR/<row>.nif``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from common import camera_for, make_family, print_device, write_json  # noqa: E402
from nif_cl import data, runtime  # noqa: E402
from nif_cl.evaluation import metrics  # noqa: E402
from nif_cl.evaluation import evaluate as ev  # noqa: E402
from nif_cl.evaluation import render  # noqa: E402
from nif_cl.model.config import DEFAULT_ALBEDO_FIELD, half_tables  # noqa: E402
from nif_cl.model.model import Model, preset  # noqa: E402
from nif_cl.rt.ground_truth import GroundTruth  # noqa: E402
from nif_cl.rt.trace import trace_reference  # noqa: E402
from nif_cl.rt.traverse import Traverser  # noqa: E402
from nif_cl.training.dataset import DatasetConfig  # noqa: E402
from nif_cl.training.trainer import TrainConfig, train  # noqa: E402

ROWS = ("baseline", "cosine", "K2", "grazing", "cosine+K2")
EXTRA_ROWS = ("cosine+grazing", "L4T15", "cosine+L4T15", "lr2x", "cosine+lr2x",
              "cosine+tangent", "cosine+tangent50", "cosine+grazing+inside",
              "cosine+grazing+hard", "cosine+grazing+hard25", "cosine+grazing+ema", "ema",
              "cosine+grazing+mid", "cosine+mid", "cosine+grazing+mid+alb2",
              "cosine+grazing+mid+alb3", "cosine+grazing+mid+alb4",
              "cosine+grazing+mid+afield", "cosine+grazing+mid+afield+T15",
              "cosine+grazing+mid+afield+f16", "cosine+grazing+mid+f16",
              "cosine+grazing+mid+afield+f16+Fd4", "cosine+grazing+mid+afield+f16+occ2",
              "cosine+grazing+mid+afield+f16+prior", "cosine+grazing+mid+afield+f16+prior+nrm2",
              "cosine+grazing+mid+afield+f16+prior+nrm2+occ2")
GOALS = {"normal_deg": 6.0, "normal_deg_p95": 15.0, "distance_mae_voxels": 0.15,
         "hit_accuracy": 0.995, "false_miss_rate": 0.003, "isolated_holes_per_million": 20.0}


def row_configs(name, resolution, steps):
    """``(ModelConfig, DatasetConfig, TrainConfig keywords)`` of a row."""
    cfg = preset("proposed", resolution=resolution)
    ds = DatasetConfig()
    tk = {}
    parts = name.split("+")
    for part in parts:
        if part == "baseline":
            continue
        if part == "cosine":
            opt = dataclasses.replace(cfg.field.optimizer, schedule="cosine", total_steps=steps)
            cfg = dataclasses.replace(cfg, field=dataclasses.replace(cfg.field, optimizer=opt))
        elif part == "K2":
            cfg = dataclasses.replace(cfg, segments_per_query=2)
        elif part == "grazing":
            ds = dataclasses.replace(ds, outside_fraction=0.45, secondary_fraction=0.35)
        elif part in ("tangent", "tangent50"):
            ds = dataclasses.replace(ds, grazing_fraction=0.3 if part == "tangent" else 0.5)
        elif part == "inside":
            ds = dataclasses.replace(ds, inside_fraction=0.5)
        elif part in ("hard", "hard25"):
            tk["hard_fraction"] = 0.1 if part == "hard" else 0.25
        elif part == "ema":
            tk["ema_decay"] = 0.99
        elif part == "mid":
            cfg = dataclasses.replace(cfg, field=cfg.field.with_midpoints())
        elif part.startswith("alb") and part[3:].replace(".", "", 1).isdigit():
            # albedo task priority (LossConfig.task_priorities), e.g. alb4
            cfg = dataclasses.replace(cfg, field=cfg.field.with_albedo_priority(
                float(part[3:])))
        elif part == "afield":
            af = DEFAULT_ALBEDO_FIELD
            if "cosine" in parts:
                af = dataclasses.replace(af, optimizer=dataclasses.replace(
                    af.optimizer, schedule="cosine", total_steps=steps))
            cfg = dataclasses.replace(cfg, albedo_field=af)
        elif part == "f16":
            cfg = half_tables(cfg)
        elif part == "Fd4":
            enc = dataclasses.replace(cfg.field.encoding, n_features_per_level=4)
            cfg = dataclasses.replace(cfg, field=dataclasses.replace(cfg.field, encoding=enc))
        elif part[:3] in ("occ", "nrm") and part[3:].replace(".", "", 1).isdigit():
            task = "occlusion" if part.startswith("occ") else "normal"
            cfg = dataclasses.replace(cfg, field=cfg.field.with_task_priority(
                task, float(part[3:])))
        elif part == "prior":
            cfg = dataclasses.replace(cfg, field=dataclasses.replace(
                cfg.field, prior_resolution=resolution))
        elif part == "T15":
            enc = dataclasses.replace(cfg.field.encoding, log2_hashmap_size=15)
            cfg = dataclasses.replace(cfg, field=dataclasses.replace(cfg.field, encoding=enc))
        elif part == "L4T15":
            enc = dataclasses.replace(cfg.field.encoding, n_levels=4, log2_hashmap_size=15)
            cfg = dataclasses.replace(cfg, field=dataclasses.replace(cfg.field, encoding=enc))
        elif part == "lr2x":
            opt = cfg.field.optimizer
            opt = dataclasses.replace(opt, learning_rate=2 * opt.learning_rate)
            cfg = dataclasses.replace(cfg, field=dataclasses.replace(cfg.field, optimizer=opt))
        else:
            raise ValueError(f"unknown row part {part!r}; rows: {', '.join(ROWS + EXTRA_ROWS)}")
    return cfg, ds, tk


def p95(parts):
    a = np.concatenate(parts)
    return float(np.percentile(a, 95)) if a.size else float("nan")


def angles(a, b):
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-300)
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-300)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), (a * b).sum(1)))


def references(model, rest, poses, rays, image_size, q):
    """The exact and linearized answers of every evaluation ray, and the exact image."""
    vox = model.voxels
    trav = Traverser(vox, q)
    gt = GroundTruth(vox, rest, q)
    refs = []
    for th, (o, d, _) in zip(poses, rays):
        ex = trace_reference(rest, model.deformation, th, o, d, queue=q)
        trav.set_pose(model.deformation, th)
        refs.append((ex, ev.linearized_reference(trav, gt, o, d)))
    cam = camera_for(vox, model.deformation, poses[:1], image_size)
    img_ref = render.render_reference(rest, model.deformation, poses[0], cam, queue=q)
    return refs, cam, img_ref


KEYS = ("normal_deg", "distance_mae_voxels", "hit_accuracy", "false_miss_rate",
        "false_hit_rate", "albedo_psnr", "material_accuracy", "wrong_surface_rate")


def measure(model, poses, rays, refs, cam, img_ref):
    R = model.resolution
    rows, ang_pred, ang_lin, t_query = [], [], [], 0.0
    model.trace(rays[0][0][:256], rays[0][1][:256], poses[0])    # warm-up: kernel builds
    for th, (o, d, _), (ex, lin) in zip(poses, rays, refs):
        t0 = time.perf_counter()
        pred = model.trace(o, d, th)
        t_query += time.perf_counter() - t0
        both = pred["hit"] & ex["hit"]
        ang_pred.append(angles(pred["normal"][both], ex["normal"][both]))
        lb = lin["hit"] & ex["hit"]
        ang_lin.append(angles(lin["normal"][lb], ex["normal"][lb]))
        rows.append((metrics.compare(pred, ex, R), metrics.compare(lin, ex, R)))
    out = {k: float(np.mean([r[0][k] for r in rows])) for k in KEYS}
    out["normal_deg_p95"] = p95(ang_pred)
    lin = {k: float(np.mean([r[1][k] for r in rows])) for k in KEYS}
    lin["normal_deg_p95"] = p95(ang_lin)
    out["query_rays_per_s"] = sum(len(r[0]) for r in rays) / t_query
    img = render.render(model, cam, poses[0], hole_threshold=None)
    im = render.image_metrics(img, img_ref, 1.0 / R)
    out.update({f"image_{k}": v for k, v in im.items()})
    out["isolated_holes_per_million"] = im["isolated_holes_per_million"]
    # the same image with the render's hole pass (its default threshold)
    img = render.render(model, cam, poses[0], hole_threshold=render.DEFAULT_HOLE_THRESHOLD)
    im = render.image_metrics(img, img_ref, 1.0 / R)
    out["isolated_holes_per_million_hole_pass"] = im["isolated_holes_per_million"]
    out["image_false_hit_pixels_hole_pass"] = int((img.hit & ~img_ref.hit).sum())
    out["image_filled_pixels"] = int(img.filled.sum())
    return out, lin


def report(name, m, lin):
    print(f"{name:>16}: normal {m['normal_deg']:.2f} (p95 {m['normal_deg_p95']:.1f}) deg, "
          f"distance {m['distance_mae_voxels']:.3f} vox, hit {m['hit_accuracy']:.4f}, false "
          f"miss {m['false_miss_rate']:.4f}, false hit {m['false_hit_rate']:.4f}, holes/M "
          f"{m['isolated_holes_per_million']:.0f} (hole pass "
          f"{m.get('isolated_holes_per_million_hole_pass', float('nan')):.0f}), albedo PSNR {m['albedo_psnr']:.1f}, "
          f"material {m['material_accuracy']:.3f}, {m['model_bytes'] / 1e3:.0f} KB, "
          f"{m['query_rays_per_s'] / 1e3:.0f} k rays/s, train {m['train_s']:.0f} s | "
          f"linearized: normal {lin['normal_deg']:.2f}, hit {lin['hit_accuracy']:.4f}",
          flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", default=",".join(ROWS))
    ap.add_argument("--scene", default="default")
    ap.add_argument("--deformation", default="twist")
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=8192)
    ap.add_argument("--poses", type=int, default=8)
    ap.add_argument("--rays", type=int, default=8192)
    ap.add_argument("--image", type=int, default=384)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--thresholds", default="0.5",
                    help="hit-decision thresholds to measure each trained model at")
    ap.add_argument("--save", default=None, help="directory to keep the trained models in")
    ap.add_argument("--out", default=str(HERE / "results" / "ablation_accuracy.json"))
    args = ap.parse_args(argv)
    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if not (out_path.parent.is_dir() and (not out_path.exists() or out_path.is_file())):
        raise SystemExit(f"cannot write {out_path}")
    q = runtime.default_queue()
    dev, cpu = print_device(q)
    raw = data.load(args.scene)
    fam = make_family(args.deformation)
    results = {"settings": vars(args), "device": dev, "cpu": cpu, "goals": GOALS, "rows": {}}
    if out_path.exists():
        try:
            old = json.loads(out_path.read_text())
            if old.get("settings", {}).get("steps") == args.steps:
                results["rows"] = old.get("rows", {})
        except (OSError, ValueError):
            pass
    for name in [r.strip() for r in args.rows.split(",") if r.strip()]:
        cfg, ds, tk = row_configs(name, args.resolution, args.steps)
        model = Model(raw, fam, cfg, queue=q, seed=args.seed)
        t0 = time.perf_counter()
        train(model, TrainConfig(steps=args.steps, batch_size=args.batch, seed=args.seed,
                                 dataset=ds, progress=False, **tk))
        train_s = time.perf_counter() - t0
        rest = model.mesh
        rng = np.random.default_rng(args.seed + 1000)
        poses, _ = ev.sample_poses(fam, args.poses, rng, voxels=model.voxels)
        rays = [ev.sample_rays(rest, fam, th, model.voxels, args.rays, rng) for th in poses]
        refs, cam, img_ref = references(model, rest, poses, rays, args.image, q)
        if args.save:
            Path(args.save).mkdir(parents=True, exist_ok=True)
            model.save(Path(args.save) / f"{name}.nif")
        base_cfg = model.config
        for thr in [float(x) for x in args.thresholds.split(",") if x.strip()]:
            model.config = dataclasses.replace(base_cfg, hit_threshold=thr)
            m, lin = measure(model, poses, rays, refs, cam, img_ref)
            m.update(train_s=train_s, model_bytes=int(model.nbytes), hit_threshold=thr)
            key = name if thr == 0.5 else f"{name}@{thr:g}"
            results["rows"][key] = {"model": m, "linearized_alone": lin}
            report(key, m, lin)
        model.config = base_cfg
        write_json(results, out_path)
    cols = ("normal_deg", "normal_deg_p95", "distance_mae_voxels", "hit_accuracy",
            "false_miss_rate", "isolated_holes_per_million", "albedo_psnr", "model_bytes",
            "query_rays_per_s")
    print("\n| row | " + " | ".join(cols) + " |\n|" + "---|" * (len(cols) + 1))
    for name, r in results["rows"].items():
        print(f"| {name} | " + " | ".join(f"{r['model'][c]:.4g}" for c in cols) + " |")
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
