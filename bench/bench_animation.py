"""Frames of a skinned animation of a >= 1 M-triangle mesh: the neural model (one network for
every pose, nothing rebuilt per frame but the deformed voxel grid) against the exact paths a
user would take (deform every vertex, refit or rebuild a triangle BVH, trace), on the same
camera rays and the same shadow rays, frame after frame.

* **Mesh.**  The bundled Stanford bunny (56 k triangles) subdivided at run time until it has
  at least ``--subdiv-target`` (1 000 000) triangles: midpoint (1 → 4, flat: the surface is
  the bunny's, only finer) while four times the count still fits the target, then the
  largest triangles split at their centroid (1 → 3, flat, no T-junctions: still watertight)
  to land on the target; per-face materials, face/vertex colours, UVs and vertex normals
  are carried along.  Nothing is downloaded.  Built as a :class:`nif_cl.geometry.mesh.Mesh`;
  :class:`nif_cl.model.Model` normalizes it into the rest cube and ``model.mesh`` (that rest
  mesh) is the geometry of every path.
* **Deformation and poses.**  :class:`nif_cl.geometry.deform.LinearBlendSkinning` with its defaults
  (3 bones along z, joints about x, box +-60 deg).  ``--keyframes`` (4) poses drawn
  uniformly in the box with ``--seed``, ``--frames`` (24) poses along them
  (``interpolate``, piecewise linear, uniform times); none is a training pose specially.
* **Neural path.**  ``Model(mesh, lbs, preset("proposed", resolution=32), seed=0)`` trained
  ``--train-steps`` (1000, as the paper tables) steps (batch 8192, the pose distribution;
  its wall time is printed, not part of the frames).  Per frame: ``model.set_pose(theta)``,
  ``model.trace`` of the ``--size``² primary rays of a fixed pinhole camera
  (``Camera.orbit``, field of view fitted to the box of the occupied voxels' deformed
  corners over all the frames' poses), then one shadow ray per hit toward a fixed point
  light (above, beside the camera): origin ``o + t d`` pushed ``--shadow-offset-neural``
  (0.25) voxels along the predicted normal turned toward the ray's side, ``tmax`` = the
  distance to the light, ``model.occluded``.  The neural offset is larger than the exact
  paths' (0.01 voxel) because the network's hit distance is off by 0.15-0.25 voxel after
  1000-1500 steps; of
  0.25, 0.5, 1 and 2 voxels, 0.25 agreed best with the exact shadows (measured on the
  200 k-triangle mesh, 1500 steps).
* **Exact paths** (the same frames, rays and light), each doing all of its own per-frame
  work:  ``tracer``: ``lbs.forward(model.mesh.vertices, theta)``,
  :class:`nif_cl.rt.trace.TriangleTracer` built once before the loop and ``refit`` per frame,
  ``intersect`` the primary rays, geometric normals of the hit triangles, shadow rays
  offset ``--shadow-offset-exact`` voxels along them, ``occluded``;  ``embreex`` (Embree 4
  through embreex, when importable): the same deformation, a new ``EmbreeScene`` +
  ``TriangleMesh`` per frame, committed (built) by a one-ray ``run``, ``run(...,
  output=1)`` for the primary rays (t, primitive, ``Ng``), ``run(..., dists=,
  query="OCCLUDED")`` for the shadow rays; one call each from one thread (embreex holds the
  GIL: bench_tracer.py measured no gain from two threads), while Embree's scene build uses
  its own threads.  (embreex exposes no refit: an Embree user in C could refit instead.)
* **Timing.**  Wall time of everything a path does per frame (above), stage by stage;
  shading (N.L, albedo) is not in any path's time.  The paths alternate within each frame,
  their order rotated from frame to frame, so all see the same machine load; one untimed
  warm-up frame at a pose outside the animation (the rest pose) first (kernel builds).
  Frames/s: ``median`` = 1 / the median frame time, ``total`` = frames / the summed time.
  ``frame_speedup_vs_*`` = neural median frames/s over the exact path's (same run).
* **Resident bytes.**  neural: ``model.nbytes`` (float32 parameters + occupancy bits) and,
  beside it, the traverser's persistent device buffers (voxel corner ids, neighbours,
  deformed corners, BVH nodes; not the per-query scratch).  exact: float32 positions +
  int32 indices + the TriangleTracer's BVH (as ``Model.reference_nbytes``), and the
  tracer's whole device footprint (``tracer.nbytes``: with its leaf-ordered triangle copy).
  embreex: an *estimate*, the process's resident-set growth over one scene build + commit
  (Embree keeps its own copy of the vertices and indices plus its BVH).
* **Accuracy sanity** (not asserted; computed outside the timed regions): per frame, the
  agreement of the neural hit mask with the tracer's, the mean angle between the neural
  normal and the exact geometric normal on pixels both hit (both turned toward the ray),
  the neural distance error there (voxels), the shadow agreement on those pixels (all of
  them, and those facing the light by the exact normal, where the shadow shows), and the
  tracer's hit agreement with embreex.
* **Outputs.**  JSON with every figure (per-frame stage times, frames/s, speedups, bytes,
  device, CPU, args) at ``--out`` (default ``bench/results/animation.json``) and a PNG of
  the middle frame, neural left, exact (TriangleTracer) right, shaded ``albedo (ambient +
  (1 - ambient) max(0, N.L) (1 - shadow))``, beside it (``animation_frame.png``), both
  written atomically.  The machine may be shared: compare figures of one run only.  The
  last lines are ``neural_fps=``, ``tracer_fps=``, ``embreex_fps=``,
  ``frame_speedup_vs_tracer=``, ``frame_speedup_vs_embreex=``.

    python bench/bench_animation.py [--quick] [--frames 24] [--size 512] [--train-steps S]
                                    [--subdiv-target 1000000] [--seed 0] [--out PATH]
                                    [--no-embree]
"""
from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from common import cpu_info, tile_rows  # noqa: E402
from nif_cl import data, runtime  # noqa: E402
from nif_cl.geometry import deform  # noqa: E402
from nif_cl.evaluation import images  # noqa: E402
from nif_cl.evaluation.camera import Camera  # noqa: E402
from nif_cl.training.dataset import DatasetConfig  # noqa: E402
from nif_cl.evaluation.images import atomic_path  # noqa: E402
from nif_cl.model.model import Model, preset  # noqa: E402
from nif_cl.rt.trace import TriangleTracer  # noqa: E402
from nif_cl.training.trainer import TrainConfig, train  # noqa: E402

