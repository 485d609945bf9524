"""Linearized rest-space ground truth along traversal segments, on the OpenCL device.

:class:`GroundTruth` intersects, for each ray, the rest chords ``r0 → r1`` of its segments
(from :meth:`nif_cl.rt.traverse.Traverser.traverse`) with the rest triangles listed for each
voxel (the VoxelGrid's CSR lists), in order, and reports the first hit: segment ``k`` in the
window, chord parameter ``s``, triangle, barycentrics, absolute deformed ``t``, the
distances ``D`` (deformed, from the window's first entry) and ``D_rest`` (along the window's
rest chords), rest shading normal, deformed normal ``J^{-T} n_rest``, material and albedo
(docs/design.md §7–9).  The rules, tolerances and conventions are those of the float64 twin
:mod:`nif_cl.reference.ground_truth` (its docstring is the specification).

Choices made here where the paper and docs/design.md are silent:

* **Windows.**  ``compute(segments, window_start, K)`` looks at segments ``window_start ..
  window_start + K - 1`` of each ray (``window_start`` a scalar or one per ray; ``K=None``:
  every segment from ``window_start``); ``k`` is relative to the window and ``D``/``D_rest``
  are measured from its first segment, so the model's sliding windows (docs/design.md §9) get their
  own targets.  A window past a ray's ``count`` is a miss.  Segments a traversal could not
  store (``overflow``) are not seen: resume the traversal first.
* **Albedo** is looked up on the host for every albedo kind with the mesh's vectorized
  ``albedo_at(tri, bary)`` (textures are sampled bilinearly there); the device returns the
  triangle and barycentrics.  ``compute(..., albedo=False)`` skips it.
* **Poses.**  The deformed normal uses the corners of each ray's pose as the Traverser that
  made the segments holds them (its ``voxel_corners``); computing ground truth after that
  Traverser moved to other poses raises ``ValueError``.
* **Mesh.**  ``mesh`` must be the rest-cube mesh the voxel grid was built from (same
  triangle ids); its float64 vertices and normals are rounded to float32 for the device.
"""
from __future__ import annotations

import time

import numpy as np
import pyopencl.array as cla

from .. import runtime
from ..reference.ground_truth import GT_FIELDS

__all__ = ["GroundTruth", "GroundTruthResult"]

# Quantization of the clipped triangle boxes of the kernel's cull (cl/ground_truth.cl
# GT_QSCALE, GT_QOFF): voxel-local coordinate x (x R - voxel) stored as the byte
# q = (x + QOFF) * QSCALE, rounded outward; local [-QOFF, 1 + QOFF] maps into [0, 204].
QSCALE = 192.0
QOFF = 0.0625
CLIP = 1.0 / 32.0   # boxes are clipped to the voxel grown by h/32 (chords lie in the voxel)


def _clipped_boxes(ct, occupied, offs, R):
    """``(nnz, 8) uint8``: for each CSR entry, the box of its float32 rest triangle
    ``ct (nnz, 3, 3+)`` intersected with its voxel grown by ``CLIP`` voxels, in voxel-local
    units, quantized outward (lo down, hi up); bytes 6, 7 unused.  A chord of the voxel that
    hits the triangle passes through that box (the kernel grows it by a further h/256)."""
    nnz = int(offs[-1])
    out = np.zeros((max(nnz, 1), 8), np.uint8)
    if nnz == 0:
        return out
    vox = np.repeat(np.asarray(occupied, np.float64), np.diff(offs), axis=0)   # (nnz, 3)
    P = np.asarray(ct[:nnz, :, :3], np.float64) * R - vox[:, None, :]
    lo = np.clip(P.min(axis=1), -CLIP, 1.0 + CLIP)
    hi = np.clip(P.max(axis=1), -CLIP, 1.0 + CLIP)
    out[:nnz, 0:3] = np.clip(np.floor((lo + QOFF) * QSCALE), 0, 255).astype(np.uint8)
    out[:nnz, 3:6] = np.clip(np.ceil((hi + QOFF) * QSCALE), 0, 255).astype(np.uint8)
    return out


