"""Exit-face traversal of deformed voxels on the OpenCL device (docs/design.md §6).

A :class:`Traverser` holds one voxel grid (the occupied voxels of a
:class:`~nif_cl.geometry.voxelize.VoxelGrid`), one or many poses of it, and for every pose a BVH over
the deformed voxels' boxes.  :meth:`Traverser.traverse` walks deformed-space rays
``o + t d`` through the occupied deformed voxels, one ray per work-item, and returns their
:class:`Segments` in ray order: voxel (occupied index), ``t0, t1``, deformed ``x0, x1``,
rest ``r0, r1``, entry and exit face triangles.

The rules (queries, exits, steps, tolerances, rest points) are those of the float64 twin
:mod:`nif_cl.reference.traverse`, whose docstring is the specification.  In short: the BVH
finds the first voxel event after a cursor (the voxel entered, or the voxel the ray is
inside of: secondary and shadow rays start inside); inside a voxel the exit is the closing
crossing of its inside interval found with the watertight test on its 12 face triangles;
the ray steps to the neighbour across that face, or asks the BVH again when the neighbour is
empty, outside the grid or unusable.

Choices made here where the paper and docs/design.md are silent:

* **Output capacity.**  A fixed number of segment slots per ray, ``max_segments``
  (default 32), rather than a count pass and a fill pass: one pass, no host round trip.  A
  ray with more segments stops with ``overflow`` set and keeps its *resume state* (the start
  of the segment that did not fit); ``traverse(..., resume=segments)`` continues those rays
  exactly there (the model slides windows of K segments, docs/design.md §9).
* **Step guard** ``max_steps`` (default ``16 R + 64``): voxel steps plus BVH queries per
  ray; a ray that reaches it stops with ``guard_hit`` set instead of looping.
* **Poses.**  One BVH is built once over the *rest* voxel boxes; per pose
  (``set_pose``/``set_poses``/``set_grids``) its topology is rebuilt from the deformed voxel
  boxes (``tree="rebuild"``, the default: Morton codes of the deformed boxes, so the tree
  follows the deformation: fewer node visits per query and a faster traversal for a little
  more work per pose; README, "Measurements behind design choices") or only refitted
  (``tree="refit"``: the rest topology, the cheapest pose update).  The tree changes which
  leaves a query tests and in which order; what it finds can differ only where two voxels'
  events tie within the snapping tolerance (the query keeps the first best it meets, as
  before).  ``refit_ms`` is
  then the rebuild's time.  The node arrays of
  all ``B`` poses stay on the device side by side, with the child-box records the traversal
  kernel walks (``pack_nodes``), the corners as ``(B, M, 3)`` float32 for the ``M`` corners
  used by occupied voxels.  Each ray carries a pose index (``pose_ids``), so rays of many
  poses are traced in one launch.
* **Inverted voxels** (trilinear Jacobian determinant ≤ 0 at a corner, docs/design.md §3): poses
  with any raise :class:`~nif_cl.geometry.grid.InvertedVoxelsError` unless the Traverser was made
  with ``allow_inverted=True``; then the inverted voxels are treated as empty for that pose
  (never traced through silently: :attr:`Traverser.inverted_counts` reports them), the same
  rule as ``brute_force_segments(..., inverted="skip")``.
* **Rays.**  Directions are normalized on the host (float64, then float32); zero, NaN or
  infinite directions or origins, NaN/infinite ``tmin``, NaN ``tmax`` or ``tmax < tmin``
  raise ``ValueError`` naming how many rays and the first index.
* **Result arrays** live on the device; the NumPy views (``count``, ``voxel``, ...) are
  fetched on first access.  ``x0``/``x1`` are not stored: they are ``o + t d`` computed on
  the host from ``t0``/``t1`` (float32), so a traversal writes 38 bytes a slot instead of 62.
  ``entry_face``/``exit_face`` are the local face-triangle ids ``2f+t`` (int8, −1: the ray
  starts / ends inside); ``entry_tri``/``exit_tri`` give the CONVENTIONS ids
  ``12*voxel + 2f + t``.  Slots past ``count`` hold ``voxel = -1``.
* **Timing.**  ``Segments.timing['traverse_ms']`` is the kernel's wall time (one launch,
  synchronized once).  With ``record_queries=Q`` the traversal logs the cursors of its first
  ``Q`` BVH queries per ray and :meth:`Traverser.replay_queries` runs exactly those queries
  again and nothing else: its time over the traversal time is the share of traversal time
  spent in BVH queries (the benchmark's figure).
"""
from __future__ import annotations

