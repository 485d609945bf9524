"""Accuracy metrics, one definition everywhere (docs/design.md §14 "Metrics").

A *query result* is a mapping with at least ``hit (n,) bool`` and, for hit rays, ``t (n,)``
(deformed distance along the unit-length ray), ``normal (n,3)`` (deformed, unit),
``albedo (n,3)`` in [0,1] and ``material (n,) int``.  Entries of missed rays are ignored.

Over rays where prediction and reference both hit:

- ``distance_mae``: mean |t̂ − t| in rest-cube units (the object fits the unit cube and the
  built-in deformations keep that scale), ``distance_mae_voxels`` = the same × R;
- ``normal_deg``: mean angle between the unit normals, in degrees (both normalised here;
  the sign is kept, so a flipped normal counts as 180°);
- ``albedo_l1``: mean over rays of the per-channel mean |â − a|; ``albedo_psnr``:
  10·log10(1 / MSE) over all channels of those rays (inf when equal);
- ``material_accuracy``: fraction with the same material id;
- ``wrong_surface_rate``: fraction with ``|t̂ − t| > 1`` voxel (``1/R``): a hit on another
  surface than the exact first one, typically a missed front surface whose ray went on to
  the back of a closed shell (the speckles of a depth map; they are hits, so neither
  ``false_miss_rate`` nor the isolated holes count them).

Over all rays:

- ``hit_accuracy``: fraction whose hit/miss agrees;
- ``false_hit_rate``: predicted hits among reference misses / reference misses;
- ``false_miss_rate``: predicted misses among reference hits / reference hits;
- ``iou``: |pred ∩ ref| / |pred ∪ ref| of the hit masks.

A metric with nothing to average over (no ray hit in both, no reference miss …) is NaN,
never a made-up 0.

Over an image (:func:`image_metrics`, the render error maps):

- ``isolated_holes``: false misses (reference hit, prediction miss) at least 5 of whose 8
  neighbours are predicted hits (neighbours outside the image count as misses): the speckle
  holes a renderer shows; ``isolated_holes_per_million`` per million reference-hit pixels;
- ``normal_deg_median``, ``normal_deg_p95``, ``normal_frac_above_15deg``: the distribution
  of the normal error over pixels where both hit;
- ``wrong_surface_pixels``, ``wrong_surface_per_million`` (per million reference-hit pixels;
  with depths and the voxel size): pixels where both hit with ``|t̂ − t|`` above one voxel,
  the depth-map speckles of a missed front surface.
"""
from __future__ import annotations

import numpy as np

__all__ = ["compare", "mean_over_poses", "METRIC_NAMES", "image_metrics", "isolated_holes",
           "isolated_misses",
           "IMAGE_METRIC_NAMES", "HOLE_MIN_NEIGHBOURS", "neighbour_depths"]

METRIC_NAMES = (
    "distance_mae", "distance_mae_voxels", "normal_deg", "albedo_l1", "albedo_psnr",
    "material_accuracy", "hit_accuracy", "false_hit_rate", "false_miss_rate", "iou",
    "n_rays", "n_both_hit", "wrong_surface_rate",
)


IMAGE_METRIC_NAMES = ("isolated_holes", "isolated_holes_per_million", "normal_deg_median",
                      "normal_deg_p95", "normal_frac_above_15deg", "n_ref_hit_pixels",
                      "wrong_surface_pixels", "wrong_surface_per_million")

#: a false miss is an isolated hole when at least this many of its 8 neighbours are hits
HOLE_MIN_NEIGHBOURS = 5
#: the render's hole pass (:func:`nif_cl.evaluation.render.render`): an isolated miss is
#: traced again deciding at this ``p(hit)``
DEFAULT_HOLE_THRESHOLD = 0.05
#: the hole pass's depth-guided stage: an isolated miss left after the threshold passes is
#: traced once more only across its hit neighbours' depths (± ``HOLE_DEPTH_MARGIN_VOXELS``),
#: deciding at this ``p(hit)``, when those depths span less than ``HOLE_DEPTH_SPREAD_VOXELS``
DEFAULT_HOLE_DEPTH_THRESHOLD = 0.01
HOLE_DEPTH_SPREAD_VOXELS = 1.0
HOLE_DEPTH_MARGIN_VOXELS = 1.0


