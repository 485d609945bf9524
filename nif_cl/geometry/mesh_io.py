"""Loading triangle meshes into a :class:`~nif_cl.geometry.mesh.Mesh` (docs/design.md §1, CONVENTIONS
"Mesh"): :func:`load_mesh`, with the file checks and the assembly of a Mesh from the parts of
a trimesh scene.  :mod:`nif_cl.geometry.mesh` re-exports its public names.

``load_mesh`` reads anything trimesh reads among OBJ / PLY / GLB / GLTF / OFF / STL (or
takes a ``trimesh.Trimesh``, a ``trimesh.Scene``, a ``(vertices, faces)`` tuple or an
existing ``Mesh``) and returns a ``Mesh`` of flat float64 / int64 arrays.

Choices made here where docs/design.md and the paper are silent (each is also stated where it
applies):

* **Materials.** Files are read with ``trimesh.load_scene(process=False)``: trimesh keeps
  one geometry per material there, whereas ``load_mesh`` merges them and packs textures into
  an atlas, losing the ids. Every scene-graph instance of a geometry is baked with its node
  transform. A part's material key is its material's name when it has a named material,
  else the geometry's name. Parts with the same key share a material id. An OBJ without
  ``usemtl`` but with two or more ``g`` groups (else ``o`` objects) gets one material per
  group (object), named as the file names it. For OBJ files the ids follow the order of
  first ``usemtl`` (``g``/``o``) in the file; otherwise (and for materials the OBJ never
  names) the order of first appearance in the scene graph.
* **Welding.** ``process=False`` keeps trimesh from silently deleting NaN vertices and the
  faces that use them, but it also leaves vertices split at UV seams (OBJ) or not shared at
  all (STL). ``load_mesh(weld=True)`` (default) therefore merges vertices whose position --
  and file normal and vertex colour, where the file has them -- are bit-identical. UVs are
  per face corner, so welding never touches them; the textured dragon becomes closed. Order
  of first occurrence is kept.
* **Degenerate triangles** (twice the area <= ``DEGENERATE_RTOL`` x the square of the
  triangle's longest edge, which includes repeated vertices) are dropped after welding with
  a :class:`DegenerateTrianglesWarning` saying how many; every per-face array stays aligned.
  Unreferenced vertices stay (their generated normal is 0).  The test (and the normals)
  square areas in float64: a mesh where that overflows (edges beyond about ``MAX_EDGE``
  = 1e77) is refused as "coordinates too large", one whose longest edge is below
  ``MIN_EDGE`` (1e-75, where it underflows) as "coordinates too small", not as degenerate.
* **File checks.** An OBJ must be UTF-8 text and a PLY's vertices must have ``x``, ``y``
  and ``z``; otherwise :class:`MeshError` says so (trimesh itself would fail with a
  missing-module or ``KeyError`` message).
* **Normals.** The file's vertex normals when it has them (re-normalized; a zero-length one
  falls back to the generated one), else ``igl.per_vertex_normals`` with *angle* weighting
  (insensitive to how a surface is triangulated). A mirroring node transform flips the
  winding of its faces so outward stays outward; normals go through the inverse transpose.
* **Albedo**, one kind per mesh, in priority order: ``"texture"`` when any material has a
  texture image and UVs, ``"vertex"`` for vertex colours, ``"face"`` for face colours, else
  ``"constant"`` (one colour per material). Faces of parts that lack the chosen source use
  their material's constant colour. A material's constant colour is the MTL ``Kd`` (exact
  floats), a glTF ``baseColorFactor`` (white when absent, the glTF default), another trimesh
  material's diffuse colour, else the mean of the part's vertex/face colours, else
  ``DEFAULT_COLOR``. OBJ textures are used as they are (``Kd`` is not multiplied in, as
  most viewers do); glTF textures are multiplied by ``baseColorFactor`` (the glTF rule).
  Colours are kept as stored in the file (sRGB-encoded values, no linearization); alpha is
  dropped. Textures are stored as float32 ``(H, W, 3)`` in ``[0, 1]`` (value / 255).
* **Missing assets.** trimesh silently drops a ``map_Kd`` texture it cannot read (the
  material keeps no image; when its own ``load_mesh`` packs several materials into one
  atlas, the missing texture becomes a 2x2 patch of the ``Kd`` colour) and silently
  ignores a missing MTL file (an OBJ with UVs then gets a uniform 2x2 placeholder
  texture). For OBJ files ``load_mesh`` checks both: by default (``on_missing="raise"``)
  it raises :class:`MeshError` naming the file; ``on_missing="warn"`` warns
  (:class:`MissingAssetWarning`) and uses the material's constant colour instead. Any
  texture that is a uniform 2x2 image (trimesh's placeholder, also seen when a caller
  hands over a trimesh it loaded itself) gets a warning and becomes that constant colour,
  which loses nothing.
"""
from __future__ import annotations

