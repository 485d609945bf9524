"""Bundled scenes: ``names()``, ``load(name)``, ``path(name)`` (sources and licences in
``CREDITS`` next to this file).

* ``"default"`` -- procedural, built in code (no file): a square column standing on a base
  along ``+z``, three rings around it and a sphere on top. Four materials (``base``,
  ``column``, ``rings``, ``sphere``), vertex colours (checkers and stripes), every part a
  closed, outward-oriented surface; about 6.5 k triangles; deterministic. Parts touch by
  interpenetrating slightly (never by coplanar faces), so rays see no coincident surfaces.
* ``"bunny"`` -- Stanford bunny, 56 k triangles, closed (binary PLY).
* ``"dragon"`` -- textured Stanford dragon, 19.3 k triangles, UVs + a 512x512 texture.
* ``"teapot"`` -- Utah teapot, 2.3 k triangles, four parts (body, lid, handle, spout) as
  four materials with constant colours.

The real meshes keep their file's units but are turned z-up (their files are y-up; the
built-in deformations bend and twist along ``z`` by default): a proper rotation of +90°
about ``x``, ``(x, y, z) -> (x, -z, y)``, applied to vertices and normals (pass
``z_up=False`` for the file's own orientation). ``Mesh.normalized`` puts any of them into
the rest cube.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

_HERE = Path(__file__).resolve().parent

_FILES = {
    "bunny": "bunny.ply",
    "dragon": "dragon.obj",
    "teapot": "teapot.obj",
}
_PROCEDURAL = ("default",)


def names() -> list:
    """Names of the bundled scenes, ``"default"`` first."""
    return list(_PROCEDURAL) + list(_FILES)


def path(name: str) -> Path:
    """The main file of a bundled scene (e.g. the OBJ, next to its MTL and texture).

    ``"default"`` is built in code and has no file: asking for its path raises
    ``ValueError``, as does an unknown name.
    """
    if name in _PROCEDURAL:
        raise ValueError(f"scene {name!r} is procedural (built in code); it has no file")
    if name not in _FILES:
        raise ValueError(f"unknown scene {name!r}; bundled scenes: {', '.join(names())}")
    return _HERE / _FILES[name]


def load(name: str, **kwargs):
    """Load a bundled scene as a ``nif_cl.mesh.Mesh`` (in its own units, not normalized).

    ``name`` is one of :func:`names`; as a convenience, a path to an existing mesh file is
    also accepted and goes to ``load_mesh``. Extra keyword arguments go to
    ``load_mesh`` (file scenes; e.g. ``weld``); ``"default"`` takes none.
    """
    from ..geometry.mesh import load_mesh

    if name in _PROCEDURAL:
        return make_default_scene(**kwargs)
    if name in _FILES:
        z_up = kwargs.pop("z_up", True)
        mesh = load_mesh(path(name), **kwargs)
        return _y_up_to_z_up(mesh) if z_up else mesh
    if Path(str(name)).is_file():
        return load_mesh(name, **kwargs)
    raise ValueError(f"unknown scene {name!r}; bundled scenes: {', '.join(names())} "
                     "(or give a path to a mesh file)")


_Y_TO_Z = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _y_up_to_z_up(mesh):
    """Rotate +90° about x (det +1, so face winding and orientation are kept)."""
    return mesh.copy_with(vertices=mesh.vertices @ _Y_TO_Z.T,
                          vertex_normals=mesh.vertex_normals @ _Y_TO_Z.T)


# --------------------------------------------------------------------------------------
# the procedural default scene
# --------------------------------------------------------------------------------------


def _square_tube(half: float, z0: float, z1: float, per_side: int, rings: int):
    """Closed square prism ``[-half, half]^2 x [z0, z1]``: side grid of ``4*per_side``
    columns x ``rings`` rows of quads, caps as fans around a centre vertex.
    Returns vertices, faces (outward, counter-clockwise seen from outside) and the
    (around, along) grid index of each vertex (caps' centres get -1)."""
    corners = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    ring = []
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        for i in range(per_side):
            ring.append(a + (b - a) * (i / per_side))
    ring = np.array(ring)  # (n, 2), counter-clockwise seen from +z
    n = len(ring)
    zs = np.linspace(z0, z1, rings + 1)
    V = np.concatenate([np.column_stack([ring, np.full(n, z)]) for z in zs])
    grid = np.array([(i, j) for j in range(rings + 1) for i in range(n)])
    faces = []
    for j in range(rings):
        for i in range(n):
            a = j * n + i
            b = j * n + (i + 1) % n
            c = (j + 1) * n + (i + 1) % n
            d = (j + 1) * n + i
            faces += [[a, b, c], [a, c, d]]
    bottom = len(V)
    top = bottom + 1
    V = np.concatenate([V, [[0.0, 0.0, z0], [0.0, 0.0, z1]]])
    grid = np.concatenate([grid, [[-1, -1], [-1, -1]]])
    for i in range(n):
        i1 = (i + 1) % n
        faces.append([bottom, i1, i])  # seen from -z: clockwise ring -> reversed
        faces.append([top, rings * n + i, rings * n + i1])
    return V, np.array(faces, dtype=np.int64), grid


def _torus(center_z: float, major: float, minor: float, n_major: int, n_minor: int):
    """Closed torus around the z axis at height ``center_z``; outward faces."""
    u = 2 * np.pi * np.arange(n_major) / n_major
    v = 2 * np.pi * np.arange(n_minor) / n_minor
    U, W = np.meshgrid(u, v, indexing="ij")
    r = major + minor * np.cos(W)
    V = np.column_stack([(r * np.cos(U)).ravel(), (r * np.sin(U)).ravel(),
                         (center_z + minor * np.sin(W)).ravel()])
    faces = []
    for i in range(n_major):
        for j in range(n_minor):
            a = i * n_minor + j
            b = ((i + 1) % n_major) * n_minor + j
            c = ((i + 1) % n_major) * n_minor + (j + 1) % n_minor
            d = i * n_minor + (j + 1) % n_minor
            faces += [[a, b, c], [a, c, d]]
    return V, np.array(faces, dtype=np.int64), U.ravel(), W.ravel()


def make_default_scene():
    """The procedural ``"default"`` scene (see the module docstring); deterministic.

    Sizes (scene units, ``z`` up): base ``0.6 x 0.6 x 0.12`` at ``z in [0, 0.12]``; column
    half-width 0.12 from ``z = 0.10`` to ``1.30`` (32 x 48 quads on its sides); rings
    (major radius 0.22, minor 0.035) at ``z = 0.45, 0.75, 1.05``, clear of the column
    (inner radius 0.185 > half-diagonal 0.170); sphere radius 0.2 at ``z = 1.46``
    (icosphere, 3 subdivisions) sunk 0.04 into the column top.
    """
    import trimesh

    from ..geometry.mesh import load_mesh

    scene = trimesh.Scene()

    # base: dark/light checker on the side grid
    V, F, g = _square_tube(0.30, 0.0, 0.12, per_side=6, rings=2)
    chk = ((g[:, 0] + g[:, 1]) % 2).astype(np.float64)
    col = np.where(chk[:, None] > 0.5, [0.85, 0.85, 0.80], [0.25, 0.25, 0.30])
    col[g[:, 0] < 0] = [0.55, 0.55, 0.55]
    scene.add_geometry(_colored(V, F, col), geom_name="base")

    # column: checker of 4-quad blocks, orange / blue
    V, F, g = _square_tube(0.12, 0.10, 1.30, per_side=8, rings=48)
    chk = ((g[:, 0] // 4 + g[:, 1] // 4) % 2).astype(np.float64)
    col = np.where(chk[:, None] > 0.5, [0.90, 0.55, 0.20], [0.20, 0.35, 0.80])
    col[g[:, 0] < 0] = [0.50, 0.45, 0.50]
    scene.add_geometry(_colored(V, F, col), geom_name="column")

    # rings: one hue each, modulated around the ring
    ring_colors = np.array([[0.85, 0.20, 0.25], [0.20, 0.70, 0.35], [0.60, 0.30, 0.80]])
    Vs, Fs, Cs, off = [], [], [], 0
    for z, base in zip((0.45, 0.75, 1.05), ring_colors):
        V, F, U, W = _torus(z, 0.22, 0.035, n_major=32, n_minor=10)
        shade = 0.65 + 0.35 * (0.5 + 0.5 * np.cos(4 * U))
        Vs.append(V)
        Fs.append(F + off)
        Cs.append(base[None, :] * shade[:, None])
        off += len(V)
    scene.add_geometry(_colored(np.concatenate(Vs), np.concatenate(Fs), np.concatenate(Cs)),
                       geom_name="rings")

    # sphere: latitude stripes
    sph = trimesh.creation.icosphere(subdivisions=3, radius=0.2)
    V = np.asarray(sph.vertices) + [0.0, 0.0, 1.46]
    t = 0.5 + 0.5 * np.cos(12 * np.pi * (V[:, 2] - 1.46) / 0.4)
    col = (1 - t)[:, None] * [0.95, 0.90, 0.30] + t[:, None] * [0.15, 0.55, 0.60]
    scene.add_geometry(_colored(V, np.asarray(sph.faces), col), geom_name="sphere")

    return load_mesh(scene, name="default")


def _colored(vertices, faces, rgb):
    import trimesh

    rgba = np.concatenate([np.round(np.clip(rgb, 0, 1) * 255), np.full((len(rgb), 1), 255)],
                          axis=1).astype(np.uint8)
    return trimesh.Trimesh(vertices, faces, vertex_colors=rgba, process=False)
