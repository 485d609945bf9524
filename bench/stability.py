"""Stability where methods fail (issue 6): deformation magnitude, seeds, hard geometry and
rays, the linearization error against R, and training robustness.

Sections (``--sections``, default all, in this order; each writes its part of
``bench/results/stability.json`` and a chart ``bench/results/stability_<section>.png``):

* ``magnitude``: the three presets of each case of ``table_deformed.py`` (default
  ``twist:bunny,bend:dragon,skinning:teapot``, the same settings, so its cached models are
  reused) evaluated at growing deformation magnitude: twist 0 → 360° (total twist across
  the cube; the box is ±360°), bend 0 → 180° (the whole box), skinning with every joint at
  the same angle 0 → 1.5 × the box limit (60° → 90°: past the box, where linear blend
  skinning starts to fold).  A pose whose deformed grid has inverted voxels cannot be
  traversed (:class:`nif_cl.geometry.grid.InvertedVoxelsError`): it is recorded as ``inverted`` with
  the smallest corner determinant, not evaluated.  Metrics vs the exact deformed mesh and
  vs the linearized ground truth, and the linearization gap, per magnitude.
* ``seeds``: ``--n-seeds`` (5) training seeds per preset on one case (``--seed-case``,
  default ``skinning:teapot``: the cheapest real mesh to train, 2.3 k triangles, and one on
  which every preset has learned the hits by 600 steps), ``--seed-steps`` 600 ×
  ``--seed-batch`` 8192 (the tables use 1000; 15 trainings of 1000 would not fit the
  10-minute budget); all evaluated on the same held-out poses and rays.
  Reports mean, standard deviation, min, max per metric and the issue's check: the spread
  of ``proposed``'s held-out normal error within 10 % of its mean, as both
  ``max |x_i − mean| / mean`` (every seed within ±10 %) and ``std / mean``.
* ``hard``: hard geometry and rays, each on held-out poses, vs the exact mesh and vs the
  linearized ground truth (so the network's share and the linearization's share are
  separate), plus whether every answer is finite (``t`` finite or ``inf``, unit normals):
  a thin sheet (a tilted plane mesh, zero thickness; its own models are trained,
  ``--sheet-steps``), the teapot's handle (rays aimed at handle points vs at body points,
  the ``skinning:teapot`` models), grazing rays (bunny/twist models: rays through surface
  points at 1°, 5° and 20° to the tangent plane), rays from inside the object (origins at
  deformed interior points: winding number > 0.5 in rest space) and far rays (origins 2,
  10, 100, 1000 and 10000 rest units from the object, aimed at its bounds).
* ``linearization``: the linearized ground truth against the exact deformed mesh (no
  network) as R goes 16 → 128, per family, on the bunny: the gap should shrink with R.
* ``robustness``: training that is pushed to fail, at R = 16 on the bunny/twist
  (``--robust-steps``): learning rates 10, 1e3, 1e6; batches of 1, 8 and 64 samples;
  extreme pose boxes (twist ±720°, bend 0–360°, skinning ±90°).  Each run records whether
  it stayed finite, what the divergence guard did (its restores with their learning rates,
  or the :class:`~nif_cl.training.trainer.TrainingDivergedError` it raised), the steps the device
  guard skipped, the final loss, held-out hit accuracy/normal error, and for the extreme
  boxes the fraction of the box whose poses invert voxels (those are redrawn).  These runs
  are short: their held-out hit accuracy is printed beside that of a network that always
  says "miss" (``all_miss``), to show how little they learned.
* ``convergence`` (only on demand: ``--sections convergence``): ``proposed`` and
  ``deformed-baseline`` on ``--conv-case`` (``twist:bunny``) validated every
  ``--conv-every`` steps up to ``--conv-steps`` (1500) on held-out poses against the
  linearized ground truth (the trainer's validation), to see how many steps each needs.

    python bench/stability.py [--quick] [--sections magnitude,seeds,hard,linearization,robustness]
                              [--cases ...] [--seed-case twist:bunny] [--n-seeds 5]
                              [--seed-steps 600] [--seed-batch 8192] [--rays 2048]
                              [--no-cache] [--out bench/results/stability.json]

Default size ≈ 9–10 min on 2 PoCL CPU cores when the table models are cached (run
``table_deformed.py`` first; otherwise the magnitude section trains them, +8 min).
``--sections convergence --out bench/results/stability_convergence.json``: ≈ 5 min.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import (RESULTS, device_header, load_or_train, make_family,  # noqa: E402
                    markdown_table, pick, pyplot, quickstart_recipe, save_figure,
                    with_hit_threshold, with_parity_rule, write_json)

from nif_cl import data, runtime  # noqa: E402
from nif_cl.geometry import deform  # noqa: E402
from nif_cl.evaluation import metrics  # noqa: E402
from nif_cl.evaluation import evaluate as ev  # noqa: E402
from nif_cl.rt.ground_truth import GroundTruth  # noqa: E402
from nif_cl.geometry.mesh import load_mesh  # noqa: E402
from nif_cl.model.config import (ALBEDO_FLOOR_V3, ALBEDO_PRIORITY_V3,  # noqa: E402
                                 DEFAULT_ALBEDO_FIELD, HIT_THRESHOLD_V7, NORMAL_PRIORITY_V6)
from nif_cl.model.model import PRESETS  # noqa: E402
from nif_cl.rt.traverse import Traverser, corner_dets  # noqa: E402
from nif_cl.geometry.voxelize import voxelize, winding_number  # noqa: E402

SECTIONS = ("magnitude", "seeds", "hard", "linearization", "robustness")
EXTRA_SECTIONS = ("convergence",)   # run on demand (--sections convergence)

FULL = dict(resolution=32, steps=1000, batch=8192, rays=2048, n_mag=9,
            cases="twist:bunny,bend:dragon,skinning:teapot", seed_case="skinning:teapot",
            n_seeds=5, seed_steps=600, seed_batch=8192, seed_poses=4, seed_rays=4096,
            sheet_steps=800, sheet_batch=4096, hard_poses=2,
            lin_resolutions="16,32,64,128", lin_poses=2, lin_rays=4096,
            robust_resolution=16, robust_steps=80, robust_batch=2048,
            conv_case="twist:bunny", conv_steps=1500, conv_every=250)
QUICK = dict(resolution=16, steps=40, batch=2048, rays=512, n_mag=3,
             cases="twist:teapot", seed_case="twist:teapot",
             n_seeds=2, seed_steps=20, seed_batch=1024, seed_poses=1, seed_rays=512,
             sheet_steps=30, sheet_batch=1024, hard_poses=1,
             lin_resolutions="8,16", lin_poses=1, lin_rays=512,
             robust_resolution=12, robust_steps=12, robust_batch=512,
             conv_case="twist:teapot", conv_steps=20, conv_every=10)

HARD_KEYS = ("hit_accuracy", "false_hit_rate", "false_miss_rate", "distance_mae",
             "distance_mae_voxels", "normal_deg", "n_both_hit")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="smoke test (< 60 s)")
    p.add_argument("--sections", default=",".join(SECTIONS))
    p.add_argument("--presets", default=",".join(PRESETS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-cache", action="store_true")
    p.add_argument("--midpoints", action="store_true",
                   help="the hard section's models are preset version 2: segment midpoints "
                        "(FieldConfig.midpoints) and the run-parity rule (e.g. --sections hard "
                        "--out bench/results/stability_mid.json)")
    p.add_argument("--version3", action="store_true",
                   help="with --midpoints: the hard section's proposed models are preset "
                        "version 3 (the albedo task's priority and floor; the baselines' "
                        "fixed weights do not read them, so their models stay version 2's)")
    p.add_argument("--version6", action="store_true",
                   help="with --midpoints: the hard section's proposed models are preset "
                        "version 6 (a separate albedo field, float16 tables, the distance "
                        "prior, the normal task's priority 2); the baselines stay version 2's")
    p.add_argument("--version7", action="store_true",
                   help="with --version6: the proposed models decide at p(hit) > "
                        "HIT_THRESHOLD_V7 (preset version 7: version 6's models, query time "
                        "only)")
    p.add_argument("--quickstart-recipe", action="store_true",
                   help="the hard section's models are trained with the quickstart's recipe "
                        "(cosine learning-rate decay; 45 %% outside, 35 %% secondary, 20 %% "
                        "interior rays), as bench/table_deformed.py recipes v4+: with "
                        "--midpoints --version6 the teapot and bunny models are recipe v9's "
                        "cache entries")
    p.add_argument("--out", default=None)
    for k, v in FULL.items():
        p.add_argument("--" + k.replace("_", "-"), type=type(v), default=None)
    a = p.parse_args(argv)
    cfg = dict(QUICK if a.quick else FULL)
    for k in FULL:
        if getattr(a, k) is not None:
            cfg[k] = getattr(a, k)
    cfg["midpoints"] = bool(a.midpoints)
    if a.version3 and not a.midpoints:
        p.error("--version3 needs --midpoints (version 3 is version 2 + the albedo priority)")
    cfg["version3"] = bool(a.version3)
    if a.version6 and (not a.midpoints or a.version3):
        p.error("--version6 needs --midpoints and not --version3")
    cfg["version6"] = bool(a.version6)
    cfg["quickstart_recipe"] = bool(a.quickstart_recipe)
    if a.version7 and not a.version6:
        p.error("--version7 needs --version6 (version 7 is version 6 deciding at 0.3)")
    cfg["version7"] = bool(a.version7)
    cfg["sections"] = [s for s in a.sections.split(",") if s]
    bad = sorted(set(cfg["sections"]) - set(SECTIONS) - set(EXTRA_SECTIONS))
    if bad:
        p.error(f"unknown section(s) {bad}; sections: {', '.join(SECTIONS + EXTRA_SECTIONS)}")
    cfg["presets"] = [s for s in a.presets.split(",") if s]
    bad = sorted(set(cfg["presets"]) - set(PRESETS))
    if bad:
        p.error(f"unknown preset(s) {bad}; presets: {', '.join(PRESETS)}")

    def case(c):
        if ":" not in c:
            p.error(f"case {c!r} is not family:scene")
        fam, scene = c.split(":", 1)
        make_family(fam)
        return fam, scene

    cfg["cases"] = [case(c) for c in cfg["cases"].split(",") if c]
    cfg["seed_case"] = case(cfg["seed_case"])
    cfg["conv_case"] = case(cfg["conv_case"])
    cfg["lin_resolutions"] = [int(r) for r in str(cfg["lin_resolutions"]).split(",") if r]
    cfg.update(seed=a.seed, cache=not a.no_cache, quick=a.quick)
    default_out = RESULTS / ("tmp/stability_quick.json" if a.quick else "stability.json")
    cfg["out"] = Path(a.out) if a.out else default_out
    return cfg


# --------------------------------------------------------------------------- helpers

def min_corner_det(voxels, family, theta) -> float:
    gids = voxels.voxel_corner_ids()
    used, inv = np.unique(gids, return_inverse=True)
    R1 = int(voxels.resolution) + 1
    ijk = np.stack([used // (R1 * R1), (used // R1) % R1, used % R1], axis=1) / (R1 - 1)
    X = np.asarray(family.forward(ijk, np.asarray(theta, np.float64)), np.float64)
    return float(corner_dets(X[inv.reshape(-1, 8)], R1 - 1).min())


def finite_answers(pred) -> bool:
    """Every answer well-formed: hit rays have a finite t and a unit normal, missed rays
    t = inf; albedo finite."""
    hit = np.asarray(pred["hit"], bool)
    t = np.asarray(pred["t"], np.float64)
    ok = bool(np.isfinite(t[hit]).all() and np.isinf(t[~hit]).all())
    if "normal" in pred:
        n = np.asarray(pred["normal"], np.float64)
        ok &= bool(np.isfinite(n).all())
        if hit.any():
            ok &= bool(np.allclose(np.linalg.norm(n[hit], axis=1), 1.0, atol=1e-3))
    if "albedo" in pred:
        ok &= bool(np.isfinite(np.asarray(pred["albedo"], np.float64)).all())
    return ok


class Refs:
    """The two references of one model's mesh and grid, for rays of our own making."""

    def __init__(self, model, queue):
        self.model = model
        self.rest, self.vox = ev.prepare_mesh(model)
        self.fam = model.deformation
        self.trav = Traverser(self.vox, queue)
        self.gt = GroundTruth(self.vox, self.rest, queue)
        self.queue = queue
        self.R = int(self.vox.resolution)

    def compare(self, theta, o, d):
        pred = self.model.trace(o, d, theta)
        self.trav.set_pose(self.fam, theta)
        lin = ev.linearized_reference(self.trav, self.gt, o, d)
        ex = ev.exact_reference(self.rest, self.fam, theta, o, d, queue=self.queue)
        return {"vs_exact": metrics.compare(pred, ex, self.R),
                "vs_linearized": metrics.compare(pred, lin, self.R),
                "linearized_vs_exact": metrics.compare(lin, ex, self.R),
                "finite": finite_answers(pred), "ref_hit_fraction": float(ex["hit"].mean()),
                "n_rays": int(len(o))}