import errno
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from .mesh import Mesh, MeshError, _angle_weighted_normals, _check_faces, _check_finite

__all__ = [
    "load_mesh",
    "DegenerateTrianglesWarning",
    "MissingAssetWarning",
    "SUPPORTED_FORMATS",
    "DEFAULT_COLOR",
    "DEGENERATE_RTOL",
    "MAX_EDGE",
    "MIN_EDGE",
]

#: File extensions ``load_mesh`` accepts (lower case).
SUPPORTED_FORMATS = (".obj", ".ply", ".glb", ".gltf", ".off", ".stl")
#: Constant albedo of a material for which the file gives no colour at all.
DEFAULT_COLOR = (0.8, 0.8, 0.8)
#: A triangle is degenerate when ``|e1 x e2| <= DEGENERATE_RTOL * max_edge**2``.
DEGENERATE_RTOL = 1e-12
#: Supported edge lengths: the area test squares ``|e1 x e2|`` (edge length to the 4th
#: power), which overflows float64 beyond about 1e77 and underflows below about 1e-77;
#: a mesh outside ``[MIN_EDGE, MAX_EDGE]`` is refused as "coordinates too large/small".
MAX_EDGE = 1e77
MIN_EDGE = 1e-75


class DegenerateTrianglesWarning(UserWarning):
    """Zero-area triangles were dropped while loading a mesh."""


class MissingAssetWarning(UserWarning):
    """A material file or texture referenced by a mesh file is missing or unreadable."""


# --------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------


def _as_rgb01(colors) -> np.ndarray:
    """trimesh colours (uint8 RGBA, or floats) -> float64 RGB in [0, 1]."""
    c = np.asarray(colors)
    if c.dtype.kind in "ui":
        c = c.astype(np.float64) / 255.0
    else:
        c = c.astype(np.float64)
    return np.clip(c[..., :3], 0.0, 1.0)


def _image_to_float(image) -> np.ndarray:
    """A PIL image (or array) -> float32 (H, W, 3) in [0, 1]; alpha dropped."""
    if hasattr(image, "convert"):
        arr = np.asarray(image.convert("RGB"))
    else:
        arr = np.asarray(image)
        if arr.ndim == 2:
            arr = np.repeat(arr[:, :, None], 3, axis=2)
        arr = arr[:, :, :3]
    if arr.dtype.kind in "ui":
        out = arr.astype(np.float32) / np.float32(255.0)
    else:
        out = arr.astype(np.float32)
    if out.ndim != 3 or out.shape[2] != 3 or out.shape[0] < 1 or out.shape[1] < 1:
        raise MeshError(f"texture must be an (H, W, 3) image, got shape {out.shape}")
    return np.ascontiguousarray(np.clip(out, 0.0, 1.0))


