"""The model: a voxelized rest mesh, a deformation family and a :class:`~nif_cl.nn.field.NeuralField`,
with ray queries (docs/design.md §9, §13).  Its configuration and presets are
:mod:`nif_cl.model.config`, its checksummed file :mod:`nif_cl.model.fileformat` (both
re-exported here).

Queries (:meth:`Model.trace`, :meth:`Model.occluded`): rays in *deformed* space of the rest
cube's frame, one pose ``theta``.  The rays are traversed through the deformed voxels
(:class:`~nif_cl.rt.traverse.Traverser`), grouped into windows of ``K`` segments
(:class:`~nif_cl.rt.windows.Windows`, the same windows training sees) and the network is asked
window by window — segments ``0..K-1``, then ``K..2K-1`` for the rays that got no hit, … —
until its occlusion probability exceeds 0.5 or the ray's segments run out.  A hit's ``t`` is rebuilt
from the predicted distance (``Windows.reconstruct``, ``distance_space``), its normal from the
predicted one (``deformed_normals``, ``normal_space``: rest normals go through ``J^{-T}`` of
the voxel in the pose), albedo and material come from their heads (the albedo from the
separate albedo field's answer for the hit's window when ``ModelConfig.albedo_field`` is
set).  Rays are processed in
chunks (``chunk``, default: what fits the query engine's 256 MiB pool, at most 262 144 rays:
``QueryEngine.default_chunk``), so a 4K image (8.3 M rays) never holds more than one chunk's
state.  Rays may start inside the grid (secondary and shadow rays).  Hits count in
the open interval ``tmin < t < tmax``: a reconstructed ``t`` at or past ``tmax`` is a miss.
Directions are normalized; a zero or non-finite direction or origin raises ``ValueError``;
a pose with inverted voxels raises :class:`~nif_cl.geometry.grid.InvertedVoxelsError`.

How a query is run: by the model's :class:`~nif_cl.model.query.QueryEngine` (``query_engine()``),
a wavefront loop with every per-ray state on the device (traversal to the next window,
encoding + MLP, hit decision, ``t`` reconstruction and ``J^{-T}`` normals all in kernels; the
host reads one counter per iteration and the outputs once per chunk of ``chunk`` rays; pooled
buffers).  Its answers are those of the host-window path (:mod:`nif_cl.reference.query`): the
same segments, network inputs and decisions, ``t`` and normals in double where the device has
fp64.  The traversal's step guard counts the whole ray; rays that reach it are reported by a
``RuntimeWarning`` (and ``last_query_stats["guard"]``).  ``Model.last_query_stats`` (a dict,
replaced by every query) reports the last query's ``rays``, ``chunks``, window
``iterations``, ``windows`` inferred, ``guard`` and ``total_s``.  A model is safe to share
between threads: its queries and pose changes are serialized by a lock (they share the
pose, the traverser and the engine's buffers); training a model while another thread
queries it is not supported.

A model is saved and loaded by :meth:`Model.save` / :meth:`Model.load` (the file format:
:mod:`nif_cl.model.fileformat`).  A loaded model has no mesh (``mesh is None``): it can
answer queries; training or the exact reference needs the mesh (:meth:`Model.attach_mesh`).
"""
from __future__ import annotations

import threading
import warnings
from pathlib import Path

import numpy as np

from .. import runtime
from ..nn.field import NeuralField
from ..rt.hits import HitRecord
from ..rt.rays import (FAR_ORIGIN_DIAGONALS, advance_far_origins, check_interval,
                       padded_box, slab_entry, unit_directions, validate_rays)
from ..geometry.mesh import Mesh, NormalizeTransform
from . import fileformat
from .config import PRESETS, ModelConfig, _is_int, preset
from .fileformat import FORMAT_VERSION, MAGIC, ModelFileError
from .query import QueryEngine
from ..rt.traverse import Traverser
from ..geometry.voxelize import voxelize
from ..geometry.distance_prior import prior_values

__all__ = ["PRESETS", "ModelConfig", "preset", "Model", "ModelFileError", "FORMAT_VERSION",
           "MAGIC", "PoseOutsideBoxError", "UnrepresentablePoseError"]


class PoseOutsideBoxError(ValueError):
    """A pose outside its family's parameter box, with ``Model.pose_outside_box = "raise"``."""


class UnrepresentablePoseError(ValueError):
    """A pose whose deformation bends more within one voxel than the voxels can follow."""