def mean_rows(rows):
    out = {}
    for k in ("vs_exact", "vs_linearized", "linearized_vs_exact"):
        out[k] = metrics.mean_over_poses([r[k] for r in rows])
    out["finite"] = bool(all(r["finite"] for r in rows))
    out["ref_hit_fraction"] = float(np.mean([r["ref_hit_fraction"] for r in rows]))
    out["n_rays"] = int(sum(r["n_rays"] for r in rows))
    return out


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def surface_points(rest, fam, theta, n, rng, face_mask=None):
    """Area-uniform points on the exact deformed surface and their unit geometric normals."""
    V = np.asarray(fam.forward(rest.vertices, theta), np.float64)
    F = np.asarray(rest.faces)
    if face_mask is not None:
        F = F[face_mask]
    tri = V[F]
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(cr, axis=1)
    f = rng.choice(len(F), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    p = tri[f, 0] + u[:, None] * (tri[f, 1] - tri[f, 0]) + v[:, None] * (tri[f, 2] - tri[f, 0])
    return p, cr[f] / np.maximum(area[f], 1e-300)[:, None]


def held_out(model, n, seed):
    th, _ = ev.sample_poses(model.deformation, n, seed, voxels=model.voxels)
    return th


# --------------------------------------------------------------------------- magnitude

def magnitude_poses(fam_name, family, n):
    """``(labels_deg, thetas (n, P), in_box)``: the sweep of one family."""
    if fam_name == "twist":
        a = np.linspace(0.0, 2 * math.pi, n)
        th = a[:, None]
    elif fam_name == "bend":
        a = np.linspace(0.0, math.pi, n)
        th = a[:, None]
    elif fam_name in ("skinning", "lbs"):
        a = np.linspace(0.0, 1.5 * family.max_angle, n)
        th = np.repeat(a[:, None], family.P, axis=1)
    else:
        hi = family.highs
        a = np.linspace(0.0, 1.0, n)
        th = a[:, None] * hi[None, :]
    in_box = np.all((th >= family.lows - 1e-12) & (th <= family.highs + 1e-12), axis=1)
    return np.degrees(a), th, in_box


def section_magnitude(cfg, q):
    settings = dict(resolution=cfg["resolution"], steps=cfg["steps"], batch=cfg["batch"],
                    seed=cfg["seed"])
    out = {"settings": {**settings, "rays_per_pose": cfg["rays"], "n_magnitudes": cfg["n_mag"],
                        "cases": [f"{f}:{s}" for f, s in cfg["cases"]]}, "cases": []}
    for fam_name, scene in cfg["cases"]:
        raw = data.load(scene)
        family = make_family(fam_name)
        deg, thetas, in_box = magnitude_poses(fam_name, family, cfg["n_mag"])
        case = {"family": fam_name, "scene": scene, "magnitude_deg": deg.tolist(),
                "thetas": thetas.tolist(), "in_training_box": in_box.tolist(), "presets": {}}
        inverted = None
        for pname in cfg["presets"]:
            model, summ = load_or_train(raw, scene, fam_name, pname, queue=q,
                                        use_cache=cfg["cache"], **settings)
            if inverted is None:
                dets = [min_corner_det(model.voxels, family, th) for th in thetas]
                inverted = [d <= 0 for d in dets]
                case["min_corner_det"] = dets
                case["inverted"] = inverted
            ok = np.flatnonzero(~np.asarray(inverted))
            rows = [None] * len(thetas)
            if ok.size:
                res = ev.evaluate(model, poses=thetas[ok], n_rays=int(cfg["rays"]),
                                  seed=cfg["seed"])
                for i, r in zip(ok, res["per_pose"]):
                    rows[i] = {"vs_exact": pick(r["vs_exact"]),
                               "vs_linearized": pick(r["vs_linearized"]),
                               "linearized_vs_exact": pick(r["linearized_vs_exact"])}
            case["presets"][pname] = {"training": summ, "per_magnitude": rows}
            line = ", ".join("inv" if r is None else f"{r['vs_exact']['normal_deg']:.1f}"
                             for r in rows)
            print(f"  magnitude {scene}/{fam_name} {pname:>17}: normal deg vs exact at "
                  f"{np.round(deg).astype(int).tolist()} = [{line}]", flush=True)
        out["cases"].append(case)
    return out


def chart_magnitude(sec, path):
    plt = pyplot()
    cases = sec["cases"]
    fig, axes = plt.subplots(2, len(cases), figsize=(4.4 * len(cases), 6.4), squeeze=False)
    for j, c in enumerate(cases):
        deg = np.asarray(c["magnitude_deg"])
        for pname, pr in c["presets"].items():
            for i, (key, lab) in enumerate((("normal_deg", "normal error (deg)"),
                                            ("distance_mae_voxels", "distance MAE (voxels)"))):
                y = [np.nan if r is None or r["vs_exact"][key] is None else r["vs_exact"][key]
                     for r in pr["per_magnitude"]]
                axes[i, j].plot(deg, y, "o-", label=pname)
        lin = None
        for pr in c["presets"].values():
            lin = [np.nan if r is None or r["linearized_vs_exact"]["normal_deg"] is None else
                   r["linearized_vs_exact"]["normal_deg"] for r in pr["per_magnitude"]]
            lind = [np.nan if r is None or r["linearized_vs_exact"]["distance_mae_voxels"]
                    is None else r["linearized_vs_exact"]["distance_mae_voxels"]
                    for r in pr["per_magnitude"]]
            break
        if lin is not None:
            axes[0, j].plot(deg, lin, "k--", lw=1, label="linearization alone")
            axes[1, j].plot(deg, lind, "k--", lw=1)
        for i in range(2):
            for k, inv in enumerate(c["inverted"]):
                if inv:
                    axes[i, j].axvline(deg[k], color="r", alpha=0.3, lw=6)
            box = np.asarray(c["in_training_box"])
            if not box.all():
                axes[i, j].axvspan(deg[~box].min(), deg.max(), color="0.9", zorder=0)
        axes[0, j].set_title(f"{c['scene']} / {c['family']}")
        axes[1, j].set_xlabel("magnitude (deg)")
    axes[0, 0].set_ylabel("normal error (deg)")
    axes[1, 0].set_ylabel("distance MAE (voxels)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("error vs deformation magnitude (vs exact mesh; grey: outside the training "
                 "box; red: inverted voxels)", fontsize=9)
    return save_figure(fig, path)


# --------------------------------------------------------------------------- seeds

def section_seeds(cfg, q):
    fam_name, scene = cfg["seed_case"]
    raw = data.load(scene)
    settings = dict(resolution=cfg["resolution"], steps=cfg["seed_steps"],
                    batch=cfg["seed_batch"])
    out = {"case": f"{fam_name}:{scene}", "settings": {**settings, "n_seeds": cfg["n_seeds"],
           "poses": cfg["seed_poses"], "rays": cfg["seed_rays"]}, "presets": {}}
    poses = None
    keys = ("normal_deg", "distance_mae_voxels", "distance_mae", "hit_accuracy",
            "albedo_l1", "material_accuracy")
    for pname in cfg["presets"]:
        runs = []
        for s in range(cfg["n_seeds"]):
            model, summ = load_or_train(raw, scene, fam_name, pname, queue=q,
                                        use_cache=cfg["cache"], seed=s, **settings)
            if poses is None:  # the same held-out poses and rays for every run
                poses = held_out(model, cfg["seed_poses"], 1000 + cfg["seed"])
                out["all_miss_hit_accuracy"] = all_miss_accuracy(
                    model, poses, int(cfg["seed_rays"]), 1000 + cfg["seed"], q)
            res = ev.evaluate(model, poses=poses, n_rays=int(cfg["seed_rays"]),
                              seed=1000 + cfg["seed"], per_pose=False)
            runs.append({"seed": s, "vs_exact": pick(res["vs_exact"], keys),
                         "vs_linearized": pick(res["vs_linearized"], keys),
                         "train_wall_s": summ.get("train_wall_s"),
                         "recoveries": len(summ.get("recoveries") or [])})
        stats = {}
        for k in keys:
            v = np.array([r["vs_exact"][k] if r["vs_exact"][k] is not None else np.nan
                          for r in runs], np.float64)
            m = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
            stats[k] = {"mean": m, "std": float(np.nanstd(v)), "min": float(np.nanmin(v)),
                        "max": float(np.nanmax(v)),
                        "max_dev_over_mean": float(np.nanmax(np.abs(v - m)) / m) if m else None,
                        "std_over_mean": float(np.nanstd(v) / m) if m else None,
                        "n_nan": int(np.isnan(v).sum())}
        out["presets"][pname] = {"runs": runs, "stats": stats}
        n = stats["normal_deg"]
        print(f"  seeds {scene}/{fam_name} {pname:>17}: normal {_f(n['mean'])} ± {_f(n['std'])} "
              f"deg (min {_f(n['min'])}, max {_f(n['max'])}; max dev "
              f"{_f(n['max_dev_over_mean'], '.1%')} of mean); hit "
              f"{_f(stats['hit_accuracy']['mean'])}", flush=True)
    out["poses"] = None if poses is None else poses.tolist()
    if "proposed" in out["presets"]:
        n = out["presets"]["proposed"]["stats"]["normal_deg"]
        out["check_proposed_normal_within_10pct"] = {
            "max_dev_over_mean": n["max_dev_over_mean"], "std_over_mean": n["std_over_mean"],
            "every_seed_within_10pct": bool(n["max_dev_over_mean"] is not None and
                                            n["max_dev_over_mean"] <= 0.10),
            "std_within_10pct": bool(n["std_over_mean"] is not None and
                                     n["std_over_mean"] <= 0.10),
            # the check means something only if every seed learned the hits: hit accuracy
            # clearly above a network that always says "miss"
            "every_seed_learned_hits": bool(all(
                r["vs_exact"]["hit_accuracy"] is not None and
                r["vs_exact"]["hit_accuracy"] > out["all_miss_hit_accuracy"] + 0.1
                for r in out["presets"]["proposed"]["runs"]))}
    return out


def chart_seeds(sec, path):
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    names = list(sec["presets"])
    for ax, key, lab in ((axes[0], "normal_deg", "normal error (deg)"),
                         (axes[1], "distance_mae_voxels", "distance MAE (voxels)")):
        for i, p in enumerate(names):
            v = [r["vs_exact"][key] for r in sec["presets"][p]["runs"]]
            v = [np.nan if x is None else x for x in v]
            ax.plot(np.full(len(v), i) + np.linspace(-0.12, 0.12, len(v)), v, "o")
            m = sec["presets"][p]["stats"][key]["mean"]
            ax.hlines(m, i - 0.3, i + 0.3, color="k")
            if p == "proposed":
                ax.fill_between([i - 0.3, i + 0.3], 0.9 * m, 1.1 * m, color="g", alpha=0.15,
                                label="mean ± 10 %")
        ax.set_xticks(range(len(names)), names)
        ax.set_title(lab)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{sec['settings']['n_seeds']} seeds per preset ({sec['case']}; held-out poses, "
                 "vs exact)", fontsize=9)
    return save_figure(fig, path)


# --------------------------------------------------------------------------- hard

def plane_mesh(n=24):
    """A thin sheet: a tilted square (zero thickness), ``n × n`` quads."""
    g = np.linspace(0.0, 1.0, n + 1)
    X, Y = np.meshgrid(g, g, indexing="ij")
    Z = 0.45 + 0.2 * X + 0.07 * Y
    V = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                        np.stack([a, c, d], -1).reshape(-1, 3)])
    return load_mesh((V, F), name="sheet")