def _normalize_rows(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    length = np.linalg.norm(n, axis=1)
    ok = length > 0
    out = np.zeros_like(n)
    out[ok] = n[ok] / length[ok, None]
    return out, ok


# --------------------------------------------------------------------------------------
# assembling a Mesh from parts
# --------------------------------------------------------------------------------------


@dataclass
class _Part:
    vertices: np.ndarray  # (n, 3)
    faces: np.ndarray  # (f, 3)
    material: str
    color: Optional[np.ndarray] = None  # (3,) constant colour, None = derive
    normals: Optional[np.ndarray] = None  # (n, 3)
    uv: Optional[np.ndarray] = None  # (n, 2) per vertex
    texture: Optional[np.ndarray] = None  # float32 (H, W, 3)
    texture_key: Optional[int] = None
    vertex_colors: Optional[np.ndarray] = None  # (n, 3)
    face_colors: Optional[np.ndarray] = None  # (f, 3)
    label: str = ""


def _weld(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique rows of ``keys`` in order of first occurrence: (first index, old->new map)."""
    keys = np.ascontiguousarray(keys + 0.0)  # -0.0 -> 0.0 so both weld
    _, first, inv = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return first[order], rank[inv]


def _assemble(parts: Sequence[_Part], name: str, source: Optional[str], weld: bool,
              material_order: Sequence[str] = ()) -> Mesh:
    parts = [p for p in parts if len(p.faces)]
    if not parts:
        raise MeshError(f"{name}: the mesh has no faces")
    # validate each part on its own, so messages can name the file's own indices
    for p in parts:
        lab = name if len(parts) == 1 else f"{name} [{p.label or p.material}]"
        if p.vertices.ndim != 2 or p.vertices.shape[1] != 3:
            raise MeshError(f"{lab}: vertices must be (V, 3), got shape {p.vertices.shape}")
        _check_finite(lab, p.vertices)
        _check_faces(lab, p.faces, len(p.vertices))
        if p.uv is not None:
            _check_finite(lab + " (UVs)", p.uv, "UV")
        if p.normals is not None:
            _check_finite(lab + " (normals)", p.normals, "normal")

    # materials in order: the hint first (those present), then first appearance
    present = []
    for p in parts:
        if p.material not in present:
            present.append(p.material)
    names = [m for m in material_order if m in present]
    names += [m for m in present if m not in names]
    mat_index = {m: i for i, m in enumerate(names)}
    colors = np.empty((len(names), 3))
    for i, m in enumerate(names):
        mine = [p for p in parts if p.material == m]
        c = next((p.color for p in mine if p.color is not None), None)
        if c is None:
            samples = [p.vertex_colors for p in mine if p.vertex_colors is not None]
            samples += [p.face_colors for p in mine if p.face_colors is not None]
            c = np.concatenate(samples).mean(axis=0) if samples else DEFAULT_COLOR
        colors[i] = np.clip(np.asarray(c, dtype=np.float64)[:3], 0.0, 1.0)

    textured = [p for p in parts if p.texture is not None and p.uv is not None]
    if textured:
        kind = "texture"
    elif any(p.vertex_colors is not None for p in parts):
        kind = "vertex"
    elif any(p.face_colors is not None for p in parts):
        kind = "face"
    else:
        kind = "constant"

    tex_list, tex_index = [], {}
    for p in textured:
        key = p.texture_key if p.texture_key is not None else id(p.texture)
        if key not in tex_index:
            tex_index[key] = len(tex_list)
            tex_list.append(p.texture)

    V_all, F_all, mid_all, N_all, hasN_all = [], [], [], [], []
    uv_all, tid_all, vc_all, fc_all = [], [], [], []
    any_normals = any(p.normals is not None for p in parts)
    off = 0
    for p in parts:
        n, nf = len(p.vertices), len(p.faces)
        V_all.append(np.asarray(p.vertices, dtype=np.float64))
        F_all.append(np.asarray(p.faces, dtype=np.int64) + off)
        mid = mat_index[p.material]
        mid_all.append(np.full(nf, mid, dtype=np.int32))
        if any_normals:
            N_all.append(np.zeros((n, 3)) if p.normals is None
                         else np.asarray(p.normals, dtype=np.float64))
            hasN_all.append(np.full(n, p.normals is not None))
        if kind == "texture":
            if p.texture is not None and p.uv is not None:
                uv_all.append(np.asarray(p.uv, dtype=np.float64)[p.faces])
                key = p.texture_key if p.texture_key is not None else id(p.texture)
                tid_all.append(np.full(nf, tex_index[key], dtype=np.int32))
            else:
                uv_all.append(np.zeros((nf, 3, 2)))
                tid_all.append(np.full(nf, -1, dtype=np.int32))
        if kind == "vertex":
            vc_all.append(np.broadcast_to(colors[mid], (n, 3)) if p.vertex_colors is None
                          else np.asarray(p.vertex_colors, dtype=np.float64))
        if kind == "face":
            fc_all.append(np.broadcast_to(colors[mid], (nf, 3)) if p.face_colors is None
                          else np.asarray(p.face_colors, dtype=np.float64))
        off += n

    V = np.concatenate(V_all)
    Fc = np.concatenate(F_all)
    mids = np.concatenate(mid_all)
    N = np.concatenate(N_all) if any_normals else None
    hasN = np.concatenate(hasN_all) if any_normals else None
    VC = np.clip(np.concatenate(vc_all), 0, 1) if kind == "vertex" else None
    FC = np.clip(np.concatenate(fc_all), 0, 1) if kind == "face" else None
    UV = np.concatenate(uv_all) if kind == "texture" else None
    TID = np.concatenate(tid_all) if kind == "texture" else None

    if weld:
        cols = [V]
        if N is not None:
            cols += [N, hasN[:, None].astype(np.float64)]
        if VC is not None:
            cols.append(VC)
        keep, remap = _weld(np.concatenate(cols, axis=1))
        V = V[keep]
        Fc = remap[Fc]
        if N is not None:
            N, hasN = N[keep], hasN[keep]
        if VC is not None:
            VC = VC[keep]

    # degenerate triangles
    p0, p1, p2 = V[Fc[:, 0]], V[Fc[:, 1]], V[Fc[:, 2]]
    with np.errstate(over="ignore", invalid="ignore", under="ignore"):
        cross = np.linalg.norm(np.cross(p1 - p0, p2 - p0), axis=1)
        longest2 = np.max(np.stack([((p1 - p0) ** 2).sum(1), ((p2 - p1) ** 2).sum(1),
                                    ((p0 - p2) ** 2).sum(1)]), axis=0)
    over = ~(np.isfinite(cross) & np.isfinite(longest2))
    if over.any():
        i = int(np.flatnonzero(over)[0])
        raise MeshError(f"{name}: coordinates too large: the squared areas of "
                        f"{int(over.sum())} of {len(Fc)} triangles overflow float64 (largest "
                        f"|coordinate| {float(np.abs(V).max()):.3g}; first triangle {i}); "
                        f"edges must stay below about {MAX_EDGE:g}: rescale the mesh")
    with np.errstate(over="ignore", invalid="ignore"):
        longest_edge = float(max(np.abs(p1 - p0).max(), np.abs(p2 - p1).max(),
                                 np.abs(p0 - p2).max()))
    if 0 < longest_edge < MIN_EDGE:
        raise MeshError(f"{name}: coordinates too small: the squared areas of its "
                        f"triangles underflow float64 (longest edge component "
                        f"{longest_edge:.3g}; the longest edge must be at least about "
                        f"{MIN_EDGE:g}): rescale the mesh")
    degenerate = cross <= DEGENERATE_RTOL * longest2
    n_deg = int(degenerate.sum())
    if n_deg:
        if n_deg == len(Fc):
            raise MeshError(f"{name}: all {n_deg} triangles are degenerate (zero area)")
        warnings.warn(f"{name}: dropped {n_deg} degenerate (zero-area) triangle(s) of "
                      f"{len(Fc)}", DegenerateTrianglesWarning, stacklevel=3)
        keepf = ~degenerate
        Fc, mids = Fc[keepf], mids[keepf]
        if UV is not None:
            UV, TID = UV[keepf], TID[keepf]
        if FC is not None:
            FC = FC[keepf]

    gen = _angle_weighted_normals(V, Fc)
    from_file = False
    if N is not None:
        Nn, ok = _normalize_rows(N)
        use = hasN & ok
        gen[use] = Nn[use]
        from_file = bool(use.all())
    return Mesh(vertices=V, faces=Fc, material_ids=mids, material_names=names,
                vertex_normals=gen, material_colors=colors, albedo_kind=kind, uvs=UV,
                textures=tuple(tex_list), texture_ids=TID, vertex_colors=VC,
                face_colors=FC, name=name, source=source, normals_from_file=from_file)


# --------------------------------------------------------------------------------------
# trimesh -> parts
# --------------------------------------------------------------------------------------


def _has_file_normals(geom) -> bool:
    """Whether trimesh holds vertex normals it read (not ones it would compute lazily)."""
    try:
        return "vertex_normals" in geom._cache.cache and \
            np.shape(geom._cache.cache["vertex_normals"]) == np.shape(geom.vertices)
    except Exception:  # trimesh internals moved: fall back to generated normals
        return False


def _material_info(visual):
    """(material name or None, constant colour or None, texture image or None,
    'is PBR')."""
    mat = getattr(visual, "material", None)
    if mat is None:
        return None, None, None, False
    name = getattr(mat, "name", None) or None
    cls = type(mat).__name__
    if cls == "PBRMaterial":
        factor = getattr(mat, "baseColorFactor", None)
        color = _as_rgb01(factor) if factor is not None else np.ones(3)
        return name, color, getattr(mat, "baseColorTexture", None), True
    kw = getattr(mat, "kwargs", None) or {}
    kd = kw.get("kd", None)
    if kd is not None and np.size(kd) >= 3:
        color = np.clip(np.asarray(kd, dtype=np.float64)[:3], 0, 1)
    elif getattr(mat, "diffuse", None) is not None:
        color = _as_rgb01(mat.diffuse)
    else:
        color = None
    return name, color, getattr(mat, "image", None), False


def _parts_from_geometry(geom, transform, geom_name, textures_cache, label):
    import trimesh

    V = np.asarray(geom.vertices, dtype=np.float64)
    F = np.asarray(geom.faces, dtype=np.int64).reshape(-1, 3)
    N = np.asarray(geom.vertex_normals, dtype=np.float64) if _has_file_normals(geom) \
        else None
    T = np.asarray(transform, dtype=np.float64) if transform is not None else np.eye(4)
    if not np.array_equal(T, np.eye(4)):
        A, t = T[:3, :3], T[:3, 3]
        V = V @ A.T + t  # NaN/Inf stay non-finite and are reported by _assemble
        if N is not None:
            N = N @ np.linalg.inv(A)
        if np.linalg.det(A) < 0:
            F = F[:, ::-1]

    visual = geom.visual
    kind = getattr(visual, "kind", None)
    mname, color, image, is_pbr = _material_info(visual)
    uv = None
    tex = None
    tkey = None
    if isinstance(visual, trimesh.visual.texture.TextureVisuals):
        if getattr(visual, "uv", None) is not None and image is not None:
            uv = np.asarray(visual.uv, dtype=np.float64)[:, :2]
            tkey = (id(image), tuple(np.round(color, 12)) if is_pbr else None)
            if tkey not in textures_cache:
                t = _image_to_float(image)
                if is_pbr:
                    t = t * color.astype(np.float32)[None, None, :]
                textures_cache[tkey] = t
            tex = textures_cache[tkey]
            if tex.shape[:2] == (2, 2) and np.ptp(tex.reshape(-1, 3), axis=0).max() == 0:
                warnings.warn(f"{label}: the texture of material {mname!r} is a uniform "
                              "2x2 image -- trimesh's placeholder for a texture (or MTL) it "
                              "could not load? Using its colour as a constant instead.",
                              MissingAssetWarning, stacklevel=4)
                color = tex[0, 0].astype(np.float64)
                uv, tex, tkey = None, None, None
    vc = fc = None
    if kind == "vertex":
        vc = _as_rgb01(visual.vertex_colors)
    elif kind == "face":
        fc = _as_rgb01(visual.face_colors)
    return _Part(vertices=V, faces=F, material=mname or geom_name, color=color,
                 normals=N, uv=uv, texture=tex, texture_key=tkey if tex is not None else None,
                 vertex_colors=vc, face_colors=fc, label=geom_name)


def _parts_from_scene(scene, label):
    import trimesh

    parts, skipped = [], []
    cache: dict = {}
    for node in scene.graph.nodes_geometry:
        transform, gname = scene.graph[node]
        geom = scene.geometry[gname]
        if not isinstance(geom, trimesh.Trimesh):
            skipped.append(f"{gname} ({type(geom).__name__})")
            continue
        parts.append(_parts_from_geometry(geom, transform, str(gname), cache, label))
    if skipped:
        warnings.warn(f"{label}: ignored non-triangle geometry: {', '.join(skipped)}",
                      UserWarning, stacklevel=3)
    return parts


# --------------------------------------------------------------------------------------
# OBJ asset checks
# --------------------------------------------------------------------------------------


def _read_text(path: Path) -> str:
    return path.read_bytes().decode("utf-8", errors="replace")


def _first_names(keyword: str, text: str) -> list:
    out = []
    for m in re.finditer(rf"^[ \t]*{keyword}[ \t]+(.+?)[ \t]*$", text, re.M):
        if m.group(1) not in out:
            out.append(m.group(1))
    return out


def _obj_assets(path: Path, on_missing: str):
    """Check the MTL files and ``map_Kd`` textures an OBJ names; pick its material split.

    Returns ``(map_kd, order, split)``: material name -> (texture path as written,
    resolved Path, MTL path); the material names in file order; and extra
    ``load_scene`` arguments. Materials come from ``usemtl``; an OBJ without any
    ``usemtl`` but with two or more ``g`` groups (else ``o`` objects) uses those as
    materials, named as the ``g``/``o`` line names them. ``mtllib`` takes the rest of
    its line as one file name, as trimesh does; trimesh reads only the first ``mtllib``.
    """
    text = _read_text(path)
    usemtl = _first_names("usemtl", text)
    split: dict = {}
    order = usemtl
    if not usemtl:
        groups, objects = _first_names("g", text), _first_names("o", text)
        if len(groups) >= 2:
            split, order = {"split_groups": True}, groups
        elif len(objects) >= 2:
            split, order = {"split_objects": True}, objects
    map_kd = {}
    libs = _first_names("mtllib", text)
    if len(libs) > 1:
        warnings.warn(f"{path}: {len(libs)} mtllib lines; trimesh reads only the first "
                      f"({libs[0]!r}), materials of the others are lost",
                      MissingAssetWarning, stacklevel=3)
    for lib in libs[:1]:
        mtl = path.parent / lib
        if not mtl.is_file():
            _missing(on_missing, f"{path}: material library {lib!r} (mtllib) not "
                     f"found at {mtl}")
            continue
        current = None
        for line in _read_text(mtl).splitlines():
            s = line.strip()
            low = s.lower()
            if low.startswith("newmtl"):
                current = s[6:].strip()
            elif low.startswith("map_kd") and current is not None:
                tex = s[6:].strip()
                map_kd[current] = (tex, mtl.parent / tex, mtl)
    return map_kd, order, split


def _check_obj_text(path: Path) -> None:
    """An OBJ is UTF-8 (or ASCII) text; anything else (binary data, another encoding) is
    refused here, naming the first offending byte, rather than by whatever trimesh trips
    over (it needs the optional ``charset_normalizer`` to guess other encodings)."""
    raw = path.read_bytes()
    try:
        raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        kind = "binary data" if b"\0" in raw else "text in another encoding"
        raise MeshError(f"{path} is not a text OBJ file: byte {exc.start} (0x{raw[exc.start]:02x}) "
                        f"is not valid UTF-8 (the file looks like {kind}; OBJ is a UTF-8 "
                        "text format)") from None


def _check_ply_header(path: Path) -> None:
    """A PLY's ``vertex`` element must have ``x``, ``y`` and ``z`` properties (trimesh
    otherwise fails with ``KeyError: 'z'``); a file without a ``ply`` header line is not
    a PLY file."""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    if not head.startswith(b"ply"):
        raise MeshError(f"{path} is not a PLY file (it does not start with 'ply')")
    end = head.find(b"end_header")
    if end < 0:
        return  # trimesh reports the truncated / oversized header
    element, props = None, {}
    for line in head[:end].decode("ascii", errors="replace").splitlines():
        w = line.split()
        if len(w) >= 2 and w[0] == "element":
            element = w[1]
            props.setdefault(element, [])
        elif len(w) >= 3 and w[0] == "property" and element is not None:
            props[element].append(w[-1])
    if "vertex" in props:
        missing = [c for c in ("x", "y", "z") if c not in props["vertex"]]
        if missing:
            have = ", ".join(props["vertex"]) or "none"
            raise MeshError(f"{path}: the PLY vertices have no {', '.join(missing)} "
                            f"propert{'y' if len(missing) == 1 else 'ies'} (they have: {have}); "
                            "a mesh needs 3-D vertices x, y, z")


def _missing(on_missing: str, msg: str) -> None:
    if on_missing == "raise":
        raise MeshError(msg + " (pass on_missing='warn' to load it without)")
    warnings.warn(msg, MissingAssetWarning, stacklevel=4)


# --------------------------------------------------------------------------------------
# public loader
# --------------------------------------------------------------------------------------


def load_mesh(source, *, weld: bool = True, on_missing: str = "raise",
              name: Optional[str] = None) -> Mesh:
    """Load a triangle mesh with materials and albedo into a :class:`Mesh`.

    ``source``: a path (``str`` / ``os.PathLike``; formats :data:`SUPPORTED_FORMATS`), a
    ``trimesh.Trimesh``, a ``trimesh.Scene``, a ``(vertices, faces)`` tuple, or a
    :class:`Mesh` (returned unchanged). ``weld`` (default True) merges bit-identical
    vertices (see the module docstring). ``on_missing`` (``"raise"`` default, or
    ``"warn"``): what to do when an OBJ's MTL file or ``map_Kd`` texture is missing or
    unreadable. ``name`` defaults to the file stem.

    Errors: a missing file raises ``FileNotFoundError`` naming the path; an unsupported
    extension, a file trimesh cannot parse, no triangle faces, NaN/Inf vertices or face
    indices out of range raise :class:`MeshError` (a ``ValueError``) naming the problem.
    """
    import trimesh

    if on_missing not in ("raise", "warn"):
        raise ValueError(f"on_missing must be 'raise' or 'warn', got {on_missing!r}")
    if isinstance(source, Mesh):
        return source
    order: Sequence[str] = ()
    src_path = None
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        src_path = str(path)
        label = name or path.stem
        if not path.exists():
            raise FileNotFoundError(errno.ENOENT, "mesh file not found", str(path))
        if path.is_dir():
            raise MeshError(f"{path} is a directory, not a mesh file")
        ext = path.suffix.lower()
        if ext not in SUPPORTED_FORMATS:
            raise MeshError(f"unsupported mesh format {ext or '(no extension)'!r} for "
                            f"{path}; supported: {', '.join(SUPPORTED_FORMATS)}")
        map_kd, split = {}, {}
        if ext == ".obj":
            _check_obj_text(path)
            map_kd, order, split = _obj_assets(path, on_missing)
        elif ext == ".ply":
            _check_ply_header(path)
        try:
            scene = trimesh.load_scene(str(path), process=False, **split)
        except IndexError as exc:
            raise MeshError(f"could not load {path}: a face index is out of range "
                            f"(trimesh: IndexError: {exc})") from exc
        except ImportError as exc:
            raise MeshError(f"could not load {path}: trimesh needs the optional module "
                            f"{getattr(exc, 'name', None) or exc} to read this file (is it a "
                            f"valid {ext[1:].upper()} file?)") from exc
        except Exception as exc:
            raise MeshError(f"could not load {path}: {type(exc).__name__}: {exc}") from exc
        if map_kd:  # textures named by the MTL that trimesh did not load
            for geom in scene.geometry.values():
                mat = getattr(getattr(geom, "visual", None), "material", None)
                mname = getattr(mat, "name", None)
                if mname in map_kd and getattr(mat, "image", None) is None:
                    tex, resolved, mtl = map_kd[mname]
                    why = "does not exist" if not resolved.is_file() else \
                        "could not be read (map_Kd options are not supported)"
                    _missing(on_missing, f"{path}: texture {tex!r} (map_Kd of material "
                             f"{mname!r} in {mtl.name}) {why}; looked at {resolved}")
        parts = _parts_from_scene(scene, label)
    elif isinstance(source, trimesh.Scene):
        label = name or "scene"
        parts = _parts_from_scene(source, label)
    elif isinstance(source, trimesh.Trimesh):
        label = name or str(source.metadata.get("name", "") or "mesh")
        parts = [_parts_from_geometry(source, None, "default", {}, label)]
    elif isinstance(source, tuple) and len(source) == 2:
        label = name or "mesh"
        v = np.asarray(source[0], dtype=np.float64)
        f = np.asarray(source[1])
        if f.size and f.dtype.kind not in "iu":
            raise MeshError(f"{label}: faces must be integer indices, got dtype {f.dtype}")
        if f.ndim == 0:     # a scalar (np.array(0), a plain int) has no len()
            raise MeshError(f"{label}: faces must be an (F, 3) array of triangles, got a "
                            f"scalar (shape {f.shape})")
        parts = [_Part(vertices=v, faces=f.astype(np.int64).reshape(-1, 3) if f.size == 0
                       else f.astype(np.int64), material="default")]
    else:
        raise TypeError(f"load_mesh: cannot load a {type(source).__name__}; pass a path, "
                        "trimesh.Trimesh, trimesh.Scene, (vertices, faces) or Mesh")
    if not any(len(p.faces) for p in parts):
        raise MeshError(f"{label}: the mesh has no faces"
                        + (f" ({src_path})" if src_path else ""))
    return _assemble(parts, label, src_path, weld, order)
