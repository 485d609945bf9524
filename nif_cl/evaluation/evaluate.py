"""Held-out-pose evaluation of a model against both references (docs/design.md §14 "Metrics").

``evaluate(model, poses, n_rays, seed)`` draws held-out poses, makes rays of the dataset's
kinds for each pose, asks the model (``model.trace``: traversal + encoding + MLP, the full
query) and compares with :func:`nif_cl.evaluation.metrics.compare` against

* ``"vs_linearized"``: the linearized ground truth on the same rays — the deformed voxels
  traversed by :class:`nif_cl.rt.traverse.Traverser` and the rest chords intersected with the
  rest triangles by :class:`nif_cl.rt.ground_truth.GroundTruth` over *all* of a ray's segments
  (first hit; the network's error), and
* ``"vs_exact"``: the exact deformed mesh (:func:`nif_cl.rt.trace.trace_reference`; the user's
  error),

per pose and as the mean over poses (:func:`nif_cl.evaluation.metrics.mean_over_poses`).  It also
reports ``"linearized_vs_exact"`` (the linearization error alone, docs/design.md §8: watch it shrink
as ``R`` grows), ``rays_per_s`` of ``model.trace`` and the device name.

Choices made here where docs/design.md and the issue are silent:

* **Held-out poses.**  An integer ``poses`` draws that many poses uniformly from the
  deformation's parameter box with ``numpy.random.default_rng(SeedSequence([seed,
  EVAL_STREAM]))``: a stream training does not use (the trainer draws its poses from
  ``default_rng(seed)`` and its validation poses from the stream
  ``nif_cl.training.trainer.VALIDATION_STREAM``), so the poses are neither training nor validation
  poses (another stream, and a repeat has probability zero in a continuous box).  A drawn pose with inverted
  voxels (trilinear Jacobian determinant ≤ 0 at a corner) cannot be traversed and is
  redrawn; how many were is ``n_redrawn_inverted``.  Explicit ``(B, P)`` poses are used as
  given (an inverted one raises :class:`~nif_cl.geometry.grid.InvertedVoxelsError`).
* **Rays** (deformed space, rest-cube frame), mixed by ``ray_mix = (outside, secondary,
  interior)``, default ``(0.8, 0.1, 0.1)`` ("outside-in mostly"):
  outside-in rays start on a sphere 5 % larger than the deformed bounds' bounding sphere
  and aim at uniform points inside the bounds; secondary rays start at area-uniform points
  of the exact deformed surface, pushed ``SECONDARY_OFFSET`` (rest-cube units, 0.03 voxel
  at R = 32) along the deformed face normal, in uniform directions of that normal's
  hemisphere; interior rays start uniformly inside the deformed bounds in uniform
  directions.  ``tmin = 0``, ``tmax = inf`` for all.
* **Speed.**  ``rays_per_s`` = all rays of all poses / the summed wall time of their
  ``model.trace`` calls, after one untimed warm-up call (kernel builds).  The references'
  time is not in it.
* **The mesh.**  Both references need the mesh.  ``mesh=None`` uses ``model.mesh`` (the
  rest-cube mesh the model was built from).  A given ``mesh`` is in its own units (as
  loaded from a file or :func:`nif_cl.data.load`) and is put into the rest cube with the
  model's ``transform`` (else ``mesh.normalized(R)``); it must voxelize to exactly the
  model's occupancy, else ``ValueError`` (the wrong mesh for this model).
* Metrics with nothing to average are NaN (``metrics`` never makes up a 0);
  :func:`to_json` writes them as ``null``.
"""
from __future__ import annotations

import json
import math
import time

import numpy as np

from . import metrics
from .. import runtime

__all__ = ["evaluate", "sample_poses", "sample_rays", "linearized_reference",
           "exact_reference", "prepare_mesh", "to_json", "write_json", "EVAL_STREAM",
           "REQUIRED_METRICS", "DEFAULT_RAY_MIX", "SECONDARY_OFFSET"]

