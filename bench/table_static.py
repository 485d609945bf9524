"""The paper's Table 1 (§3.1): prediction error on a single static pose.

Three presets (``nif_cl.model.model.PRESETS``) on each scene (default: the bundled bunny, the
textured dragon and the four-material teapot), paper configuration (R = 32, L = 2, N0 = 64,
Fdim = 3, F = 3 for ``proposed``; F = 0 for the baselines):

* ``lsnif-static``: trained on the one static pose (the family's identity pose),
* ``deformed-baseline`` and ``proposed``: trained on the pose distribution of
  ``--family`` (default twist, its full ±360° box),

all evaluated on the SAME rays at the static pose (the identity: "no deformation is
applied"), ``--rays`` rays of the evaluation mix (80 % outside-in, 10 % from the surface,
10 % from inside; :func:`nif_cl.evaluation.evaluate.evaluate`).  Metrics (``nif_cl.evaluation.metrics``): distance
MAE in rest-cube units and voxels, normal error (degrees), hit accuracy, albedo L1, material
accuracy, against the exact mesh (``vs_exact``; at the identity pose the linearized ground
truth equals it up to float32, ``linearized_vs_exact`` is recorded).  Also a Figure-3-like
image per scene (``bench/results/triptychs/static_<scene>.png``: exact | the three
presets; rows normal, albedo, depth, material) and a bar chart
(``bench/results/table_static.png``).

Trained models are cached in ``out/bench_models`` (git-ignored; ``--no-cache`` retrains);
``table_deformed.py`` reuses the twist models of the same settings.

    python bench/table_static.py [--quick] [--scenes bunny,dragon,teapot] [--steps 1000]
                                 [--batch 8192] [--rays 16384] [--family twist] [--seed 0]
                                 [--no-cache] [--out bench/results/table_static.json]

Default size: 9 trainings of 1000 steps × 8192 (≈ 45–75 s each on 2 PoCL CPU cores) ≈ 9 min.
Why 1000 steps: ``proposed`` learns the hit/miss decision later than the baselines (on the
bunny under twist, held-out hit accuracy at step 250 / 500 / 750 / 1000: 0.53 (all-miss) /
0.86 / 0.97 / 0.98; the deformed baseline 0.97 at 250; ``bench/stability.py --sections
convergence``) and then overtakes them, so 600 steps would compare a half-trained
``proposed``; 1000 is what fits the 10-minute budget.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import (RESULTS, TABLE_METRICS, camera_for, depth_range, device_header,  # noqa: E402
                    grouped_bars, load_or_train, make_family, markdown_table, panels, pick,
                    quickstart_recipe, with_hit_threshold, with_parity_rule, write_columns,
                    write_json)

from nif_cl import data, runtime  # noqa: E402
from nif_cl.evaluation import evaluate as ev  # noqa: E402
from nif_cl.model.model import PRESETS  # noqa: E402
from nif_cl.model.config import (DEFAULT_ALBEDO_FIELD, HIT_THRESHOLD_V7,  # noqa: E402
                              NORMAL_PRIORITY_V6)
from nif_cl.evaluation.render import render, render_reference  # noqa: E402

FULL = dict(resolution=32, steps=1000, batch=8192, rays=16384, size=160,
            scenes="bunny,dragon,teapot")
QUICK = dict(resolution=16, steps=40, batch=2048, rays=2048, size=48, scenes="teapot")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="smoke test (< 60 s)")
    p.add_argument("--scenes", default=None)
    p.add_argument("--presets", default=",".join(PRESETS))
    p.add_argument("--family", default="twist",
                   help="pose distribution of the deformation-aware presets")
    p.add_argument("--resolution", type=int, default=None)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--rays", type=int, default=None, help="evaluation rays at the static pose")
    p.add_argument("--size", type=int, default=None, help="comparison image width=height")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-cache", action="store_true", help="retrain even if cached")
    p.add_argument("--recipe", choices=("v1", "v3", "v9", "v11"), default="v1",
                   help="v1 (default): the presets as always; v3: preset version 2 (segment "
                        "midpoints + the run-parity rule), the models of table_deformed "
                        "--recipe v3 (bench/results/table_static_v3.json, images in "
                        "triptychs_v3/); v9: table_deformed's v9 (preset version 6 for "
                        "proposed, version 2 for the baselines, cosine decay and 35 %% "
                        "secondary rays; use --steps 2000): "
                        "bench/results/table_static_v9.json, images in triptychs_v9/; v11: v9 "
                        "deciding proposed's windows at p(hit) > HIT_THRESHOLD_V7 (preset "
                        "version 7: v9's models, query time only)")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    cfg = dict(QUICK if a.quick else FULL)
    for k in ("scenes", "resolution", "steps", "batch", "rays", "size"):
        if getattr(a, k) is not None:
            cfg[k] = getattr(a, k)
    cfg["scenes"] = [s for s in str(cfg["scenes"]).split(",") if s]
    cfg["presets"] = [s for s in a.presets.split(",") if s]
    bad = sorted(set(cfg["presets"]) - set(PRESETS))
    if bad:
        p.error(f"unknown preset(s) {bad}; presets: {', '.join(PRESETS)}")
    cfg.update(family=a.family, seed=a.seed, cache=not a.no_cache, quick=a.quick,
               recipe=a.recipe)
    default_out = RESULTS / ("tmp/table_static_quick.json" if a.quick else
                             "table_static.json" if a.recipe in ("v1", "v3") else
                             f"table_static_{a.recipe}.json")
    cfg["out"] = Path(a.out) if a.out else default_out
    return cfg


def chart(rows, scenes, presets, path):
    return grouped_bars(rows, scenes, scenes, presets, lambda r, s: r["scene"] == s,
                        "Table 1: one static pose (vs exact mesh)", path)


def main(argv=None) -> int:
    cfg = parse_args(argv)
    t_all = time.perf_counter()
    q = runtime.default_queue()
    head = device_header(q)
    print(f"device: {head['device']}")
    R = int(cfg["resolution"])
    fam_name = cfg["family"]
    family = make_family(fam_name)
    static = family.identity_theta()
    if static is None:
        static = family.default_theta()
    static = np.asarray(static, np.float64)[None, :]
    settings = dict(resolution=R, steps=int(cfg["steps"]), batch=int(cfg["batch"]),
                    seed=int(cfg["seed"]))
    if cfg["recipe"] in ("v3", "v9", "v11"):
        settings["midpoints"] = True
    if cfg["recipe"] in ("v9", "v11"):   # exactly table_deformed.py's v9 settings (shared cache)
        settings.update(quickstart_recipe())
    tdir = cfg["out"].parent / ("triptychs" if cfg["recipe"] == "v1" else
                                f"triptychs_{cfg['recipe']}")
    rows, entries = [], []
    for scene in cfg["scenes"]:
        raw = data.load(scene)
        cols, labels, cam, ref_img = [], [], None, None
        for pname in cfg["presets"]:
            t0 = time.perf_counter()
            extra = {}
            if cfg["recipe"] in ("v9", "v11") and pname == "proposed":
                extra = dict(albedo_field=DEFAULT_ALBEDO_FIELD, table_dtype="float16",
                             prior=True, normal_priority=NORMAL_PRIORITY_V6)
            model, summ = load_or_train(raw, scene, fam_name, pname, queue=q,
                                        use_cache=cfg["cache"], **settings, **extra)
            if cfg["recipe"] in ("v3", "v9", "v11"):
                with_parity_rule(model)
            if cfg["recipe"] == "v11" and pname == "proposed":      # preset version 7
                with_hit_threshold(model, HIT_THRESHOLD_V7)
            res = ev.evaluate(model, poses=static, n_rays=int(cfg["rays"]),
                              seed=int(cfg["seed"]), per_pose=False)
            row = {"scene": scene, "preset": pname, **pick(res["vs_exact"])}
            rows.append(row)
            entries.append({"scene": scene, "preset": pname, "n_triangles": int(raw.n_faces),
                            "n_materials": int(raw.n_materials), "training": summ,
                            "vs_exact": res["vs_exact"], "vs_linearized": res["vs_linearized"],
                            "linearized_vs_exact": res["linearized_vs_exact"],
                            "rays_per_s": res["rays_per_s"], "wall_s":
                                time.perf_counter() - t0})
            print(f"{scene:>7} {pname:>17}: normal {row['normal_deg']:.2f} deg, distance "
                  f"{row['distance_mae']:.4f} ({row['distance_mae_voxels']:.3f} vox), hit "
                  f"{row['hit_accuracy']:.4f}, material {row['material_accuracy']:.3f}  "
                  f"[train {summ.get('train_wall_s', float('nan')):.1f} s"
                  f"{', cached' if summ.get('from_cache') else ''}]", flush=True)
            # Figure-3-like comparison at the static pose
            if cam is None:
                cam = camera_for(model.voxels, family, static, cfg["size"])
                rest, _ = ev.prepare_mesh(model)
                ref_img = render_reference(rest, family, static[0], cam, queue=q)
                cols.append(panels(ref_img, depth_range(ref_img)))
                labels.append("exact")
            cols.append(panels(render(model, cam, static[0]), depth_range(ref_img)))
            labels.append(pname)
        write_columns(tdir / f"static_{scene}.png", cols, labels)

    cols_md = ["scene", "preset"] + list(TABLE_METRICS)
    table = markdown_table(rows, cols_md)
    print()
    print(f"Table 1 (static pose = identity of {fam_name}; R={R}, {settings['steps']} steps x "
          f"{settings['batch']}; {cfg['rays']} rays; vs exact mesh; {head['device']})")
    print(table)
    png = chart(rows, cfg["scenes"], cfg["presets"], cfg["out"].with_suffix(".png"))
    js = {k: (v.to_dict() if hasattr(v, "to_dict") else v) for k, v in settings.items()}
    result = {"benchmark": "table_static", **head, "settings": {
                  **js, "recipe": cfg["recipe"], "family": fam_name, "static_pose": static[0].tolist(),
                  "rays": int(cfg["rays"]), "scenes": cfg["scenes"], "presets": cfg["presets"],
                  "ray_mix": list(ev.DEFAULT_RAY_MIX),
                  "paper_config": {"R": R, "L": 2, "N0": 64, "Fdim": 3,
                                   "F": {"proposed": 3, "baselines": 0}}},
              "table": rows, "entries": entries, "markdown": table,
              "chart": str(png), "wall_s": time.perf_counter() - t_all}
    write_json(result, cfg["out"])
    print(f"wrote {cfg['out']}, {png}, {tdir}/static_*.png ({result['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