def isolated_holes(pred_hit, ref_hit, min_neighbours: int = HOLE_MIN_NEIGHBOURS) -> np.ndarray:
    """``(H, W) bool``: the false misses of ``pred_hit`` against ``ref_hit`` (both ``(H, W)``
    bool) at least ``min_neighbours`` of whose 8 neighbours are predicted hits; pixels
    outside the image count as misses."""
    ph = np.asarray(pred_hit, dtype=bool)
    rh = np.asarray(ref_hit, dtype=bool)
    if ph.shape != rh.shape or ph.ndim != 2:
        raise ValueError(f"hit masks must be 2-D images of one shape, got {ph.shape} and "
                         f"{rh.shape}")
    return rh & isolated_misses(ph, min_neighbours)


def isolated_misses(hit, min_neighbours: int = HOLE_MIN_NEIGHBOURS) -> np.ndarray:
    """``(H, W) bool``: the misses of the 2-D hit mask ``hit`` at least ``min_neighbours``
    of whose 8 neighbours are hits (pixels outside the image count as misses): the
    speckles of :func:`isolated_holes` seen from the image alone (what the render's hole
    pass retries)."""
    h = np.asarray(hit, dtype=bool)
    if h.ndim != 2:
        raise ValueError(f"the hit mask must be a 2-D image, got shape {h.shape}")
    pad = np.pad(h, 1).astype(np.int32)
    H, W = h.shape
    count = sum(pad[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
                for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx)
    return ~h & (count >= int(min_neighbours))


def neighbour_depths(hit, t, ys, xs):
    """``(lo, hi)``: the least and greatest depth ``t`` (``(H, W)``) of the hit pixels among the
    8 neighbours of each pixel ``(ys[i], xs[i])`` of the hit mask ``hit``; ``inf`` / ``-inf``
    for a pixel with no hit neighbour (pixels outside the image count as misses)."""
    h = np.asarray(hit, dtype=bool)
    tt = np.asarray(t, dtype=np.float64)
    if h.ndim != 2 or tt.shape != h.shape:
        raise ValueError(f"hit and t must be 2-D images of one shape, got {h.shape} and "
                         f"{tt.shape}")
    ys, xs = np.asarray(ys, np.int64), np.asarray(xs, np.int64)
    H, W = h.shape
    lo = np.full(ys.shape, np.inf)
    hi = np.full(ys.shape, -np.inf)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if not (dy or dx):
                continue
            yy, xx = ys + dy, xs + dx
            ok = (yy >= 0) & (yy < H) & (xx >= 0) & (xx < W)
            yy, xx = np.clip(yy, 0, H - 1), np.clip(xx, 0, W - 1)
            ok &= h[yy, xx]
            v = tt[yy, xx]
            lo = np.where(ok, np.minimum(lo, v), lo)
            hi = np.where(ok, np.maximum(hi, v), hi)
    return lo, hi


def image_metrics(pred_hit, ref_hit, pred_normal=None, ref_normal=None, pred_t=None,
                  ref_t=None, voxel_size=None) -> dict:
    """The image metrics of the module docstring for ``(H, W)`` hit masks and, for the
    normal-error distribution, ``(H, W, 3)`` normals, for the wrong-surface pixels ``(H, W)``
    depths and ``voxel_size`` (omitted: those entries are NaN)."""
    holes = isolated_holes(pred_hit, ref_hit)
    rh = np.asarray(ref_hit, dtype=bool)
    n_ref = int(rh.sum())
    out = {"isolated_holes": int(holes.sum()), "n_ref_hit_pixels": n_ref,
           "isolated_holes_per_million": _ratio(1e6 * holes.sum(), n_ref)}
    nan = float("nan")
    out.update(normal_deg_median=nan, normal_deg_p95=nan, normal_frac_above_15deg=nan,
               wrong_surface_pixels=nan, wrong_surface_per_million=nan)
    if pred_t is not None and ref_t is not None and voxel_size is not None:
        pt, rt = np.asarray(pred_t, np.float64), np.asarray(ref_t, np.float64)
        if pt.shape != rh.shape or rt.shape != rh.shape:
            raise ValueError(f"depths must be {rh.shape} like the hit masks, got {pt.shape} "
                             f"and {rt.shape}")
        both = np.asarray(pred_hit, dtype=bool) & rh
        with np.errstate(invalid="ignore"):
            wrong = both & (np.abs(np.where(both, pt, 0.0) - np.where(both, rt, 0.0))
                            > float(voxel_size))
        out.update(wrong_surface_pixels=int(wrong.sum()),
                   wrong_surface_per_million=_ratio(1e6 * wrong.sum(), n_ref))
    if pred_normal is not None and ref_normal is not None:
        both = np.asarray(pred_hit, dtype=bool) & rh
        if both.any():
            a = _unit(np.asarray(pred_normal)[both])
            b = _unit(np.asarray(ref_normal)[both])
            ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1),
                                        np.sum(a * b, axis=-1)))
            out.update(normal_deg_median=float(np.median(ang)),
                       normal_deg_p95=float(np.percentile(ang, 95)),
                       normal_frac_above_15deg=float((ang > 15.0).mean()))
    return out