AMBIENT = 0.15
BACKGROUND = (1.0, 1.0, 1.0)


# --------------------------------------------------------------------------- machine

def rss_bytes() -> int:
    try:
        return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return -1


def device_array_bytes(obj) -> int:
    """Bytes of the pyopencl arrays/buffers held directly as attributes of ``obj``."""
    import pyopencl as cl
    import pyopencl.array as cla

    total = 0
    for v in vars(obj).values():
        if isinstance(v, cla.Array):
            total += int(v.nbytes)
        elif isinstance(v, cl.Buffer):
            total += int(v.size)
    return total


# --------------------------------------------------------------------------- the mesh

def _unit_rows(a):
    n = np.linalg.norm(a, axis=1, keepdims=True)
    return np.where(n > 0, a / np.where(n > 0, n, 1.0), 0.0)


def _midpoint(mesh):
    """1 → 4 midpoint subdivision (flat), attributes carried along."""
    V, F = mesh.vertices, mesh.faces
    nF, nV = len(F), len(V)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    e.sort(axis=1)
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    inv = inv.reshape(3, nF).T + nV                     # (F, 3): mid of ab, bc, ca
    a, b, c = F.T
    ab, bc, ca = inv.T
    F2 = np.stack([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1),
                   np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)], 1).reshape(-1, 3)

    def vmid(x):
        return np.concatenate([x, 0.5 * (x[uniq[:, 0]] + x[uniq[:, 1]])])

    kw = dict(vertices=vmid(V), faces=F2, material_ids=np.repeat(mesh.material_ids, 4),
              vertex_normals=_unit_rows(vmid(mesh.vertex_normals)))
    if mesh.vertex_colors is not None:
        kw["vertex_colors"] = vmid(mesh.vertex_colors)
    if mesh.face_colors is not None:
        kw["face_colors"] = np.repeat(mesh.face_colors, 4, axis=0)
    if mesh.texture_ids is not None:
        kw["texture_ids"] = np.repeat(mesh.texture_ids, 4)
    if mesh.uvs is not None:
        u = mesh.uvs
        m01, m12 = 0.5 * (u[:, 0] + u[:, 1]), 0.5 * (u[:, 1] + u[:, 2])
        m20 = 0.5 * (u[:, 2] + u[:, 0])
        kw["uvs"] = np.stack([np.stack([u[:, 0], m01, m20], 1), np.stack([m01, u[:, 1], m12], 1),
                              np.stack([m20, m12, u[:, 2]], 1), np.stack([m01, m12, m20], 1)],
                             1).reshape(-1, 3, 2)
    return mesh.copy_with(**kw)