def rays_at(points, rng, lo, hi):
    """Rays from outside the bounds' sphere through ``points``."""
    c = 0.5 * (lo + hi)
    r = 0.5 * np.linalg.norm(hi - lo) * 1.2 + 1e-3
    o = c + r * unit(rng.normal(size=points.shape))
    return o, unit(points - o)


def section_hard(cfg, q):
    rng = np.random.default_rng(cfg["seed"] + 77)
    n = int(cfg["rays"])
    out = {"settings": {"rays": n, "poses": cfg["hard_poses"]}, "cases": {}}
    settings = dict(resolution=cfg["resolution"], steps=cfg["steps"], batch=cfg["batch"],
                    seed=cfg["seed"])
    if cfg.get("midpoints"):
        settings["midpoints"] = True
        out["settings"]["midpoints"] = True

    if cfg.get("version3"):
        out["settings"]["version3"] = True
    if cfg.get("version6"):
        out["settings"]["version6"] = True
    if cfg.get("version7"):
        out["settings"]["version7"] = True
    sheet_set = dict(resolution=cfg["resolution"], steps=cfg["sheet_steps"],
                     batch=cfg["sheet_batch"], seed=cfg["seed"])
    if cfg.get("midpoints"):
        sheet_set["midpoints"] = True
    if cfg.get("quickstart_recipe"):
        # the same settings (so the same cache keys) as bench/table_deformed.py v4+
        recipe = quickstart_recipe()
        settings.update(recipe)
        sheet_set.update(recipe)
        out["settings"]["quickstart_recipe"] = True

    def v2(model, pname):
        """--midpoints: preset version 2, so the parity rule too (query time, K = 1);
        --version7: proposed decides at HIT_THRESHOLD_V7 (query time)."""
        model = with_parity_rule(model) if cfg.get("midpoints") else model
        if cfg.get("version7") and pname == "proposed":
            with_hit_threshold(model, HIT_THRESHOLD_V7)
        return model

    def v3(pname):
        """--version3: the proposed model's albedo priority and floor (preset version 3)."""
        if cfg.get("version3") and pname == "proposed":
            return dict(albedo_priority=ALBEDO_PRIORITY_V3, albedo_floor=ALBEDO_FLOOR_V3)
        if cfg.get("version6") and pname == "proposed":
            # preset version 6 (bench/table_deformed.py recipe v9)
            return dict(albedo_field=DEFAULT_ALBEDO_FIELD, table_dtype="float16", prior=True,
                        normal_priority=NORMAL_PRIORITY_V6)
        return {}

    def record(name, pname, rows, extra=None):
        m = mean_rows(rows)
        out["cases"].setdefault(name, {})[pname] = {**m, **(extra or {})}
        e = m["vs_exact"]
        print(f"  hard {name:<22} {pname:>17}: finite {m['finite']}, hit acc "
              f"{e['hit_accuracy']:.4f} (false miss {e['false_miss_rate']:.3f}), normal "
              f"{e['normal_deg']:.2f} deg, distance {e['distance_mae_voxels']:.3f} vox; "
              f"linearization alone: hit {m['linearized_vs_exact']['hit_accuracy']:.4f}",
              flush=True)

    # thin sheet: own models (the twist of the sheet)
    sheet = plane_mesh()
    for pname in [p for p in cfg["presets"] if p != "lsnif-static"]:
        model, summ = load_or_train(sheet, "sheet", "twist", pname, queue=q,
                                    use_cache=cfg["cache"], **sheet_set, **v3(pname))
        model = v2(model, pname)
        refs = Refs(model, q)
        rows = []
        for th in held_out(model, cfg["hard_poses"], cfg["seed"] + 5):
            p, nrm = surface_points(refs.rest, refs.fam, th, n, rng)
            X = refs.fam.forward(ev._rest_corners(refs.vox), th)
            o, d = rays_at(p, rng, X.min(0), X.max(0))
            rows.append(refs.compare(th, o, d))
        record("thin_sheet", pname, rows, {"training": summ,
                                           "n_occupied_voxels": int(model.voxels.n_occupied)})

    # the teapot's handle (skinning models of table_deformed), body rays as the control
    teapot = data.load("teapot")
    handle = teapot.material_names.index("handle")
    body = teapot.material_names.index("body")
    tp_case = next(((f, s) for f, s in cfg["cases"] if s == "teapot"), ("skinning", "teapot"))
    for pname in cfg["presets"]:
        model, summ = load_or_train(teapot, "teapot", tp_case[0], pname, queue=q,
                                    use_cache=cfg["cache"], **settings, **v3(pname))
        model = v2(model, pname)
        refs = Refs(model, q)
        rows_h, rows_b = [], []
        for th in held_out(model, cfg["hard_poses"], cfg["seed"] + 6):
            X = refs.fam.forward(ev._rest_corners(refs.vox), th)
            for mid, rows in ((handle, rows_h), (body, rows_b)):
                p, _ = surface_points(refs.rest, refs.fam, th, n, rng,
                                      face_mask=refs.rest.material_ids == mid)
                o, d = rays_at(p, rng, X.min(0), X.max(0))
                rows.append(refs.compare(th, o, d))
        record(f"teapot_handle_{tp_case[0]}", pname, rows_h)
        record(f"teapot_body_{tp_case[0]}", pname, rows_b)

    # grazing, inside, far: the bunny under twist (table models)
    bunny = data.load("bunny")
    for pname in cfg["presets"]:
        model, summ = load_or_train(bunny, "bunny", "twist", pname, queue=q,
                                    use_cache=cfg["cache"], **settings, **v3(pname))
        model = v2(model, pname)
        refs = Refs(model, q)
        poses = held_out(model, cfg["hard_poses"], cfg["seed"] + 7)
        rows = {}
        for th in poses:
            X = refs.fam.forward(ev._rest_corners(refs.vox), th)
            lo, hi = X.min(0), X.max(0)
            c = 0.5 * (lo + hi)
            # grazing: through a surface point at angle a to the tangent plane, from 0.3 away
            p, nrm = surface_points(refs.rest, refs.fam, th, n, rng)
            tan = unit(np.cross(nrm, unit(rng.normal(size=nrm.shape))))
            for a in ((5.0,) if cfg["quick"] else (1.0, 5.0, 20.0)):
                d = unit(np.cos(np.radians(a)) * tan - np.sin(np.radians(a)) * nrm)
                rows.setdefault(f"grazing_{a:g}deg", []).append(
                    refs.compare(th, p - 0.3 * d, d))
            # inside: deformed images of rest points inside the mesh
            cand = refs.rest.bounds[0] + (refs.rest.bounds[1] - refs.rest.bounds[0]) * \
                rng.random((8 * n, 3))
            inside = cand[winding_number(refs.rest, cand) > 0.5][:n]
            o = refs.fam.forward(inside, th)
            rows.setdefault("from_inside", []).append(
                refs.compare(th, o, unit(rng.normal(size=o.shape))))
            # far: origins at distance D from the centre, aimed into the bounds
            for D in ((10.0, 10000.0) if cfg["quick"] else (2.0, 10.0, 100.0, 1000.0, 10000.0)):
                o = c + D * unit(rng.normal(size=(n, 3)))
                tgt = lo + (hi - lo) * rng.random((n, 3))
                rows.setdefault(f"far_{D:g}", []).append(refs.compare(th, o, unit(tgt - o)))
        for name, rs in rows.items():
            record(name, pname, rs)
    return out