EVAL_STREAM = 0x5EED_E7A1      # second word of the held-out pose seed sequence
DEFAULT_RAY_MIX = (0.8, 0.1, 0.1)
SECONDARY_OFFSET = 1e-3
REQUIRED_METRICS = ("distance_mae", "distance_mae_voxels", "normal_deg", "albedo_l1",
                    "material_accuracy", "hit_accuracy", "false_hit_rate", "false_miss_rate")
_MAX_REDRAWS = 1000


# --------------------------------------------------------------------------- inputs

def _rng(seed_or_rng, stream=EVAL_STREAM):
    if isinstance(seed_or_rng, np.random.Generator):
        return seed_or_rng
    if isinstance(seed_or_rng, bool) or not isinstance(seed_or_rng, (int, np.integer)):
        raise ValueError(f"seed must be an integer or a numpy Generator, got {seed_or_rng!r}")
    if int(seed_or_rng) < 0:
        raise ValueError(f"seed must be >= 0, got {seed_or_rng}")
    return np.random.default_rng(np.random.SeedSequence([int(seed_or_rng), stream]))


def _rest_corners(voxels):
    """``(M,3)`` rest positions of the corners used by occupied voxels (read-only; the
    shared :attr:`VoxelTopology.used_rest_corners <nif_cl.geometry.topology.VoxelTopology>`)."""
    from ..geometry.topology import VoxelTopology

    return VoxelTopology.of(voxels).used_rest_corners


def _has_inverted(voxels, deformation, theta) -> bool:
    from ..geometry.topology import VoxelTopology

    topo = VoxelTopology.of(voxels)
    X = np.asarray(deformation.forward(topo.used_rest_corners, np.asarray(theta, np.float64)),
                   np.float64)
    return bool(topo.inverted(X).any())