import time

import numpy as np
import pyopencl as cl
import pyopencl.array as cla

from .. import runtime
from .bvh import Bvh
from .rays import advance_far_origins, check_interval, prepare_rays, validate_rays
from ..geometry.grid import InvertedVoxelsError
# corner_dets is re-exported here (it lived in this module before nif_cl.geometry.topology)
from ..geometry.topology import VoxelTopology, corner_dets, inverted_mask  # noqa: F401
from ..reference import traverse as ref

__all__ = ["Traverser", "Segments", "STATUS_OVERFLOW", "STATUS_GUARD", "STATUS_STACK"]

STATUS_OVERFLOW = ref.STATUS_OVERFLOW
STATUS_GUARD = ref.STATUS_GUARD
STATUS_STACK = ref.STATUS_STACK


class Segments:
    """Result of :meth:`Traverser.traverse` for ``n`` rays with ``S`` slots each.

    Host arrays (fetched from the device on first access): ``count (n,)``, ``status (n,)``
    (bits ``STATUS_OVERFLOW``, ``STATUS_GUARD``, ``STATUS_STACK``), ``overflow``,
    ``guard_hit``, ``stack_overflow`` (bool ``(n,)``), ``voxel (n,S)`` int32 (−1 past
    ``count``), ``t0, t1 (n,S)`` float32, ``r0, r1 (n,S,3)`` float32, ``entry_face,
    exit_face (n,S)`` int8, ``x0, x1 (n,S,3)`` (computed ``o + t d``), ``entry_tri,
    exit_tri`` (``12*voxel + face``), ``n_queries, n_steps (n,)``, the resume state
    ``state_voxel, state_tri, state_t, state_r``; the rays ``origins, directions (n,3)``
    float32 (unit), ``tmin, tmax, pose_ids (n,)``; ``timing`` (ms).  Device arrays are in
    ``device`` (a dict of ``pyopencl.array.Array``) for kernels that consume the segments
    (:class:`nif_cl.rt.ground_truth.GroundTruth`)."""

    _FIELDS = ("count", "status", "voxel", "t0", "t1", "r0", "r1", "entry_face", "exit_face",
               "n_queries", "n_steps", "state_voxel", "state_tri", "state_t", "state_r")

    def __init__(self, traverser, device, n, S, origins, directions, tmin, tmax, pose_ids,
                 timing, qcap, t_shift=None):
        self.traverser = traverser
        #: ``(n,) float64`` distance each far ray was advanced by before tracing
        #: (:func:`nif_cl.rt.rays.advance_far_origins`; ``origins``, ``tmin``/``tmax`` and
        #: the segments' ``t0``/``t1`` are relative to the advanced origins), or None when no
        #: ray was far
        self.t_shift = t_shift
        self.pose_version = traverser._pose_version
        self.device = device
        self.n = int(n)
        self.max_segments = int(S)
        self.origins = origins
        self.directions = directions
        self.tmin = tmin
        self.tmax = tmax
        self.pose_ids = pose_ids
        self.timing = timing
        self.record_queries = int(qcap)
        self._host = {}

    def __len__(self):
        return self.n

    def _get(self, name):
        a = self._host.get(name)
        if a is None:
            a = self.device[name].get()
            shp = {"voxel": (self.n, self.max_segments), "t0": (self.n, self.max_segments),
                   "t1": (self.n, self.max_segments), "entry_face": (self.n, self.max_segments),
                   "exit_face": (self.n, self.max_segments),
                   "r0": (self.n, self.max_segments, 3), "r1": (self.n, self.max_segments, 3),
                   "state_r": (self.n, 3)}.get(name)
            if shp is not None:
                a = a.reshape(shp)
            if name in ("voxel", "t0", "t1", "r0", "r1", "entry_face", "exit_face"):
                # slots past count: voxel -1, faces -1, t and r NaN (never garbage)
                valid = np.arange(self.max_segments)[None, :] < self._get("count")[:, None]
                if a.ndim == 3:
                    valid = valid[..., None]
                fill = np.nan if a.dtype.kind == "f" else -1
                a = np.where(valid, a, fill).astype(a.dtype)
            self._host[name] = a
        return a

    def get(self):
        """Fetch every array now (returns self)."""
        for f in self._FIELDS:
            self._get(f)
        return self

    def __getattr__(self, name):
        if name in Segments._FIELDS:
            return self._get(name)
        raise AttributeError(name)

    @property
    def overflow(self):
        return (self.status & STATUS_OVERFLOW) != 0

    @property
    def guard_hit(self):
        return (self.status & STATUS_GUARD) != 0

    @property
    def stack_overflow(self):
        return (self.status & STATUS_STACK) != 0

    @property
    def x0(self):
        return self.origins[:, None, :] + self.t0[..., None] * self.directions[:, None, :]

    @property
    def x1(self):
        return self.origins[:, None, :] + self.t1[..., None] * self.directions[:, None, :]

    @property
    def entry_tri(self):
        f = self.entry_face.astype(np.int64)
        return np.where(f >= 0, 12 * self.voxel.astype(np.int64) + f, -1)

    @property
    def exit_tri(self):
        f = self.exit_face.astype(np.int64)
        return np.where(f >= 0, 12 * self.voxel.astype(np.int64) + f, -1)

    def ray(self, i):
        """Ray ``i``'s segments as a dict of arrays of length ``count[i]``."""
        return ref.ray_list(self, i)


