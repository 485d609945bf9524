"""Image files: EXR with named channels and PNG previews (OpenImageIO), written atomically.

Every writer writes to a temporary file in the destination folder and renames it over the
target (``os.replace``), so an interrupted write never leaves a half file where the user's
image was.

NOTES.md pitfalls handled here: OpenImageIO does not keep EXR channel order on read (look
channels up by name: :func:`read_exr` returns a dict), a 2-D ``(H, W)`` array is written
mis-strided (always pass ``(H, W, C)``), and a uint channel in a float buffer is clamped
(material ids are stored as float).
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = [
    "write_exr", "read_exr", "write_png", "read_png", "atomic_path",
    "normal_preview", "depth_preview", "material_preview", "error_preview",
]


def _umask() -> int:
    """The process umask, read without changing it where Linux allows (/proc), else by the
    classic set-and-restore."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    m = os.umask(0o022)
    os.umask(m)
    return m


class atomic_path:
    """Context manager giving a temporary path beside ``path``; renamed over it on success.

    The temporary file (``.<name>.XXXX<suffix>`` in ``path``'s folder, created empty) is
    what the block writes.  On a clean exit it gets the mode ``path`` would have had -- a
    replaced file keeps its mode, a new file gets the umask default ``0o666 & ~umask`` --
    and is renamed over ``path`` (``os.replace``).  On any failure (an exception inside the
    block, a failed ``chmod`` or ``os.replace``) the temporary file is removed, ``path`` is
    left untouched and the exception propagates.
    """

    def __init__(self, path, suffix=None):
        self.path = Path(path)
        self.suffix = suffix if suffix is not None else self.path.suffix

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=self.suffix,
                                   dir=self.path.parent)
        os.close(fd)
        self.tmp = Path(tmp)
        return self.tmp

    def _mode(self) -> int:
        try:
            return os.stat(self.path).st_mode & 0o7777
        except FileNotFoundError:
            return 0o666 & ~_umask()

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.tmp.unlink(missing_ok=True)
            return False
        try:
            os.chmod(self.tmp, self._mode())
            os.replace(self.tmp, self.path)
        except BaseException:
            self.tmp.unlink(missing_ok=True)
            raise
        return False


def _oiio():
    import OpenImageIO as oiio

    return oiio


def _write(path, pixels: np.ndarray, fmt: str, channel_names=None):
    oiio = _oiio()
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, fmt)
    if channel_names is not None:
        spec.channelnames = tuple(channel_names)
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None or not out.open(str(tmp), spec):
            raise OSError(f"cannot write image {path}: {oiio.geterror()}")
        ok = out.write_image(np.ascontiguousarray(pixels))
        out.close()
        if not ok:
            raise OSError(f"cannot write image {path}: {oiio.geterror()}")


def write_exr(path, channels: dict):
    """Write float channels ``{name: (H, W) array}`` to one EXR, channel names as given."""
    if not channels:
        raise ValueError("write_exr needs at least one channel")
    shapes = {np.shape(v) for v in channels.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"EXR channels must all be (H, W) arrays of one shape, got {shapes}")
    names = list(channels)
    pix = np.stack([np.asarray(channels[k], dtype=np.float32) for k in names], axis=-1)
    _write(path, pix, "float", names)


def read_exr(path) -> dict:
    """Read an EXR into ``{channel name: (H, W) float32}`` (looked up by name)."""
    oiio = _oiio()
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"cannot read image {path}: {oiio.geterror()}")
    names = inp.spec().channelnames
    pix = inp.read_image("float")
    inp.close()
    if pix.ndim == 2:
        pix = pix[..., None]
    return {n: pix[..., i] for i, n in enumerate(names)}


def write_png(path, rgb):
    """Write an ``(H, W, 3|4)`` or ``(H, W)`` image; floats are clipped to [0,1], 8-bit."""
    a = np.asarray(rgb)
    if a.dtype != np.uint8:
        a = np.clip(np.nan_to_num(a.astype(np.float64), nan=0.0), 0.0, 1.0)
        a = np.round(a * 255.0).astype(np.uint8)
    _write(path, a, "uint8")


def read_png(path) -> np.ndarray:
    oiio = _oiio()
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"cannot read image {path}: {oiio.geterror()}")
    pix = inp.read_image("uint8")
    inp.close()
    return pix


# ----------------------------------------------------------------------------- previews

def normal_preview(normal, hit, background=0.0):
    """Unit normals to RGB by ``n·0.5 + 0.5``; misses get ``background``."""
    rgb = np.asarray(normal, np.float64) * 0.5 + 0.5
    return np.where(np.asarray(hit)[..., None], rgb, background)


def depth_preview(t, hit, vmin=None, vmax=None, cmap="viridis"):
    """Distances through a matplotlib colour map (near = dark); misses black."""
    from matplotlib import colormaps

    hit = np.asarray(hit, bool)
    t = np.asarray(t, np.float64)
    if hit.any():
        lo = np.min(t[hit]) if vmin is None else vmin
        hi = np.max(t[hit]) if vmax is None else vmax
    else:
        lo, hi = 0.0, 1.0
    x = np.clip((t - lo) / max(hi - lo, 1e-12), 0, 1)
    rgb = colormaps[cmap](np.where(hit, x, 0.0))[..., :3]
    return np.where(hit[..., None], rgb, 0.0)


_PALETTE = np.array([
    [0.90, 0.30, 0.25], [0.25, 0.60, 0.90], [0.35, 0.80, 0.35], [0.95, 0.75, 0.20],
    [0.65, 0.40, 0.85], [0.20, 0.80, 0.80], [0.95, 0.50, 0.70], [0.60, 0.60, 0.60],
])


def material_preview(material, hit):
    """Material ids to a fixed palette (cycled); misses black."""
    m = np.asarray(material).astype(np.int64)
    rgb = _PALETTE[np.mod(np.maximum(m, 0), len(_PALETTE))]
    return np.where((np.asarray(hit, bool) & (m >= 0))[..., None], rgb, 0.0)


def error_preview(err, mask, vmax, cmap="magma"):
    """A per-pixel error through a colour map scaled to ``[0, vmax]``; pixels outside ``mask``
    black. Used for distance, normal-angle and albedo error maps."""
    from matplotlib import colormaps

    x = np.clip(np.nan_to_num(np.asarray(err, np.float64) / max(vmax, 1e-12)), 0, 1)
    rgb = colormaps[cmap](x)[..., :3]
    return np.where(np.asarray(mask, bool)[..., None], rgb, 0.0)