def chart_hard(sec, path):
    plt = pyplot()
    names = list(sec["cases"])
    presets = sorted({p for c in sec["cases"].values() for p in c},
                     key=lambda p: PRESETS.index(p))
    fig, axes = plt.subplots(3, 1, figsize=(max(8, 0.7 * len(names)), 8.5), sharex=True)
    x = np.arange(len(names))
    w = 0.8 / max(len(presets), 1)
    for ax, key, lab in ((axes[0], "hit_accuracy", "hit accuracy"),
                         (axes[1], "normal_deg", "normal error (deg)"),
                         (axes[2], "distance_mae_voxels", "distance MAE (voxels)")):
        for i, p in enumerate(presets):
            v = [sec["cases"][nm].get(p, {}).get("vs_exact", {}).get(key) for nm in names]
            v = [np.nan if a is None else a for a in v]
            ax.bar(x + (i - (len(presets) - 1) / 2) * w, v, w, label=p)
        lin = [sec["cases"][nm][next(iter(sec["cases"][nm]))]["linearized_vs_exact"].get(key)
               for nm in names]
        ax.plot(x, [np.nan if a is None else a for a in lin], "k_", ms=14, mew=2,
                label="linearization alone")
        ax.set_ylabel(lab)
    axes[0].set_ylim(0.4, 1.0)
    axes[0].legend(fontsize=7, ncol=4, loc="lower left")
    axes[2].set_xticks(x, names, rotation=35, ha="right", fontsize=8)
    fig.suptitle("hard geometry and rays (held-out poses, vs exact)", fontsize=9)
    return save_figure(fig, path)


