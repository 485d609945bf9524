"""Voxelize a bundled mesh, deform the voxel grid, and draw rest and deformed voxels.

    python examples/voxelize_and_deform.py --scene default --resolution 32 \
        --deformation twist --out out/voxels.png

Prints the voxel count and timings, and writes a PNG with the rest-space occupied voxels
(left) and the same voxels deformed (right), drawn as their outer face triangles.  The
pose is ``--theta`` (comma-separated, one value per parameter) or, by default, 60 % of
the way from the family's default to its upper bound.  ``--quick`` uses resolution 12
and a small image (the tests run every example that way).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="default", help="bundled scene name or mesh path")
    p.add_argument("--resolution", type=int, default=32)
    p.add_argument("--deformation", default="twist",
                   help="deformation family (nif_cl.geometry.deform.FAMILIES, default arguments)")
    p.add_argument("--theta", default=None, help="pose, comma-separated")
    p.add_argument("--out", default="out/voxels.png")
    p.add_argument("--quick", action="store_true", help="resolution 12, small image")
    return p.parse_args(argv)


def boundary_triangles(grid):
    """Deformed and rest triangles of the faces whose neighbour is empty (the shell)."""
    occ, face = np.nonzero(grid.face_neighbors < 0)
    tri = np.stack([12 * occ + 2 * face, 12 * occ + 2 * face + 1], axis=1).ravel()
    fc = grid.face_corner_ids.reshape(-1, 3)[tri]
    return grid.rest_corners[fc], grid.corners[fc], np.repeat(face, 2)


def draw(rest, deformed, faces, out, title, dpi):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    light = np.array([0.4, -0.5, 0.77])
    fig = plt.figure(figsize=(10, 5), dpi=dpi)
    for k, (tris, name) in enumerate(((rest, "rest"), (deformed, "deformed"))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        shade = 0.35 + 0.65 * np.clip(n @ (light / np.linalg.norm(light)), 0, 1)
        base = np.array([[0.85, 0.35, 0.3], [0.85, 0.35, 0.3], [0.3, 0.7, 0.4],
                         [0.3, 0.7, 0.4], [0.3, 0.45, 0.85], [0.3, 0.45, 0.85]])[faces]
        col = np.clip(base * shade[:, None], 0, 1)
        ax.add_collection3d(Poly3DCollection(tris, facecolors=col, edgecolors="none"))
        lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
        c, r = (lo + hi) / 2, (hi - lo).max() / 2
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_zlim(c[2] - r, c[2] + r)
        ax.set_box_aspect((1, 1, 1))
        ax.set_title(name)
        ax.view_init(elev=20, azim=-60)
    fig.suptitle(title)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)


def main(argv=None) -> int:
    args = parse_args(argv)
    from nif_cl import data
    from nif_cl.geometry import deform
    from nif_cl.geometry.grid import DeformedGrid
    from nif_cl.geometry.voxelize import voxelize

    R = 12 if args.quick else args.resolution
    fam = deform.FAMILIES.get(args.deformation)
    if fam is None:
        print(f"unknown deformation {args.deformation!r}; known: "
              f"{', '.join(sorted(deform.FAMILIES))}", file=sys.stderr)
        return 2
    try:
        d = fam()
    except (TypeError, ValueError) as exc:
        print(f"deformation {args.deformation!r} needs arguments: {exc}", file=sys.stderr)
        return 2
    if args.theta is not None:
        theta = np.array([float(v) for v in args.theta.split(",") if v.strip()])
    else:
        theta = d.default_theta() + 0.6 * (d.highs - d.default_theta())

    t0 = time.perf_counter()
    try:
        mesh, _ = data.load(args.scene).normalized(R)
    except (ValueError, FileNotFoundError) as exc:
        print(f"cannot load scene {args.scene!r}: {exc}", file=sys.stderr)
        return 2
    t1 = time.perf_counter()
    vox = voxelize(mesh, R)
    t2 = time.perf_counter()
    grid = DeformedGrid(vox, d, theta, allow_inverted=True)
    t3 = time.perf_counter()
    rest, deformed, faces = boundary_triangles(grid)
    out = Path(args.out)
    title = (f"{args.scene}: {vox.n_occupied} voxels at R={R}, {d.name} "
             f"theta={np.round(theta, 3).tolist()}")
    draw(rest, deformed, faces, out, title, dpi=60 if args.quick else 120)
    t4 = time.perf_counter()
    print(f"scene {args.scene}: {mesh.n_faces} triangles, resolution {R}")
    print(f"occupied voxels: {vox.n_occupied} ({vox.tri_ids.size} voxel-triangle pairs); "
          f"inverted at this pose: {int(grid.inverted.sum())}")
    print(f"time: load+normalize {t1 - t0:.3f} s, voxelize {t2 - t1:.3f} s, "
          f"deform grid {t3 - t2:.3f} s, draw {t4 - t3:.3f} s")
    print(f"wrote {out} ({os.path.getsize(out)} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