def sample_poses(deformation, n, seed_or_rng, voxels=None):
    """``(n, P)`` held-out poses from ``deformation``'s box (see the module docstring);
    with ``voxels``, poses with inverted voxels are redrawn.  Returns ``(poses,
    n_redrawn)``."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < 1:
        raise ValueError(f"the number of poses must be an integer >= 1, got {n!r}")
    rng = _rng(seed_or_rng)
    out, redrawn = [], 0
    while len(out) < int(n):
        th = np.asarray(deformation.sample(1, rng), np.float64)[0]
        if voxels is not None and _has_inverted(voxels, deformation, th):
            redrawn += 1
            if redrawn > _MAX_REDRAWS:
                raise ValueError(f"{redrawn} poses drawn from the {deformation.name!r} box had "
                                 "inverted voxels: narrow the box or raise the resolution")
            continue
        out.append(th)
    P = len(deformation.parameters)
    return np.asarray(out, np.float64).reshape(int(n), P), redrawn


def _check_poses(deformation, poses):
    th = np.asarray(poses, dtype=np.float64)
    P = len(deformation.parameters)
    if th.ndim == 1 and P != 1 and th.size == P:
        th = th[None, :]
    if th.ndim == 1 and P == 1:
        th = th[:, None]
    if th.ndim != 2 or th.shape[1] != P or th.shape[0] < 1:
        names = ", ".join(p.name for p in deformation.parameters) or "none"
        raise ValueError(f"poses must have shape (B, {P}) for the {deformation.name!r} family "
                         f"(parameters: {names}), got {np.shape(poses)}")
    if not np.isfinite(th).all():
        raise ValueError("poses contain NaN or infinite values")
    return th


def _unit_sphere(rng, n):
    v = rng.normal(size=(n, 3))
    nv = np.linalg.norm(v, axis=1, keepdims=True)
    while (nv < 1e-12).any():  # practically never
        bad = nv[:, 0] < 1e-12
        v[bad] = rng.normal(size=(int(bad.sum()), 3))
        nv = np.linalg.norm(v, axis=1, keepdims=True)
    return v / nv


def _split(n, mix):
    mix = np.asarray(mix, np.float64)
    if mix.shape != (3,) or (mix < 0).any() or not np.isfinite(mix).all() or mix.sum() <= 0:
        raise ValueError(f"ray_mix must be three non-negative fractions (outside, secondary, "
                         f"interior) with a positive sum, got {mix.tolist()}")
    mix = mix / mix.sum()
    counts = np.floor(mix * n).astype(int)
    counts[int(np.argmax(mix))] += n - counts.sum()
    return counts


def sample_rays(rest_mesh, deformation, theta, voxels, n, rng, ray_mix=DEFAULT_RAY_MIX):
    """``(origins, directions, kind)`` of ``n`` deformed-space rays for pose ``theta``
    (kinds 0 outside-in, 1 secondary, 2 interior; see the module docstring)."""
    n = int(n)
    if n < 1:
        raise ValueError(f"the number of rays must be >= 1, got {n}")
    th = np.asarray(theta, np.float64)
    n_out, n_sec, n_int = _split(n, ray_mix)
    X = np.asarray(deformation.forward(_rest_corners(voxels), th), np.float64)
    lo, hi = X.min(0), X.max(0)
    c = 0.5 * (lo + hi)
    radius = 0.5 * np.linalg.norm(hi - lo) * 1.05 + 1e-6
    o_parts, d_parts = [], []
    # outside-in
    o = c + radius * _unit_sphere(rng, n_out)
    tgt = lo + (hi - lo) * rng.random((n_out, 3))
    d = tgt - o
    o_parts.append(o)
    d_parts.append(d)
    # secondary: exact deformed surface points
    if n_sec:
        V = np.asarray(deformation.forward(rest_mesh.vertices, th), np.float64)
        F = np.asarray(rest_mesh.faces, np.int64)
        tri = V[F]
        cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area = np.linalg.norm(cr, axis=1)
        if not area.sum() > 0:
            raise ValueError("the deformed mesh has zero area: no secondary rays possible")
        f = rng.choice(F.shape[0], size=n_sec, p=area / area.sum())
        u, v = rng.random(n_sec), rng.random(n_sec)
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        p = tri[f, 0] + u[:, None] * (tri[f, 1] - tri[f, 0]) + v[:, None] * (tri[f, 2] - tri[f, 0])
        nrm = cr[f] / np.maximum(area[f], 1e-300)[:, None]
        dirs = _unit_sphere(rng, n_sec)
        dirs *= np.where(np.sum(dirs * nrm, 1) < 0, -1.0, 1.0)[:, None]
        o_parts.append(p + SECONDARY_OFFSET * nrm)
        d_parts.append(dirs)
    # interior
    if n_int:
        o_parts.append(lo + (hi - lo) * rng.random((n_int, 3)))
        d_parts.append(_unit_sphere(rng, n_int))
    o = np.concatenate(o_parts)
    d = np.concatenate(d_parts)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    kind = np.repeat(np.arange(3, dtype=np.int8), [n_out, n_sec, n_int])
    return o, d, kind


# --------------------------------------------------------------------------- references

def linearized_reference(traverser, ground_truth, origins, directions, tmin=0.0, tmax=np.inf):
    """First hit along *all* segments of each ray (linearized ground truth) for the one pose
    set on ``traverser``: traverse, ground truth of every stored segment, and for rays that
    overflowed the segment slots without a hit, resume the traversal and continue.

    Returns a query dict (``hit, t, normal (n_def), albedo, material``) plus
    ``n_guard_hit`` (rays stopped by the step guard: their tail is unseen) and
    ``n_resumes``."""
    seg = traverser.traverse(origins, directions, tmin, tmax)
    gt = ground_truth.compute(seg, 0, None)
    n = seg.n
    hit = gt.hit.copy()
    t = np.where(hit, gt.t.astype(np.float64), np.inf)
    normal = np.where(hit[:, None], gt.n_def.astype(np.float64), 0.0)
    albedo = np.where(hit[:, None], np.asarray(gt.albedo, np.float64), 0.0)
    material = np.where(hit, gt.material, -1).astype(np.int32)
    guard = seg.guard_hit.copy()
    resumes = 0
    while True:
        pending = seg.overflow & ~hit
        if not pending.any():
            break
        seg = traverser.traverse(origins, directions, tmin, tmax, resume=seg)
        resumes += 1
        gt = ground_truth.compute(seg, 0, None)
        new = pending & gt.hit
        hit |= new
        t[new] = gt.t[new]
        normal[new] = gt.n_def[new]
        albedo[new] = np.asarray(gt.albedo)[new]
        material[new] = gt.material[new]
        guard |= pending & seg.guard_hit
        # rays that did not overflow now (or already hit) leave the loop via `pending`
        if resumes > 4096:  # each resume consumes >= 1 segment; the step guard ends rays
            raise RuntimeError("traversal resume did not terminate")
    return {"hit": hit, "t": t, "normal": normal, "albedo": albedo, "material": material,
            "n_guard_hit": int(guard.sum()), "n_resumes": resumes, "n_rays": int(n)}


def exact_reference(rest_mesh, deformation, theta, origins, directions, queue=None):
    """The exact deformed mesh's answer as a query dict."""
    from ..rt.trace import trace_reference

    r = trace_reference(rest_mesh, deformation, theta, origins, directions, queue=queue)
    return {"hit": np.asarray(r.hit, bool), "t": np.asarray(r.t, np.float64),
            "normal": r.normal, "albedo": r.albedo, "material": r.material}