def _centroid_split(mesh, k):
    """Split the ``k`` largest triangles 1 → 3 at their centroid (flat, watertight)."""
    V, F = mesh.vertices, mesh.faces
    area = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    sel = np.sort(np.argsort(-area, kind="stable")[:k])
    keep = np.setdiff1d(np.arange(len(F)), sel)
    g = len(V) + np.arange(k)
    a, b, c = F[sel].T
    Fs = np.stack([np.stack([a, b, g], 1), np.stack([b, c, g], 1),
                   np.stack([c, a, g], 1)], 1).reshape(-1, 3)
    order = np.concatenate([keep, np.repeat(sel, 3)])   # source face of each new face

    def vcen(x):
        return np.concatenate([x, x[F[sel]].mean(axis=1)])

    kw = dict(vertices=vcen(V), faces=np.concatenate([F[keep], Fs]),
              material_ids=mesh.material_ids[order],
              vertex_normals=_unit_rows(vcen(mesh.vertex_normals)))
    if mesh.vertex_colors is not None:
        kw["vertex_colors"] = vcen(mesh.vertex_colors)
    if mesh.face_colors is not None:
        kw["face_colors"] = mesh.face_colors[order]
    if mesh.texture_ids is not None:
        kw["texture_ids"] = mesh.texture_ids[order]
    if mesh.uvs is not None:
        u = mesh.uvs[sel]
        gu = u.mean(axis=1)
        us = np.stack([np.stack([u[:, 0], u[:, 1], gu], 1), np.stack([u[:, 1], u[:, 2], gu], 1),
                       np.stack([u[:, 2], u[:, 0], gu], 1)], 1).reshape(-1, 3, 2)
        kw["uvs"] = np.concatenate([mesh.uvs[keep], us])
    return mesh.copy_with(**kw)


def subdivide_to(mesh, target):
    """``mesh`` refined (flat) to at least ``target`` triangles; returns (mesh, steps)."""
    steps = []
    while mesh.n_faces < target:
        F = mesh.n_faces
        k = -(-(target - F) // 2)                       # centroid splits to reach target
        if 4 * F <= target or k > F:
            mesh = _midpoint(mesh)
            steps.append("midpoint")
        else:
            mesh = _centroid_split(mesh, k)
            steps.append(f"centroid x{k}")
    return mesh, steps


def occupied_bounds(voxels, fam, thetas):
    """Box of the deformed corners of the occupied voxels over all ``thetas``."""
    h = 1.0 / voxels.resolution
    off = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    C = np.unique((np.asarray(voxels.occupied)[:, None, :] + off[None]).reshape(-1, 3), axis=0) * h
    lo = hi = None
    for th in thetas:
        Y = fam.forward(C, th)
        lo = Y.min(0) if lo is None else np.minimum(lo, Y.min(0))
        hi = Y.max(0) if hi is None else np.maximum(hi, Y.max(0))
    return lo, hi


def fit_camera(lo, hi, size, azimuth=-60.0, elevation=20.0, margin=1.05):
    """``Camera.orbit`` around the box, its field of view then narrowed until the box's 8
    corners just fit the image (times ``margin``)."""
    cam = Camera.orbit(lo, hi, azimuth_deg=azimuth, elevation_deg=elevation, width=size,
                       height=size)
    r, u, f = cam.basis()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])]) - np.asarray(cam.eye)
    depth = corners @ f
    half = float(np.max(np.abs(np.stack([corners @ r, corners @ u], 1)) / depth[:, None]))
    fov = float(np.degrees(2.0 * np.arctan(margin * half)))
    return Camera(cam.eye, cam.target, cam.up, min(fov, cam.fov_deg), size, size)


# --------------------------------------------------------------------------- the paths

def orient(n, d):
    """Unit normals turned toward the side the rays come from (n . d <= 0)."""
    n = _unit_rows(n)
    return np.where((np.sum(n * d, axis=1) > 0)[:, None], -n, n)


def shadow_rays(p, n_f, light, eps):
    """Origins pushed ``eps`` along the ray-facing normals, unit directions to the light
    and the distance to it (tmax)."""
    so = p + eps * n_f
    sd = light[None, :] - so
    dist = np.linalg.norm(sd, axis=1)
    return so, sd / dist[:, None], dist


class Timer:
    def __init__(self):
        self.stages = {}
        self._t = time.perf_counter()
        self._t0 = self._t

    def lap(self, name):
        t = time.perf_counter()
        self.stages[name] = self.stages.get(name, 0.0) + (t - self._t)
        self._t = t

    def done(self):
        self.stages["total"] = time.perf_counter() - self._t0
        return self.stages