class GroundTruthResult:
    """Per-ray ground truth arrays (host NumPy): ``hit (n,) bool``, ``k (n,)`` (segment in
    the window, −1 on a miss), ``s``, ``tri`` (−1), ``bary (n,3)``, ``t``, ``D``, ``D_rest``
    (``inf`` on a miss), ``n_rest, n_def (n,3)`` (zero on a miss), ``material`` (−1),
    ``albedo (n,3)`` (zero on a miss; ``None`` when not computed), ``timing`` (ms)."""

    def __init__(self, fields, timing):
        for k, v in fields.items():
            setattr(self, k, v)
        self.timing = timing

    def as_dict(self):
        return {k: getattr(self, k) for k in GT_FIELDS}

    def __len__(self):
        return int(self.hit.shape[0])


class GroundTruth:
    """Ground truth along segments for the rest-cube ``mesh`` voxelized as ``voxels``."""

    def __init__(self, voxels, mesh, queue=None):
        if getattr(voxels, "tri_offsets", None) is None:
            raise ValueError("the VoxelGrid has no triangle lists (voxelize it again, or load "
                             "it with include_triangles)")
        for name in ("vertices", "faces", "vertex_normals", "material_ids"):
            if not hasattr(mesh, name):
                raise TypeError(f"mesh must be a nif_cl.Mesh (missing .{name})")
        V = np.asarray(mesh.vertices, dtype=np.float64)
        F = np.asarray(mesh.faces, dtype=np.int64)
        nt = getattr(voxels, "n_triangles", None)
        if nt is not None and nt != F.shape[0]:
            raise ValueError(f"the voxel grid was built from {nt} triangles but the mesh has "
                             f"{F.shape[0]}: give the rest-cube mesh that was voxelized")
        tids = np.asarray(voxels.tri_ids, dtype=np.int64)
        if tids.size and (tids.min() < 0 or tids.max() >= F.shape[0]):
            raise ValueError("the voxel grid's triangle lists name triangles the mesh does not "
                             "have: give the rest-cube mesh that was voxelized")
        self.queue = q = runtime.get_queue(queue)
        self.voxels = voxels
        self.mesh = mesh
        self.resolution = int(voxels.resolution)
        self.n_occupied = int(voxels.n_occupied)
        offs = np.asarray(voxels.tri_offsets, dtype=np.int64)
        if offs[-1] >= 2 ** 31:
            raise ValueError("too many voxel-triangle pairs for int32 offsets")
        ct = np.zeros((max(tids.size, 1), 3, 4), dtype=np.float32)
        ct[:tids.size, :, :3] = V[F[tids]]
        occ4 = np.zeros((self.n_occupied, 4), np.int32)
        occ4[:, :3] = np.asarray(voxels.occupied)
        self._d = {
            "offs": cla.to_device(q, offs.astype(np.int32)),
            "ctris": cla.to_device(q, ct.reshape(-1)),
            "ctid": cla.to_device(q, np.ascontiguousarray(
                tids.astype(np.int32) if tids.size else np.zeros(1, np.int32))),
            "faces": cla.to_device(q, np.ascontiguousarray(F.astype(np.int32).ravel())),
            "verts": cla.to_device(q, np.ascontiguousarray(V.astype(np.float32).ravel())),
            "vnorm": cla.to_device(q, np.ascontiguousarray(
                np.asarray(mesh.vertex_normals, dtype=np.float32).ravel())),
            "material": cla.to_device(q, np.ascontiguousarray(
                np.asarray(mesh.material_ids, dtype=np.int32))),
            "occ": cla.to_device(q, occ4.ravel()),
            "cbox": cla.to_device(q, _clipped_boxes(ct, voxels.occupied, offs,
                                                    self.resolution).ravel()),
        }
        self.program = runtime.build_program(q, "ground_truth.cl",
                                             {"GT_QSCALE": QSCALE, "GT_QOFF": QOFF})
        self._k = runtime.Launcher(self.program, "ground_truth", q)
        self.local_size = self._k.local_size

    def compute(self, segments, window_start=0, K=None, *, albedo=True) -> GroundTruthResult:
        """Ground truth of the window ``[window_start, window_start + K)`` of every ray of
        ``segments`` (a :class:`nif_cl.rt.traverse.Segments`)."""
        from .traverse import Segments

        if not isinstance(segments, Segments):
            raise TypeError("segments must be the Segments of Traverser.traverse")
        tr = segments.traverser
        if tr.voxels is not self.voxels and (tr.resolution != self.resolution or
                                             tr.n_occupied != self.n_occupied):
            raise ValueError("the segments were traced on another voxel grid")
        if segments.pose_version != tr._pose_version:
            raise ValueError("the Traverser's poses changed since these segments were traced: "
                             "the deformed normals would use the wrong corners")
        q = self.queue
        n = segments.n
        wsa = np.asarray(window_start)
        if wsa.dtype.kind not in "iu":
            raise ValueError(f"window_start must be integer, got {wsa.dtype}")
        if wsa.ndim == 0:
            if int(wsa) < 0:
                raise ValueError(f"window_start must be >= 0, got {int(wsa)}")
            ws, wss = np.array([int(wsa)], np.int32), 0
        else:
            if wsa.shape != (n,):
                raise ValueError(f"window_start must be a scalar or shape ({n},), got {wsa.shape}")
            if (wsa < 0).any():
                raise ValueError(f"{int((wsa < 0).sum())} window starts are negative (first "
                                 f"index {int(np.flatnonzero(wsa < 0)[0])})")
            ws, wss = np.ascontiguousarray(wsa, dtype=np.int32), 1
        if K is None:
            Kv = 0
        else:
            Kv = int(K)
            if Kv < 1:
                raise ValueError(f"K must be >= 1 (or None for every segment), got {K}")
        sd = segments.device
        d = self._d
        out = {
            "hit": cla.empty(q, n, np.uint8), "k": cla.empty(q, n, np.int32),
            "s": cla.empty(q, n, np.float32), "tri": cla.empty(q, n, np.int32),
            "bary": cla.empty(q, 3 * n, np.float32), "t": cla.empty(q, n, np.float32),
            "D": cla.empty(q, n, np.float32), "D_rest": cla.empty(q, n, np.float32),
            "n_rest": cla.empty(q, 3 * n, np.float32), "n_def": cla.empty(q, 3 * n, np.float32),
            "material": cla.empty(q, n, np.int32),
        }
        d_ws = cla.to_device(q, ws)
        sp = 1 if sd["pose"].size == n and n > 1 else 0
        q.finish()
        t0 = time.perf_counter()
        self._k(q, n, np.int32(n),
                np.int32(segments.max_segments), np.int32(self.n_occupied),
                np.int32(self.resolution), sd["voxel"].data, sd["t0"].data, sd["t1"].data,
                sd["r0"].data, sd["r1"].data, sd["count"].data, sd["pose"].data,
                np.int32(sp), d_ws.data, np.int32(wss), np.int32(Kv),
                tr.voxel_corners.data, d["occ"].data, d["offs"].data, d["ctris"].data,
                d["ctid"].data, d["cbox"].data, d["faces"].data, d["verts"].data, d["vnorm"].data,
                d["material"].data, out["hit"].data, out["k"].data, out["s"].data,
                out["tri"].data, out["bary"].data, out["t"].data, out["D"].data,
                out["D_rest"].data, out["n_rest"].data, out["n_def"].data,
                out["material"].data)
        q.finish()
        timing = {"ground_truth_ms": (time.perf_counter() - t0) * 1e3}
        host = {k: v.get() for k, v in out.items()}
        host["hit"] = host["hit"].astype(bool)
        for k in ("bary", "n_rest", "n_def"):
            host[k] = host[k].reshape(n, 3)
        if segments.t_shift is not None:
            # far rays were traced from advanced origins (Segments.t_shift): t along the
            # caller's ray, in float64 (D and D_rest are window-relative: unchanged)
            host["t"] = np.where(host["hit"], host["t"].astype(np.float64) + segments.t_shift,
                                 host["t"].astype(np.float64))
        if albedo:
            t1 = time.perf_counter()
            host["albedo"] = self.mesh.albedo_at(host["tri"].astype(np.int64),
                                                 host["bary"].astype(np.float64))
            timing["albedo_ms"] = (time.perf_counter() - t1) * 1e3
        else:
            host["albedo"] = None
        return GroundTruthResult(host, timing)
