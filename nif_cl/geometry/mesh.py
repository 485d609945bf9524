"""Triangle meshes: per-face attributes, albedo lookup and normalization into the rest cube
(docs/design.md §1, CONVENTIONS "Mesh").  Loading a mesh (:func:`load_mesh`) is
:mod:`nif_cl.geometry.mesh_io`; its names are re-exported here.

A choice made here where docs/design.md and the paper are silent (also stated where it applies):

* **Texture sampling** (:func:`sample_texture`): bilinear between the four nearest texel
  centres, wrap-around (repeat) on both axes, OBJ/OpenGL UV convention: ``u`` to the
  right, ``v`` up, image row 0 at the top, so texel ``(row i, column j)`` of an ``H x W``
  image has its centre at ``u = (j + 0.5) / W``, ``v = 1 - (i + 0.5) / H``: the GPU
  ``GL_LINEAR`` + ``GL_REPEAT`` rule. (trimesh's ``uv_to_interpolated_color`` maps ``u`` to
  ``u * (W - 1)`` texels instead, putting the border texels' centres at ``u = 0`` and
  ``u = 1``, so it differs by up to half a texel and is not periodic with period 1.)
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Optional

import numpy as np

__all__ = [
    "Mesh",
    "NormalizeTransform",
    "load_mesh",
    "sample_texture",
    "MeshError",
    "DegenerateTrianglesWarning",
    "MissingAssetWarning",
    "SUPPORTED_FORMATS",
    "DEFAULT_COLOR",
    "DEGENERATE_RTOL",
    "MAX_EDGE",
    "MIN_EDGE",
]

ALBEDO_KINDS = ("texture", "vertex", "face", "constant")


class MeshError(ValueError):
    """A mesh (file or arrays) that cannot be used; the message names the problem."""


# --------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------


def _check_finite(name: str, a: np.ndarray, what: str = "vertex") -> None:
    """Raise MeshError naming NaN or Inf entries (how many rows, first row)."""
    if a.size == 0:
        return
    rows_nan = np.isnan(a).reshape(len(a), -1).any(axis=1)
    if rows_nan.any():
        idx = np.flatnonzero(rows_nan)
        raise MeshError(f"{name}: {idx.size} {what}(s) have NaN coordinates "
                        f"(first: {what} {idx[0]})")
    rows_inf = np.isinf(a).reshape(len(a), -1).any(axis=1)
    if rows_inf.any():
        idx = np.flatnonzero(rows_inf)
        raise MeshError(f"{name}: {idx.size} {what}(s) have Inf coordinates "
                        f"(first: {what} {idx[0]})")


def _check_faces(name: str, faces: np.ndarray, n_vertices: int) -> None:
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError(f"{name}: faces must be an (F, 3) array of triangles, got shape "
                        f"{faces.shape}")
    bad = (faces < 0) | (faces >= n_vertices)
    if bad.any():
        f, c = np.argwhere(bad)[0]
        raise MeshError(f"{name}: face indices out of range: {int(bad.sum())} index(es) "
                        f"outside [0, {n_vertices}) (first: face {f} refers to vertex "
                        f"{int(faces[f, c])})")


def _angle_weighted_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    import igl

    n = igl.per_vertex_normals(np.ascontiguousarray(vertices, dtype=np.float64),
                               np.ascontiguousarray(faces, dtype=np.int64),
                               igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_ANGLE)
    n = np.asarray(n, dtype=np.float64)
    n[~np.isfinite(n)] = 0.0  # unreferenced vertices
    return n


def sample_texture(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear, wrap-around (repeat) lookup of ``image (H, W, C)`` at ``uv (n, 2)``.

    UV convention (OBJ / OpenGL): ``u`` to the right, ``v`` up, image row 0 at the top.
    Texel ``(i, j)`` (row, column) has its centre at ``u = (j + 0.5) / W``,
    ``v = 1 - (i + 0.5) / H``; between centres the four nearest texels are blended
    bilinearly, and both axes wrap (``u`` and ``u + 1`` give the same colour), so the
    border blends with the opposite border. Returns float64 ``(n, C)``.
    """
    img = np.asarray(image)
    uv = np.asarray(uv, dtype=np.float64)
    if img.ndim != 3:
        raise ValueError(f"image must be (H, W, C), got shape {img.shape}")
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must be (n, 2), got shape {uv.shape}")
    if not np.isfinite(uv).all():
        raise ValueError(f"uv: {int((~np.isfinite(uv)).any(axis=1).sum())} non-finite "
                         "coordinate pair(s)")
    H, W = img.shape[:2]
    x = np.mod(uv[:, 0] * W - 0.5, W)
    y = np.mod((1.0 - uv[:, 1]) * H - 0.5, H)
    x0f = np.floor(x)
    y0f = np.floor(y)
    fx = (x - x0f)[:, None]
    fy = (y - y0f)[:, None]
    x0 = x0f.astype(np.int64) % W
    y0 = y0f.astype(np.int64) % H
    x1 = (x0 + 1) % W
    y1 = (y0 + 1) % H
    img = img.astype(np.float64, copy=False)
    return ((1.0 - fy) * ((1.0 - fx) * img[y0, x0] + fx * img[y0, x1])
            + fy * ((1.0 - fx) * img[y1, x0] + fx * img[y1, x1]))


