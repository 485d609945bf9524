"""Pose-sampled training data: rays in deformed space → traversal → windows of ``K``
segments → linearized ground truth (docs/design.md §8–9), generated on the device in chunks.

:class:`SampleGenerator` turns poses ``thetas (B, P)`` and a ray count into
:class:`Samples`, the network's training rows: ``points (N, 2K, 3)`` rest points of a
window, ``valid (N, 2K)`` point validity, ``flags (N, K)`` segment flags, ``targets (N, 8)``
(:mod:`nif_cl.nn.loss` layout) and ``labels (N,)``.

Rays (deformed space, one pose each, drawn uniformly among the ``B`` poses), three kinds
mixed by :class:`DatasetConfig` (``outside_fraction``, ``secondary_fraction``,
``interior_fraction``, summing to 1; counts are rounded, the remainder goes to outside-in):

* **outside-in** (kind 0): origins uniform on the sphere around the pose's deformed bounds
  (the box of the deformed corners of the occupied voxels; centre = box centre, radius =
  ``sphere_scale`` × half its diagonal, default 1.2), aimed at a uniform point in the box.
* **secondary** (kind 1): from an *exact* surface point: a rest triangle drawn by area, a
  uniform point on it, mapped by the deformation ``f(p; θ)`` (the point a renderer's
  secondary ray starts at), direction uniform in the hemisphere of the deformed outward
  normal ``J^{-T} n_face``; these rays start inside the grid.  Their ``tmin`` is
  ``secondary_tmin_voxels / R`` (default 0.05 voxel): the linearized surface is not the
  exact one, so a ray leaving the exact surface can re-cross the linearized one right
  away; a renderer uses the same small offset (give it as ``tmin`` to ``Model.trace``).
* **interior** (kind 2): origins uniform in the deformed bounds box, directions uniform on
  the sphere (shadow / ambient-occlusion style rays that start inside the object's box).
* **just inside** (part of kind 2, ``inside_fraction`` of the interior rays, default 0): rays
  from an exact deformed surface point moved inward along its normal by a depth uniform in
  ``[0, inside_depth_voxels]`` voxels (default 2), directions uniform on the sphere: rays that
  start inside the solid, which box-uniform interior origins rarely do on thin objects.
* **grazing** (part of kind 0, ``grazing_fraction`` of the outside-in rays, default 0): rays
  through an exact deformed surface point at an angle to its tangent plane uniform in
  ``[0, grazing_max_deg]`` (default 10°), heading into the surface, from origins half to one
  and a half bounds diagonals before it.  Where the model errs most (near silhouettes),
  ordinary outside-in rays are rare: ``bench/diagnose_accuracy.py`` found rays within 10° of
  the tangent plane 5–10× more often false misses than the rest.

Windows, and "the proportion inference meets them": at inference (:meth:`Model.trace`) a
ray's windows ``0, 1, 2, …`` are queried in order until one predicts a hit, or the segments
run out.  A network that answers the ground truth therefore meets, for each ray, exactly
the windows ``0 .. w_hit`` (``w_hit`` = the window of the ray's first ground-truth hit),
or all of them on a ray that hits nothing; rays that meet no occupied voxel are never
queried.  The generated set is exactly that: every such window of every ray, once, so
window ``w`` appears in the proportion a (correct) inference meets it.  Targets: windows
before ``w_hit`` are misses (their segments hold no hit: the ray's first hit is later), the
hit window's targets are the :class:`~nif_cl.rt.ground_truth.GroundTruth` of that window
(computed on the device with a per-ray window start, so ``k``, ``D`` and ``D_rest`` are
relative to the window).

The traversal stores ``max_segments`` slots per ray, rounded up to a multiple of ``K``; a
ray with more segments is *resumed* (``Traverser.traverse(resume=…)``) until it is done, so
long rays are complete and every window boundary is where inference puts it.

Distances and normals follow the model's ``distance_space`` and ``normal_space``: target
column 1 is ``D_rest`` (``"rest"``) or ``D`` (``"deformed"``); columns 2–4 the rest
(``n_rest``) or deformed (``n_def``) unit normal; 5–7 the albedo; ``labels`` the material
(−1 on a miss; the loss reads neither on a miss).

Memory: ``memory_budget_mb`` bounds what one :meth:`SampleGenerator.generate` call holds:
the rays are processed in device batches of at most ``rays_per_chunk`` rays and at most
what a quarter of the budget allows (``working_bytes_per_ray``: traversal slots, ground
truth, host copies), and the accumulated :class:`Samples` may use the remaining three
quarters; past that :class:`MemoryBudgetError` (a ``ValueError``) says how many samples
fit.  Everything is seeded by the ``rng`` passed in.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..nn.loss import N_TARGET_COLUMNS, TARGET_SLICES
from ..rt.ground_truth import GroundTruth
from ..rt.traverse import Traverser
from ..rt.windows import DISTANCE_SPACES, NORMAL_SPACES, Windows, enumerate_windows

__all__ = ["DatasetConfig", "SampleGenerator", "Samples", "MemoryBudgetError",
           "RAY_KINDS", "kind_counts", "sample_rays", "deformed_bounds", "sample_poses",
           "linearized_first_hit"]

RAY_KINDS = ("outside", "secondary", "interior")
_MAX_RESUMES = 64


class MemoryBudgetError(ValueError):
    """The requested samples do not fit in :attr:`DatasetConfig.memory_budget_mb`."""


@dataclass(frozen=True)
class DatasetConfig(Config):
    """Training-data configuration (module docstring).

    outside_fraction / secondary_fraction / interior_fraction: ray kind mix (sum 1).
    rays_per_chunk:   rays generated per refresh (the trainer's pool), also the largest
                      device batch of one traversal (default 32768).
    poses_per_chunk:  poses drawn per refresh (default 16).
    refresh_every:    steps between refreshes with fresh rays and poses (default 20;
                      0 = one fixed set for the whole training).  Measured at R=16 on the
                      default scene under twist (300 steps, batch 4096): pools of 16384
                      rays refreshed every 100 steps over 8 poses overfit each pool (the
                      loss jumped at every refresh; held-out normal error 31.8 deg), every
                      25 steps over 16 poses reached 21.9 deg in less time.
    memory_budget_mb: bound on one generate call's memory, samples included (default 512).
    max_segments:     traversal slots per ray (rounded up to a multiple of K; default 32).
    sphere_scale:     outside-in origin sphere radius / half the bounds diagonal (1.2).
    grazing_fraction: fraction of the outside-in rays made grazing (module docstring; 0).
    grazing_max_deg:  the grazing rays' largest angle to the tangent plane (10).
    inside_fraction:  fraction of the interior rays started just inside the surface (0).
    inside_depth_voxels: their largest depth below the surface, in voxels (2).
    secondary_tmin_voxels: tmin of secondary rays in voxels (0.05).

    Dicts and JSON: :class:`nif_cl.config.Config` (no type tag).
    """

    outside_fraction: float = 0.6
    secondary_fraction: float = 0.2
    interior_fraction: float = 0.2
    rays_per_chunk: int = 32768
    poses_per_chunk: int = 16
    refresh_every: int = 20
    memory_budget_mb: float = 512.0
    max_segments: int = 32
    sphere_scale: float = 1.2
    secondary_tmin_voxels: float = 0.05
    grazing_fraction: float = 0.0
    grazing_max_deg: float = 10.0
    inside_fraction: float = 0.0
    inside_depth_voxels: float = 2.0

    def __post_init__(self):
        fr = (self.outside_fraction, self.secondary_fraction, self.interior_fraction)
        for name, v in zip(("outside_fraction", "secondary_fraction", "interior_fraction"), fr):
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not 0 <= v <= 1:
                raise ValueError(f"DatasetConfig.{name} must be a number in [0, 1], got {v!r}")
        if abs(sum(fr) - 1.0) > 1e-9:
            raise ValueError(f"DatasetConfig ray fractions must sum to 1, got {fr} "
                             f"(sum {sum(fr)})")
        for name, lo in (("rays_per_chunk", 1), ("poses_per_chunk", 1), ("refresh_every", 0),
                         ("max_segments", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"DatasetConfig.{name} must be an integer >= {lo}, got {v!r}")
        for name in ("memory_budget_mb", "sphere_scale", "secondary_tmin_voxels"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise ValueError(f"DatasetConfig.{name} must be a finite number, got {v!r}")
        if self.memory_budget_mb <= 0:
            raise ValueError(f"DatasetConfig.memory_budget_mb must be > 0, got "
                             f"{self.memory_budget_mb}")
        if self.sphere_scale < 1.0:
            raise ValueError(f"DatasetConfig.sphere_scale must be >= 1 (origins outside the "
                             f"bounds), got {self.sphere_scale}")
        for name, hi in (("grazing_fraction", 1.0), ("grazing_max_deg", 90.0),
                         ("inside_fraction", 1.0), ("inside_depth_voxels", 1e6)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= hi:
                raise ValueError(f"DatasetConfig.{name} must be a number in [0, {hi:g}], got "
                                 f"{v!r}")
        if self.secondary_tmin_voxels < 0:
            raise ValueError(f"DatasetConfig.secondary_tmin_voxels must be >= 0, got "
                             f"{self.secondary_tmin_voxels}")

    @property
    def fractions(self) -> tuple:
        return (self.outside_fraction, self.secondary_fraction, self.interior_fraction)


class Samples:
    """Training rows (host NumPy).  ``points (N, 2K, 3) float32``, ``valid (N, 2K) uint8``,
    ``flags (N, K) float32`` (0/1), ``targets (N, 8) float32``, ``labels (N,) int32``,
    ``pose_ids (N,) int32`` (index into ``thetas``), ``ray_ids (N,) int64`` (ray index in
    the generate call), ``window (N,) int32`` (window index along the ray), ``kind (N,)
    int8`` (``RAY_KINDS``), ``thetas (B, P)``; ``stats`` (a dict of counts and timings);
    ``rays`` (after :meth:`SampleGenerator.generate`: the generated rays, a dict of
    ``origins, directions (n,3)``, ``tmin, pose_ids, kind (n,)``; ``ray_ids`` index it)."""

    _ARRAYS = ("points", "valid", "flags", "targets", "labels", "pose_ids", "ray_ids",
               "window", "kind")

    def __init__(self, K, points, valid, flags, targets, labels, pose_ids, ray_ids, window,
                 kind, thetas, stats=None):
        self.K = int(K)
        self.points = points
        self.valid = valid
        self.flags = flags
        self.targets = targets
        self.labels = labels
        self.pose_ids = pose_ids
        self.ray_ids = ray_ids
        self.window = window
        self.kind = kind
        self.thetas = thetas
        self.stats = stats or {}
        self.rays = None

    def __len__(self):
        return int(self.labels.shape[0])

    @property
    def hit(self) -> np.ndarray:
        return self.targets[:, 0] > 0.5

    @property
    def nbytes(self) -> int:
        return int(sum(getattr(self, a).nbytes for a in self._ARRAYS))

    @staticmethod
    def bytes_per_sample(K) -> int:
        K = int(K)
        return 2 * K * 3 * 4 + 2 * K + K * 4 + 8 * 4 + 4 + 4 + 8 + 4 + 1

    def take(self, idx) -> "Samples":
        """The rows ``idx`` (an index array or slice) as a new Samples."""
        return Samples(self.K, *(getattr(self, a)[idx] for a in self._ARRAYS), self.thetas,
                       dict(self.stats))

    @classmethod
    def concatenate(cls, parts, K, thetas, stats=None) -> "Samples":
        if not parts:
            return cls.empty(K, thetas, stats)
        arrs = [np.concatenate([getattr(p, a) for p in parts]) for a in cls._ARRAYS]
        return cls(K, *arrs, thetas, stats)

    @classmethod
    def empty(cls, K, thetas, stats=None) -> "Samples":
        K = int(K)
        return cls(K, np.zeros((0, 2 * K, 3), np.float32), np.zeros((0, 2 * K), np.uint8),
                   np.zeros((0, K), np.float32), np.zeros((0, 8), np.float32),
                   np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0, np.int64),
                   np.zeros(0, np.int32), np.zeros(0, np.int8), thetas, stats)


# --------------------------------------------------------------------------- rays

def kind_counts(n_rays, fractions) -> tuple:
    """``(outside, secondary, interior)`` ray counts of ``n_rays`` for the kind fractions
    (secondary and interior rounded, the remainder outside-in)."""
    n_rays = int(n_rays)
    n_sec = min(int(round(n_rays * fractions[1])), n_rays)
    n_int = min(int(round(n_rays * fractions[2])), n_rays - n_sec)
    return (n_rays - n_sec - n_int, n_sec, n_int)


def _unit_sphere(n, rng):
    v = rng.normal(size=(n, 3))
    nrm = np.linalg.norm(v, axis=1, keepdims=True)
    return v / np.where(nrm > 0, nrm, 1.0)


def deformed_bounds(deformation, thetas, rest_corners):
    """``(lo, hi)`` ``(B, 3)``: the boxes of ``rest_corners (M, 3)`` deformed by each pose."""
    th = np.atleast_2d(np.asarray(thetas, dtype=np.float64))
    X = np.asarray(deformation.forward(np.asarray(rest_corners, np.float64), th))
    X = X.reshape(th.shape[0], -1, 3)
    return X.min(axis=1), X.max(axis=1)


def _triangle_sampler(mesh):
    V = np.asarray(mesh.vertices, np.float64)
    F = np.asarray(mesh.faces, np.int64)
    P = V[F]
    fn = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    area = 0.5 * np.linalg.norm(fn, axis=1)
    if not area.sum() > 0:
        raise ValueError("the mesh has no triangle with positive area: cannot sample surface "
                         "points for secondary rays")
    cdf = np.cumsum(area)
    cdf /= cdf[-1]
    unit_n = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    return P, cdf, unit_n


def _surface_points(n, pose_ids, deformation, th, mesh, rng, tri_sampler=None):
    """``n`` exact deformed surface points (area-uniform on the rest mesh) of the poses
    ``pose_ids``, with their deformed (not normalized) normals ``J^{-T} n_rest``."""
    P, cdf, fn = tri_sampler if tri_sampler is not None else _triangle_sampler(mesh)
    f = np.minimum(np.searchsorted(cdf, rng.uniform(size=n), side="right"), cdf.size - 1)
    u = rng.uniform(size=(n, 2))
    su = np.sqrt(u[:, 0])
    b = np.stack([1 - su, su * (1 - u[:, 1]), su * u[:, 1]], axis=1)
    pr = np.einsum("nc,ncj->nj", b, P[f])
    nr = fn[f]
    x = np.empty((n, 3))
    nd = np.empty((n, 3))
    for bidx in np.unique(pose_ids):
        m = pose_ids == bidx
        x[m] = deformation.forward(pr[m], th[bidx])
        J = np.asarray(deformation.jacobian(pr[m], th[bidx]))
        nd[m] = np.linalg.solve(np.swapaxes(J, -1, -2), nr[m][..., None])[..., 0]
    return x, nd


def _surface_points_unit(n, pose_ids, deformation, th, mesh, rng, tri_sampler=None):
    """:func:`_surface_points` with the normals scaled to unit length."""
    x, nd = _surface_points(n, pose_ids, deformation, th, mesh, rng, tri_sampler)
    nd /= np.maximum(np.linalg.norm(nd, axis=1, keepdims=True), 1e-300)
    return x, nd


def sample_rays(kind_counts, pose_ids, deformation, thetas, bounds, mesh, resolution,
                rng, config: DatasetConfig, tri_sampler=None):
    """Rays of the three kinds (module docstring).  ``kind_counts`` = (outside, secondary,
    interior) counts; ``pose_ids`` one per ray, in that kind order.  Returns ``origins,
    directions (n,3)`` float64, ``tmin (n,)`` and ``kind (n,) int8``."""
    n_out, n_sec, n_int = (int(c) for c in kind_counts)
    n = n_out + n_sec + n_int
    pose_ids = np.asarray(pose_ids, np.int64)
    if pose_ids.shape != (n,):
        raise ValueError(f"pose_ids must be ({n},), got {pose_ids.shape}")
    lo, hi = bounds
    th = np.atleast_2d(np.asarray(thetas, np.float64))
    o = np.empty((n, 3))
    d = np.empty((n, 3))
    tmin = np.zeros(n)
    kind = np.repeat(np.arange(3, dtype=np.int8), [n_out, n_sec, n_int])
    # outside-in
    if n_out:
        p = pose_ids[:n_out]
        c = 0.5 * (lo[p] + hi[p])
        rad = config.sphere_scale * 0.5 * np.linalg.norm(hi[p] - lo[p], axis=1, keepdims=True)
        o[:n_out] = c + rad * _unit_sphere(n_out, rng)
        target = lo[p] + rng.uniform(size=(n_out, 3)) * (hi[p] - lo[p])
        d[:n_out] = target - o[:n_out]
        n_gr = int(round(n_out * config.grazing_fraction))
        if n_gr:
            # grazing: the last n_gr outside-in rays pass a surface point near tangentially
            gs = slice(n_out - n_gr, n_out)
            pg = pose_ids[gs]
            x, nd = _surface_points_unit(n_gr, pg, deformation, th, mesh, rng, tri_sampler)
            tan = np.cross(nd, _unit_sphere(n_gr, rng))
            tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-300)
            a = np.radians(rng.uniform(0.0, config.grazing_max_deg, n_gr))[:, None]
            dg = np.cos(a) * tan - np.sin(a) * nd
            diag = np.linalg.norm(hi[pg] - lo[pg], axis=1, keepdims=True)
            o[gs] = x - rng.uniform(0.5, 1.5, size=(n_gr, 1)) * diag * dg
            d[gs] = dg
    # secondary: exact surface points, outward hemisphere
    if n_sec:
        sl = slice(n_out, n_out + n_sec)
        x, nd = _surface_points(n_sec, pose_ids[sl], deformation, th, mesh, rng, tri_sampler)
        w = _unit_sphere(n_sec, rng)
        s = np.sign(np.einsum("nj,nj->n", w, nd))
        d[sl] = w * np.where(s == 0, 1.0, s)[:, None]
        o[sl] = x
        tmin[sl] = config.secondary_tmin_voxels / int(resolution)
    # interior
    if n_int:
        sl = slice(n_out + n_sec, n)
        p = pose_ids[sl]
        o[sl] = lo[p] + rng.uniform(size=(n_int, 3)) * (hi[p] - lo[p])
        d[sl] = _unit_sphere(n_int, rng)
        n_in = int(round(n_int * config.inside_fraction))
        if n_in:
            # just inside the surface: the last n_in interior rays start at a surface point
            # moved inward along its normal by up to inside_depth_voxels
            gs = slice(n - n_in, n)
            pg = pose_ids[gs]
            x, nd = _surface_points_unit(n_in, pg, deformation, th, mesh, rng, tri_sampler)
            depth = rng.uniform(0.0, config.inside_depth_voxels / int(resolution), size=(n_in, 1))
            o[gs] = x - depth * nd
            d[gs] = _unit_sphere(n_in, rng)
    nrm = np.linalg.norm(d, axis=1, keepdims=True)
    bad = ~(nrm[:, 0] > 0)
    if bad.any():  # a target exactly at the origin (measure zero): any direction does
        d[bad] = np.array([0.0, 0.0, 1.0])
        nrm[bad] = 1.0
    return o, d / nrm, tmin, kind


# --------------------------------------------------------------------------- generator

class SampleGenerator:
    """Training samples of one voxelized rest mesh under one deformation family.

    ``SampleGenerator(model, config)`` takes the parts from a :class:`nif_cl.model.Model`
    (its ``voxels``, ``mesh``, ``deformation``, ``config.segments_per_query``,
    ``distance_space``, ``normal_space``); or give them as keywords:
    ``SampleGenerator(voxels=…, mesh=…, deformation=…, K=1, distance_space="rest",
    normal_space="rest", config=…)``.  ``allow_inverted``: poses with inverted voxels are
    rejected (:class:`~nif_cl.geometry.grid.InvertedVoxelsError`) unless True (then those voxels are
    empty, as the Traverser does)."""

    def __init__(self, model=None, config: DatasetConfig | None = None, queue=None, *,
                 voxels=None, mesh=None, deformation=None, K=None, distance_space=None,
                 normal_space=None, allow_inverted=False):
        if model is not None:
            voxels = model.voxels if voxels is None else voxels
            mesh = model.mesh if mesh is None else mesh
            deformation = model.deformation if deformation is None else deformation
            mc = model.config
            K = mc.segments_per_query if K is None else K
            distance_space = mc.distance_space if distance_space is None else distance_space
            normal_space = mc.normal_space if normal_space is None else normal_space
            queue = model.queue if queue is None else queue
        if voxels is None or mesh is None or deformation is None:
            raise ValueError("SampleGenerator needs a model, or voxels, mesh and deformation "
                             "(a model loaded from a file has no mesh: give mesh=)")
        self.config = config if config is not None else DatasetConfig()
        if not isinstance(self.config, DatasetConfig):
            raise TypeError(f"config must be a DatasetConfig, got {type(self.config).__name__}")
        self.K = int(1 if K is None else K)
        if self.K < 1:
            raise ValueError(f"K must be >= 1, got {K}")
        self.distance_space = distance_space or "rest"
        self.normal_space = normal_space or "rest"
        if self.distance_space not in DISTANCE_SPACES:
            raise ValueError(f"distance_space must be one of {DISTANCE_SPACES}, got "
                             f"{self.distance_space!r}")
        if self.normal_space not in NORMAL_SPACES:
            raise ValueError(f"normal_space must be one of {NORMAL_SPACES}, got "
                             f"{self.normal_space!r}")
        self.voxels = voxels
        self.mesh = mesh
        self.deformation = deformation
        self.resolution = int(voxels.resolution)
        S = int(self.config.max_segments)
        self.max_segments = ((S + self.K - 1) // self.K) * self.K
        self.traverser = Traverser(voxels, queue, max_segments=self.max_segments,
                                   allow_inverted=allow_inverted)
        self.queue = self.traverser.queue
        self.ground_truth = GroundTruth(voxels, mesh, self.queue)
        self._tri = _triangle_sampler(mesh)

    # --------------------------------------------------------------- memory
    def working_bytes_per_ray(self) -> int:
        """Bytes one ray of a device batch costs while it is processed: traversal slots
        (38 B each, device, plus the host copies and the x0/x1-free float64 windows), ground
        truth outputs (two calls), the ray arrays."""
        S = self.max_segments
        per_window = 8 * self.K * (1 + 2 + 6) + self.K + Samples.bytes_per_sample(self.K)
        windows = -(-S // self.K)
        return int(2 * 38 * S + 2 * 100 + 200 + windows * per_window)

    def budget(self):
        """``(rays per device batch, bytes for samples)`` under the memory budget."""
        total = int(self.config.memory_budget_mb * 2 ** 20)
        per_ray = self.working_bytes_per_ray()
        batch = min(int(self.config.rays_per_chunk), (total // 4) // per_ray)
        if batch < 1:
            raise MemoryBudgetError(
                f"memory_budget_mb={self.config.memory_budget_mb} is too small for even one "
                f"ray ({per_ray} bytes of working memory a ray, a quarter of the budget)")
        return batch, total - batch * per_ray

    # --------------------------------------------------------------- main
    def kind_counts(self, n_rays) -> tuple:
        return kind_counts(n_rays, self.config.fractions)

    def generate(self, thetas, n_rays, rng) -> Samples:
        """Samples of ``n_rays`` rays spread uniformly at random over the poses ``thetas
        (B, P)`` (module docstring); ``rng`` a ``numpy.random.Generator`` (or a seed)."""
        if not isinstance(rng, np.random.Generator):
            if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
                rng = np.random.default_rng(int(rng))
            else:
                raise TypeError("generate() needs a numpy.random.Generator or an integer seed")
        th = np.asarray(thetas, dtype=np.float64)
        if th.ndim == 1:
            th = th[None, :]
        P = len(self.deformation.parameters)
        if th.ndim != 2 or th.shape[0] < 1 or th.shape[1] != P:
            raise ValueError(f"thetas must be (B, {P}) with B >= 1 for the "
                             f"{self.deformation.name!r} family, got shape {th.shape}")
        if isinstance(n_rays, bool) or not isinstance(n_rays, (int, np.integer)) or n_rays < 1:
            raise ValueError(f"n_rays must be an integer >= 1, got {n_rays!r}")
        n_rays = int(n_rays)
        t_start = time.perf_counter()
        tr = self.traverser
        tr.set_poses(self.deformation, th)
        bounds = deformed_bounds(self.deformation, th, tr.rest_corners)
        counts = self.kind_counts(n_rays)
        B = th.shape[0]
        pose_ids = rng.integers(0, B, n_rays)
        o, d, tmin, kind = sample_rays(counts, pose_ids, self.deformation, th, bounds,
                                       self.mesh, self.resolution, rng, self.config,
                                       tri_sampler=self._tri)
        batch, sample_bytes = self.budget()
        per_sample = Samples.bytes_per_sample(self.K)
        parts = []
        used = 0
        stats = {"n_rays": n_rays, "kind_rays": dict(zip(RAY_KINDS, counts)),
                 "rays_with_segments": 0, "rays_hit": 0, "resumes": 0, "device_batches": 0,
                 "rays_per_batch": batch, "traverse_ms": 0.0, "ground_truth_ms": 0.0}
        for a in range(0, n_rays, batch):
            b = min(n_rays, a + batch)
            part = self._batch(o[a:b], d[a:b], tmin[a:b], pose_ids[a:b], kind[a:b], a, stats)
            used += len(part) * per_sample
            if used > sample_bytes:
                raise MemoryBudgetError(
                    f"the samples of {n_rays} rays exceed memory_budget_mb="
                    f"{self.config.memory_budget_mb}: {sample_bytes // per_sample} samples "
                    f"({per_sample} bytes each) fit, rays {0}..{b} already gave "
                    f"{used // per_sample}; ask for fewer rays or a larger budget")
            parts.append(part)
            stats["device_batches"] += 1
        stats["generate_ms"] = (time.perf_counter() - t_start) * 1e3
        out = Samples.concatenate(parts, self.K, th, stats)
        out.rays = {"origins": o, "directions": d, "tmin": tmin, "pose_ids": pose_ids,
                    "kind": kind}
        stats["n_samples"] = len(out)
        stats["n_hit_samples"] = int(out.hit.sum())
        stats["nbytes"] = out.nbytes
        return out

    def _batch(self, o, d, tmin, pose_ids, kind, ray_offset, stats) -> Samples:
        tr, gt, K = self.traverser, self.ground_truth, self.K
        segs = [tr.traverse(o, d, tmin, np.inf, pose_ids.astype(np.int32))]
        stats["traverse_ms"] += segs[0].timing["traverse_ms"]
        while segs[-1].overflow.any():
            if len(segs) > _MAX_RESUMES:
                raise RuntimeError(f"rays still overflow after {_MAX_RESUMES} resumed "
                                   "traversals: the step guard should have stopped them")
            segs.append(tr.traverse(o, d, tmin, np.inf, pose_ids.astype(np.int32),
                                    resume=segs[-1]))
            stats["traverse_ms"] += segs[-1].timing["traverse_ms"]
            stats["resumes"] += 1
        parts = []
        S = self.max_segments
        done = np.zeros(o.shape[0], bool)          # first hit found in an earlier pass
        w_base = np.zeros(o.shape[0], np.int64)     # windows of the earlier passes
        for seg in segs:
            count = seg.count.astype(np.int64)
            # first hit along the stored segments of this pass (the whole ray, window 0..)
            full = gt.compute(seg, 0, None, albedo=False)
            stats["ground_truth_ms"] += full.timing["ground_truth_ms"]
            hit = full.hit & ~done
            k_hit = np.where(hit, full.k, -1).astype(np.int64)
            w_hit = np.where(hit, k_hit // K, -1)
            # this pass: every window of rays not yet done, up to and including w_hit
            last = np.where(hit, w_hit, -1)
            cnt = np.where(done, 0, count)
            rays, win = enumerate_windows(cnt, K, last=last)
            if rays.size:
                # ground truth of each ray's hit window, relative to that window
                ws = np.where(hit, w_hit * K, 0).astype(np.int32)
                hw = gt.compute(seg, ws, K, albedo=True)
                stats["ground_truth_ms"] += hw.timing["ground_truth_ms"]
                wnd = Windows.from_segments(seg, rays, win * K, K)
                pts, pv, flags = wnd.inputs()
                is_hit = hit[rays] & (win == w_hit[rays])
                tg = np.zeros((rays.size, N_TARGET_COLUMNS), np.float32)
                lab = np.full(rays.size, -1, np.int32)
                hr = rays[is_hit]
                tg[is_hit, TARGET_SLICES["hit"]] = 1.0
                dist = hw.D_rest if self.distance_space == "rest" else hw.D
                nrm = hw.n_rest if self.normal_space == "rest" else hw.n_def
                tg[is_hit, TARGET_SLICES["distance"]] = dist[hr]
                tg[is_hit, TARGET_SLICES["normal"]] = nrm[hr]
                tg[is_hit, TARGET_SLICES["albedo"]] = hw.albedo[hr]
                lab[is_hit] = hw.material[hr]
                if not np.array_equal(hw.hit[hr], np.ones(hr.size, bool)):
                    raise RuntimeError("internal: the hit window's ground truth is a miss")
                parts.append(Samples(
                    K, pts, pv, flags.astype(np.float32), tg, lab,
                    pose_ids[rays].astype(np.int32), rays + ray_offset,
                    (win + w_base[rays]).astype(np.int32), kind[rays], None))
            stats["rays_with_segments"] += int(((count > 0) & (w_base == 0)).sum())
            stats["rays_hit"] += int(hit.sum())
            done |= hit
            w_base += -(-np.minimum(count, S) // K)
        return Samples.concatenate(parts, K, None)


# --------------------------------------------------------------------------- helpers

def sample_poses(deformation, n, rng, traverser=None, max_redraws=1000):
    """``(n, P)`` poses drawn uniformly from the family's box, redrawing any pose with
    inverted voxels (trilinear corner determinant <= 0) on ``traverser``'s grid when one is
    given.  Returns ``(poses, n_redrawn)``."""
    from ..geometry.topology import corner_dets, inverted_mask

    out = []
    redrawn = 0
    while len(out) < n:
        th = deformation.sample(n - len(out), rng)
        if traverser is None:
            out.extend(th)
            break
        X = np.asarray(deformation.forward(traverser.rest_corners, th)).reshape(
            th.shape[0], -1, 3)
        det = corner_dets(X[:, traverser.cids], traverser.resolution)
        ok = ~inverted_mask(det).any(axis=1)
        out.extend(th[ok])
        redrawn += int((~ok).sum())
        if redrawn > max_redraws:
            raise ValueError(f"more than {max_redraws} poses drawn from the "
                             f"{deformation.name!r} box invert voxels of this grid: narrow "
                             "the parameter box")
    return np.asarray(out, dtype=np.float64).reshape(n, len(deformation.parameters)), redrawn


def linearized_first_hit(traverser, ground_truth, origins, directions, tmin=0.0,
                         pose_ids=None, tmax=np.inf) -> dict:
    """The linearized ground truth of whole rays (docs/design.md §8) as a query result: ``hit, t,
    normal`` (deformed), ``albedo, material``; overflowing rays are resumed until done.
    With a finite ``tmax`` the traversal ends the last segment at ``tmax`` (its rest chord
    then ends at the rest point of ``tmax``) and hits at ``t >= tmax`` are misses."""
    n = np.asarray(origins).shape[0]
    pid = None if pose_ids is None else np.asarray(pose_ids).astype(np.int32)
    seg = traverser.traverse(origins, directions, tmin, tmax, pid)
    t_max = np.broadcast_to(np.asarray(tmax, np.float64), (n,))
    out = {"hit": np.zeros(n, bool), "t": np.full(n, np.inf), "normal": np.zeros((n, 3)),
           "albedo": np.zeros((n, 3)), "material": np.full(n, -1, np.int32)}
    done = np.zeros(n, bool)
    for _ in range(_MAX_RESUMES + 1):
        g = ground_truth.compute(seg, 0, None, albedo=True)
        h = g.hit & ~done
        done |= h
        h &= g.t < t_max
        out["hit"][h] = True
        out["t"][h] = g.t[h]
        out["normal"][h] = g.n_def[h]
        out["albedo"][h] = g.albedo[h]
        out["material"][h] = g.material[h]
        if not (seg.overflow & ~done).any():
            return out
        seg = traverser.traverse(origins, directions, tmin, tmax, pid, resume=seg)
    raise RuntimeError(f"rays still overflow after {_MAX_RESUMES} resumed traversals")