def prepare_mesh(model, mesh=None):
    """``(rest_mesh, voxels)`` for the references: see "The mesh" in the module docstring."""
    from ..geometry.voxelize import voxelize

    mv = getattr(model, "voxels", None)
    if mv is None:
        raise ValueError("the model has no voxel grid (.voxels)")
    R = int(mv.resolution)
    if mesh is None:
        rest = getattr(model, "mesh", None)
        if rest is None:
            raise ValueError("this model carries no mesh (a loaded model file holds only "
                             "its voxels): give the mesh it was trained on (--mesh)")
        if getattr(mv, "tri_offsets", None) is not None:
            return rest, mv
        vox = voxelize(rest, R)
    else:
        tf = getattr(model, "transform", None)
        if tf is not None:
            rest = mesh.copy_with(vertices=tf.apply(mesh.vertices),
                                  vertex_normals=mesh.vertex_normals)
        else:
            rest, _ = mesh.normalized(R)
        lo, hi = rest.bounds
        if (lo < -1e-9).any() or (hi > 1 + 1e-9).any():
            raise ValueError("the mesh does not match the model: it leaves the rest cube "
                             "under the model's normalization (is it the mesh the model was "
                             "trained on?)")
        vox = voxelize(rest, R)
    diff = int(np.count_nonzero(vox.occupancy != mv.occupancy))
    if diff:
        raise ValueError(f"the mesh does not match the model: its voxelization at R={R} "
                         f"differs from the model's occupancy in {diff} voxels (is it the "
                         "mesh the model was trained on?)")
    return rest, vox


# --------------------------------------------------------------------------- evaluate

