"""The paper's §3.2: the three presets under deformation, on held-out poses.

For each case ``family:scene`` (default ``twist:bunny,bend:dragon,skinning:teapot``: every
bundled real mesh, every family the issue names) the three presets are trained on the same
pose distribution (the family's full parameter box; ``lsnif-static`` on its one rest pose,
as in the paper) in the paper configuration (R = 32, L = 2, N0 = 64, Fdim = 3, F = 3 for
``proposed``) and evaluated with :func:`nif_cl.evaluation.evaluate.evaluate` on the SAME held-out
poses and rays (``--poses`` poses drawn from the evaluation seed stream, never trained on;
``--rays`` rays each), against the exact deformed mesh (``vs_exact``, the user's error) and
the linearized ground truth (``vs_linearized``, the network's error); the linearization gap
alone (``linearized_vs_exact``) is recorded too.

Render triptychs like the paper's Figures 1 and 4, at the held-out pose of largest
magnitude (``bench/results/triptychs/``):

* ``<scene>_<family>_<preset>.png``: rest | exact deformed reference | prediction, rows
  normal, albedo, depth (shared range), material;
* ``<scene>_<family>.png``: rest | exact | the three presets side by side.

Also ``bench/results/table_deformed.png`` (bar chart) and the JSON
(``bench/results/table_deformed.json``; other recipes than v1:
``table_deformed_<recipe>.json`` / ``.png``).  Models are cached in ``out/bench_models``
(``table_static.py``'s twist models are reused when the settings match; ``stability.py``'s
magnitude sweep reuses these).

    python bench/table_deformed.py [--quick] [--cases twist:bunny,bend:dragon,skinning:teapot]
                                   [--steps 1000] [--batch 8192] [--poses 6] [--rays 4096]
                                   [--size 160] [--seed 0] [--no-cache] [--out PATH]

Default size: 9 trainings of 1000 steps × 8192 (≈ 45–75 s each on 2 PoCL CPU cores; the
bunny/twist ones are shared with ``table_static.py``) ≈ 7 min after ``table_static.py``.
(1000 steps: see ``table_static.py``.)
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
from nif_cl.model.config import (ALBEDO_FLOOR_V3, ALBEDO_PRIORITY_V3,  # noqa: E402
                              DEFAULT_ALBEDO_FIELD, HIT_THRESHOLD_V7)
from nif_cl.model.model import PRESETS  # noqa: E402
from nif_cl.evaluation.render import (DEFAULT_HOLE_DEPTH_THRESHOLD,  # noqa: E402
                                      DEFAULT_HOLE_THRESHOLD, render, render_reference)

FULL = dict(resolution=32, steps=1000, batch=8192, poses=6, rays=4096, size=160,
            cases="twist:bunny,bend:dragon,skinning:teapot")
QUICK = dict(resolution=16, steps=40, batch=2048, poses=2, rays=1024, size=48,
             cases="twist:teapot")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="smoke test (< 60 s)")
    p.add_argument("--cases", default=None, help="comma list of family:scene")
    p.add_argument("--presets", default=",".join(PRESETS))
    p.add_argument("--resolution", type=int, default=None)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--poses", type=int, default=None, help="held-out poses per case")
    p.add_argument("--rays", type=int, default=None, help="rays per held-out pose")
    p.add_argument("--size", type=int, default=None, help="triptych tile width=height")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--recipe", choices=("v1", "v2", "v3", "v4", "v5", "v6", "v7", "v8", "v9",
                                                 "v10", "v11"),
                   default="v1",
                   help="training recipe for every preset: v1 (default) the constant rate and "
                        "default ray mix of the earlier tables; v2 a cosine learning-rate decay "
                        "over the run and 35 %% secondary rays (from "
                        "bench/ablation_accuracy.py; measured: not better here at 1000 steps, "
                        "bench/results/table_deformed_v2.json); v3 v1 with segment midpoints "
                        "as inputs (FieldConfig.midpoints) and the run-parity rule "
                        "(ModelConfig.parity_rule), i.e. preset version 2 "
                        "(bench/results/table_deformed_v3.json); v4 v2's training (cosine + "
                        "mix) with preset version 2, for --steps 2000, the quickstart's "
                        "recipe and budget (bench/results/table_deformed_v4.json); v5 v4 "
                        "with preset version 3 (the albedo task's priority raised; the "
                        "baselines' fixed weights do not read it, so their models are v4's: "
                        "the same cache entries); v6 v4 with preset version 4 for proposed "
                        "(a separate albedo field, DEFAULT_ALBEDO_FIELD; its main field is "
                        "v4's; the baselines are v4's); v7 v6 with float16 hash tables for "
                        "proposed (preset version 5: v6's training, the cached v6 models "
                        "converted with Model.with_table_dtype); v8 v7 with the distance prior "
                        "for proposed (FieldConfig.prior_resolution = R); v9 v8 with the normal "
                        "task's priority 2 for proposed (preset version 6); v10 v9 with the "
                        "occlusion task's priority 2 for proposed; v11 v9 deciding proposed's windows at "
                        "p(hit) > HIT_THRESHOLD_V7 (preset version 7: v9's models, query time "
                        "only)."
                        " Other recipes than v1 write their triptychs to triptychs_<recipe>/")
    p.add_argument("--no-cache", action="store_true")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    cfg = dict(QUICK if a.quick else FULL)
    for k in ("cases", "resolution", "steps", "batch", "poses", "rays", "size"):
        if getattr(a, k) is not None:
            cfg[k] = getattr(a, k)
    cases = []
    for c in str(cfg["cases"]).split(","):
        if not c:
            continue
        if ":" not in c:
            p.error(f"--cases entry {c!r} is not family:scene")
        fam, scene = c.split(":", 1)
        make_family(fam)  # validates
        cases.append((fam, scene))
    cfg["cases"] = cases
    cfg["presets"] = [s for s in a.presets.split(",") if s]
    bad = sorted(set(cfg["presets"]) - set(PRESETS))
    if bad:
        p.error(f"unknown preset(s) {bad}; presets: {', '.join(PRESETS)}")
    cfg.update(seed=a.seed, cache=not a.no_cache, quick=a.quick, recipe=a.recipe)
    # recipes other than v1 get their own file (as their triptychs get their own folder), so
    # a run of one recipe never overwrites another's results
    default_out = RESULTS / ("tmp/table_deformed_quick.json" if a.quick else
                             "table_deformed.json" if a.recipe == "v1" else
                             f"table_deformed_{a.recipe}.json")
    cfg["out"] = Path(a.out) if a.out else default_out
    return cfg


def magnitude(family, theta):
    """Mean over parameters of |θ| / the box's largest |bound| (0 = rest, 1 = box edge)."""
    th = np.asarray(theta, np.float64)
    span = np.maximum(np.abs(family.lows), np.abs(family.highs))
    return float(np.mean(np.abs(th) / np.where(span > 0, span, 1.0)))


