"""Shared helpers of the evaluation harnesses in ``bench/`` (issue 6).

Import from a bench script with ``from common import ...`` after the script has put its own
directory on ``sys.path`` (``HERE = Path(__file__).resolve().parent``; scripts run as
``python bench/<name>.py``); importing this module also puts the repository root first on
``sys.path`` so the working tree's ``nif_cl`` is the one used.

Contents:

* ``FAMILIES`` / :func:`make_family`: the deformation families by their bench names
  (``twist``, ``bend``, ``skinning`` = ``lbs``, …), each with its library defaults.
* :func:`paper_config`: the paper's configuration of a preset (R = 32, L = 2, N0 = 64,
  Fdim = 3, F = 3 for ``proposed``; the baselines keep their grid-only encoding, F = 0).
* :func:`train_preset`: build a :class:`nif_cl.model.Model` and train it with a
  :class:`nif_cl.training.trainer.TrainConfig` from a few flags; returns the model, the report and a
  JSON-able summary of the training (steps, batch, samples/s, recoveries, wall time).
* :func:`model_cache_path`, :func:`load_or_train`: trained models cached under ``out/``
  (git-ignored) so a harness can reuse another's models; the cache key is every setting
  that changes the training; :func:`quickstart_recipe` the quickstart's training settings;
  :func:`with_parity_rule`, :func:`with_hit_threshold` the query-time switches of preset
  versions 2 and 7.
* :func:`pick`, :func:`markdown_table`, :func:`write_json`, :func:`device_header`.
* :func:`tile_rows`: compose image tiles into one PNG (triptychs), with labels.
* :func:`med`, :func:`outside_in_rays`, :func:`cpu_info`: the timing median, the
  outside-in ray set and the CPU/ISA record that the speed benches (and
  tests/test_linearization.py) share.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from nif_cl.geometry import deform  # noqa: E402
from nif_cl import runtime  # noqa: E402
from nif_cl.evaluation import evaluate as ev  # noqa: E402
from nif_cl.training.dataset import DatasetConfig  # noqa: E402

RESULTS = HERE / "results"
MODEL_CACHE = ROOT / "out" / "bench_models"

# the headline metrics of the paper tables, in print order
TABLE_METRICS = ("distance_mae", "distance_mae_voxels", "normal_deg", "hit_accuracy",
                 "albedo_l1", "material_accuracy", "false_hit_rate", "false_miss_rate")

FAMILIES = {
    "twist": lambda: deform.Twist(),
    "bend": lambda: deform.Bend(),
    "skinning": lambda: deform.LinearBlendSkinning(),
    "lbs": lambda: deform.LinearBlendSkinning(),
    "taper": lambda: deform.Taper(),
    "identity": lambda: deform.Identity(),
}


def make_family(name: str):
    """A deformation family by its bench name (``FAMILIES``)."""
    key = str(name).lower()
    if key not in FAMILIES:
        raise ValueError(f"unknown deformation family {name!r}; choose one of "
                         f"{', '.join(sorted(FAMILIES))}")
    return FAMILIES[key]()


def paper_config(preset_name: str, resolution: int = 32):
    """The paper's configuration of a preset: R = 32, L = 2 levels, N0 = 64, Fdim = 3
    features per level, F = 3 PE bands (``proposed``; the baselines are grid-only, F = 0).
    The library defaults already are these values; they are checked here so a change of a
    default cannot silently change the paper tables."""
    from nif_cl.model.model import preset

    cfg = preset(preset_name, resolution=int(resolution))
    enc = cfg.field.encoding
    want_F = 3 if preset_name == "proposed" else 0
    got = (enc.n_levels, enc.base_resolution, enc.n_features_per_level, enc.n_frequencies)
    if got != (2, 64, 3, want_F):
        raise RuntimeError(f"preset {preset_name!r} encoding is (L, N0, Fdim, F) = {got}, not "
                           f"the paper's (2, 64, 3, {want_F}): fix paper_config")
    return cfg


def dataset_config(rays_per_chunk=32768, poses_per_chunk=16, refresh_every=40):
    return DatasetConfig(rays_per_chunk=int(rays_per_chunk), poses_per_chunk=int(poses_per_chunk),
                         refresh_every=int(refresh_every))


def train_preset(mesh, family, preset_name, *, resolution=32, steps=600, batch=8192, seed=0,
                 queue=None, dataset=None, learning_rate=None, config=None, midpoints=False,
                 albedo_priority=None, albedo_floor=None, albedo_field=None, prior=False,
                 normal_priority=None, occlusion_priority=None, **train_kw):
    """Build and train one model; returns ``(model, report, summary)``.

    ``config`` (a ModelConfig) overrides :func:`paper_config`; ``midpoints`` sets
    ``FieldConfig.midpoints``; ``albedo_priority`` / ``albedo_floor`` the albedo's
    ``LossConfig.task_priorities`` / ``loss_floors`` entries (preset version 3; not read by
    the baselines' fixed weighting); ``albedo_field`` a FieldConfig for
    ``ModelConfig.albedo_field`` (preset version 4's separate albedo field); ``prior`` the
    distance prior at the voxel resolution (``FieldConfig.prior_resolution``);
    ``normal_priority`` / ``occlusion_priority`` those tasks' ``LossConfig.task_priorities``
    entries; ``train_kw`` go to
    :class:`~nif_cl.training.trainer.TrainConfig` (e.g. ``max_recoveries``)."""
    import dataclasses

    from nif_cl.model.model import Model
    from nif_cl.training.trainer import TrainConfig, train

    cfg = config if config is not None else paper_config(preset_name, resolution)
    if midpoints:
        cfg = dataclasses.replace(cfg, field=cfg.field.with_midpoints())
    if albedo_priority is not None:
        cfg = dataclasses.replace(cfg, field=cfg.field.with_albedo_priority(
            albedo_priority, floor=albedo_floor))
    if albedo_field is not None:
        cfg = dataclasses.replace(cfg, albedo_field=albedo_field)
    if prior:
        cfg = dataclasses.replace(cfg, field=dataclasses.replace(
            cfg.field, prior_resolution=int(cfg.resolution)))
    for task, priority in (("normal", normal_priority), ("occlusion", occlusion_priority)):
        if priority is not None:
            cfg = dataclasses.replace(cfg, field=cfg.field.with_task_priority(
                task, float(priority)))
    t0 = time.perf_counter()
    model = Model(mesh, family, cfg, queue=queue, seed=int(seed))
    t_build = time.perf_counter() - t0
    kw = dict(progress=False, validate_every=0, n_val_poses=0)
    kw.update(train_kw)
    tc = TrainConfig(steps=int(steps), batch_size=int(batch), seed=int(seed),
                     dataset=dataset if dataset is not None else dataset_config(),
                     learning_rate=learning_rate, **kw)
    t0 = time.perf_counter()
    rep = train(model, tc)
    t_train = time.perf_counter() - t0
    summary = {
        "preset": preset_name, "steps": int(steps), "batch_size": int(batch), "seed": int(seed),
        "resolution": int(cfg.resolution), "n_occupied_voxels": int(model.voxels.n_occupied),
        "model_bytes": int(model.nbytes), "build_s": t_build, "train_wall_s": t_train,
        "train_s": rep.train_s, "generate_s": rep.generate_s,
        "samples_per_s": rep.samples_per_s, "recoveries": rep.recoveries,
        "skipped_steps": int(model.field.skipped_steps),
        "final_loss": rep.history[-1]["loss"] if rep.history else None,
        "n_train_poses": len(rep.train_poses),
        "dataset": tc.dataset.to_dict(),
        "learning_rate": float(model.field.learning_rate),
        "validations": [{"step": v["step"], "mean": v["mean"],
                         "all_miss_hit_accuracy": v["all_miss_hit_accuracy"]}
                        for v in rep.validations],
    }
    return model, rep, summary


def model_cache_path(scene, family_name, preset_name, **settings) -> Path:
    key = json.dumps({"scene": scene, "family": family_name, "preset": preset_name,
                      **settings}, sort_keys=True, default=str)
    h = hashlib.sha1(key.encode()).hexdigest()[:10]
    return MODEL_CACHE / f"{scene}_{family_name}_{preset_name}_{h}.nif"


def quickstart_recipe() -> dict:
    """The quickstart's training recipe as :func:`load_or_train` settings: the cosine
    learning-rate decay and 45 / 35 / 20 % outside / secondary / interior rays on
    :func:`dataset_config`'s chunking.  ``table_deformed`` recipes v2 and v4+,
    ``table_static`` v9+ and ``stability --quickstart-recipe`` all take it from here, so
    their cache keys agree (one trained model serves them all)."""
    from nif_cl.training.dataset import DatasetConfig

    return dict(lr_schedule="cosine", dataset=DatasetConfig(**{
        **dataset_config().to_dict(), "outside_fraction": 0.45, "secondary_fraction": 0.35,
        "interior_fraction": 0.2}))


def with_hit_threshold(model, threshold):
    """``model`` deciding its windows at ``p(hit) > threshold`` (``ModelConfig.hit_threshold``:
    query time only, so a cached version-6 model serves preset version 7 as is)."""
    import dataclasses

    model.config = dataclasses.replace(model.config, hit_threshold=float(threshold))
    return model


def with_parity_rule(model):
    """``model`` with the run-parity rule on (``ModelConfig.parity_rule``) where its K allows
    (K = 1): a query-time rule, so a cached trained model serves preset version 2 as is."""
    import dataclasses

    if model.K == 1:
        model.config = dataclasses.replace(model.config, parity_rule=True)
    return model


def load_or_train(raw_mesh, scene, family_name, preset_name, *, queue=None, use_cache=True,
                  save=True, table_dtype=None, **settings):
    """A trained model from the cache (``out/bench_models``) when one with exactly these
    settings exists, else trained (:func:`train_preset`) and cached.  Returns ``(model,
    summary)``; ``summary["from_cache"]`` says which.

    ``table_dtype`` (``"float16"``): the model is then converted to those tables
    (:meth:`~nif_cl.model.Model.with_table_dtype`) after loading or training; the cache key
    leaves it out, because float16 tables are trained in float32 exactly as float32 ones
    (tests/test_half_tables.py), so the float32 entry is the same training."""
    from nif_cl.model.model import Model

    if table_dtype is not None:
        model, summary = load_or_train(raw_mesh, scene, family_name, preset_name, queue=queue,
                                       use_cache=use_cache, save=save, **settings)
        model = model.with_table_dtype(table_dtype)
        return model, dict(summary, table_dtype=table_dtype, model_bytes=int(model.nbytes))

    path = model_cache_path(scene, family_name, preset_name, **settings)
    if use_cache and path.is_file():
        model = Model.load(path, queue=queue, mesh=raw_mesh)
        summary = dict(model.training.get("bench_summary") or {})
        summary["from_cache"] = str(path.relative_to(ROOT))
        return model, summary
    fam = make_family(family_name)
    model, rep, summary = train_preset(raw_mesh, fam, preset_name, queue=queue, **settings)
    summary["from_cache"] = None
    if save:
        model.training["bench_summary"] = summary
        path.parent.mkdir(parents=True, exist_ok=True)
        model.save(path)
    return model, summary


def pick(metrics: dict, keys=TABLE_METRICS) -> dict:
    return {k: metrics.get(k) for k in keys}


def _fmt(v, digits=4):
    if v is None:
        return "—"
    if isinstance(v, float):
        if math.isnan(v):
            return "—"
        return f"{v:.{digits}g}"
    return str(v)


def markdown_table(rows, columns, headers=None) -> str:
    """``rows``: list of dicts; ``columns``: keys; NaN/None print as an em dash."""
    headers = headers or columns
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    for r in rows:
        out.append("| " + " | ".join(_fmt(r.get(c)) for c in columns) + " |")
    return "\n".join(out)


def write_json(obj, path) -> Path:
    """Strict JSON (NaN/inf → null), written atomically."""
    return ev.write_json(obj, path)


def device_header(queue) -> dict:
    import platform

    return {"device": runtime.device_name(queue), "host": platform.node(),
            "python": platform.python_version(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S")}


def rest_corner_bounds(voxels, family, theta):
    X = family.forward(ev._rest_corners(voxels), np.asarray(theta, np.float64))
    return X.min(0), X.max(0)


def tile_rows(rows, col_labels=None, row_labels=None, pad=3, scale=1):
    """Compose ``rows`` (list of lists of ``(H, W, 3)`` float RGB tiles in [0, 1]) into one
    image with white padding; labels (when PIL can draw them) above columns / left of
    rows.  Returns the ``(H', W', 3)`` float array."""
    from PIL import Image as PILImage, ImageDraw

    h, w = rows[0][0].shape[:2]
    ncol = max(len(r) for r in rows)
    top = 14 if col_labels else 0
    left = 64 if row_labels else 0
    H = top + len(rows) * (h + pad) + pad
    W = left + ncol * (w + pad) + pad
    canvas = np.ones((H, W, 3))
    for i, r in enumerate(rows):
        for j, tile in enumerate(r):
            y, x = top + pad + i * (h + pad), left + pad + j * (w + pad)
            canvas[y:y + h, x:x + w] = np.clip(tile, 0, 1)
    im = PILImage.fromarray(np.round(canvas * 255).astype(np.uint8))
    dr = ImageDraw.Draw(im)
    for j, s in enumerate(col_labels or []):
        dr.text((left + pad + j * (w + pad) + 2, 1), str(s), fill=(0, 0, 0))
    for i, s in enumerate(row_labels or []):
        dr.text((2, top + pad + i * (h + pad) + h // 2 - 5), str(s), fill=(0, 0, 0))
    if scale != 1:
        im = im.resize((im.width * scale, im.height * scale), PILImage.NEAREST)
    return np.asarray(im, np.float64) / 255.0


# --------------------------------------------------------------------------- renders

PANEL_CHANNELS = ("normal", "albedo", "depth", "material")


def camera_for(voxels, family, thetas, size, azimuth=-60.0, elevation=20.0):
    """One orbit camera framing the deformed grid corners over all ``thetas``."""
    from nif_cl.evaluation.camera import Camera

    lo, hi = None, None
    for th in np.atleast_2d(np.asarray(thetas, np.float64)):
        a, b = rest_corner_bounds(voxels, family, th)
        lo = a if lo is None else np.minimum(lo, a)
        hi = b if hi is None else np.maximum(hi, b)
    return Camera.orbit(lo, hi, azimuth_deg=azimuth, elevation_deg=elevation,
                        width=int(size), height=int(size))


def panels(img, depth_range=None):
    """The preview tiles of a :class:`nif_cl.evaluation.render.Image` in ``PANEL_CHANNELS`` order."""
    p = img.previews(depth_range)
    return [p[c] for c in PANEL_CHANNELS]


def depth_range(img):
    if img.hit.any():
        return float(np.min(img.t[img.hit])), float(np.max(img.t[img.hit]))
    return (0.0, 1.0)


def write_columns(path, columns, labels):
    """A PNG whose columns are images (each a list of ``PANEL_CHANNELS`` tiles) and whose
    rows are the channels."""
    from nif_cl.evaluation import images

    rows = [[col[i] for col in columns] for i in range(len(PANEL_CHANNELS))]
    im = tile_rows(rows, col_labels=labels, row_labels=list(PANEL_CHANNELS))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    images.write_png(path, im)
    return Path(path)


def save_figure(fig, path) -> Path:
    """``fig.savefig`` atomically (matplotlib Agg), then close the figure."""
    import matplotlib.pyplot as plt
    from nif_cl.evaluation.images import atomic_path

    p = Path(path)
    with atomic_path(p) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    return p


def grouped_bars(rows, groups, tick_labels, presets, in_group, title, path) -> Path:
    """The tables' chart: normal error, distance MAE (voxels) and hit accuracy, one bar per
    preset within each group (a scene, or a (family, scene) case); ``in_group(row, group)``
    says whether a result row belongs to a group.  Written atomically."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    x = np.arange(len(groups))
    w = 0.8 / max(len(presets), 1)
    for ax, (key, label) in zip(axes, (("normal_deg", "normal error (deg)"),
                                       ("distance_mae_voxels", "distance MAE (voxels)"),
                                       ("hit_accuracy", "hit accuracy"))):
        for i, p in enumerate(presets):
            vals = [next((r[key] for r in rows if in_group(r, g) and r["preset"] == p), None)
                    for g in groups]
            vals = [np.nan if v is None else v for v in vals]
            ax.bar(x + (i - (len(presets) - 1) / 2) * w, vals, w, label=p)
        ax.set_xticks(x, tick_labels)
        ax.set_title(label)
        if key == "hit_accuracy":
            lo = np.nanmin([r[key] for r in rows if r[key] is not None] + [1.0])
            ax.set_ylim(max(0.0, lo - 0.05), 1.0)
    axes[0].legend(fontsize=8)
    fig.suptitle(title, y=1.03)
    return save_figure(fig, path)


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# --------------------------------------------------------------------------- speed benches

def timed(fn):
    """``(seconds, fn())``: one wall-clock timing."""
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def med(xs):
    """Median of a list of timings as a float, None for an empty list."""
    return float(np.median(np.asarray(xs, dtype=np.float64))) if len(xs) else None


def outside_in_rays(lo, hi, n, rng, spread=1.0):
    """``n`` rays from a sphere of 1.3x the bounding radius of the box ``[lo, hi]``, aimed
    at uniform points of the box's central ``spread`` fraction (per axis).  Directions are
    not normalized.  Draws ``rng.normal`` then ``rng.uniform``, in that order."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    c = 0.5 * (lo + hi)
    rad = 0.5 * np.linalg.norm(hi - lo)
    o = rng.normal(size=(n, 3))
    o = c + 1.3 * rad * o / np.linalg.norm(o, axis=1, keepdims=True)
    h = 0.5 * spread
    d = c + rng.uniform(-h, h, (n, 3)) * (hi - lo) - o
    return o, d


def print_device(queue) -> tuple:
    """Print the OpenCL device and the CPU (model, vector ISA, logical CPUs) a benchmark
    measures on; returns ``(device name, cpu_info())`` for its JSON."""
    dev, cpu = runtime.device_name(queue), cpu_info()
    print(f"device: {dev}\ncpu: {cpu['model']} ({cpu['isa']}, {cpu['logical_cpus']} logical "
          "CPUs)", flush=True)
    return dev, cpu


def cpu_info() -> dict:
    """CPU model, logical CPU count and the widest x86 vector ISA from /proc/cpuinfo
    (AVX-512 vs AVX2 moves PoCL-vs-peer ratios by about 2x): keys ``model``,
    ``logical_cpus``, ``isa``, ``avx2``, ``avx512f``."""
    model, flags = platform.processor() or "?", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            k, _, v = line.partition(":")
            k = k.strip()
            if k == "model name" and model in ("?", "", "x86_64"):
                model = v.strip()
            elif k == "flags" and not flags:
                flags = set(v.split())
    except OSError:
        pass
    if "avx512f" in flags:
        isa = "AVX-512 (" + " ".join(sorted(f for f in flags if f.startswith("avx512"))) + ")"
    elif "avx2" in flags:
        isa = "AVX2 (no AVX-512)"
    elif "avx" in flags:
        isa = "AVX (no AVX2)"
    else:
        isa = "SSE only" if flags else "unknown"
    return {"model": model, "logical_cpus": os.cpu_count(), "isa": isa,
            "avx2": "avx2" in flags, "avx512f": "avx512f" in flags}