def evaluate(model, poses=8, n_rays=4096, seed=0, mesh=None, *, rng=None,
             ray_mix=DEFAULT_RAY_MIX, per_pose=True) -> dict:
    """Evaluate ``model`` on held-out poses (``(B, P)`` array, or a count to draw) with
    ``n_rays`` rays per pose; ``seed`` (or a ``numpy`` Generator as ``rng``) fixes poses
    and rays.  Returns a JSON-able dict: ``vs_linearized``, ``vs_exact``,
    ``linearized_vs_exact`` (means over poses of :func:`nif_cl.evaluation.metrics.compare`),
    ``per_pose`` (list), ``poses``, ``rays_per_s``, ``device``, counts and settings."""
    from ..rt.ground_truth import GroundTruth
    from ..rt.traverse import Traverser

    t_start = time.perf_counter()
    deformation = model.deformation
    queue = runtime.get_queue(getattr(model, "queue", None))
    rest, vox = prepare_mesh(model, mesh)
    R = int(vox.resolution)
    if isinstance(n_rays, bool) or not isinstance(n_rays, (int, np.integer)) or n_rays < 1:
        raise ValueError(f"n_rays must be an integer >= 1, got {n_rays!r}")
    gen = rng if rng is not None else _rng(seed)
    if isinstance(poses, (int, np.integer)) and not isinstance(poses, bool):
        thetas, redrawn = sample_poses(deformation, int(poses), gen, voxels=vox)
    else:
        thetas, redrawn = _check_poses(deformation, poses), 0

    trav = Traverser(vox, queue)
    gtr = GroundTruth(vox, rest, queue)

    rays = [sample_rays(rest, deformation, th, vox, int(n_rays), gen, ray_mix) for th in thetas]
    # warm-up (kernel builds, first-enqueue compiles): not timed
    o0, d0, _ = rays[0]
    model.trace(o0[:min(256, len(o0))], d0[:min(256, len(d0))], thetas[0])

    trace_s = 0.0
    rows = []
    guard = 0
    for th, (o, d, kind) in zip(thetas, rays):
        t0 = time.perf_counter()
        pred = model.trace(o, d, th)
        trace_s += time.perf_counter() - t0
        trav.set_pose(deformation, th)
        lin = linearized_reference(trav, gtr, o, d)
        guard += lin["n_guard_hit"]
        ex = exact_reference(rest, deformation, th, o, d, queue=queue)
        rows.append({
            "theta": [float(v) for v in th],
            "vs_linearized": metrics.compare(pred, lin, R),
            "vs_exact": metrics.compare(pred, ex, R),
            "linearized_vs_exact": metrics.compare(lin, ex, R),
            "ray_kinds": np.bincount(kind, minlength=3).tolist(),
        })
    n_total = int(len(thetas) * n_rays)
    out = {
        "vs_linearized": metrics.mean_over_poses([r["vs_linearized"] for r in rows]),
        "vs_exact": metrics.mean_over_poses([r["vs_exact"] for r in rows]),
        "linearized_vs_exact": metrics.mean_over_poses([r["linearized_vs_exact"] for r in rows]),
        "rays_per_s": float(n_total / trace_s) if trace_s > 0 else float("nan"),
        "trace_s": float(trace_s),
        "device": runtime.device_name(queue),
        "n_poses": int(len(thetas)),
        "n_rays_per_pose": int(n_rays),
        "n_rays": n_total,
        "poses": thetas.tolist(),
        "n_redrawn_inverted": int(redrawn),
        "n_guard_hit": int(guard),
        "ray_mix": [float(v) for v in np.asarray(ray_mix, float) / np.sum(ray_mix)],
        "resolution": R,
        "deformation": getattr(deformation, "name", type(deformation).__name__),
        "seed": None if rng is not None else int(seed),
    }
    cfg = getattr(model, "config", None)
    if cfg is not None and getattr(cfg, "preset", None) is not None:
        out["preset"] = cfg.preset
    if per_pose:
        out["per_pose"] = rows
    out["wall_s"] = float(time.perf_counter() - t_start)
    return out


# --------------------------------------------------------------------------- JSON

def _clean(v):
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return _clean(v.tolist())
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    return v


def to_json(result, indent=2) -> str:
    """Strict JSON text of an evaluation result (NaN/inf written as ``null``)."""
    return json.dumps(_clean(result), indent=indent, allow_nan=False)


def write_json(result, path):
    """Write :func:`to_json` to ``path`` atomically (parent directories created)."""
    from pathlib import Path

    from .images import atomic_path

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(p) as tmp:
        Path(tmp).write_text(to_json(result) + "\n")
    return p