class Traverser:
    """Traversal of deformed-space rays through the occupied voxels of ``voxels``.

    ``voxels`` is a :class:`~nif_cl.geometry.voxelize.VoxelGrid` (its topology is
    ``VoxelTopology.of(voxels)``, the one its DeformedGrids share) or a
    :class:`~nif_cl.geometry.grid.DeformedGrid` (its voxels and topology; the poses are
    still set with ``set_pose``/``set_poses``/``set_grids``).

    ``max_segments`` (default 32) slots per ray, ``max_steps`` (default ``16 R + 64``) step
    guard, ``allow_inverted`` (default False: poses with inverted voxels raise; True: those
    voxels are empty for that pose), ``eps_rel`` the relative tolerance of the rules (default
    ``1e-5``, see :mod:`nif_cl.reference.traverse`), ``local_size`` work-group size of the
    traversal kernel (default 64, clamped to the device's limits), ``tree`` the per-pose BVH
    update (``"rebuild"``, default, or ``"refit"``; see the module docstring), ``bvh_width``
    the node width the BVH queries walk (4, default: 4-wide records, one float4 slab test
    for 4 boxes, ``pack_wide``; 2: the binary child-box records, ``pack_nodes``).  Both find
    the same segments except where two voxels' events tie within the snapping tolerance.
    """

    def __init__(self, voxels, queue=None, *, max_segments=32, max_steps=None,
                 allow_inverted=False, eps_rel=ref.EPS_REL, local_size=64, tree="rebuild",
                 bvh_width=4):
        topology = None
        if isinstance(getattr(voxels, "topology", None), VoxelTopology) and \
                hasattr(voxels, "voxels"):
            # a DeformedGrid: its voxels and its topology (poses still come from set_*)
            topology, voxels = voxels.topology, voxels.voxels
        for name in ("resolution", "occupied", "index_of"):
            if not hasattr(voxels, name):
                raise TypeError(f"voxels must be a VoxelGrid (missing .{name})")
        self.queue = runtime.get_queue(queue)
        self.voxels = voxels
        self.resolution = R = int(voxels.resolution)
        self.max_segments = int(max_segments)
        if not 1 <= self.max_segments <= 1 << 16:
            raise ValueError(f"max_segments must be in [1, 65536], got {max_segments}")
        self.max_steps = ref.default_max_steps(R) if max_steps is None else int(max_steps)
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.allow_inverted = bool(allow_inverted)
        if tree not in ("rebuild", "refit"):
            raise ValueError(f"tree must be 'rebuild' or 'refit', got {tree!r}")
        self.tree = tree
        self.eps_rel = float(eps_rel)
        if not (0.0 < self.eps_rel < 1e-2):
            raise ValueError(f"eps_rel must be in (0, 0.01), got {eps_rel}")
        #: the :class:`~nif_cl.geometry.topology.VoxelTopology` of the voxels (shared with
        #: their DeformedGrids); ``cids``, ``rest_corners`` (the compact table's
        #: ``used_rest_corners``) and ``face_neighbors`` are its arrays
        self.topology = topo = VoxelTopology.of(voxels) if topology is None else topology
        if topo.n_occupied == 0:
            raise ValueError("the voxel grid has no occupied voxels: nothing to traverse")
        self.cids = topo.cids
        self.rest_corners = topo.used_rest_corners
        self.face_neighbors = topo.face_neighbors
        self.n_occupied = topo.n_occupied
        self.n_corners = topo.n_corners
        q = self.queue
        if bvh_width not in (2, 4):
            raise ValueError(f"bvh_width must be 2 or 4, got {bvh_width!r}")
        self.bvh_width = int(bvh_width)
        defines = {"TRAV_BVH_WIDE": int(self.bvh_width == 4)}
        if self.eps_rel != ref.EPS_REL:
            defines["TRAV_EPS_REL"] = float(np.float32(self.eps_rel))
        #: the -D defines of the traversal machinery (cl/hexahedron.h): a kernel that walks
        #: this traverser's buffers (the query engine's) must be built with them
        self.defines = dict(defines)
        self.program = runtime.build_program(q, "traverse.cl", defines)
        # the traversal's work-group size: local_size clamped to the kernel's and the
        # device's limits; the replay runs with the same; boxes and packing with 64
        self._k_trav = runtime.Launcher(self.program, "traverse", q, max_local=int(local_size))
        self.local_size = self._k_trav.local_size
        self._k_replay = runtime.Launcher(self.program, "replay_queries", q,
                                          local_size=self.local_size)
        self._k_boxes = runtime.Launcher(self.program, "voxel_boxes", q, local_size=64)
        self._k_pack = runtime.Launcher(self.program,
                                        "pack_wide" if self.bvh_width == 4 else "pack_nodes", q,
                                        local_size=64)
        self._d_cids = cla.to_device(q, np.ascontiguousarray(self.cids.ravel()))
        self._d_nbr = cla.to_device(q, np.ascontiguousarray(self.face_neighbors.ravel()))
        self._d_occ = cla.to_device(q, np.ascontiguousarray(topo.occ4.ravel()))
        lo, hi = voxels.rest_bounds()
        t0 = time.perf_counter()
        self.bvh = Bvh.build(np.asarray(lo, np.float32), np.asarray(hi, np.float32), queue=q)
        self.build_ms = (time.perf_counter() - t0) * 1e3
        self.n_poses = 0
        self.thetas = None
        self.inverted = None
        self._pose_version = 0
        self._d_corners = self._d_skip = self._d_nodes = self._d_packed = None
        self.refit_ms = None
        self.pose_update_ms = None
        self._dummy_f = cla.zeros(q, 4, np.float32)
        self._dummy_i = cla.zeros(q, 4, np.int32)

    # ----------------------------------------------------------------- poses
    @property
    def inverted_counts(self):
        """``(B,)`` number of inverted (hence skipped) voxels per pose."""
        return None if self.inverted is None else self.inverted.sum(axis=1)

    @property
    def voxel_corners(self):
        """Device ``(B*N*8*3,)`` float32 corners of every voxel of the current poses, voxel
        ``v`` of pose ``b`` at ``(b*N + v)*24``, local corner ``c`` at ``+3c`` (for other
        kernels, e.g. the ground truth's Jacobians)."""
        return self._d_corners

    def set_pose(self, deformation, theta):
        """One pose: deform the corners, refit the BVH (returns self)."""
        th = np.asarray(theta, dtype=np.float64)
        if th.ndim == 0:
            th = th.reshape(1)
        if th.ndim != 1:
            raise ValueError(f"theta must be a 1-D pose vector, got shape {th.shape}")
        return self.set_poses(deformation, th[None, :])

    def set_poses(self, deformation, thetas):
        """``B`` poses ``thetas (B, P)``: corners deformed on the host
        (``deformation.forward``, float64, then float32), inversion checked, one BVH refit per
        pose on the device (returns self)."""
        if not hasattr(deformation, "forward"):
            raise TypeError("deformation must have forward(x, theta)")
        th = np.asarray(thetas, dtype=np.float64)
        if th.ndim == 1:
            th = th[None, :]
        if th.ndim != 2 or th.shape[0] < 1:
            raise ValueError(f"thetas must be (B, P) with B >= 1, got shape {th.shape}")
        if not np.isfinite(th).all():
            b = int(np.flatnonzero(~np.isfinite(th).all(axis=1))[0])
            raise ValueError(f"thetas has non-finite entries (first pose {b}: {th[b].tolist()})")
        X = np.asarray(deformation.forward(self.rest_corners, th), dtype=np.float64)
        if X.shape != (th.shape[0], self.n_corners, 3):
            X = X.reshape(th.shape[0], self.n_corners, 3)
        self._set_corners(X, th)
        return self

    def set_grids(self, grids):
        """Poses from :class:`~nif_cl.geometry.grid.DeformedGrid` objects of the same voxels (their
        float32 corners, bit for bit, and their inverted masks)."""
        if not isinstance(grids, (list, tuple)):
            grids = [grids]
        X = []
        th = []
        topo = self.topology
        for g in grids:
            if getattr(g, "topology", None) is not topo and (
                    int(g.resolution) != self.resolution or g.n_occupied != self.n_occupied or
                    not np.array_equal(np.asarray(g.corner_ids), topo.corner_ids)):
                raise ValueError("set_grids: the grid is not a deformation of this Traverser's "
                                 "voxels")
            X.append(np.asarray(g.corners_f32)[topo.used_corner_ids])
            th.append(np.asarray(g.theta, dtype=np.float64))
        self._set_corners(np.stack(X).astype(np.float64), np.stack(th), exact32=np.stack(X))
        return self

    def _set_corners(self, X, th, exact32=None):
        B = X.shape[0]
        bad = ~np.isfinite(X).all(axis=2)
        if bad.any():
            b, c = (int(v[0]) for v in np.nonzero(bad))
            raise ValueError(f"the deformation gave {int(bad.sum())} non-finite corners (first: "
                             f"pose {b}, rest corner {self.rest_corners[c].tolist()})")
        C32 = exact32 if exact32 is not None else X.astype(np.float32)
        if not np.isfinite(C32).all() or np.abs(C32).max() > 1e30:
            raise ValueError("deformed corners beyond float32 range")
        det = self.topology.corner_dets(X)  # (B,N,8)
        inv = inverted_mask(det)
        if inv.any() and not self.allow_inverted:
            b = int(np.flatnonzero(inv.any(axis=1))[0])
            idx = np.flatnonzero(inv[b])
            raise InvertedVoxelsError(idx.size, np.asarray(self.voxels.occupied)[idx], idx,
                                      th[b], det[b].min(), self.n_occupied)
        q = self.queue
        t0 = time.perf_counter()
        N = self.n_occupied
        VC = np.ascontiguousarray(np.asarray(C32, dtype=np.float32)[:, self.cids])  # (B,N,8,3)
        self._d_corners = cla.to_device(q, VC.ravel())
        self._d_skip = cla.to_device(q, np.ascontiguousarray(inv, dtype=np.uint8).ravel())
        per = 8 * (2 * N - 1)
        self._d_nodes = cla.empty(q, B * per, np.float32)
        # child-box records for the traversal kernel (pack_nodes in cl/traverse.cl)
        # 4-wide records (pack_wide: 8 float4 per binary internal node) or binary child-box
        # records (pack_nodes: 4 float4)
        self._d_packed = cla.empty(q, max(1, B * (32 if self.bvh_width == 4 else 16) * (N - 1)),
                                   np.float32)
        t_refit = 0.0
        for b in range(B):
            self._k_boxes(q, N, self._d_corners.data, np.int32(N), np.int32(b),
                          self.bvh.lowers.data, self.bvh.uppers.data)
            if self.tree == "rebuild":
                self.bvh.rebuild()          # synchronizes (host sort of the Morton codes)
                if B == 1:
                    t_refit = self.bvh.build_ms
            else:
                self.bvh.refit(sync=(B == 1), validate=False)
                if B == 1:
                    t_refit = self.bvh.refit_ms
            cl.enqueue_copy(q, self._d_nodes.data, self.bvh.nodes.data, byte_count=per * 4,
                            dst_offset=b * per * 4)
            if N > 1:
                self._k_pack(q, N - 1, self.bvh.nodes.data, np.int32(N), np.int32(b),
                             self._d_packed.data)
        q.finish()
        self.pose_update_ms = (time.perf_counter() - t0) * 1e3 / B
        self.refit_ms = t_refit if B == 1 else None
        self.n_poses = B
        self.thetas = th
        # (B,3) boxes of each pose's deformed corners (the far-origin rule of _rays)
        self._pose_bounds = (X.min(axis=1), X.max(axis=1))
        self.inverted = inv
        self._pose_version += 1

    # ----------------------------------------------------------------- rays
    def _rays(self, origins, directions, tmin, tmax, pose_ids):
        o64 = np.asarray(origins, dtype=np.float64)
        d64 = np.asarray(directions, dtype=np.float64)
        if o64.ndim != 2 or o64.shape[1] != 3 or d64.shape != o64.shape:
            validate_rays(o64, d64)                      # raises the shape error
        n = o64.shape[0]
        check_interval(tmin, tmax, n)
        if self.n_poses == 0:
            raise RuntimeError("no pose set: call set_pose/set_poses/set_grids first")
        if pose_ids is None:
            if self.n_poses != 1:
                raise ValueError(f"{self.n_poses} poses are set: pass pose_ids (n,)")
            p, sp = np.zeros(1, np.int32), 0
        else:
            pa = np.asarray(pose_ids)
            if pa.ndim == 0:
                pa = np.full(n, int(pa))
            if pa.shape != (n,) or pa.dtype.kind not in "iu":
                raise ValueError(f"pose_ids must be an integer array of shape ({n},), got "
                                 f"{pa.dtype} {pa.shape}")
            badp = (pa < 0) | (pa >= self.n_poses)
            if badp.any():
                raise ValueError(f"{int(badp.sum())} pose ids outside [0, {self.n_poses}) "
                                 f"(first index {int(np.flatnonzero(badp)[0])})")
            p, sp = np.ascontiguousarray(pa, dtype=np.int32), 1
        # far origins start at their entry into the padded box of their pose's deformed
        # corners, in float64 (near rays: untouched, bit-identical)
        lo, hi = self._pose_bounds[0][p], self._pose_bounds[1][p]
        if sp == 0:
            lo, hi = lo[0], hi[0]
        o2, t0, t1, shift = advance_far_origins(o64, d64, tmin, tmax, lo, hi, unit=False)
        if shift is None:
            o2, t0, t1 = origins, tmin, tmax
        o, d, t0, s0, t1, s1 = prepare_rays(o2, directions, t0, t1)
        return o, d, t0, s0, t1, s1, p, sp, shift

    def traverse(self, origins, directions, tmin=0.0, tmax=np.inf, pose_ids=None, *,
                 resume=None, record_queries=0) -> Segments:
        """Segments of rays ``o + t d``, ``tmin <= t <= tmax`` (scalars or ``(n,)``), of
        pose ``pose_ids (n,)`` (may be omitted with one pose).  ``resume``: the Segments of
        a previous call on the same rays; its overflowed rays continue from their resume
        state, the others return nothing.  ``record_queries``: log the first that many BVH
        query cursors per ray for :meth:`replay_queries`."""
        q = self.queue
        o, d, t0, s0, t1, s1, p, sp, shift = self._rays(origins, directions, tmin, tmax,
                                                        pose_ids)
        n = o.shape[0]
        S = self.max_segments
        if n == 0:
            raise ValueError("no rays")
        if resume is not None:
            if not isinstance(resume, Segments) or resume.n != n:
                raise ValueError("resume must be the Segments of a previous call on the same "
                                 "rays")
            if resume.traverser is not self or resume.pose_version != self._pose_version:
                raise ValueError("resume: the poses changed since those Segments were made")
        qcap = int(record_queries)
        info = runtime.device_info(q)
        if n * S * 12 > info.max_mem_alloc_size:
            raise ValueError(f"{n} rays x {S} segments exceed the device's largest buffer "
                             f"({info.max_mem_alloc_size} bytes): trace fewer rays per call")
        dev = {
            "voxel": cla.empty(q, n * S, np.int32),
            "t0": cla.empty(q, n * S, np.float32),
            "t1": cla.empty(q, n * S, np.float32),
            "r0": cla.empty(q, n * S * 3, np.float32),
            "r1": cla.empty(q, n * S * 3, np.float32),
            "entry_face": cla.empty(q, n * S, np.int8),
            "exit_face": cla.empty(q, n * S, np.int8),
            "count": cla.empty(q, n, np.int32),
            "status": cla.empty(q, n, np.int32),
            "n_queries": cla.empty(q, n, np.int32),
            "n_steps": cla.empty(q, n, np.int32),
            "state_voxel": cla.empty(q, n, np.int32),
            "state_tri": cla.empty(q, n, np.int32),
            "state_t": cla.empty(q, n, np.float32),
            "state_r": cla.empty(q, n * 3, np.float32),
            "origins": cla.to_device(q, o.ravel()),
            "directions": cla.to_device(q, d.ravel()),
            "tmin": cla.to_device(q, t0),
            "tmax": cla.to_device(q, t1),
            "pose": cla.to_device(q, p),
        }
        dev["qlog"] = cla.empty(q, n * qcap, np.float32) if qcap > 0 else self._dummy_f
        if resume is not None:
            rd = resume.device
            st = (np.int32(1), rd["state_voxel"].data, rd["state_tri"].data,
                  rd["state_t"].data, rd["state_r"].data)
        else:
            st = (np.int32(0), self._dummy_i.data, self._dummy_i.data, self._dummy_f.data,
                  self._dummy_f.data)
        q.finish()
        tt = time.perf_counter()
        self._k_trav(q, n,
                     np.int32(n), np.int32(S), np.int32(self.max_steps),
                     np.int32(self.n_occupied), np.int32(self.resolution),
                     self._d_corners.data, self._d_nbr.data,
                     self._d_occ.data, self._d_skip.data, self._d_nodes.data,
                     self._d_packed.data, dev["origins"].data, dev["directions"].data,
                     dev["tmin"].data, np.int32(s0), dev["tmax"].data, np.int32(s1),
                     dev["pose"].data, np.int32(sp), *st,
                     dev["voxel"].data, dev["t0"].data, dev["t1"].data, dev["r0"].data,
                     dev["r1"].data, dev["entry_face"].data, dev["exit_face"].data,
                     dev["count"].data, dev["status"].data, dev["n_queries"].data,
                     dev["n_steps"].data, dev["state_voxel"].data, dev["state_tri"].data,
                     dev["state_t"].data, dev["state_r"].data, dev["qlog"].data,
                     np.int32(qcap))
        q.finish()
        timing = {"traverse_ms": (time.perf_counter() - tt) * 1e3}
        pose_host = np.broadcast_to(p, (n,)) if sp == 0 else p
        t0h = np.broadcast_to(t0, (n,)) if s0 == 0 else t0
        t1h = np.broadcast_to(t1, (n,)) if s1 == 0 else t1
        seg = Segments(self, dev, n, S, o, d, t0h, t1h, pose_host, timing, qcap, shift)
        if int(seg.stack_overflow.sum()):
            raise RuntimeError(f"{int(seg.stack_overflow.sum())} rays overflowed the BVH "
                               "traversal stack (their segments are unreliable)")
        return seg

    def replay_queries(self, segments) -> float:
        """Run again exactly the BVH queries ``segments`` logged (``record_queries``) and
        nothing else; returns the wall time in ms (one launch, synchronized)."""
        if segments.record_queries <= 0:
            raise ValueError("these Segments were traced without record_queries")
        if segments.traverser is not self or segments.pose_version != self._pose_version:
            raise ValueError("replay_queries: the poses changed since those Segments were made")
        q = self.queue
        dev = segments.device
        n = segments.n
        chk = cla.empty(q, n, np.int32)
        sp = 0 if dev["pose"].size == 1 and n > 1 else 1
        s1 = 0 if dev["tmax"].size == 1 and n > 1 else 1
        q.finish()
        tt = time.perf_counter()
        self._k_replay(q, n, np.int32(n),
                       np.int32(self.n_occupied),
                       self._d_corners.data, self._d_skip.data,
                       self._d_nodes.data, self._d_packed.data, dev["origins"].data, dev["directions"].data,
                       dev["tmax"].data, np.int32(s1), dev["pose"].data, np.int32(sp),
                       dev["n_queries"].data, dev["qlog"].data,
                       np.int32(segments.record_queries), chk.data)
        q.finish()
        ms = (time.perf_counter() - tt) * 1e3
        self._last_checksum = chk
        return ms
