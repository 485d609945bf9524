"""Quickstart: train one deformation-aware NIF and check it on a pose it never saw.

    python examples/quickstart.py                 # 2.5-5 minutes on a 2-core CPU (PoCL)
    python examples/quickstart.py --quick         # seconds (tiny: R=16, 100 steps)

The bundled ``default`` scene (a column with rings and a sphere, four materials) under the
``twist`` family: trains the ``proposed`` preset (pose distribution, log distance,
uncertainty weighting, PE∘hash-grid encoding; the full run is preset version 6: it also
encodes each segment's midpoint, uses the run-parity hit rule, learns the albedo in a
separate small field, stores both fields' hash tables as float16, reads the rest mesh's
signed distance from a coarse grid as one more input (the distance prior) and weighs the
normal task twice, and it decays the learning rate by a cosine), then

* renders one held-out pose with the model beside the exact deformed mesh, with error
  maps (EXR + PNG files of both, and one overview PNG: rows normal / albedo / depth /
  material, columns model / exact / error),
* evaluates held-out poses against the linearized ground truth (the network's error) and
  the exact deformed mesh (the user's error) and prints both, with the query speed,
* saves the model (``model.nif``; try ``nif-cl info`` / ``nif-cl render`` on it) and the
  metrics (``metrics.json``), and prints the wall time of each stage.

``--out`` is a directory (default ``out/quickstart``), or a ``.png`` path: then that is the
overview image and the other files go beside it.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="out/quickstart",
                   help="output directory, or the overview .png (files go beside it)")
    p.add_argument("--quick", action="store_true", help="tiny run for tests (seconds)")
    p.add_argument("--scene", default="default")
    p.add_argument("--deformation", default="twist")
    p.add_argument("--resolution", type=int, default=None, help="default 32 (quick: 16)")
    p.add_argument("--steps", type=int, default=None,
                   help="training steps (default 2000, quick: 100)")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-poses", type=int, default=None, help="held-out poses (quick: 2)")
    p.add_argument("--eval-rays", type=int, default=None, help="rays per pose (quick: 1000)")
    p.add_argument("--size", type=int, default=None, help="image width=height (quick: 48)")
    p.add_argument("--preset-version", type=int, default=None, choices=(1, 2, 3, 4, 5, 6, 7),
                   help="the proposed preset's version (default 6, quick: 1); 3: version 2 "
                        "with the albedo task's priority raised; 4: version 2 with a separate "
                        "albedo field (1.49x the bytes); 5: version 4 with float16 hash "
                        "tables (0.78x the default model's bytes); 6: version 5 with the "
                        "distance prior and the normal task's priority 2")
    return p.parse_args(argv)


# Full-run settings, chosen so the whole script (training ~2.5 min, rest ~20 s) stays within
# 3 minutes on the 2-core development machine (PoCL CPU) at its usual speed; that shared
# machine's speed varies ~2x: on 2026-12-22 the version-6 run took 173 s and the version-5
# run 164 s in the same hour, another version-6 run 204 s, a version-5 run 300 s in an
# earlier session (README's figures).
FULL = dict(resolution=32, steps=2000, batch_size=8192, eval_poses=8, eval_rays=8192, size=256)
QUICK = dict(resolution=16, steps=100, batch_size=4096, eval_poses=2, eval_rays=1000, size=48)


def overview(pred, ref, voxel_size):
    """Rows normal / albedo / depth / material; columns model / exact / error."""
    from nif_cl.evaluation import images, render

    e = render.error_maps(pred, ref)
    lo = np.min(ref.t[ref.hit]) if ref.hit.any() else 0.0
    hi = np.max(ref.t[ref.hit]) if ref.hit.any() else 1.0
    pp, rp = pred.previews((lo, hi)), ref.previews((lo, hi))
    mism = np.zeros(pred.hit.shape + (3,))
    mism[pred.hit & ~ref.hit] = (1.0, 0.2, 0.2)   # false hit: red
    mism[~pred.hit & ref.hit] = (0.2, 0.5, 1.0)   # false miss: blue
    errs = {
        "normal": images.error_preview(e["normal_deg"], e["both"], 45.0),
        "albedo": images.error_preview(e["albedo"], e["both"], 0.5),
        "depth": images.error_preview(e["distance"], e["both"], 2 * voxel_size),
        "material": mism,
    }
    pad = np.ones(pred.hit.shape[:1] + (2, 3))
    rows = []
    for k in ("normal", "albedo", "depth", "material"):
        rows.append(np.concatenate([pp[k], pad, rp[k], pad, errs[k]], axis=1))
        rows.append(np.ones((2, rows[-1].shape[1], 3)))
    return np.concatenate(rows[:-1], axis=0)


def main(argv=None) -> int:
    args = parse_args(argv)
    cfg = dict(QUICK if args.quick else FULL)
    for k in ("resolution", "steps", "batch_size", "eval_poses", "eval_rays", "size"):
        if getattr(args, k) is not None:
            cfg[k] = getattr(args, k)
    out = Path(args.out)
    if out.suffix.lower() == ".png":
        out_dir, png = out.parent, out
    else:
        out_dir, png = out, out / "quickstart.png"
    out_dir.mkdir(parents=True, exist_ok=True)

    from nif_cl import data, runtime
    from nif_cl.evaluation import evaluate as ev, images, render
    from nif_cl.evaluation.camera import Camera
    from nif_cl.cli import make_deformation, metrics_table
    from nif_cl.model.model import Model, preset
    from nif_cl.training.dataset import DatasetConfig
    from nif_cl.training.trainer import TrainConfig, train

    t_all = time.perf_counter()
    q = runtime.default_queue()
    print(f"device: {runtime.device_name(q)}")
    R = int(cfg["resolution"])
    deformation = make_deformation(args.deformation)
    mesh = data.load(args.scene)
    t0 = time.perf_counter()
    # full run: preset version 6 encodes each segment's midpoint too (FieldConfig.midpoints,
    # the best input of bench/ablation_accuracy.py: normal error 5.3 -> 4.4 deg, distance
    # 0.13 -> 0.10 voxel, false misses 0.71 -> 0.57 % against the exact mesh), decides runs
    # between exterior and interior cells by parity (ModelConfig.parity_rule), learns the
    # albedo in a separate field (ModelConfig.albedo_field: albedo PSNR 14 -> 25 dB, the
    # checkers learned, the geometry unchanged) and queries float16 hash tables
    # (EncodingConfig.table_dtype: 2455 -> 1276 KB, the same metrics to 3 digits); version 6
    # adds the distance prior (FieldConfig.prior_resolution: the rest mesh's signed distance
    # on a 33^3 grid as an input, +144 KB) and weighs the normal task twice: on the paper's
    # three meshes normal error 5.1-6.1 -> 3.6-5.0 deg, distance 0.11-0.15 -> 0.08-0.15 voxel;
    # version 7 decides a window at p(hit) > 0.3 (ModelConfig.hit_threshold, query time only:
    # the threshold of best hit accuracy on validation poses; false misses about a third fewer)
    version = args.preset_version if args.preset_version is not None else \
        (1 if args.quick else 7)
    mcfg = preset("proposed", version=version, resolution=R)
    model = Model(mesh, deformation, mcfg, queue=q, seed=args.seed)
    t_build = time.perf_counter() - t0
    print(f"scene {args.scene!r}: {mesh.n_faces} triangles -> {model.voxels.n_occupied} voxels "
          f"at R={R}; {deformation.name} over "
          + ", ".join(f"{p.name} in [{p.low:.3g}, {p.high:.3g}]" for p in deformation.parameters)
          + f"; model {model.nbytes / 1024:.1f} KiB ({t_build:.1f} s)")

    t0 = time.perf_counter()
    # full run: a cosine learning-rate decay over the run and more secondary
    # (surface-leaving) rays, the best row of bench/ablation_accuracy.py at this budget
    # (normal error 7.4 -> 5.3 deg, distance 0.17 -> 0.13 voxels, hit accuracy 0.993 ->
    # 0.995 against the exact mesh); --quick's 100 steps are too few for either (the
    # network has not yet learned to say "hit"), so it keeps the defaults
    tkw = {} if args.quick else dict(lr_schedule="cosine", dataset=DatasetConfig(
        outside_fraction=0.45, secondary_fraction=0.35, interior_fraction=0.2))
    report = train(model, TrainConfig(steps=int(cfg["steps"]), batch_size=int(cfg["batch_size"]),
                                      seed=args.seed, progress=not args.quick, **tkw))
    t_train = time.perf_counter() - t0
    sps = getattr(report, "samples_per_s", float("nan"))
    print(f"trained {cfg['steps']} steps x {cfg['batch_size']} in {t_train:.1f} s "
          f"({sps:.3g} samples/s)")
    model.save(str(out_dir / "model.nif"))

    # one held-out pose, rendered beside the exact deformed mesh
    t0 = time.perf_counter()
    poses, _ = ev.sample_poses(deformation, 1, args.seed + 1, voxels=model.voxels)
    theta = poses[0]
    X = deformation.forward(ev._rest_corners(model.voxels), theta)
    cam = Camera.orbit(X.min(0), X.max(0), azimuth_deg=-60, elevation_deg=20,
                       width=int(cfg["size"]), height=int(cfg["size"]))
    pred = render.render(model, cam, theta)
    rest_mesh, _ = ev.prepare_mesh(model)
    ref = render.render_reference(rest_mesh, deformation, theta, cam, queue=q)
    files = render.write_comparison(pred, ref, out_dir, "heldout", 1.0 / R)
    images.write_png(png, overview(pred, ref, 1.0 / R))
    t_render = time.perf_counter() - t0
    print(f"held-out pose {np.round(theta, 4).tolist()}: rendered {cam.width}x{cam.height} "
          f"model + exact + error maps in {t_render:.1f} s ({len(files)} files)")

    # held-out metrics, both references
    t0 = time.perf_counter()
    res = ev.evaluate(model, poses=int(cfg["eval_poses"]), n_rays=int(cfg["eval_rays"]),
                      seed=args.seed)
    t_eval = time.perf_counter() - t0
    ev.write_json(dict(res, train_wall_s=t_train, train_samples_per_s=sps),
                  out_dir / "metrics.json")
    print(f"held-out metrics: mean over {res['n_poses']} poses x {res['n_rays_per_pose']} rays "
          f"({t_eval:.1f} s)")
    print(metrics_table(res))
    print(f"query speed: {res['rays_per_s']:.4g} rays/s (traversal + encoding + MLP)")
    wall = time.perf_counter() - t_all
    print(f"wall time: {wall:.1f} s (build {t_build:.1f}, train {t_train:.1f}, "
          f"render {t_render:.1f}, eval {t_eval:.1f})")
    print(f"wrote {png} and {out_dir / 'model.nif'}, {out_dir / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