def _identity_transform(R):
    return NormalizeTransform(scale=1.0, offset=(0.0, 0.0, 0.0), resolution=int(R))


def _in_rest_cube(mesh) -> bool:
    lo, hi = mesh.bounds
    return bool((lo >= 0.0).all() and (hi <= 1.0).all())


class Model:
    """A trainable, queryable deformation-aware neural intersection function.

    ``Model(mesh, deformation, config=None, queue=None, seed=0, normalize=None)``: ``mesh``
    a :class:`~nif_cl.geometry.mesh.Mesh`; with ``normalize=None`` a mesh whose bounds lie in
    ``[0,1]^3`` is taken as already in the rest cube (``transform`` is then the identity),
    any other is normalized with ``mesh.normalized(R)`` (``normalize=True`` always does,
    ``False`` never).  The rest mesh is voxelized at ``R``; the field is built with
    ``seed``.  Attributes: ``mesh`` (rest cube; None after :meth:`load`), ``voxels``,
    ``deformation``, ``config``, ``field``, ``transform``, ``n_materials``,
    ``material_names``, ``queue``, ``seed``, ``training`` (a dict the trainer fills).
    """

    def __init__(self, mesh, deformation, config: ModelConfig | None = None, queue=None,
                 seed: int = 0, *, normalize=None, _voxels=None, _transform=None,
                 _n_materials=None, _material_names=None):
        self.config = config if config is not None else preset("proposed")
        if not isinstance(self.config, ModelConfig):
            raise TypeError(f"config must be a ModelConfig, got {type(self.config).__name__}")
        if not hasattr(deformation, "forward") or not hasattr(deformation, "parameters"):
            raise TypeError("deformation must be a nif_cl.Deformation")
        R = self.config.resolution
        self.deformation = deformation
        self.queue = runtime.get_queue(queue)
        self.seed = int(seed)
        if mesh is not None:
            if not isinstance(mesh, Mesh):
                raise TypeError(f"mesh must be a nif_cl.Mesh, got {type(mesh).__name__}")
            if normalize is None:
                normalize = not _in_rest_cube(mesh)
            if normalize:
                mesh, tf = mesh.normalized(R)
            else:
                if not _in_rest_cube(mesh):
                    raise ValueError("normalize=False but the mesh does not lie in the rest "
                                     "cube [0,1]^3")
                tf = _identity_transform(R)
            self.transform = tf if _transform is None else _transform
            self.mesh = mesh
            self.voxels = voxelize(mesh, R) if _voxels is None else _voxels
            self.n_materials = int(mesh.n_materials)
            self.material_names = list(mesh.material_names)
        else:
            if _voxels is None or _transform is None or _n_materials is None:
                raise ValueError("Model needs a mesh (or the parts of a model file)")
            self.mesh = None
            self.voxels = _voxels
            self.transform = _transform
            self.n_materials = int(_n_materials)
            self.material_names = list(_material_names or [f"m{i}" for i in
                                                            range(self.n_materials)])
        if int(self.voxels.resolution) != R:
            raise ValueError(f"voxel grid resolution {self.voxels.resolution} != config "
                             f"resolution {R}")
        if self.voxels.n_occupied == 0:
            raise ValueError("the mesh occupies no voxel")
        self.field_config = self.config.resolved_field(self.n_materials)
        self.field = NeuralField(self.field_config, self.queue, seed=self.seed)
        if self.field_config.prior_resolution and self.mesh is not None:
            # the distance prior (FieldConfig.prior_resolution): the rest mesh's clamped
            # signed distance; a model read from a file gets it with the parameters
            self.field.set_prior(prior_values(self.mesh, self.field_config.prior_resolution))
        #: the separate albedo field (ModelConfig.albedo_field), or None
        self.albedo_field_config = self.config.resolved_albedo_field()
        self.albedo_field = (None if self.albedo_field_config is None else
                             NeuralField(self.albedo_field_config, self.queue,
                                         seed=self.seed + 1))
        self.training = {}
        self._traverser = None
        self._pose = None
        self._vc = None
        self._engine = None
        self._extra_engines = {}
        self._lock = threading.RLock()
        self.last_query_stats = {}

    # ------------------------------------------------------------------ parts
    @property
    def K(self) -> int:
        return self.config.segments_per_query

    @property
    def resolution(self) -> int:
        return self.config.resolution

    @property
    def max_segments(self) -> int:
        K = self.K
        return ((self.config.max_segments + K - 1) // K) * K

    def attach_mesh(self, mesh, normalize=None) -> "Model":
        """Give a loaded model its mesh (in its own units: the model's ``transform`` puts it
        in the rest cube; or already in the rest cube with ``normalize=False``).  Its
        voxelization must equal the model's occupancy."""
        if not isinstance(mesh, Mesh):
            raise TypeError(f"mesh must be a nif_cl.Mesh, got {type(mesh).__name__}")
        if normalize is None:
            normalize = not _in_rest_cube(mesh)
        if normalize:
            tf = self.transform
            rest = mesh.copy_with(vertices=tf.apply(mesh.vertices),
                                  vertex_normals=mesh.vertex_normals)
        else:
            rest = mesh
        if not _in_rest_cube(rest):
            raise ValueError("the mesh does not fit the rest cube with this model's transform: "
                             "not the mesh this model was built from")
        vox = voxelize(rest, self.resolution)
        diff = int(np.count_nonzero(vox.occupancy != self.voxels.occupancy))
        if diff:
            raise ValueError(f"the mesh's voxelization differs from the model's occupancy in "
                             f"{diff} voxels: not the mesh this model was built from")
        if rest.n_materials != self.n_materials:
            raise ValueError(f"the mesh has {rest.n_materials} materials, the model "
                             f"{self.n_materials}")
        self.mesh = rest
        self.voxels = vox
        self._traverser = None
        self._pose = None
        return self

    def with_table_dtype(self, dtype: str = "float16") -> "Model":
        """A new model answering with this one's parameters and its hash tables stored as
        ``dtype`` (``"float16"`` or ``"float32"``; ``EncodingConfig.table_dtype``, in both
        fields when it has an albedo field): e.g. a trained float32 model compressed to half
        the table bytes, or a float16 one back (its tables are then the float16 values).
        Config, voxels, mesh, seed and training info are this model's; the optimizer state
        is fresh.  Raises ``FloatingPointError`` when a table value overflows float16."""
        from .config import half_tables
        from ..nn.encoding import round_tables_half

        with self._lock:
            cfg = half_tables(self.config, dtype)   # EncodingConfig checks dtype
            m = type(self)(None, self.deformation, cfg, self.queue, seed=self.seed,
                           _voxels=self.voxels, _transform=self.transform,
                           _n_materials=self.n_materials, _material_names=self.material_names)
            m.mesh = self.mesh
            pairs = [(self.field, m.field)]
            if self.albedo_field is not None:
                pairs.append((self.albedo_field, m.albedo_field))
            for src, dst in pairs:
                p = src.query_params()
                if dtype == "float16":   # a clear error now rather than at the first query
                    b = src.layout["encoding"]
                    round_tables_half(p[b.offset:b.end])
                dst.set_params(p)
            m.training = dict(self.training)
            return m

    def traverser(self) -> Traverser:
        if self._traverser is None:
            self._traverser = Traverser(self.voxels, self.queue, max_segments=self.max_segments)
        return self._traverser

    def _theta(self, theta) -> np.ndarray:
        th = np.asarray(theta, dtype=np.float64)
        if th.ndim == 0:
            th = th.reshape(1)
        P = len(self.deformation.parameters)
        if th.ndim != 1 or th.shape[0] != P:
            raise ValueError(f"theta must be one pose of {P} parameters "
                             f"{list(self.deformation.parameter_names)} for the "
                             f"{self.deformation.name!r} family, got shape {th.shape}")
        if not np.isfinite(th).all():
            raise ValueError(f"theta must be finite, got {th.tolist()}")
        return th

    #: what a pose outside the family's parameter box does (the box poses are trained on):
    #: ``"warn"`` (default: a RuntimeWarning naming the parameters), ``"raise"``
    #: (:class:`PoseOutsideBoxError`) or ``"ignore"``; set it on the class or on one model
    pose_outside_box = "warn"
    #: a pose whose deformation the model's voxels cannot represent raises
    #: :class:`UnrepresentablePoseError`: when, in some occupied voxel, the deformation's
    #: first-order (Jacobian) map at the voxel centre misses the deformed corners by more
    #: than this fraction of the voxel's first-order size (measured on the bunny at R = 32:
    #: twist 2 rad 0.025, 6.28 rad (the box) 0.08, 25 rad 0.30, 50 rad 0.55, 1e12 rad 1.0;
    #: bend 2 rad 0.022; skinning at its box corner 0.028)
    UNREPRESENTABLE_RATIO = 0.5

    def set_pose(self, theta) -> Traverser:
        """Deform the grid to ``theta`` (cached: the same pose is not set twice).

        A pose outside the family's parameter box warns (:attr:`pose_outside_box`); one the
        voxels cannot represent (:attr:`UNREPRESENTABLE_RATIO`) raises
        :class:`UnrepresentablePoseError`; one with inverted voxels raises
        :class:`~nif_cl.geometry.grid.InvertedVoxelsError`."""
        th = self._theta(theta)
        with self._lock:
            tr = self.traverser()
            if self._pose is None or not np.array_equal(self._pose, th):
                self._pose = None
                in_box = self._check_box(th)
                tr.set_pose(self.deformation, th)   # raises InvertedVoxelsError
                vc = tr.voxel_corners.get().reshape(tr.n_occupied, 8, 3).astype(np.float64)
                self._check_representable(th, vc, every_voxel=not in_box)
                self._vc = vc
                self._pose = th.copy()
        return tr

    def _check_box(self, th):
        mode = self.pose_outside_box
        if mode not in ("warn", "raise", "ignore"):
            raise ValueError(f"Model.pose_outside_box must be 'warn', 'raise' or 'ignore', got "
                             f"{mode!r}")
        out = [(p.name, float(v), p.low, p.high) for p, v in zip(self.deformation.parameters, th)
               if not p.low <= v <= p.high]
        if not out:
            return True
        if mode == "ignore":
            return False
        msg = (f"pose outside the {self.deformation.name!r} family's parameter box (the poses "
               "it is trained on): " + ", ".join(f"{n} = {v:.6g} not in [{lo:.6g}, {hi:.6g}]"
                                                 for n, v, lo, hi in out))
        if mode == "raise":
            raise PoseOutsideBoxError(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=4)
        return False

    #: occupied voxels the representability check samples for a pose inside the family's
    #: box (every voxel for a pose outside it): the box is where the families are designed
    #: to be representable, so the sample only has to catch a grid too coarse for the whole
    #: box (aliasing shows in every voxel); it keeps set_pose cheap (skinning at R = 32:
    #: 8.4 ms for all 3038 voxels)
    REPRESENTABLE_SAMPLE = 256

    def _check_representable(self, th, vc, every_voxel=True):
        R = self.resolution
        occ = np.asarray(self.voxels.occupied, dtype=np.float64)
        if not every_voxel and occ.shape[0] > self.REPRESENTABLE_SAMPLE:
            pick = np.linspace(0, occ.shape[0] - 1, self.REPRESENTABLE_SAMPLE).astype(np.int64)
            occ, vc = occ[pick], vc[pick]
        c = (occ + 0.5) / R
        local = np.array([[k & 1, (k >> 1) & 1, (k >> 2) & 1] for k in range(8)], np.float64)
        dx = (local - 0.5) / R                                   # (8, 3) corner - centre
        with np.errstate(all="ignore"):
            fc = np.asarray(self.deformation.forward(c, th), dtype=np.float64)
            J = np.asarray(self.deformation.jacobian(c, th), dtype=np.float64)
            lin = np.einsum("nij,kj->nki", J, dx)                 # first-order corner offsets
            err = np.linalg.norm(fc[:, None, :] + lin - vc, axis=2).max(axis=1)
            size = np.linalg.norm(lin, axis=2).max(axis=1)
            ratio = err / size
        bad = ~(ratio <= self.UNREPRESENTABLE_RATIO)              # NaN counts as bad
        if bad.any():
            worst = float(np.nanmax(ratio)) if np.isfinite(ratio).any() else float("nan")
            raise UnrepresentablePoseError(
                f"pose {th.tolist()} of the {self.deformation.name!r} family cannot be "
                f"represented by the R = {R} voxels: in {int(bad.sum())} of "
                f"{ratio.size} occupied voxels the deformation bends by more than one voxel "
                f"can follow (first-order miss up to {worst:.3g} of the voxel's size, limit "
                f"{self.UNREPRESENTABLE_RATIO}); use a pose nearer the family's box or a "
                f"finer resolution")

    # ------------------------------------------------------------------ queries
    @staticmethod
    def _rays(origins, directions, tmin, tmax):
        o, d, ss, _ = validate_rays(origins, directions)     # the one ray check (rt/rays.py)
        n = o.shape[0]
        d = unit_directions(d, ss)
        t0, t1 = check_interval(tmin, tmax, n)
        return o, d, np.broadcast_to(t0, (n,)), np.broadcast_to(t1, (n,))

    def intersect(self, origins, directions, theta, tmin=0.0, tmax=np.inf,
                  chunk=None) -> HitRecord:
        """Closest hits of deformed-space rays at pose ``theta`` (module docstring).

        Returns a :class:`~nif_cl.rt.hits.HitRecord` (the exact tracer's type): ``hit (n,)
        bool``, ``t (n,)`` (inf on a miss), ``normal (n,3)`` deformed unit (0 on a miss),
        ``albedo (n,3)`` (0), ``material (n,) int32`` (−1)."""
        return self._query(origins, directions, theta, tmin, tmax, chunk, shade=True)

    def trace(self, origins, directions, theta, tmin=0.0, tmax=np.inf,
              chunk=None, hit_threshold=None) -> HitRecord:
        """The same as :meth:`intersect` (closest hit; embree/CONVENTIONS call it
        ``intersect``, the any-hit query is :meth:`occluded`).  ``hit_threshold``: this
        call's ``p(hit)`` that decides a window (``None``: ``config.hit_threshold``); the
        render's hole pass (:func:`nif_cl.evaluation.render.render`) uses it."""
        return self._query(origins, directions, theta, tmin, tmax, chunk, shade=True,
                           hit_threshold=hit_threshold)

    def occluded(self, origins, directions, theta, tmin=0.0, tmax=np.inf,
                 chunk=None, hit_threshold=None) -> np.ndarray:
        """``(n,) bool``: whether each ray hits anything in ``(tmin, tmax)`` (the same
        windows and decisions as :meth:`trace`, without shading)."""
        return self._query(origins, directions, theta, tmin, tmax, chunk, shade=False,
                           hit_threshold=hit_threshold)["hit"]

    def _query(self, origins, directions, theta, tmin, tmax, chunk, shade, hit_threshold=None):
        if chunk is not None and (not _is_int(chunk) or chunk < 1):
            raise ValueError(f"chunk must be a positive integer or None, got {chunk!r}")
        if hit_threshold is not None and (
                isinstance(hit_threshold, (bool, np.bool_)) or
                not isinstance(hit_threshold, (int, float, np.integer, np.floating)) or
                not 0.0 < float(hit_threshold) < 1.0):
            raise ValueError(f"hit_threshold must be None or a number in (0, 1), got "
                             f"{hit_threshold!r}")
        o, d, t0, t1 = self._rays(origins, directions, tmin, tmax)
        with self._lock:
            self.set_pose(theta)
            o, t0, t1, back = self._start_at_tmin(o, d, t0, t1)
            o, t0, t1, shift = self._advance_far_origins(o, d, t0, t1)
            if back is not None:
                shift = back if shift is None else shift + back
            eng = self.query_engine(hit_threshold)
            eng.chunk = eng.default_chunk() if chunk is None else int(chunk)
            out = eng.run(o, d, t0, t1, shade=shade)
            self.last_query_stats = dict(eng.last_stats)
        if shift is not None:
            out["t"] = np.where(out["hit"], out["t"] + shift, out["t"])
        g = self.last_query_stats.get("guard", 0)
        if g:
            warnings.warn(f"{g} of {o.shape[0]} rays reached the traversal's step guard "
                          f"({self.traverser().max_steps} steps): their answers stop there "
                          "(is the pose far outside the family's parameter box?)",
                          RuntimeWarning, stacklevel=3)
        return out

    #: engines kept for thresholds other than ``config.hit_threshold`` (per-call
    #: ``hit_threshold``; each is one compiled program), least recently used dropped first
    MAX_EXTRA_ENGINES = 4

    def query_engine(self, hit_threshold=None) -> QueryEngine:
        """The :class:`~nif_cl.model.query.QueryEngine` of this model's traverser and field (made
        on first use; made again when either is replaced).  ``hit_threshold`` other than
        ``None`` / ``config.hit_threshold``: an engine deciding at that threshold, kept among
        the last :attr:`MAX_EXTRA_ENGINES` such."""
        tr = self.traverser()
        cfg = self.config
        thr = float(np.float32(cfg.hit_threshold if hit_threshold is None else hit_threshold))
        main = thr == float(np.float32(cfg.hit_threshold))
        e = self._engine if main else self._extra_engines.pop(thr, None)
        if e is None or e.traverser is not tr or e.field is not self.field or \
                e.hit_threshold != thr or \
                e.parity != cfg.parity_rule or e.albedo_field is not self.albedo_field:
            e = QueryEngine(tr, self.field, self.K, cfg.distance_space, cfg.normal_space,
                            hit_threshold=thr, parity=cfg.parity_rule,
                            albedo_field=self.albedo_field)
        if main:
            self._engine = e
        else:
            self._extra_engines[thr] = e       # re-inserted: the most recently used is last
            while len(self._extra_engines) > self.MAX_EXTRA_ENGINES:
                self._extra_engines.pop(next(iter(self._extra_engines)))
        return e

    def _padded_box(self):
        """This pose's deformed-corner box padded by one diagonal: ``(lo, hi, centre,
        diagonal)``; nothing occupied lies outside it."""
        vc = self._vc.reshape(-1, 3)
        return padded_box(vc.min(axis=0), vc.max(axis=0))

    def _start_at_tmin(self, o, d, t0, t1):
        """Rays with ``tmin < 0`` start where their interval meets the padded box
        (:meth:`_padded_box`), in float64: at ``s = max(tmin, t_entry)`` (``o' = o + s d``,
        interval ``(0, tmax - s)``; ``s`` is added back to the hits' ``t``); one that
        misses the box gets an empty interval.  The traversal's float32 tolerance grows with
        the cursor, which starts at ``tmin``: with ``tmin = -1e4`` it saw no voxel at all.
        Rays with ``tmin >= 0`` are not touched.  Returns ``(o, tmin, tmax, shift or
        None)``."""
        neg = t0 < 0.0
        if not neg.any():
            return o, t0, t1, None
        plo, phi, _, _ = self._padded_box()
        tn, tf = slab_entry(plo, phi, o[neg], d[neg])
        a, b = t0[neg], t1[neg]
        hit_box = (tn <= tf) & (tf > a) & (tn < b)
        s = np.where(hit_box, np.maximum(a, tn), 0.0)
        back = np.zeros(o.shape[0])
        back[neg] = s
        t0 = np.array(t0, dtype=np.float64)
        t1 = np.array(t1, dtype=np.float64)
        t0[neg] = 0.0          # nothing occupied lies between tmin and the box entry
        t1[neg] = np.where(hit_box, b - s, 0.0)       # missed: the empty interval (0, 0)
        return o + back[:, None] * d, t0, t1, back

    #: a ray whose origin is farther than this many bounding-box diagonals from the deformed
    #: grid's box is advanced (:func:`nif_cl.rt.rays.advance_far_origins`)
    FAR_ORIGIN_DIAGONALS = FAR_ORIGIN_DIAGONALS

    def _advance_far_origins(self, o, d, t0, t1):
        """Move far ray origins up to the deformed grid's bounds, in float64
        (:func:`nif_cl.rt.rays.advance_far_origins` with this pose's deformed-corner box).
        Returns ``(o, tmin, tmax, shift or None)``."""
        vc = self._vc.reshape(-1, 3)
        return advance_far_origins(o, d, t0, t1, vc.min(axis=0), vc.max(axis=0),
                                   self.FAR_ORIGIN_DIAGONALS)

    # ------------------------------------------------------------------ sizes
    @property
    def nbytes(self) -> int:
        """Model bytes: float32 parameters + packed occupancy bits."""
        return int(sum(self.nbytes_breakdown().values()))

    def nbytes_breakdown(self) -> dict:
        """``{"hash_grid", "mlp", "loss", "occupancy"}`` bytes (occupancy: 1 bit a voxel),
        and ``"albedo_field"`` (all its parameters) when the model has one."""
        b = dict(self.field.nbytes_breakdown())
        if self.albedo_field is not None:
            b["albedo_field"] = int(self.albedo_field.nbytes)
        b["occupancy"] = int((self.resolution ** 3 + 7) // 8)
        return b

    def reference_nbytes(self) -> dict:
        """What an exact tracer holds for the same mesh: ``mesh`` (float32 positions + int32
        triangle indices), ``bvh`` (the triangle LBVH of :class:`nif_cl.rt.trace.TriangleTracer`
        over it), ``total``; and ``mesh_host`` (every array of the Mesh, attributes
        included).  Needs the mesh."""
        if self.mesh is None:
            raise ValueError("reference_nbytes needs the mesh: attach_mesh() first")
        from ..rt.trace import TriangleTracer

        m = self.mesh
        tt = TriangleTracer(m.vertices, m.faces, queue=self.queue)
        mesh_b = int(m.n_vertices * 12 + m.n_faces * 12)
        bvh_b = int(tt.bvh.nbytes)
        return {"mesh": mesh_b, "bvh": bvh_b, "total": mesh_b + bvh_b,
                "mesh_host": int(m.nbytes)}

    def info(self) -> dict:
        """A JSON-able summary (``nif-cl info``)."""
        fc = self.field_config
        d = {
            "preset": self.config.preset,
            "config": self.config.to_dict(),
            "resolution": self.resolution,
            "segments_per_query": self.K,
            "distance_space": self.config.distance_space,
            "normal_space": self.config.normal_space,
            "n_occupied_voxels": int(self.voxels.n_occupied),
            "deformation": self.deformation.to_json(),
            "parameters": [{"name": p.name, "low": p.low, "high": p.high,
                            "default": p.default} for p in self.deformation.parameters],
            "n_materials": self.n_materials,
            "material_names": self.material_names,
            "transform": self.transform.to_json(),
            "n_params": int(self.field.n_params),
            "n_in": int(fc.n_in),
            "encoding": fc.encoding.to_dict(),
            "network": fc.resolved_network().to_dict(),
            "albedo_field": (None if self.albedo_field is None else
                             {"n_params": int(self.albedo_field.n_params),
                              "encoding": self.albedo_field_config.encoding.to_dict(),
                              "network": self.albedo_field_config.resolved_network().to_dict()}),
            "nbytes": self.nbytes,
            "nbytes_breakdown": self.nbytes_breakdown(),
            "has_mesh": self.mesh is not None,
            "training": self.training,
            "device": runtime.device_name(self.queue),
        }
        if self.mesh is not None:
            d["reference_nbytes"] = self.reference_nbytes()
        return d

    # ------------------------------------------------------------------ save / load
    def to_bytes(self) -> bytes:
        """The bytes of this model's file (:func:`nif_cl.model.fileformat.to_bytes`)."""
        return fileformat.to_bytes(self)

    def save(self, path) -> Path:
        """Write the model file atomically (:mod:`nif_cl.model.fileformat`); returns the path."""
        return fileformat.write(self, path)

    @classmethod
    def load(cls, path, queue=None, mesh=None) -> "Model":
        """Read a model file (:mod:`nif_cl.model.fileformat`); ``mesh`` (optional) is attached
        (:meth:`attach_mesh`).  The read is bounded (:func:`~nif_cl.model.fileformat.read`:
        a regular file of at most 4 GiB); any failure is a :class:`ModelFileError`, a
        missing file raises ``FileNotFoundError``."""
        p = Path(path)
        data = fileformat.read(p)
        model = cls.from_bytes(data, queue=queue, name=str(p))
        if mesh is not None:
            model.attach_mesh(mesh)
        return model

    @classmethod
    def from_bytes(cls, data: bytes, queue=None, name="model") -> "Model":
        """The model in ``data`` (the bytes of a model file).  Every malformed part -- the
        framing, the checksum, a header field of the wrong type or value, configs that do
        not rebuild the stored layout -- raises :class:`ModelFileError` naming it; nothing
        the header declares is built before it is checked
        (:func:`~nif_cl.model.fileformat.decode`)."""
        f = fileformat.decode(data, name)
        try:
            model = cls(None, f.deformation, f.config, queue, seed=f.seed,
                        _voxels=f.voxels, _transform=f.transform, _n_materials=f.n_materials,
                        _material_names=f.material_names)
        except ModelFileError:
            raise
        except fileformat.HEADER_ERRORS as exc:
            raise fileformat.invalid_header(name, exc) from None
        params = f.params
        if model.field.layout != f.layout or model.field.buffer_size != params.size:
            raise ModelFileError(f"{name}: the parameters ({params.size} floats) do not match "
                                 f"the network this config builds ({model.field.buffer_size})")
        model.field.set_params(params)
        if model.albedo_field is not None:
            # decode checked the albedo field's config, layout and count against the file
            model.albedo_field.set_params(f.albedo_params)
        model.training = dict(f.training or {})
        return model