# --------------------------------------------------------------------------- linearization

def section_linearization(cfg, q):
    bunny = data.load("bunny")
    out = {"scene": "bunny", "resolutions": cfg["lin_resolutions"],
           "settings": {"poses": cfg["lin_poses"], "rays": cfg["lin_rays"]}, "families": {}}
    fams = []
    for f, _ in cfg["cases"]:
        if f not in fams:
            fams.append(f)
    for fam_name in fams:
        family = make_family(fam_name)
        rows = []
        for R in cfg["lin_resolutions"]:
            t0 = time.perf_counter()
            rest, _ = bunny.normalized(R)
            vox = voxelize(rest, R)
            rng = np.random.default_rng(np.random.SeedSequence([cfg["seed"], 4242]))
            poses, redrawn = ev.sample_poses(family, cfg["lin_poses"], rng, voxels=vox)
            trav = Traverser(vox, q)
            gt = GroundTruth(vox, rest, q)
            per = []
            for th in poses:
                o, d, _ = ev.sample_rays(rest, family, th, vox, int(cfg["lin_rays"]), rng)
                trav.set_pose(family, th)
                lin = ev.linearized_reference(trav, gt, o, d)
                ex = ev.exact_reference(rest, family, th, o, d, queue=q)
                per.append(metrics.compare(lin, ex, R))
            m = metrics.mean_over_poses(per)
            rows.append({"R": R, "n_occupied_voxels": int(vox.n_occupied),
                         "n_redrawn_inverted": int(redrawn), "poses": poses.tolist(),
                         **pick(m, HARD_KEYS), "wall_s": time.perf_counter() - t0})
            print(f"  linearization bunny/{fam_name} R={R:>3}: distance {m['distance_mae']:.2e} "
                  f"({m['distance_mae_voxels']:.3f} vox), normal {m['normal_deg']:.3f} deg, hit "
                  f"{m['hit_accuracy']:.4f}", flush=True)
        out["families"][fam_name] = rows
    return out


