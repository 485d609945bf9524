"""A pinhole look-at camera that makes primary rays (the first stage of rendering)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Camera", "MAX_RENDER_PIXELS"]

#: Most pixels of one camera image (4096 x 4096).  ``rays()`` holds 48 bytes of rays a
#: pixel and a render a few hundred bytes a pixel (query results, reference, error maps,
#: previews) at once: about 8 GiB at this bound.  ``nif-cl render`` uses the same bound.
MAX_RENDER_PIXELS = 4096 * 4096


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_real(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and \
        not isinstance(v, (bool, np.bool_))


def _vec3(name, v) -> tuple:
    """``v`` as a tuple of 3 finite Python floats, or ValueError naming ``name``."""
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"camera {name} must be 3 finite numbers, got {v!r:.80}") from None
    if a.shape != (3,):
        raise ValueError(f"camera {name} must be 3 finite numbers, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"camera {name} must be finite, got {tuple(a.tolist())}")
    return tuple(float(x) for x in a)


def _unit(v):
    """``v / |v|`` computed without overflow or underflow (scaled by its largest
    component first); None for a zero vector."""
    with np.errstate(over="ignore", under="ignore"):
        n = float(np.linalg.norm(v))
    if 1e-150 < n < 1e150:          # the usual case: the plain quotient (bit for bit as before)
        return v / n
    m = float(np.max(np.abs(v)))
    if m == 0.0:
        return None
    s = v / m
    return s / np.linalg.norm(s)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera.

    ``eye`` looks at ``target`` with ``up`` roughly up; ``fov_deg`` is the vertical field of
    view; ``width × height`` pixels. Rays go through pixel centres, row 0 at the top, column
    0 at the left; ``rays()`` returns them flattened row-major (``index = row·width + col``).

    Checked on construction (``ValueError`` naming the problem): ``width`` and ``height``
    are integers >= 1 (Python or numpy integers; not bool, not 2.5) with ``width·height``
    at most :data:`MAX_RENDER_PIXELS`; ``fov_deg`` a number in ``(0, 180)``; ``eye``,
    ``target`` and ``up`` 3 finite numbers each (stored as tuples of floats), ``eye`` and
    ``target`` distinct with a finite difference, ``up`` not parallel to the view
    direction, so that every ray direction is a finite unit vector.
    """

    eye: tuple = (0.5, -1.6, 0.9)
    target: tuple = (0.5, 0.5, 0.5)
    up: tuple = (0.0, 0.0, 1.0)
    fov_deg: float = 40.0
    width: int = 256
    height: int = 256

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            if not _is_int(v):
                raise ValueError(f"camera {name} must be an integer number of pixels, got "
                                 f"{v!r:.80} ({type(v).__name__})")
        w, h = int(self.width), int(self.height)
        if w < 1 or h < 1:
            raise ValueError(f"camera resolution must be positive, got {w}x{h}")
        if w * h > MAX_RENDER_PIXELS:
            raise ValueError(f"camera resolution {w}x{h} = {w * h} pixels is too large: at "
                             f"most {MAX_RENDER_PIXELS} pixels (4096x4096) per image "
                             "(nif_cl.evaluation.camera.MAX_RENDER_PIXELS)")
        object.__setattr__(self, "width", w)
        object.__setattr__(self, "height", h)
        if not _is_real(self.fov_deg) or not 0.0 < float(self.fov_deg) < 180.0:
            raise ValueError(f"fov_deg must be a number in (0, 180), got {self.fov_deg!r:.80}")
        object.__setattr__(self, "fov_deg", float(self.fov_deg))
        for name in ("eye", "target", "up"):
            object.__setattr__(self, name, _vec3(name, getattr(self, name)))
        with np.errstate(over="ignore", invalid="ignore"):
            f = np.subtract(self.target, self.eye, dtype=np.float64)
        if not np.all(np.isfinite(f)):
            raise ValueError("camera eye and target are too far apart: target - eye "
                             "overflows float64")
        if not np.any(f):
            raise ValueError("camera eye and target must be finite and distinct")
        if _unit(np.asarray(self.up, np.float64)) is None:
            raise ValueError("camera up vector must be nonzero")
        r, u, f = self.basis()
        if not (np.isfinite(r).all() and np.isfinite(u).all() and np.isfinite(f).all()):
            raise ValueError("camera basis is not finite (eye, target or up out of range)")

    def basis(self):
        """``(right, up, forward)`` unit vectors (float64), normalised without overflow."""
        f = _unit(np.subtract(self.target, self.eye, dtype=np.float64))
        up = _unit(np.asarray(self.up, np.float64))
        c = np.cross(f, up)
        # |f x up| = sin(angle) of two unit vectors: parallel below 1e-12 (NaN too)
        if not np.linalg.norm(c) >= 1e-12:
            raise ValueError("camera up vector is parallel to the view direction")
        r = c / np.linalg.norm(c)
        u = np.cross(r, f)
        return r, u, f

    @classmethod
    def orbit(cls, lower, upper, azimuth_deg=-90.0, elevation_deg=20.0, fov_deg=40.0,
              width=256, height=256, margin=1.15, up=(0.0, 0.0, 1.0)):
        """A camera on a sphere around the box ``[lower, upper]`` that frames it whole."""
        lo, hi = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
        c = 0.5 * (lo + hi)
        r = 0.5 * np.linalg.norm(hi - lo) * margin
        dist = r / np.sin(np.radians(fov_deg) / 2)
        az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
        direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        # width / height go through unconverted: Camera checks them (int(2.5) would hide one)
        return cls(tuple(c + dist * direction), tuple(c), tuple(up), fov_deg, width, height)

    def rays(self, rows=None):
        """``(origins, directions)``, each ``(height·width, 3)`` float64, directions unit,
        row-major from the top row; ``rows=(r0, r1)``: only image rows ``r0 <= y < r1``
        (``(r1-r0)·width`` rays, bit for bit those rows of the whole image's rays)."""
        r, u, f = self.basis()
        th = np.tan(np.radians(self.fov_deg) / 2)
        aspect = self.width / self.height
        xs = ((np.arange(self.width) + 0.5) / self.width * 2 - 1) * th * aspect
        r0, r1 = (0, self.height) if rows is None else (int(rows[0]), int(rows[1]))
        if not 0 <= r0 <= r1 <= self.height:
            raise ValueError(f"rows must satisfy 0 <= r0 <= r1 <= height = {self.height}, got "
                             f"{rows!r}")
        ys = (1 - (np.arange(r0, r1) + 0.5) / self.height * 2) * th
        X, Y = np.meshgrid(xs, ys)
        d = f[None, None] + X[..., None] * r + Y[..., None] * u
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        o = np.broadcast_to(np.asarray(self.eye, np.float64), d.shape)
        return np.ascontiguousarray(o.reshape(-1, 3)), np.ascontiguousarray(d.reshape(-1, 3))

    def to_json(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}

    @classmethod
    def from_json(cls, d: dict) -> "Camera":
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})