def frame_neural(model, theta, o, d, light, eps):
    tm = Timer()
    model.set_pose(theta)
    tm.lap("set_pose")
    q = model.trace(o, d, theta)
    tm.lap("primary")
    hit = q["hit"]
    idx = np.flatnonzero(hit)
    dh = d[idx]
    p = o[idx] + q["t"][idx, None] * dh
    n_f = orient(q["normal"][idx], dh)
    so, sd, dist = shadow_rays(p, n_f, light, eps)
    tm.lap("shadow_rays")
    shadow = model.occluded(so, sd, theta, tmin=0.0, tmax=dist)
    tm.lap("shadow")
    return tm.done(), dict(hit=hit, t=q["t"], idx=idx, normal=n_f, albedo=q["albedo"][idx],
                           shadow=shadow, p=p)


def frame_tracer(fam, rest_v, faces, tracer, theta, o, d, light, eps):
    tm = Timer()
    Y = fam.forward(rest_v, theta)
    tm.lap("deform")
    tracer.refit(Y)
    tm.lap("refit")
    t, tri, bary = tracer.intersect(o, d)
    tm.lap("primary")
    idx = np.flatnonzero(tri >= 0)
    f = faces[tri[idx]]
    v0 = Y[f[:, 0]]
    ng = np.cross(Y[f[:, 1]] - v0, Y[f[:, 2]] - v0)
    dh = d[idx]
    n_f = orient(ng, dh)
    p = o[idx] + t[idx, None].astype(np.float64) * dh
    so, sd, dist = shadow_rays(p, n_f, light, eps)
    tm.lap("shadow_rays")
    shadow = tracer.occluded(so, sd, 0.0, dist)
    tm.lap("shadow")
    return tm.done(), dict(hit=tri >= 0, t=t, idx=idx, normal=n_f, tri=tri[idx],
                           bary=bary[idx], shadow=shadow, p=p)


def embree_scene(Y, faces32):
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    sc = rtcs.EmbreeScene()
    TriangleMesh(sc, np.ascontiguousarray(Y, np.float32), faces32)
    return sc


def frame_embree(fam, rest_v, faces32, theta, o32, d, d32, light, eps):
    tm = Timer()
    Y = fam.forward(rest_v, theta)
    tm.lap("deform")
    sc = embree_scene(Y, faces32)
    sc.run(o32[:1], d32[:1])                             # commits (builds) the scene
    tm.lap("scene")
    r = sc.run(o32, d32, output=1)
    tm.lap("primary")
    prim = np.asarray(r["primID"])
    idx = np.flatnonzero(prim >= 0)
    dh = d[idx]
    n_f = orient(np.asarray(r["Ng"], np.float64)[idx], dh)
    p = o32[idx].astype(np.float64) + np.asarray(r["tfar"], np.float64)[idx, None] * dh
    so, sd, dist = shadow_rays(p, n_f, light, eps)
    so32, sd32 = so.astype(np.float32), sd.astype(np.float32)
    tm.lap("shadow_rays")
    shadow = np.asarray(sc.run(so32, sd32, dists=dist.astype(np.float32),
                               query="OCCLUDED")) >= 0
    tm.lap("shadow")
    return tm.done(), dict(hit=prim >= 0, idx=idx, shadow=shadow)


# --------------------------------------------------------------------------- figures

def accuracy(nr, er, R, light):
    """Neural vs tracer on one frame (the sanity figures of the docstring)."""
    n = nr["hit"].size
    hit_agree = float(np.mean(nr["hit"] == er["hit"]))
    both = nr["hit"] & er["hit"]
    pos_n = np.full(n, -1)
    pos_n[nr["idx"]] = np.arange(nr["idx"].size)
    pos_e = np.full(n, -1)
    pos_e[er["idx"]] = np.arange(er["idx"].size)
    bi = np.flatnonzero(both)
    a, b = pos_n[bi], pos_e[bi]
    out = dict(hit_agreement=hit_agree, neural_hit_fraction=float(nr["hit"].mean()),
               exact_hit_fraction=float(er["hit"].mean()), both_hit=int(bi.size),
               false_hit_rate=float(np.mean(nr["hit"] & ~er["hit"])),
               false_miss_rate=float(np.mean(~nr["hit"] & er["hit"])))
    if bi.size:
        cos = np.clip(np.sum(nr["normal"][a] * er["normal"][b], axis=1), -1.0, 1.0)
        out["normal_deg"] = float(np.degrees(np.arccos(cos)).mean())
        dt = np.abs(nr["t"][bi].astype(np.float64) - er["t"][bi].astype(np.float64))
        out["distance_mae_voxels"] = float(dt.mean() * R)
        out["shadow_agreement"] = float(np.mean(nr["shadow"][a] == er["shadow"][b]))
        lit = np.sum(er["normal"][b] * _unit_rows(light[None, :] - er["p"][b]), axis=1) > 0
        out["shadow_agreement_lit"] = (float(np.mean(nr["shadow"][a][lit] == er["shadow"][b][lit]))
                                       if lit.any() else float("nan"))
        out["neural_shadow_fraction"] = float(nr["shadow"][a].mean())
        out["exact_shadow_fraction"] = float(er["shadow"][b].mean())
    else:
        out.update(normal_deg=float("nan"), distance_mae_voxels=float("nan"),
                   shadow_agreement=float("nan"), shadow_agreement_lit=float("nan"),
                   neural_shadow_fraction=float("nan"), exact_shadow_fraction=float("nan"))
    return out