def chart_linearization(sec, path):
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for fam, rows in sec["families"].items():
        R = [r["R"] for r in rows]
        for ax, key in zip(axes, ("distance_mae", "normal_deg", "hit_accuracy")):
            v = [np.nan if r[key] is None else r[key] for r in rows]
            if key == "hit_accuracy":
                v = [100 * (1 - a) for a in v]
                ax.plot(R, v, "o-", label=fam)
            else:
                ax.loglog(R, v, "o-", label=fam)
    axes[0].set_title("distance MAE (rest units)")
    axes[1].set_title("normal error (deg)")
    axes[2].set_title("hit disagreement (% of rays)")
    axes[2].set_ylim(bottom=0)
    Rs = sorted({r["R"] for rows in sec["families"].values() for r in rows})
    for ax in axes:
        ax.set_xscale("log", base=2)
        ax.set_xticks(Rs, [str(r) for r in Rs])
        ax.xaxis.set_minor_locator(plt.NullLocator())
        ax.set_xlabel("R")
    axes[0].legend(fontsize=8)
    fig.suptitle("linearized ground truth vs exact deformed mesh (bunny, held-out poses)",
                 fontsize=9)
    return save_figure(fig, path)


# --------------------------------------------------------------------------- robustness

def inverted_fraction(family, voxels, n, rng):
    th = family.sample(n, rng)
    return float(np.mean([min_corner_det(voxels, family, t) <= 0 for t in th]))


def all_miss_accuracy(model, poses, n_rays, seed, q):
    """Hit accuracy of a network that always says "miss", on the rays
    ``ev.evaluate(model, poses, n_rays, seed)`` draws (the same generator, same order)."""
    rest, vox = ev.prepare_mesh(model)
    gen = ev._rng(seed)
    acc = []
    for th in poses:
        o, d, _ = ev.sample_rays(rest, model.deformation, th, vox, int(n_rays), gen)
        acc.append(1.0 - ev.exact_reference(rest, model.deformation, th, o, d, queue=q)
                   ["hit"].mean())
    return float(np.mean(acc))