# --------------------------------------------------------------------------------------
# the normalization transform
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NormalizeTransform:
    """Uniform scale + translation from mesh units to the rest cube: ``y = scale * x + offset``.

    ``resolution`` records the voxel resolution the margin was chosen for (one voxel,
    ``1 / resolution``, on each side of the longest axis). Normals are unchanged by it
    (uniform scale); lengths scale by ``scale`` (see :meth:`length_to_mesh`).
    """

    scale: float
    offset: tuple
    resolution: int

    def __post_init__(self):
        off = tuple(float(v) for v in np.asarray(self.offset, dtype=np.float64).reshape(-1))
        if len(off) != 3:
            raise ValueError(f"offset must have 3 components, got {len(off)}")
        if not (np.isfinite(self.scale) and self.scale > 0) or not np.isfinite(off).all():
            raise ValueError(f"NormalizeTransform needs a finite scale > 0 and a finite "
                             f"offset, got scale={self.scale!r}, offset={off!r}")
        object.__setattr__(self, "offset", off)
        object.__setattr__(self, "scale", float(self.scale))
        object.__setattr__(self, "resolution", int(self.resolution))

    def apply(self, x) -> np.ndarray:
        """Mesh units -> rest cube; ``x`` is ``(..., 3)``."""
        return np.asarray(x, dtype=np.float64) * self.scale + np.asarray(self.offset)

    def inverse(self, y) -> np.ndarray:
        """Rest cube -> mesh units; ``y`` is ``(..., 3)``."""
        return (np.asarray(y, dtype=np.float64) - np.asarray(self.offset)) / self.scale

    def length_to_mesh(self, d):
        """A rest-cube length (e.g. a hit distance) in mesh units."""
        return np.asarray(d, dtype=np.float64) / self.scale

    def length_to_rest(self, d):
        """A mesh-unit length in rest-cube units."""
        return np.asarray(d, dtype=np.float64) * self.scale

    def to_json(self) -> dict:
        """A JSON-serializable dict (``json.dumps`` it to store it)."""
        return {"type": "NormalizeTransform", "scale": self.scale,
                "offset": list(self.offset), "resolution": self.resolution}

    @classmethod
    def from_json(cls, data) -> "NormalizeTransform":
        """Inverse of :meth:`to_json`; accepts the dict or its JSON string."""
        if isinstance(data, (str, bytes)):
            data = json.loads(data)
        if data.get("type", "NormalizeTransform") != "NormalizeTransform":
            raise ValueError(f"not a NormalizeTransform: type={data.get('type')!r}")
        return cls(scale=float(data["scale"]), offset=tuple(data["offset"]),
                   resolution=int(data["resolution"]))


# --------------------------------------------------------------------------------------
# the mesh
# --------------------------------------------------------------------------------------


