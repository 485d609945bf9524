"""Rendering: camera rays for a pose → queries → images, EXR + PNG previews + error maps.

``render(model, camera, theta)`` asks the neural model (anything with
``trace(origins, directions, theta) -> dict``); ``render_reference(mesh, deformation, theta,
camera)`` asks the exact deformed mesh (:func:`nif_cl.rt.trace.trace_reference`). Both return
an :class:`Image` of per-pixel results: ``hit (H,W) bool``, ``t (H,W)`` (inf on a miss),
``normal (H,W,3)``, ``albedo (H,W,3)``, ``material (H,W)`` (−1 on a miss).

Files (``Image.write(dir, stem)``): ``<stem>.exr`` with channels ``N.X N.Y N.Z``,
``albedo.R albedo.G albedo.B``, ``Z`` (distance; 0 on a miss since EXR viewers dislike inf),
``material`` (float id, −1 on a miss) and ``hit``; PNG previews ``<stem>_normal.png``,
``<stem>_albedo.png``, ``<stem>_depth.png``, ``<stem>_material.png``.
``write_comparison`` adds error maps (distance, normal angle, albedo, hit disagreement with
isolated holes in yellow) against a reference image; :func:`image_metrics` gives the image's
isolated holes per million hit pixels and the normal-error distribution.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import images, metrics
from .camera import Camera

__all__ = ["Image", "render", "render_reference", "render_animation", "write_comparison",
           "error_maps", "image_metrics", "Camera"]


@dataclass
class Image:
    hit: np.ndarray
    t: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray
    material: np.ndarray
    #: ``(H, W) bool`` or ``None``: pixels that :func:`render`'s hole pass made hits
    filled: np.ndarray | None = None

    @classmethod
    def from_query(cls, q: dict, camera: Camera) -> "Image":
        h, w = camera.height, camera.width
        hit = np.asarray(q["hit"], bool).reshape(h, w)
        t = np.where(hit, np.asarray(q["t"], np.float64).reshape(h, w), np.inf)
        normal = np.where(hit[..., None], np.asarray(q["normal"], np.float64).reshape(h, w, 3), 0.0)
        albedo = np.where(hit[..., None], np.asarray(q["albedo"], np.float64).reshape(h, w, 3), 0.0)
        material = np.where(hit, np.asarray(q["material"]).reshape(h, w), -1).astype(np.int32)
        return cls(hit, t, normal, albedo, material)

    def as_query(self) -> dict:
        return {"hit": self.hit.ravel(), "t": self.t.ravel(), "normal": self.normal.reshape(-1, 3),
                "albedo": self.albedo.reshape(-1, 3), "material": self.material.ravel()}

    def write(self, directory, stem: str) -> list:
        d = Path(directory)
        paths = [d / f"{stem}.exr"]
        images.write_exr(paths[0], {
            "N.X": self.normal[..., 0], "N.Y": self.normal[..., 1], "N.Z": self.normal[..., 2],
            "albedo.R": self.albedo[..., 0], "albedo.G": self.albedo[..., 1],
            "albedo.B": self.albedo[..., 2],
            "Z": np.where(self.hit, self.t, 0.0),
            "material": self.material.astype(np.float32),
            "hit": self.hit.astype(np.float32),
        })
        for name, rgb in self.previews().items():
            p = d / f"{stem}_{name}.png"
            images.write_png(p, rgb)
            paths.append(p)
        return paths

    def previews(self, depth_range=None) -> dict:
        lo, hi = depth_range if depth_range else (None, None)
        return {
            "normal": images.normal_preview(self.normal, self.hit),
            "albedo": np.where(self.hit[..., None], self.albedo, 0.0),
            "depth": images.depth_preview(self.t, self.hit, lo, hi),
            "material": images.material_preview(self.material, self.hit),
        }


#: pixels per tile of :func:`render` (its rays and query results exist one tile at a time)
RENDER_TILE_PIXELS = 1 << 18

#: the hole pass's threshold: an isolated miss is traced again deciding at this ``p(hit)``
DEFAULT_HOLE_THRESHOLD = metrics.DEFAULT_HOLE_THRESHOLD
#: the depth-guided stage's threshold (see :func:`render`)
DEFAULT_HOLE_DEPTH_THRESHOLD = metrics.DEFAULT_HOLE_DEPTH_THRESHOLD
#: at most this many hole passes (a filled pixel can make a neighbouring miss isolated)
HOLE_PASSES = 3


def _store(img: Image, where, q, shape) -> np.ndarray:
    """Write query results ``q`` into the pixels ``img.<channel>[where]`` (``shape``: their
    pixel shape, e.g. a tile's ``(rows, width)`` or ``(n,)`` picked pixels); returns their
    hits."""
    hit = np.asarray(q["hit"], bool).reshape(shape)
    img.hit[where] = hit
    img.t[where] = np.where(hit, np.asarray(q["t"], np.float64).reshape(shape), np.inf)
    for k in ("normal", "albedo"):
        getattr(img, k)[where] = np.where(hit[..., None], np.asarray(q[k], np.float64)
                                          .reshape(shape + (3,)), 0.0)
    img.material[where] = np.where(hit, np.asarray(q["material"]).reshape(shape), -1)
    return hit


def _threshold_arg(name, value, model, default):
    """``"auto"`` → ``default`` for a :class:`~nif_cl.model.Model` (``None`` for other
    models); ``None`` or a number in ``(0, 1)`` as given; anything else ``ValueError``."""
    if isinstance(value, str) and value == "auto":
        from ..model.model import Model
        return default if isinstance(model, Model) else None
    if value is not None and (
            isinstance(value, (bool, np.bool_, str)) or
            not isinstance(value, (int, float, np.integer, np.floating)) or
            not 0.0 < float(value) < 1.0):
        raise ValueError(f"{name} must be 'auto', None or a number in (0, 1), got {value!r}")
    return None if value is None else float(value)


def _retrace(img, model, camera, theta, ys, xs, rows, kw, tmin=None, tmax=None):
    """Trace the pixels ``(ys, xs)`` again (``kw``: ``model.trace``'s keywords; per-pixel
    ``tmin`` / ``tmax`` arrays or ``None``), tile by tile as the first pass made their rays,
    and store the answers; their new hits are marked in ``img.filled``."""
    h, w = camera.height, camera.width
    for r0 in range(0, h, rows):
        sel = (ys >= r0) & (ys < r0 + rows)
        if not sel.any():
            continue
        r1 = min(h, r0 + rows)
        o, d = camera.rays(rows=(r0, r1))
        k = (ys[sel] - r0) * w + xs[sel]
        extra = {} if tmin is None else {"tmin": tmin[sel], "tmax": tmax[sel]}
        q = model.trace(o[k], d[k], theta, **{**kw, **extra})
        px = (ys[sel], xs[sel])
        img.filled[px] = _store(img, px, q, shape=(len(k),))


def render(model, camera: Camera, theta, tile_pixels: int = RENDER_TILE_PIXELS,
           hole_threshold="auto", hole_depth_threshold="auto", **kw) -> Image:
    """Render the neural model at pose ``theta`` (one pose; no retraining).

    Streamed in tiles of whole rows, about ``tile_pixels`` pixels each: only the image
    (61 bytes a pixel) and one tile's rays and query results are held at a time.  The
    result does not depend on the tiling (per-ray queries).

    **Hole pass** (``hole_threshold``): a pixel that misses while at least
    ``metrics.HOLE_MIN_NEIGHBOURS`` (5) of its 8 neighbours hit is a speckle unless the
    surface really has a one-pixel gap there; such pixels are traced again with the model
    deciding at ``p(hit) > hole_threshold`` instead of ``config.hit_threshold`` (the
    neighbours are the prior that a lower threshold needs), and their new answers kept.
    Repeated at most :data:`HOLE_PASSES` times on the misses that became isolated, each
    pixel retried once.  ``"auto"`` (default): :data:`DEFAULT_HOLE_THRESHOLD` for a
    :class:`nif_cl.model.Model`, none for other models (an exact tracer has no threshold);
    ``None``: no hole pass, every pixel exactly ``model.trace`` of its ray; a number in
    ``(0, 1)``: that threshold (``model.trace`` must take ``hit_threshold=``; a
    ``hit_threshold`` in ``kw`` is the first pass's).

    **Depth-guided stage** (``hole_depth_threshold``, after the threshold passes; only with
    a hole pass): an isolated miss whose hit neighbours' depths span less than
    ``metrics.HOLE_DEPTH_SPREAD_VOXELS`` (1) voxel (``1 / model.resolution``: one smooth
    surface around it, not a gap between two) is traced once more over just those depths
    ± ``metrics.HOLE_DEPTH_MARGIN_VOXELS`` (1) voxel (``tmin`` / ``tmax``; the traversal
    starts there) deciding at ``p(hit) > hole_depth_threshold``: the interval is the prior
    that so low a threshold needs.  ``"auto"``: :data:`DEFAULT_HOLE_DEPTH_THRESHOLD` (0.01)
    for a Model; ``None``: no such stage.  ``model`` must have ``resolution`` and take
    ``tmin=`` / ``tmax=`` arrays.
    ``Image.filled`` marks the pixels either turned into hits."""
    if isinstance(tile_pixels, bool) or not isinstance(tile_pixels, (int, np.integer)) or \
            tile_pixels < 1:
        raise ValueError(f"tile_pixels must be a positive integer, got {tile_pixels!r}")
    hole_threshold = _threshold_arg("hole_threshold", hole_threshold, model,
                                    DEFAULT_HOLE_THRESHOLD)
    hole_depth_threshold = _threshold_arg("hole_depth_threshold", hole_depth_threshold, model,
                                          DEFAULT_HOLE_DEPTH_THRESHOLD)
    if hole_threshold is not None and hole_depth_threshold is not None:
        res = getattr(model, "resolution", None)
        if isinstance(res, bool) or not isinstance(res, (int, np.integer)) or res < 1:
            raise ValueError("hole_depth_threshold needs a model with an integer "
                             f"`resolution` (its voxel size), got {res!r}; pass "
                             "hole_depth_threshold=None")
    h, w = camera.height, camera.width
    img = Image(hit=np.zeros((h, w), bool), t=np.full((h, w), np.inf),
                normal=np.zeros((h, w, 3)), albedo=np.zeros((h, w, 3)),
                material=np.full((h, w), -1, np.int32), filled=np.zeros((h, w), bool))
    rows = max(1, int(tile_pixels) // w)
    for r0 in range(0, h, rows):
        r1 = min(h, r0 + rows)
        o, d = camera.rays(rows=(r0, r1))
        _store(img, np.s_[r0:r1], model.trace(o, d, theta, **kw), shape=(r1 - r0, w))
    if hole_threshold is None:
        return img
    tried = np.zeros((h, w), bool)
    for _ in range(HOLE_PASSES):
        todo = metrics.isolated_misses(img.hit) & ~tried
        if not todo.any():
            break
        tried |= todo
        ys, xs = np.nonzero(todo)
        _retrace(img, model, camera, theta, ys, xs, rows,
                 {**kw, "hit_threshold": hole_threshold})
    if hole_depth_threshold is None:
        return img
    voxel = 1.0 / int(model.resolution)
    margin = metrics.HOLE_DEPTH_MARGIN_VOXELS * voxel
    # within the caller's (scalar) interval, if one was given for the whole image
    user_t0, user_t1 = float(kw.get("tmin", 0.0)), float(kw.get("tmax", np.inf))
    depth_kw = {**{k: v for k, v in kw.items() if k not in ("tmin", "tmax")},
                "hit_threshold": hole_depth_threshold}
    tried[:] = False
    for _ in range(HOLE_PASSES):
        todo = metrics.isolated_misses(img.hit) & ~tried
        ys, xs = np.nonzero(todo)
        lo, hi = metrics.neighbour_depths(img.hit, img.t, ys, xs)
        ok = (hi - lo) < metrics.HOLE_DEPTH_SPREAD_VOXELS * voxel
        if not ok.any():
            break
        ys, xs, lo, hi = ys[ok], xs[ok], lo[ok], hi[ok]
        tried[ys, xs] = True
        _retrace(img, model, camera, theta, ys, xs, rows, depth_kw,
                 tmin=np.maximum(lo - margin, user_t0), tmax=np.minimum(hi + margin, user_t1))
    return img


def render_reference(mesh, deformation, theta, camera: Camera, queue=None) -> Image:
    """Render the exact deformed mesh (forward-deformed vertices, watertight tracer)."""
    from ..rt.trace import trace_reference

    o, d = camera.rays()
    r = trace_reference(mesh, deformation, theta, o, d, queue=queue)
    return Image.from_query(r, camera)


def error_maps(pred: Image, ref: Image) -> dict:
    """Per-pixel error arrays over pixels where both hit (others NaN)."""
    both = pred.hit & ref.hit
    nan = np.full(both.shape, np.nan)
    dist = np.where(both, np.abs(np.where(both, pred.t, 0.0) - np.where(both, ref.t, 0.0)), nan)
    cosang = np.sum(pred.normal * ref.normal, -1) / np.maximum(
        np.linalg.norm(pred.normal, axis=-1) * np.linalg.norm(ref.normal, axis=-1), 1e-12)
    ang = np.where(both, np.degrees(np.arccos(np.clip(cosang, -1, 1))), nan)
    alb = np.where(both, np.abs(pred.albedo - ref.albedo).mean(-1), nan)
    return {"distance": dist, "normal_deg": ang, "albedo": alb, "hit_mismatch": pred.hit != ref.hit,
            "both": both, "isolated_holes": metrics.isolated_holes(pred.hit, ref.hit)}


def image_metrics(pred: Image, ref: Image, voxel_size: float | None = None) -> dict:
    """:func:`nif_cl.evaluation.metrics.image_metrics` of two images (isolated holes, the
    normal-error distribution, and with ``voxel_size`` the wrong-surface pixels)."""
    return metrics.image_metrics(pred.hit, ref.hit, pred.normal, ref.normal, pred.t, ref.t,
                                 voxel_size)


def write_comparison(pred: Image, ref: Image, directory, stem: str, voxel_size: float) -> list:
    """Write ``pred`` and ``ref`` images and the error maps between them.

    Error-map scales: distance up to 2 voxels, normal up to 45°, albedo up to 0.5."""
    d = Path(directory)
    lo = np.min(ref.t[ref.hit]) if ref.hit.any() else 0.0
    hi = np.max(ref.t[ref.hit]) if ref.hit.any() else 1.0
    paths = []
    for img, tag in ((pred, "pred"), (ref, "ref")):
        paths += img.write(d, f"{stem}_{tag}")
        # overwrite depth with a shared range so the two are comparable
        p = d / f"{stem}_{tag}_depth.png"
        images.write_png(p, images.depth_preview(img.t, img.hit, lo, hi))
    e = error_maps(pred, ref)
    for name, arr, vmax in (("distance", e["distance"], 2 * voxel_size),
                            ("normal", e["normal_deg"], 45.0), ("albedo", e["albedo"], 0.5)):
        p = d / f"{stem}_err_{name}.png"
        images.write_png(p, images.error_preview(arr, e["both"], vmax))
        paths.append(p)
    p = d / f"{stem}_err_hit.png"
    mism = np.zeros(pred.hit.shape + (3,))
    mism[pred.hit & ~ref.hit] = (1.0, 0.2, 0.2)   # false hit: red
    mism[~pred.hit & ref.hit] = (0.2, 0.5, 1.0)   # false miss: blue
    mism[pred.hit & ref.hit] = (0.25, 0.25, 0.25)
    mism[e["isolated_holes"]] = (1.0, 1.0, 0.0)   # isolated hole (speckle): yellow
    images.write_png(p, mism)
    paths.append(p)
    return paths


def render_animation(model, camera: Camera, keyframes, frames: int, directory, deformation=None,
                     mesh=None, stem="frame", channel="normal", queue=None,
                     hole_threshold="auto", hole_depth_threshold="auto") -> dict:
    """Render a keyframed pose sequence with one model (no retraining).

    Poses are ``deformation.interpolate(keyframes, t)`` at ``frames`` uniform times in
    [0, 1] (``deformation`` defaults to ``model.deformation``). Writes numbered EXR/PNG
    frames ``<stem>_0000.exr`` …, and, when ``mesh`` is given, the exact reference beside
    each frame (``<stem>_ref_0000…``) and a side-by-side animated GIF preview
    ``<stem>.gif`` of ``channel`` (prediction | reference).  ``hole_threshold``,
    ``hole_depth_threshold``: as in :func:`render`.
    """
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    deformation = deformation if deformation is not None else model.deformation
    ts = np.linspace(0.0, 1.0, frames) if frames > 1 else np.zeros(1)
    poses = deformation.interpolate(np.asarray(keyframes, np.float64), ts)
    d = Path(directory)
    strips = []
    files = []
    for i, theta in enumerate(np.atleast_2d(poses)):
        img = render(model, camera, theta, hole_threshold=hole_threshold,
                     hole_depth_threshold=hole_depth_threshold)
        files += img.write(d, f"{stem}_{i:04d}")
        tiles = [img.previews()[channel]]
        if mesh is not None:
            ref = render_reference(mesh, deformation, theta, camera, queue=queue)
            files += ref.write(d, f"{stem}_ref_{i:04d}")
            tiles.append(ref.previews()[channel])
        strips.append(np.concatenate(tiles, axis=1))
    gif = d / f"{stem}.gif"
    _write_gif(gif, strips)
    files.append(gif)
    return {"poses": np.atleast_2d(poses), "files": files}


def _write_gif(path, frames_rgb, fps=12):
    from PIL import Image as PILImage

    ims = [PILImage.fromarray(np.round(np.clip(f, 0, 1) * 255).astype(np.uint8)) for f in frames_rgb]
    with images.atomic_path(path) as tmp:
        ims[0].save(tmp, format="GIF", save_all=True, append_images=ims[1:],
                    duration=int(1000 / fps), loop=0)