def section_robustness(cfg, q):
    from nif_cl.training.trainer import TrainingDivergedError

    bunny = data.load("bunny")
    R = int(cfg["robust_resolution"])
    base = dict(resolution=R, steps=cfg["robust_steps"], batch=cfg["robust_batch"],
                seed=cfg["seed"])
    runs = []
    trials = []
    for lr in (10.0, 1e3, 1e6):
        for pname in ("proposed", "deformed-baseline"):
            trials.append((f"lr={lr:g}", pname, "twist", deform.Twist(), dict(learning_rate=lr)))
    for b in (1, 8, 64):
        trials.append((f"batch={b}", "proposed", "twist", deform.Twist(), dict(batch=b)))
    trials += [
        ("twist ±720°", "proposed", "twist", deform.Twist(max_angle=2 * math.pi), {}),
        ("bend 0-360°", "proposed", "bend", deform.Bend(max_angle=2 * math.pi), {}),
        ("skinning ±90°", "proposed", "skinning",
         deform.LinearBlendSkinning(max_angle=math.pi / 2), {}),
    ]
    if cfg["quick"]:   # one of each kind
        trials = [t for t in trials if t[0] in ("lr=1000", "batch=8", "bend 0-360°")
                  and t[1] == "proposed"]
    from common import train_preset

    for name, pname, fam_name, family, over in trials:
        kw = dict(base, **over)
        t0 = time.perf_counter()
        row = {"trial": name, "preset": pname, "family": family.to_json(),
               "settings": {k: v for k, v in kw.items()}}
        rng = np.random.default_rng(cfg["seed"] + 99)
        try:
            with warnings.catch_warnings(record=True) as wlist:
                warnings.simplefilter("always")
                model, rep, summ = train_preset(bunny, family, pname, queue=q, **kw)
            row["warnings"] = sorted({str(w.message)[:160] for w in wlist
                                      if issubclass(w.category, RuntimeWarning)})[:5]
            prm = model.field.get_params()
            losses = np.array([h["loss"] for h in rep.history], np.float64)
            row.update(outcome="completed", params_finite=bool(np.isfinite(prm).all()),
                       max_abs_param=float(np.abs(prm).max()),
                       recoveries=rep.recoveries, n_recoveries=len(rep.recoveries),
                       skipped_steps=int(model.field.skipped_steps),
                       final_learning_rate=float(model.field.learning_rate),
                       final_loss=float(losses[-1]) if losses.size else None,
                       max_loss=float(np.nanmax(np.where(np.isfinite(losses), losses,
                                                         np.nan))) if losses.size else None,
                       n_nonfinite_losses=int((~np.isfinite(losses)).sum()))
            if fam_name in ("bend", "skinning") or "720" in name:
                row["inverted_fraction_of_box"] = inverted_fraction(family, model.voxels, 200,
                                                                    rng)
            try:
                poses = held_out(model, 2, cfg["seed"] + 3)
                res = ev.evaluate(model, poses=poses, n_rays=1024, seed=cfg["seed"] + 3,
                                  per_pose=False)
                row["held_out_vs_exact"] = pick(res["vs_exact"], HARD_KEYS)
                row["all_miss_hit_accuracy"] = all_miss_accuracy(model, poses, 1024,
                                                                 cfg["seed"] + 3, q)
                row["held_out_finite"] = True
            except (ValueError, RuntimeError) as exc:
                row["held_out_error"] = f"{type(exc).__name__}: {exc}"
        except TrainingDivergedError as exc:
            row.update(outcome="TrainingDivergedError", error=str(exc))
        except ValueError as exc:
            row.update(outcome=type(exc).__name__, error=str(exc))
        row["wall_s"] = time.perf_counter() - t0
        runs.append(row)
        if row["outcome"] == "completed":
            h = row.get("held_out_vs_exact") or {}
            extra = (f", inverted fraction of box {row['inverted_fraction_of_box']:.2f}"
                     if "inverted_fraction_of_box" in row else "")
            print(f"  robustness {name:<14} {pname:>17}: finite params {row['params_finite']}, "
                  f"{row['n_recoveries']} restores, {row['skipped_steps']} skipped, lr -> "
                  f"{row['final_learning_rate']:g}, final loss {row['final_loss']:.3g}, "
                  f"held-out hit {h.get('hit_accuracy', float('nan')):.3f} (all-miss "
                  f"{row.get('all_miss_hit_accuracy', float('nan')):.3f}){extra}", flush=True)
        else:
            print(f"  robustness {name:<14} {pname:>17}: {row['outcome']}: {row['error'][:140]}",
                  flush=True)
    return {"scene": "bunny", "resolution": R, "runs": runs}


# --------------------------------------------------------------------------- convergence

def _f(v, spec=".3g"):
    return "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def section_convergence(cfg, q):
    fam_name, scene = cfg["conv_case"]
    raw = data.load(scene)
    settings = dict(resolution=cfg["resolution"], steps=cfg["conv_steps"], batch=cfg["batch"],
                    seed=cfg["seed"], validate_every=cfg["conv_every"], n_val_poses=4,
                    val_rays=2048)
    out = {"case": f"{fam_name}:{scene}", "settings": settings, "presets": {}}
    for pname in [p for p in cfg["presets"] if p != "lsnif-static"]:
        model, summ = load_or_train(raw, scene, fam_name, pname, queue=q,
                                    use_cache=cfg["cache"], **settings)
        curve = [{"step": v["step"], "all_miss_hit_accuracy": v["all_miss_hit_accuracy"],
                  **pick(v["mean"], HARD_KEYS)} for v in summ.get("validations", [])]
        out["presets"][pname] = {"curve": curve, "train_wall_s": summ.get("train_wall_s")}
        print(f"  convergence {scene}/{fam_name} {pname:>17}: " + "; ".join(
            f"{c['step']}: hit {_f(c['hit_accuracy'])} normal {_f(c['normal_deg'])}"
            for c in curve), flush=True)
    return out


def chart_convergence(sec, path):
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for pname, pr in sec["presets"].items():
        st = [c["step"] for c in pr["curve"]]
        for ax, key in zip(axes, ("hit_accuracy", "normal_deg", "distance_mae_voxels")):
            ax.plot(st, [np.nan if c[key] is None else c[key] for c in pr["curve"]], "o-",
                    label=pname)
    for ax, t in zip(axes, ("hit accuracy", "normal error (deg)", "distance MAE (voxels)")):
        ax.set_title(t)
        ax.set_xlabel("step")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"held-out validation (vs linearized) during training, {sec['case']}",
                 fontsize=9)
    return save_figure(fig, path)