def chart(rows, cases, presets, path):
    return grouped_bars(rows, cases, [f"{s}\n{f}" for f, s in cases], presets,
                        lambda r, c: (r["family"], r["scene"]) == c,
                        "§3.2: held-out poses (vs exact deformed mesh)", path)


def main(argv=None) -> int:
    cfg = parse_args(argv)
    t_all = time.perf_counter()
    q = runtime.default_queue()
    head = device_header(q)
    print(f"device: {head['device']}")
    R = int(cfg["resolution"])
    settings = dict(resolution=R, steps=int(cfg["steps"]), batch=int(cfg["batch"]),
                    seed=int(cfg["seed"]))
    if cfg["recipe"] in ("v2", "v4", "v5", "v6", "v7", "v8", "v9", "v10", "v11"):
        settings.update(quickstart_recipe())
    if cfg["recipe"] in ("v3", "v4", "v5", "v6", "v7", "v8", "v9", "v10", "v11"):
        settings.update(midpoints=True)
    tdir = cfg["out"].parent / ("triptychs" if cfg["recipe"] == "v1" else
                                f"triptychs_{cfg['recipe']}")
    rows, entries, images_written = [], [], []
    for fam_name, scene in cfg["cases"]:
        family = make_family(fam_name)
        raw = data.load(scene)
        rest_theta = family.identity_theta()
        rest_theta = family.default_theta() if rest_theta is None else rest_theta
        cam, ref_img, rest_img, show, cols, labels = None, None, None, None, [], []
        for pname in cfg["presets"]:
            t0 = time.perf_counter()
            extra = {}
            if cfg["recipe"] == "v5" and pname == "proposed":
                # preset version 3: only the uncertainty weighting reads task priorities
                extra = dict(albedo_priority=ALBEDO_PRIORITY_V3, albedo_floor=ALBEDO_FLOOR_V3)
            elif cfg["recipe"] in ("v6", "v7", "v8", "v9", "v10", "v11") and pname == "proposed":
                # preset version 4: version 2 + the separate albedo field; version 5 the same
                # with float16 tables (trained as version 4, then converted)
                extra = dict(albedo_field=DEFAULT_ALBEDO_FIELD)
                if cfg["recipe"] in ("v7", "v8", "v9", "v10", "v11"):
                    extra["table_dtype"] = "float16"
                if cfg["recipe"] in ("v8", "v9", "v10", "v11"):
                    extra["prior"] = True
                if cfg["recipe"] in ("v9", "v10", "v11"):
                    extra["normal_priority"] = 2.0
                if cfg["recipe"] == "v10":
                    extra["occlusion_priority"] = 2.0
            model, summ = load_or_train(raw, scene, fam_name, pname, queue=q,
                                        use_cache=cfg["cache"], **settings, **extra)
            if cfg["recipe"] in ("v3", "v4", "v5", "v6", "v7", "v8", "v9", "v10", "v11"):
                with_parity_rule(model)
            if cfg["recipe"] == "v11" and pname == "proposed":      # preset version 7
                with_hit_threshold(model, HIT_THRESHOLD_V7)
            res = ev.evaluate(model, poses=int(cfg["poses"]), n_rays=int(cfg["rays"]),
                              seed=int(cfg["seed"]))
            row = {"family": fam_name, "scene": scene, "preset": pname,
                   **pick(res["vs_exact"]),
                   "model_bytes": int(model.nbytes),
                   "lin_normal_deg": res["vs_linearized"]["normal_deg"],
                   "lin_distance_mae_voxels": res["vs_linearized"]["distance_mae_voxels"]}
            rows.append(row)
            per_pose = [{"theta": r["theta"], "vs_exact": pick(r["vs_exact"]),
                         "vs_linearized": pick(r["vs_linearized"])} for r in res["per_pose"]]
            entries.append({"family": fam_name, "scene": scene, "preset": pname,
                            "deformation": family.to_json(), "training": summ,
                            "poses": res["poses"], "n_redrawn_inverted":
                                res["n_redrawn_inverted"],
                            "vs_exact": res["vs_exact"], "vs_linearized": res["vs_linearized"],
                            "linearized_vs_exact": res["linearized_vs_exact"],
                            "per_pose": per_pose, "rays_per_s": res["rays_per_s"],
                            "wall_s": time.perf_counter() - t0})
            print(f"{scene:>7}/{fam_name:<8} {pname:>17}: normal {row['normal_deg']:.2f} deg, "
                  f"distance {row['distance_mae']:.4f} ({row['distance_mae_voxels']:.3f} vox), "
                  f"hit {row['hit_accuracy']:.4f}, albedo {row['albedo_l1']:.4f}, material "
                  f"{row['material_accuracy']:.3f}  [train "
                  f"{summ.get('train_wall_s', float('nan')):.1f} s"
                  f"{', cached' if summ.get('from_cache') else ''}]", flush=True)
            if cam is None:   # the same pose, camera and reference for every preset
                poses = np.asarray(res["poses"])
                show = poses[int(np.argmax([magnitude(family, th) for th in poses]))]
                cam = camera_for(model.voxels, family, np.stack([rest_theta, show]),
                                 cfg["size"])
                rest_mesh, _ = ev.prepare_mesh(model)
                rest_img = render_reference(rest_mesh, family, rest_theta, cam, queue=q)
                ref_img = render_reference(rest_mesh, family, show, cam, queue=q)
                cols = [panels(rest_img, depth_range(rest_img)),
                        panels(ref_img, depth_range(ref_img))]
                labels = ["rest", "exact deformed"]
            pred = panels(render(model, cam, show), depth_range(ref_img))
            p = write_columns(tdir / f"{scene}_{fam_name}_{pname}.png", cols[:2] + [pred],
                              ["rest", "exact deformed", pname])
            images_written.append(str(p))
            cols.append(pred)
            labels.append(pname)
            entries[-1]["triptych"] = {"theta": show.tolist(), "file": str(p)}
        p = write_columns(tdir / f"{scene}_{fam_name}.png", cols, labels)
        images_written.append(str(p))

    cols_md = ["scene", "family", "preset"] + list(TABLE_METRICS)
    table = markdown_table(rows, cols_md)
    print()
    print(f"§3.2 held-out poses ({cfg['poses']} poses x {cfg['rays']} rays per case; R={R}, "
          f"{settings['steps']} steps x {settings['batch']}; vs exact deformed mesh; "
          f"{head['device']})")
    print(table)
    png = chart(rows, cfg["cases"], cfg["presets"], cfg["out"].with_suffix(".png"))
    js = {k: (v.to_dict() if hasattr(v, "to_dict") else v) for k, v in settings.items()}
    result = {"benchmark": "table_deformed", **head, "settings": {
                  **js, "recipe": cfg["recipe"], "cases": [f"{f}:{s}" for f, s in cfg["cases"]],
                  "proposed_albedo_priority": ALBEDO_PRIORITY_V3 if cfg["recipe"] == "v5"
                  else 1.0,
                  "proposed_albedo_floor": ALBEDO_FLOOR_V3 if cfg["recipe"] == "v5" else 0.0,
                  "proposed_albedo_field": (DEFAULT_ALBEDO_FIELD.to_dict()
                                            if cfg["recipe"] in ("v6", "v7", "v8", "v9", "v10", "v11") else None),
                  "proposed_table_dtype": "float16" if cfg["recipe"] in ("v7", "v8", "v9", "v10", "v11") else
                  "float32",
                  "proposed_prior_resolution": R if cfg["recipe"] in ("v8", "v9", "v10", "v11") else 0,
                  "proposed_normal_priority": 2.0 if cfg["recipe"] in ("v9", "v10", "v11") else 1.0,
                  "proposed_occlusion_priority": 2.0 if cfg["recipe"] == "v10" else 1.0,
                  "proposed_hit_threshold": HIT_THRESHOLD_V7 if cfg["recipe"] == "v11" else 0.5,
                  "hole_threshold_of_triptychs": DEFAULT_HOLE_THRESHOLD,
                  "hole_depth_threshold_of_triptychs": DEFAULT_HOLE_DEPTH_THRESHOLD,
                  "poses": int(cfg["poses"]), "rays": int(cfg["rays"]),
                  "presets": cfg["presets"], "ray_mix": list(ev.DEFAULT_RAY_MIX),
                  "paper_config": {"R": R, "L": 2, "N0": 64, "Fdim": 3,
                                   "F": {"proposed": 3, "baselines": 0}}},
              "table": rows, "entries": entries, "markdown": table, "chart": str(png),
              "triptychs": images_written, "wall_s": time.perf_counter() - t_all}
    write_json(result, cfg["out"])
    print(f"wrote {cfg['out']}, {png}, {len(images_written)} triptychs in {tdir} "
          f"({result['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