def shade(res, albedo, light, size):
    """``albedo (ambient + (1 - ambient) max(0, N.L) (1 - shadow))`` on a white background."""
    img = np.tile(np.asarray(BACKGROUND, np.float64), (size * size, 1))
    idx = res["idx"]
    L = _unit_rows(light[None, :] - res["p"])
    ndl = np.maximum(np.sum(res["normal"] * L, axis=1), 0.0)
    lit = AMBIENT + (1.0 - AMBIENT) * ndl * (~res["shadow"])
    img[idx] = albedo * lit[:, None]
    return img.reshape(size, size, 3)


def fps_figures(times):
    t = np.asarray(times, np.float64)
    return dict(median_frame_s=float(np.median(t)), fps_median=float(1.0 / np.median(t)),
                total_s=float(t.sum()), fps_total=float(len(t) / t.sum()),
                min_frame_s=float(t.min()), max_frame_s=float(t.max()))


def _nan(x):
    return float("nan") if x is None else x


# --------------------------------------------------------------------------- main

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--size", type=int, default=512, help="image side (size x size rays)")
    ap.add_argument("--train-steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=8192, help="training batch")
    ap.add_argument("--subdiv-target", type=int, default=1_000_000,
                    help="subdivide the bunny to at least this many triangles")
    ap.add_argument("--keyframes", type=int, default=4)
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--shadow-offset-neural", type=float, default=0.25,
                    help="neural shadow-ray origin offset along the normal, in voxels")
    ap.add_argument("--shadow-offset-exact", type=float, default=0.01,
                    help="exact paths' shadow-ray origin offset along the normal, in voxels")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-embree", action="store_true")
    ap.add_argument("--out", default=str(HERE / "results" / "animation.json"))
    ap.add_argument("--quick", action="store_true",
                    help="mesh >= 200 k triangles, 6 frames of 256x256, 400 training steps")
    args = ap.parse_args(argv)
    if args.quick:
        args.subdiv_target = min(args.subdiv_target, 200_000)
        args.frames = min(args.frames, 6)
        args.size = min(args.size, 256)
        args.train_steps = min(args.train_steps, 400)
    if args.frames < 1 or args.size < 8 or args.train_steps < 1 or args.keyframes < 1:
        raise SystemExit("--frames, --train-steps, --keyframes must be >= 1 and --size >= 8")
    t_start = time.perf_counter()
    load0 = os.getloadavg()
    q = runtime.default_queue()
    dev = runtime.device_name(q)
    cpu = cpu_info()
    print(f"device: {dev}")
    print(f"cpu: {cpu['model']}, {cpu['logical_cpus']} logical CPUs, {cpu['isa']}", flush=True)

    # ---- mesh, family, poses
    t0 = time.perf_counter()
    base = data.load("bunny")
    mesh, steps = subdivide_to(base, int(args.subdiv_target))
    t_sub = time.perf_counter() - t0
    print(f"mesh: bunny {base.n_faces} triangles -> {mesh.n_faces} triangles, "
          f"{mesh.n_vertices} vertices ({', '.join(steps) or 'as is'}; {t_sub:.1f} s)",
          flush=True)
    fam = deform.LinearBlendSkinning()
    rng = np.random.default_rng(args.seed)
    keyframes = fam.sample(int(args.keyframes), rng)
    thetas = fam.interpolate(keyframes, np.linspace(0.0, 1.0, int(args.frames)))
    thetas = np.atleast_2d(thetas)
    box = [(p.name, p.low, p.high) for p in fam.parameters]
    print(f"deformation: lbs, {fam.n_bones} bones, box "
          + ", ".join(f"{n} [{lo:.3f}, {hi:.3f}]" for n, lo, hi in box)
          + f"; {args.keyframes} keyframes (seed {args.seed}), {args.frames} frames", flush=True)

    # ---- the neural model
    t0 = time.perf_counter()
    model = Model(mesh, fam, preset("proposed", resolution=int(args.resolution)), queue=q, seed=0)
    t_model = time.perf_counter() - t0
    R = int(model.resolution)
    h = 1.0 / R
    t0 = time.perf_counter()
    rep = train(model, TrainConfig(
        steps=int(args.train_steps), batch_size=int(args.batch), seed=0, validate_every=0,
        n_val_poses=0, progress=False,
        dataset=DatasetConfig(rays_per_chunk=32768, poses_per_chunk=16, refresh_every=40)))
    t_train = time.perf_counter() - t0
    print(f"model: R={R}, {model.voxels.n_occupied} occupied voxels, built in {t_model:.1f} s; "
          f"trained {args.train_steps} steps (batch {args.batch}) in {t_train:.1f} s "
          f"(not part of the frames)", flush=True)

    rest_v = np.ascontiguousarray(model.mesh.vertices, np.float64)
    faces = np.ascontiguousarray(model.mesh.faces, np.int64)
    faces32 = faces.astype(np.int32)
    lo, hi = occupied_bounds(model.voxels, fam, thetas)
    cam = fit_camera(lo, hi, int(args.size))
    o, d = cam.rays()
    o32, d32 = o.astype(np.float32), d.astype(np.float32)
    c, rad = 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo))
    az, el = math.radians(-20.0), math.radians(55.0)
    light = c + 3.0 * rad * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az),
                                      math.sin(el)])
    eps_n, eps_e = args.shadow_offset_neural * h, args.shadow_offset_exact * h
    print(f"camera: {args.size}x{args.size} rays from {np.round(cam.eye, 3).tolist()}, fov "
          f"{cam.fov_deg:.1f} deg; point "
          f"light at {np.round(light, 3).tolist()}; shadow offsets {args.shadow_offset_neural} "
          f"voxel (neural), {args.shadow_offset_exact} voxel (exact)", flush=True)

    # ---- exact paths: one-time setup
    warm = fam.identity_theta()
    t0 = time.perf_counter()
    tracer = TriangleTracer(fam.forward(rest_v, warm), faces, queue=q)
    t_tracer_build = time.perf_counter() - t0
    use_embree = not args.no_embree
    embree_note = "--no-embree" if args.no_embree else None
    emb_version = None
    if use_embree:
        try:
            import embreex
            from embreex import rtcore_scene  # noqa: F401
            from embreex import mesh_construction  # noqa: F401
            emb_version = getattr(embreex, "__version__", "?")
        except ImportError as exc:
            use_embree = False
            embree_note = f"embreex not importable ({exc}); pip install embreex"
    if not use_embree:
        print(f"NOTE: embreex path skipped: {embree_note}", flush=True)

    # ---- warm-up (untimed): the rest pose, not an animation frame
    frame_neural(model, warm, o, d, light, eps_n)
    frame_tracer(fam, rest_v, faces, tracer, warm, o, d, light, eps_e)
    emb_bytes = None
    if use_embree:
        Yw = np.ascontiguousarray(fam.forward(rest_v, warm), np.float32)
        gc.collect()
        r0 = rss_bytes()
        sc = embree_scene(Yw, faces32)
        sc.run(o32[:1], d32[:1])                       # commit
        r1 = rss_bytes()
        emb_bytes = (r1 - r0) if (r0 >= 0 and r1 > r0) else None
        del sc, Yw
        frame_embree(fam, rest_v, faces32, warm, o32, d, d32, light, eps_e)

    # ---- resident bytes
    neural_bytes = int(model.nbytes)
    try:
        trav_bytes = device_array_bytes(model.traverser())
    except Exception:                                  # internals may change: optional figure
        trav_bytes = None
    mesh_bytes = int(model.mesh.n_vertices * 12 + model.mesh.n_faces * 12)
    bvh_bytes = int(tracer.bvh.nbytes)
    bytes_ = dict(
        neural_model=neural_bytes, neural_traverser_device=trav_bytes,
        neural_total=neural_bytes + (trav_bytes or 0),
        exact_mesh_f32_i32=mesh_bytes, exact_tracer_bvh=bvh_bytes,
        exact_total=mesh_bytes + bvh_bytes, tracer_device_total=int(tracer.nbytes),
        embreex_estimate=emb_bytes,
        embreex_estimate_how="process RSS growth over one EmbreeScene + TriangleMesh + commit "
                             "(Embree's own vertex/index copy + its BVH); an estimate")
    mib = 2.0 ** 20
    print(f"bytes: neural model {neural_bytes / mib:.2f} MiB (+ traverser device buffers "
          f"{'?' if trav_bytes is None else f'{trav_bytes / mib:.2f}'} MiB); exact: mesh "
          f"f32+i32 {mesh_bytes / mib:.1f} MiB + TriangleTracer BVH {bvh_bytes / mib:.1f} MiB "
          f"= {(mesh_bytes + bvh_bytes) / mib:.1f} MiB (tracer device total "
          f"{tracer.nbytes / mib:.1f} MiB); embreex "
          + ("skipped" if not use_embree else "~?" if emb_bytes is None else
             f"~{emb_bytes / mib:.1f} MiB (estimate: RSS growth of one scene build)"),
          flush=True)

    # ---- the frames
    paths = ["neural", "tracer"] + (["embreex"] if use_embree else [])
    times = {p: [] for p in paths}
    stages = {p: [] for p in paths}
    acc, emb_agree = [], []
    mid = len(thetas) // 2
    keep = None
    for i, th in enumerate(thetas):
        res = {}
        order = paths[i % len(paths):] + paths[:i % len(paths)]
        for p in order:
            gc.collect()
            if p == "neural":
                st, r = frame_neural(model, th, o, d, light, eps_n)
            elif p == "tracer":
                st, r = frame_tracer(fam, rest_v, faces, tracer, th, o, d, light, eps_e)
            else:
                st, r = frame_embree(fam, rest_v, faces32, th, o32, d, d32, light, eps_e)
            times[p].append(st["total"])
            stages[p].append(st)
            res[p] = r
        a = accuracy(res["neural"], res["tracer"], R, light)
        acc.append(a)
        if use_embree:
            emb_agree.append(float(np.mean(res["embreex"]["hit"] == res["tracer"]["hit"])))
        print(f"frame {i:2d} theta {np.round(th, 3).tolist()}: "
              + ", ".join(f"{p} {times[p][-1] * 1e3:.0f} ms" for p in paths)
              + f" | hits agree {a['hit_agreement']:.4f}, normal {a['normal_deg']:.1f} deg, "
                f"dist {a['distance_mae_voxels']:.2f} vox, shadow agree "
                f"{a['shadow_agreement']:.3f} ({a['shadow_agreement_lit']:.3f} where N.L > 0)"
              + (f", tracer~embreex hits {emb_agree[-1]:.4f}" if use_embree else ""),
              flush=True)
        if i == mid:
            keep = (res["neural"], res["tracer"])
        del res

    # ---- image of the middle frame
    size = int(args.size)
    nr, er = keep
    img_n = shade(nr, nr["albedo"], light, size)
    img_e = shade(er, model.mesh.albedo_at(er["tri"], er["bary"].astype(np.float64)), light,
                  size)
    out = Path(args.out)
    png = out.with_name(out.stem + "_frame.png")
    pic = tile_rows([[img_n, img_e]], col_labels=[
        f"neural (frame {mid}, theta {np.round(thetas[mid], 2).tolist()})",
        f"exact TriangleTracer, {model.mesh.n_faces} triangles"])
    images.write_png(png, pic)                         # written via atomic_path

    # ---- figures
    fig = {p: fps_figures(times[p]) for p in paths}
    for p in paths:
        fig[p]["stages_median_s"] = {k: float(np.median([s[k] for s in stages[p]]))
                                     for k in stages[p][0]}
    nfps = fig["neural"]["fps_median"]
    sp_tr = nfps / fig["tracer"]["fps_median"]
    sp_em = nfps / fig["embreex"]["fps_median"] if use_embree else float("nan")
    sp_tr_tot = fig["neural"]["fps_total"] / fig["tracer"]["fps_total"]
    sp_em_tot = (fig["neural"]["fps_total"] / fig["embreex"]["fps_total"] if use_embree
                 else float("nan"))
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # all-NaN figures stay NaN
        acc_mean = {k: float(np.nanmean([a[k] for a in acc])) for k in acc[0]}
    acc_min_hit = float(min(a["hit_agreement"] for a in acc))
    for p in paths:
        f = fig[p]
        sg = ", ".join(f"{k} {v * 1e3:.0f}" for k, v in f["stages_median_s"].items()
                       if k != "total")
        print(f"{p}: {f['fps_median']:.3f} frames/s median ({f['median_frame_s'] * 1e3:.0f} ms "
              f"a frame), {f['fps_total']:.3f} total ({f['total_s']:.1f} s for {len(thetas)} "
              f"frames); median stages ms: {sg}", flush=True)
    print(f"accuracy (neural vs tracer, mean over frames): hit agreement "
          f"{acc_mean['hit_agreement']:.4f} (min {acc_min_hit:.4f}), normal "
          f"{acc_mean['normal_deg']:.2f} deg, distance {acc_mean['distance_mae_voxels']:.3f} "
          f"voxels, shadow agreement {acc_mean['shadow_agreement']:.4f} "
          f"({acc_mean['shadow_agreement_lit']:.4f} where the exact N.L > 0)"
          + (f"; tracer vs embreex hit agreement {np.mean(emb_agree):.5f}" if use_embree else ""))
    result = dict(
        device=dev, device_info=runtime.info(q), cpu=cpu, platform=platform.platform(),
        python=sys.version.split()[0], args=vars(args), quick=bool(args.quick),
        mesh=dict(base="bunny", base_triangles=int(base.n_faces), triangles=int(mesh.n_faces),
                  vertices=int(mesh.n_vertices), subdivision=steps, subdivide_s=t_sub),
        deformation=fam.to_json(), keyframes=keyframes.tolist(), thetas=thetas.tolist(),
        camera=cam.to_json(), light=light.tolist(),
        shadow_offset_voxels=dict(neural=args.shadow_offset_neural,
                                  exact=args.shadow_offset_exact),
        model=dict(resolution=R, n_occupied=int(model.voxels.n_occupied), build_s=t_model,
                   train_steps=int(args.train_steps), batch_size=int(args.batch),
                   train_wall_s=t_train, train_s=rep.train_s, generate_s=rep.generate_s,
                   final_loss=rep.history[-1]["loss"] if rep.history else None),
        tracer_build_s=t_tracer_build,
        embreex=dict(available=use_embree, version=emb_version, note=embree_note),
        bytes=bytes_, figures=fig,
        frames=[dict(theta=th.tolist(), accuracy=acc[i],
                     tracer_vs_embreex_hit_agreement=emb_agree[i] if use_embree else None,
                     **{f"{p}_s": stages[p][i] for p in paths})
                for i, th in enumerate(thetas)],
        accuracy_mean=acc_mean, accuracy_min_hit_agreement=acc_min_hit,
        headline=dict(
            neural_fps=nfps, tracer_fps=fig["tracer"]["fps_median"],
            embreex_fps=fig["embreex"]["fps_median"] if use_embree else None,
            frame_speedup_vs_tracer=sp_tr, frame_speedup_vs_embreex=sp_em,
            frame_speedup_vs_tracer_total=sp_tr_tot, frame_speedup_vs_embreex_total=sp_em_tot,
            includes="frames/s = 1 / median frame wall time; a frame = neural: set_pose + trace "
                     "+ shadow-ray build + occluded; tracer: forward-deform + refit + intersect "
                     "+ shadow-ray build + occluded; embreex: forward-deform + scene rebuild + "
                     "primary run + shadow-ray build + occluded run; "
                     f"{size}x{size} primary rays, one shadow ray per hit"),
        image=str(png), load_average_start=load0, load_average_end=os.getloadavg(),
        wall_s=time.perf_counter() - t_start, time=time.strftime("%Y-%m-%d %H:%M:%S"))
    with atomic_path(out) as tmp:
        tmp.write_text(json.dumps(_strict(result), indent=2))
    print(f"wrote {out} and {png} ({result['wall_s']:.1f} s; load average {load0[0]:.1f} -> "
          f"{result['load_average_end'][0]:.1f})")
    print(f"triangles={mesh.n_faces}")
    print(f"neural_fps={nfps:.4f}")
    print(f"tracer_fps={fig['tracer']['fps_median']:.4f}")
    print(f"embreex_fps={_nan(fig.get('embreex', {}).get('fps_median')):.4f}")
    print(f"frame_speedup_vs_tracer={sp_tr:.4f}")
    print(f"frame_speedup_vs_embreex={sp_em:.4f}")
    return result


def _strict(x):
    """JSON-safe copy: NaN/inf → None, numpy scalars → Python."""
    if isinstance(x, dict):
        return {str(k): _strict(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_strict(v) for v in x]
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.ndarray):
        return _strict(x.tolist())
    return x


if __name__ == "__main__":
    main()