# --------------------------------------------------------------------------- main

def summary_tables(res):
    lines = []
    if "magnitude" in res:
        for c in res["magnitude"]["cases"]:
            rows = []
            for k, deg in enumerate(c["magnitude_deg"]):
                r = {"deg": round(deg, 1), "inverted": c["inverted"][k],
                     "in_box": c["in_training_box"][k]}
                for p, pr in c["presets"].items():
                    m = pr["per_magnitude"][k]
                    r[p] = None if m is None else m["vs_exact"]["normal_deg"]
                rows.append(r)
            cols = ["deg", "in_box", "inverted"] + list(c["presets"])
            lines.append(f"\nmagnitude {c['scene']}/{c['family']}: normal error (deg) vs exact")
            lines.append(markdown_table(rows, cols))
    if "seeds" in res:
        rows = []
        for p, pr in res["seeds"]["presets"].items():
            s = pr["stats"]
            rows.append({"preset": p, "normal mean": s["normal_deg"]["mean"],
                         "normal std": s["normal_deg"]["std"],
                         "max dev/mean": s["normal_deg"]["max_dev_over_mean"],
                         "dist vox mean": s["distance_mae_voxels"]["mean"],
                         "dist vox std": s["distance_mae_voxels"]["std"],
                         "hit mean": s["hit_accuracy"]["mean"]})
        lines.append(f"\nseeds ({res['seeds']['case']}, {res['seeds']['settings']['n_seeds']} "
                     "seeds; vs exact)")
        lines.append(markdown_table(rows, list(rows[0]) if rows else []))
        chk = res["seeds"].get("check_proposed_normal_within_10pct")
        if chk:
            lines.append(f"proposed normal error within 10 % of its mean: every seed "
                         f"{chk['every_seed_within_10pct']} (max dev "
                         f"{_f(chk['max_dev_over_mean'], '.1%')}), std "
                         f"{chk['std_within_10pct']} ({_f(chk['std_over_mean'], '.1%')}); every "
                         f"seed learned the hits (hit accuracy > all-miss "
                         f"{res['seeds']['all_miss_hit_accuracy']:.3f} + 0.1): "
                         f"{chk['every_seed_learned_hits']}")
    if "hard" in res:
        rows = []
        for nm, c in res["hard"]["cases"].items():
            for p, m in c.items():
                rows.append({"case": nm, "preset": p, "finite": m["finite"],
                             **{k: m["vs_exact"][k] for k in ("hit_accuracy", "false_miss_rate",
                                                              "normal_deg",
                                                              "distance_mae_voxels")},
                             "lin hit": m["linearized_vs_exact"]["hit_accuracy"],
                             "lin dist vox": m["linearized_vs_exact"]["distance_mae_voxels"]})
        lines.append("\nhard geometry and rays (vs exact)")
        lines.append(markdown_table(rows, list(rows[0]) if rows else []))
    if "linearization" in res:
        rows = [{"family": f, **{k: r[k] for k in ("R", "distance_mae", "distance_mae_voxels",
                                                   "normal_deg", "hit_accuracy")}}
                for f, rs in res["linearization"]["families"].items() for r in rs]
        lines.append("\nlinearization error vs R (linearized vs exact, bunny)")
        lines.append(markdown_table(rows, list(rows[0]) if rows else []))
    if "robustness" in res:
        rows = []
        for r in res["robustness"]["runs"]:
            h = r.get("held_out_vs_exact") or {}
            rows.append({"trial": r["trial"], "preset": r["preset"], "outcome": r["outcome"],
                         "finite": r.get("params_finite"), "restores": r.get("n_recoveries"),
                         "lr end": r.get("final_learning_rate"),
                         "final loss": r.get("final_loss"),
                         "inv. frac": r.get("inverted_fraction_of_box"),
                         "hit acc": h.get("hit_accuracy"),
                         "all-miss acc": r.get("all_miss_hit_accuracy"),
                         "normal": h.get("normal_deg")})
        lines.append(f"\ntraining robustness (bunny/twist unless named, R = "
                     f"{res['robustness']['resolution']})")
        lines.append(markdown_table(rows, list(rows[0]) if rows else []))
    if "convergence" in res:
        rows = [{"preset": p, **{k: c[k] for k in ("step", "hit_accuracy",
                                                  "all_miss_hit_accuracy", "normal_deg",
                                                  "distance_mae_voxels")}}
                for p, pr in res["convergence"]["presets"].items() for c in pr["curve"]]
        lines.append(f"\nconvergence ({res['convergence']['case']}; held-out, vs linearized)")
        lines.append(markdown_table(rows, list(rows[0]) if rows else []))
    return "\n".join(lines)


def main(argv=None) -> int:
    cfg = parse_args(argv)
    t_all = time.perf_counter()
    q = runtime.default_queue()
    head = device_header(q)
    print(f"device: {head['device']}")
    res = {}
    charts = {}
    timing = {}
    out_dir = cfg["out"].parent
    stem = cfg["out"].stem
    funcs = {"magnitude": (section_magnitude, chart_magnitude),
             "seeds": (section_seeds, chart_seeds),
             "hard": (section_hard, chart_hard),
             "linearization": (section_linearization, chart_linearization),
             "robustness": (section_robustness, None),
             "convergence": (section_convergence, chart_convergence)}
    for s in cfg["sections"]:
        t0 = time.perf_counter()
        print(f"[{s}]", flush=True)
        run, ch = funcs[s]
        res[s] = run(cfg, q)
        if ch is not None:
            name = stem if stem.endswith(s) else f"{stem}_{s}"
            charts[s] = str(ch(res[s], out_dir / f"{name}.png"))
        timing[s] = time.perf_counter() - t0
        print(f"[{s}] {timing[s]:.0f} s", flush=True)
    text = summary_tables(res)
    print(text)
    result = {"benchmark": "stability", **head,
              "settings": {k: (v if not isinstance(v, Path) else str(v))
                           for k, v in cfg.items()},
              **res, "charts": charts, "markdown": text, "section_wall_s": timing,
              "wall_s": time.perf_counter() - t_all}
    write_json(result, cfg["out"])
    print(f"wrote {cfg['out']} and {len(charts)} charts ({result['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