@dataclass(eq=False)
class Mesh:
    """A triangle mesh with per-face materials and an albedo source.

    Fields (validated and coerced in ``__post_init__``; bad data raises :class:`MeshError`):

    * ``vertices (V, 3) float64``, ``faces (F, 3) int64`` (indices in ``[0, V)``),
    * ``material_ids (F,) int32`` in ``[0, M)``, ``material_names`` (M names),
      ``material_colors (M, 3) float64`` constant diffuse colour per material,
    * ``vertex_normals (V, 3) float64`` unit (0 for unreferenced vertices),
    * ``albedo_kind`` one of ``"texture" | "vertex" | "face" | "constant"`` and its data:
      ``uvs (F, 3, 2)`` per face corner + ``textures`` (tuple of float32 ``(H, W, 3)``) +
      ``texture_ids (F,) int32`` (``-1``: the face uses its material colour) for
      ``"texture"``; ``vertex_colors (V, 3)`` for ``"vertex"``; ``face_colors (F, 3)`` for
      ``"face"``; nothing more for ``"constant"``. Colours are float64 RGB in ``[0, 1]``.
    * ``name`` (file stem or given), ``source`` (file path or ``None``),
      ``normals_from_file`` (whether the normals came from the file).
    """

    vertices: np.ndarray
    faces: np.ndarray
    material_ids: np.ndarray
    material_names: list
    vertex_normals: np.ndarray
    material_colors: np.ndarray
    albedo_kind: str = "constant"
    uvs: Optional[np.ndarray] = None
    textures: tuple = ()
    texture_ids: Optional[np.ndarray] = None
    vertex_colors: Optional[np.ndarray] = None
    face_colors: Optional[np.ndarray] = None
    name: str = ""
    source: Optional[str] = None
    normals_from_file: bool = False

    def __post_init__(self):
        nm = self.name or "mesh"
        v = np.ascontiguousarray(self.vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise MeshError(f"{nm}: vertices must be (V, 3), got shape {v.shape}")
        _check_finite(nm, v)
        f = np.asarray(self.faces)
        if f.size and f.dtype.kind not in "iu":
            raise MeshError(f"{nm}: faces must be integer indices, got dtype {f.dtype}")
        f = np.ascontiguousarray(f, dtype=np.int64)
        if f.size == 0:
            raise MeshError(f"{nm}: the mesh has no faces")
        _check_faces(nm, f, len(v))
        F, V = len(f), len(v)
        self.vertices, self.faces = v, f

        self.material_names = [str(s) for s in self.material_names]
        M = len(self.material_names)
        if M < 1:
            raise MeshError(f"{nm}: at least one material name is required")
        mid = np.ascontiguousarray(self.material_ids, dtype=np.int32)
        if mid.ndim != 1:
            mid = mid.reshape(-1)
        if mid.shape != (F,):
            raise MeshError(f"{nm}: material_ids must be (F,) = ({F},), got {mid.shape}")
        if mid.size and (mid.min() < 0 or mid.max() >= M):
            raise MeshError(f"{nm}: material_ids must lie in [0, {M}), got range "
                            f"[{mid.min()}, {mid.max()}]")
        self.material_ids = mid
        mc = np.ascontiguousarray(self.material_colors, dtype=np.float64)
        if mc.shape != (M, 3) or not np.isfinite(mc).all():
            raise MeshError(f"{nm}: material_colors must be finite (M, 3) = ({M}, 3), "
                            f"got {mc.shape}")
        self.material_colors = mc

        vn = np.ascontiguousarray(self.vertex_normals, dtype=np.float64)
        if vn.shape != (V, 3):
            raise MeshError(f"{nm}: vertex_normals must be (V, 3) = ({V}, 3), got {vn.shape}")
        _check_finite(nm + " (vertex normals)", vn, "normal")
        self.vertex_normals = vn

        if self.albedo_kind not in ALBEDO_KINDS:
            raise MeshError(f"{nm}: albedo_kind must be one of {ALBEDO_KINDS}, got "
                            f"{self.albedo_kind!r}")
        k = self.albedo_kind
        if k == "texture":
            if self.uvs is None or self.texture_ids is None or not len(self.textures):
                raise MeshError(f"{nm}: albedo_kind 'texture' needs uvs, textures and "
                                "texture_ids")
            uv = np.ascontiguousarray(self.uvs, dtype=np.float64)
            if uv.shape != (F, 3, 2):
                raise MeshError(f"{nm}: uvs must be (F, 3, 2) = ({F}, 3, 2), got {uv.shape}")
            _check_finite(nm + " (uvs)", uv, "face UV")
            tid = np.ascontiguousarray(self.texture_ids, dtype=np.int32)
            if tid.ndim != 1:
                tid = tid.reshape(-1)
            T = len(self.textures)
            if tid.shape != (F,) or tid.min() < -1 or tid.max() >= T:
                raise MeshError(f"{nm}: texture_ids must be (F,) in [-1, {T})")
            texs = []
            for t in self.textures:
                t = np.ascontiguousarray(t, dtype=np.float32)
                if t.ndim != 3 or t.shape[2] != 3 or t.shape[0] < 1 or t.shape[1] < 1:
                    raise MeshError(f"{nm}: textures must be (H, W, 3), got {t.shape}")
                texs.append(t)
            self.uvs, self.texture_ids, self.textures = uv, tid, tuple(texs)
        if k == "vertex":
            if self.vertex_colors is None:
                raise MeshError(f"{nm}: albedo_kind 'vertex' needs vertex_colors")
            vc = np.ascontiguousarray(self.vertex_colors, dtype=np.float64)
            if vc.shape != (V, 3) or not np.isfinite(vc).all():
                raise MeshError(f"{nm}: vertex_colors must be finite (V, 3) = ({V}, 3)")
            self.vertex_colors = vc
        if k == "face":
            if self.face_colors is None:
                raise MeshError(f"{nm}: albedo_kind 'face' needs face_colors")
            fc = np.ascontiguousarray(self.face_colors, dtype=np.float64)
            if fc.shape != (F, 3) or not np.isfinite(fc).all():
                raise MeshError(f"{nm}: face_colors must be finite (F, 3) = ({F}, 3)")
            self.face_colors = fc

    # -- properties ----------------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @property
    def n_materials(self) -> int:
        return len(self.material_names)

    @property
    def bounds(self) -> np.ndarray:
        """``(2, 3)``: per-axis minimum and maximum over the vertices that faces use."""
        used = self.vertices[np.unique(self.faces)]
        return np.stack([used.min(axis=0), used.max(axis=0)])

    @property
    def nbytes(self) -> int:
        """Host bytes of the vertex, index and attribute arrays (textures included)."""
        total = 0
        for a in (self.vertices, self.faces, self.material_ids, self.vertex_normals,
                  self.material_colors, self.uvs, self.texture_ids, self.vertex_colors,
                  self.face_colors):
            if a is not None:
                total += a.nbytes
        return int(total + sum(t.nbytes for t in self.textures))

    # -- albedo --------------------------------------------------------------------------
    def albedo_at(self, face_ids, barycentrics) -> np.ndarray:
        """Albedo (float64 RGB in ``[0, 1]``, shape ``(n, 3)``) at surface points.

        ``face_ids (n,)`` integer, ``barycentrics (n, 3)`` weights of the face's vertices
        0, 1, 2 (used as given, not renormalized). A face id of ``-1`` (the project's miss
        sentinel) gives albedo 0 and its barycentrics are ignored; any other id outside
        ``[0, F)`` raises ``ValueError``. Textures are sampled by :func:`sample_texture`
        (bilinear, wrap-around) at the barycentric interpolation of the corner UVs.
        """
        fid = np.asarray(face_ids)
        if fid.size and fid.dtype.kind not in "iu":
            raise ValueError(f"face_ids must be integers, got dtype {fid.dtype}")
        fid = fid.astype(np.int64).reshape(-1)
        bary = np.asarray(barycentrics, dtype=np.float64)
        if bary.shape != (len(fid), 3):
            raise ValueError(f"barycentrics must be (n, 3) = ({len(fid)}, 3), got "
                             f"{bary.shape}")
        F = self.n_faces
        bad = (fid < -1) | (fid >= F)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"face_ids out of range: {int(bad.sum())} id(s) outside "
                             f"[0, {F}) and not -1 (first: index {i}, id {fid[i]})")
        out = np.zeros((len(fid), 3), dtype=np.float64)
        hit = fid >= 0
        if not hit.any():
            return out
        f = fid[hit]
        b = bary[hit]
        if not np.isfinite(b).all():
            raise ValueError("barycentrics of hit faces must be finite")
        const = self.material_colors[self.material_ids[f]]
        k = self.albedo_kind
        if k == "constant":
            col = const
        elif k == "face":
            col = self.face_colors[f]
        elif k == "vertex":
            vc = self.vertex_colors[self.faces[f]]  # (n, 3 corners, 3 rgb)
            col = np.einsum("nc,ncj->nj", b, vc)
        else:
            col = const.copy()
            uv = np.einsum("nc,ncj->nj", b, self.uvs[f])
            tid = self.texture_ids[f]
            for t in np.unique(tid):
                if t < 0:
                    continue
                sel = tid == t
                col[sel] = sample_texture(self.textures[t], uv[sel])
        out[hit] = np.clip(col, 0.0, 1.0)
        return out

    # -- derived meshes ------------------------------------------------------------------
    def copy_with(self, **changes) -> "Mesh":
        """A new Mesh with some fields replaced, everything else shared (faces, materials,
        UVs, textures, colours). Used e.g. to forward-deform the vertices.

        When ``vertices`` is replaced and ``vertex_normals`` is not given, the normals are
        recomputed (angle-weighted) for the new geometry, since the old ones would be
        stale; pass ``vertex_normals=`` to keep or transform them yourself. New vertices
        must have the same count (``(V, 3)``) unless ``faces`` is also given.
        """
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise TypeError(f"copy_with: unknown field(s) {sorted(unknown)}")
        if "vertices" in changes:
            v = np.asarray(changes["vertices"], dtype=np.float64)
            if "faces" not in changes and v.shape != self.vertices.shape:
                raise MeshError(f"copy_with: vertices must keep shape {self.vertices.shape}, "
                                f"got {v.shape}")
            changes["vertices"] = v
            if "vertex_normals" not in changes:
                _check_finite(self.name or "mesh", v.reshape(-1, 3))
                faces = np.asarray(changes.get("faces", self.faces), dtype=np.int64)
                changes["vertex_normals"] = _angle_weighted_normals(v, faces)
                changes.setdefault("normals_from_file", False)
        return dataclasses.replace(self, **changes)

    def normalized(self, resolution: int) -> tuple["Mesh", NormalizeTransform]:
        """Scale uniformly and translate into the rest cube ``[0, 1]^3``.

        The bounding box (of the vertices faces use) is centred at ``(0.5, 0.5, 0.5)`` and
        its longest extent maps to ``1 - 2 / resolution``: a margin of exactly one voxel on
        both ends of the longest axis, more on the others. ``resolution`` must be an
        integer >= 3 (at 2 the margin would leave nothing). Normals are unchanged.
        """
        if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
            raise ValueError(f"resolution must be an integer, got {resolution!r}")
        R = int(resolution)
        if R < 3:
            raise ValueError(f"resolution must be >= 3 to leave room for a one-voxel "
                             f"margin on both sides, got {R}")
        lo, hi = self.bounds
        extent = float((hi - lo).max())
        if not extent > 0:
            raise MeshError(f"{self.name or 'mesh'}: zero bounding-box extent, cannot "
                            "normalize")
        scale = (1.0 - 2.0 / R) / extent
        centre = 0.5 * (lo + hi)
        offset = 0.5 - scale * centre
        tf = NormalizeTransform(scale=scale, offset=tuple(offset), resolution=R)
        return self.copy_with(vertices=tf.apply(self.vertices),
                              vertex_normals=self.vertex_normals), tf

    def to_trimesh(self):
        """A ``trimesh.Trimesh`` of the geometry (no processing, no visuals)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def __repr__(self):
        return (f"Mesh(name={self.name!r}, V={self.n_vertices}, F={self.n_faces}, "
                f"materials={self.material_names}, albedo_kind={self.albedo_kind!r})")


# --------------------------------------------------------------------------------------
# loading: nif_cl.geometry.mesh_io, re-exported; it imports the names above, so it is
# imported here, at the end
# --------------------------------------------------------------------------------------

from .mesh_io import (DEFAULT_COLOR, DEGENERATE_RTOL, MAX_EDGE, MIN_EDGE,  # noqa: E402
                      SUPPORTED_FORMATS, DegenerateTrianglesWarning, MissingAssetWarning,
                      load_mesh)