def _ratio(num, den):
    return float(num) / float(den) if den else float("nan")


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, v / np.where(n > 0, n, 1), 0.0)


def compare(pred, ref, resolution: int) -> dict:
    """Metrics of ``pred`` against ``ref`` (both query results over the same rays)."""
    ph = np.asarray(pred["hit"], dtype=bool)
    rh = np.asarray(ref["hit"], dtype=bool)
    if ph.shape != rh.shape or ph.ndim != 1:
        raise ValueError(f"hit masks must be 1-D and the same length, got {ph.shape} and {rh.shape}")
    n = ph.size
    both = ph & rh
    nb = int(both.sum())
    out = {"n_rays": int(n), "n_both_hit": nb}
    if nb:
        dt = np.abs(np.asarray(pred["t"], np.float64)[both] - np.asarray(ref["t"], np.float64)[both])
        out["distance_mae"] = float(dt.mean())
        out["distance_mae_voxels"] = float(dt.mean() * resolution)
        out["wrong_surface_rate"] = float(np.mean(dt * resolution > 1.0))
        if "normal" in pred and "normal" in ref:
            cosang = np.sum(_unit(pred["normal"])[both] * _unit(ref["normal"])[both], axis=-1)
            out["normal_deg"] = float(np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0))).mean())
        if "albedo" in pred and "albedo" in ref:
            da = np.asarray(pred["albedo"], np.float64)[both] - np.asarray(ref["albedo"], np.float64)[both]
            out["albedo_l1"] = float(np.abs(da).mean())
            mse = float((da ** 2).mean())
            out["albedo_psnr"] = float("inf") if mse == 0 else float(10 * np.log10(1.0 / mse))
        if "material" in pred and "material" in ref:
            out["material_accuracy"] = float(
                (np.asarray(pred["material"])[both] == np.asarray(ref["material"])[both]).mean())
    for k in ("distance_mae", "distance_mae_voxels", "wrong_surface_rate", "normal_deg",
              "albedo_l1", "albedo_psnr", "material_accuracy"):
        out.setdefault(k, float("nan"))
    out["hit_accuracy"] = _ratio((ph == rh).sum(), n)
    out["false_hit_rate"] = _ratio((ph & ~rh).sum(), (~rh).sum())
    out["false_miss_rate"] = _ratio((~ph & rh).sum(), rh.sum())
    out["iou"] = _ratio(nb, (ph | rh).sum())
    return out


def mean_over_poses(per_pose: list) -> dict:
    """Mean of each metric over poses, ignoring NaNs (a pose with no hits has no normal error).

    ``n_rays`` and ``n_both_hit`` are summed.
    """
    if not per_pose:
        raise ValueError("no per-pose metrics to average")
    keys = per_pose[0].keys()
    out = {}
    for k in keys:
        vals = np.array([m[k] for m in per_pose], dtype=np.float64)
        if k in ("n_rays", "n_both_hit"):
            out[k] = int(vals.sum())
        else:
            finite = vals[~np.isnan(vals)]
            out[k] = float(finite.mean()) if finite.size else float("nan")
    return out
