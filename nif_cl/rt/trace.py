"""Exact reference tracer: a triangle mesh traced on the device with the watertight
ray/triangle test (Woop, Benthin, Wald 2013) over the LBVH of :mod:`nif_cl.rt.bvh`, and
:func:`trace_reference`, the "true" answer for a deformed pose (forward-deformed vertices,
traced exactly; docs/design.md §8).

API (embree/warp style)::

    tr = TriangleTracer(vertices, faces, queue=None)
    t, tri, bary = tr.intersect(origins, directions, tmin=0.0, tmax=np.inf)
    hit = tr.occluded(origins, directions, tmin=0.0, tmax=np.inf)
    tr.refit(new_vertices)        # same faces, deformed vertices
    tr.rebuild()                  # new BVH topology for the current vertices
    tr.stats(), tr.nbytes

    res = trace_reference(mesh, deformation, theta, origins, directions)
    res.t, res.hit, res.tri, res.bary, res.normal, res.albedo, res.material, res.position

Choices made where the paper and docs/design.md are silent:

- Hits are accepted in the open interval ``tmin < t < tmax`` (so ``tmin = 0`` does not
  re-hit the surface a ray starts on); ``tmin``/``tmax`` are scalars or ``(n,)`` arrays,
  rounded to float32.  Distances are along the *normalized* direction.
- Back faces are not culled.  A zero-area triangle has det = 0 in exact arithmetic and is
  missed whenever its sheared edge functions sum to exactly 0 (e.g. collinear vertices on
  exactly representable coordinates); rounding may otherwise report a hit, which then lies
  on the degenerate triangle's segment to within rounding.
- Vertices are rounded to float32 (nearest) on upload; :attr:`TriangleTracer.vertices32`
  holds exactly what the device traces.  Faces are int32 indices checked to lie in range.
- ``tmin`` must be finite (not NaN, not infinite) and ``tmax`` not NaN nor below ``tmin``
  (``tmin == tmax`` is an empty interval: a miss), the rule of :meth:`nif_cl.model.Model.trace`;
  a violation raises ``ValueError`` naming how many rays and the first index, as does a
  ``tmin``/``tmax`` array whose length is not the number of rays.
- **Scale.**  The float32 watertight test computes products of three coordinate
  differences, which overflow beyond about 1e12 and lose precision to subnormals below
  about 1e-13.  A mesh whose bounds leave the safe range (``max |coord| > 1e4`` or
  ``extent < 1e-4``, :data:`SAFE_MAX_COORD` / :data:`SAFE_MIN_EXTENT`) is therefore traced
  in a normalized frame: vertices and ray origins are translated by the centre of the
  mesh's box and scaled by a power of two ``s`` (box extent in ``[0.5, 1)``) in float64 on
  the host, ``tmin``/``tmax`` are multiplied by ``s``, and ``t`` is divided by it (exact:
  ``s`` is a power of two).  Barycentrics and triangle ids do not change under this
  similarity.  Meshes inside the safe range are traced as given (bit-identical to no
  frame).  :attr:`TriangleTracer.frame` is ``(offset (3,), scale)``; ``vertices32`` is in
  that frame.  Supported: ``max |coord| <= 1e30`` and ``extent >= 1e-30`` (or a mesh of
  one point); beyond these ``ValueError`` says so.  Rays whose origins lie very far from
  the mesh (more than ~1e12 box extents) still overflow in float32.
- ``intersect``/``occluded`` wait for the device and return host arrays;
  :attr:`TriangleTracer.last_timings` splits the last call into host preparation, device
  time and read-back.
- A traversal-stack overflow (impossible with the default stack of 64 and trees built by
  :mod:`nif_cl.rt.bvh`, possible with a smaller ``stack_size``) raises
  :class:`nif_cl.rt.bvh.BvhStackOverflowError` rather than returning a possibly wrong answer.

Speed against embreex: ``bench/bench_tracer.py`` (README, benchmarks).
"""
from __future__ import annotations

import math
import time
import weakref
from collections import OrderedDict

import numpy as np
import pyopencl.array as cla

from .. import runtime
from .bvh import Bvh, BvhStackOverflowError
from .hits import HitRecord
from .rays import advance_far_origins, check_interval, prepare_rays

__all__ = ["TriangleTracer", "TraceResult", "trace_reference", "clear_tracer_cache",
           "BvhStackOverflowError"]

_DEFAULT_STACK = 64
#: Meshes with ``max |coord|`` above this or a box extent below :data:`SAFE_MIN_EXTENT`
#: are traced in a normalized frame (module docstring, "Scale").
SAFE_MAX_COORD = 1e4
SAFE_MIN_EXTENT = 1e-4
_MAX_COORD = 1e30
_MIN_EXTENT = 1e-30


def _check_vertices(vertices, n_expected=None):
    """Checked vertices as float64 ``(V, 3)`` (they must also fit float32)."""
    v = np.asarray(vertices)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
    if n_expected is not None and v.shape[0] != n_expected:
        raise ValueError(f"refit needs {n_expected} vertices (the mesh the tracer was built "
                         f"for), got {v.shape[0]}; build a new TriangleTracer instead")
    if not np.issubdtype(v.dtype, np.number):
        raise ValueError(f"vertices must be numeric, got dtype {v.dtype}")
    v64 = np.ascontiguousarray(v, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        bad = ~np.isfinite(v64.astype(np.float32)).all(axis=1)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise ValueError(f"{idx.size} vertex position(s) are NaN, infinite or beyond float32 "
                         f"range; first at index {int(idx[0])}: {v[idx[0]].tolist()}")
    if v64.size and np.abs(v64).max() > _MAX_COORD:
        raise ValueError(f"vertex coordinates beyond {_MAX_COORD:g} are not supported "
                         f"(float32 distances); largest |coordinate| {np.abs(v64).max():.3g}")
    return v64


def _frame(v64):
    """``(offset (3,) float64, scale)`` of the tracing frame (module docstring, "Scale")."""
    if v64.shape[0] == 0:
        return np.zeros(3), 1.0
    lo, hi = v64.min(axis=0), v64.max(axis=0)
    extent = float((hi - lo).max())
    if extent == 0.0 or (np.abs(v64).max() <= SAFE_MAX_COORD and extent >= SAFE_MIN_EXTENT):
        return np.zeros(3), 1.0
    if extent < _MIN_EXTENT:
        raise ValueError(f"the mesh's extent {extent:.3g} is below {_MIN_EXTENT:g}: too small "
                         "for float32 distances")
    _, e = math.frexp(extent)           # extent = m * 2**e, m in [0.5, 1)
    return 0.5 * (lo + hi), math.ldexp(1.0, -e)


def _to_frame32(v64, frame):
    off, s = frame
    if s == 1.0 and not off.any():
        return np.ascontiguousarray(v64, dtype=np.float32)
    return np.ascontiguousarray((v64 - off) * s, dtype=np.float32)


def _check_faces(faces, nv):
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integer vertex indices, got dtype {f.dtype}")
    if f.size:
        lo, hi = int(f.min()), int(f.max())
        if lo < 0 or hi >= nv:
            bad = np.flatnonzero(((f < 0) | (f >= nv)).any(axis=1))
            raise ValueError(f"{bad.size} face(s) index vertices outside [0, {nv}); first at "
                             f"index {int(bad[0])}: {f[bad[0]].tolist()}")
    if f.shape[0] >= 2 ** 30:
        raise ValueError("more than 2^30 triangles are not supported")
    return np.ascontiguousarray(f, dtype=np.int32)


class TriangleTracer:
    """Closest-hit / any-hit ray queries against a triangle mesh on the OpenCL device.

    ``vertices (V,3)``, ``faces (F,3)`` integer.  ``sort`` and ``stack_size`` are passed to
    :class:`nif_cl.rt.bvh.Bvh`.  ``F = 0`` is allowed (every ray misses).  Meshes outside the
    safe coordinate range are traced in a normalized frame (:attr:`frame`; module
    docstring, "Scale"); ``max |coord| > 1e30`` or ``0 < extent < 1e-30`` raise
    ``ValueError``.
    """

    def __init__(self, vertices, faces, queue=None, sort="auto", stack_size=_DEFAULT_STACK):
        t0 = time.perf_counter()
        self.queue = q = runtime.get_queue(queue)
        v64 = _check_vertices(vertices)
        self.frame = _frame(v64)
        self.vertices32 = _to_frame32(v64, self.frame)
        self._set_bounds()
        self.faces = _check_faces(faces, self.vertices32.shape[0])
        self.num_vertices = int(self.vertices32.shape[0])
        self.num_triangles = nf = int(self.faces.shape[0])
        self.stack_size = int(stack_size)
        defines = {} if self.stack_size == _DEFAULT_STACK else {"BVH_STACK_SIZE": self.stack_size}
        prg = runtime.build_program(q, "trace.cl", defines)
        self._k_bounds = runtime.Launcher(prg, "tri_bounds", q)
        self._k_gather = runtime.Launcher(prg, "tri_gather", q)
        self._k_closest = runtime.Launcher(prg, "trace_closest", q)
        self._k_any = runtime.Launcher(prg, "trace_any", q)
        self._verts = cla.to_device(q, self.vertices32 if self.num_vertices else np.zeros((1, 3), np.float32))
        self._faces = cla.to_device(q, self.faces if nf else np.zeros((1, 3), np.int32))
        self._tris = cla.zeros(q, 4 * 3 * max(nf, 1), np.float32)
        self._status = cla.zeros(q, 1, np.uint32)
        if nf:
            lo = cla.empty(q, (nf, 3), np.float32)
            hi = cla.empty(q, (nf, 3), np.float32)
            self._k_bounds(q, nf, self._verts.data, self._faces.data, np.int32(nf), lo.data, hi.data)
            self.bvh = Bvh.build(lo, hi, queue=q, sort=sort, stack_size=self.stack_size)
            self._gather()
        else:
            self.bvh = Bvh.build(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32),
                                 queue=q, sort=sort, stack_size=self.stack_size)
        q.finish()
        self.build_ms = (time.perf_counter() - t0) * 1e3
        self.refit_ms = None
        self.num_refits = 0
        self.last_timings = {}

    def _set_bounds(self):
        """The frame-space box of the vertices (the far-origin rule's box), or None."""
        v = self.vertices32
        self._bounds = (v.min(axis=0).astype(np.float64), v.max(axis=0).astype(np.float64)) \
            if v.shape[0] else None

    def _gather(self):
        nf = self.num_triangles
        self._k_gather(self.queue, nf, self._verts.data, self._faces.data, self.bvh.order.data,
                       np.int32(nf), self._tris.data)

    # ------------------------------------------------------------------ poses
    def refit(self, vertices, sync=True):
        """New positions for the same vertices (same faces): upload, recompute the triangle
        boxes into the BVH's box buffers, refit the BVH bottom-up, regather the triangles.
        ``sync``: wait and record ``refit_ms``."""
        t0 = time.perf_counter()
        v64 = _check_vertices(vertices, self.num_vertices)
        self.frame = _frame(v64)
        v32 = _to_frame32(v64, self.frame)
        self.vertices32 = v32
        self._set_bounds()
        q = self.queue
        nf = self.num_triangles
        if self.num_vertices:
            # non-blocking would be unsafe: v32 may be garbage-collected before the copy
            self._verts.set(v32, queue=q)
        if nf:
            self._k_bounds(q, nf, self._verts.data, self._faces.data, np.int32(nf),
                           self.bvh.lowers.data, self.bvh.uppers.data)
            # boxes of finite float32 vertices are valid: no device-side check needed
            self.bvh.refit(sync=False, validate=False)
            self._gather()
        self.num_refits += 1
        if sync:
            q.finish()
            self.refit_ms = (time.perf_counter() - t0) * 1e3
        else:
            self.refit_ms = None

    def rebuild(self):
        """New BVH topology for the current vertices (after large deformations)."""
        t0 = time.perf_counter()
        if self.num_triangles:
            self.bvh.rebuild()
            self._gather()
        self.queue.finish()
        self.build_ms = (time.perf_counter() - t0) * 1e3

    # ------------------------------------------------------------------ queries
    def _launch(self, kernel, origins, directions, tmin, tmax, outs):
        t0 = time.perf_counter()
        o64 = np.asarray(origins, dtype=np.float64)
        if o64.ndim != 2 or o64.shape[1] != 3:
            prepare_rays(origins, directions, tmin, tmax)   # raises the shape error
        tmin, tmax = check_interval(tmin, tmax, o64.shape[0])
        off, s = self.frame
        if s != 1.0 or off.any():          # o64 is (n, 3) here: prepare_rays checked it
            with np.errstate(over="ignore", invalid="ignore"):
                o64 = (o64 - off) * s
            tmin, tmax = tmin * s, tmax * s
        shift = None
        if self._bounds is not None:
            d64 = np.asarray(directions, dtype=np.float64)
            if d64.shape == o64.shape:
                # far origins start near the mesh, in float64 (rays.advance_far_origins)
                o2, tmn2, tmx2, shift = advance_far_origins(o64, d64, tmin, tmax,
                                                            *self._bounds, unit=False)
                if shift is not None:
                    o64, tmin, tmax = o2, tmn2, tmx2
        o, d, tmn, smn, tmx, smx = prepare_rays(o64, directions, tmin, tmax)
        n = o.shape[0]
        q = self.queue
        t1 = time.perf_counter()
        if n == 0:
            return n, None, t0, t1, None
        bufs = [cla.to_device(q, x) for x in (o, d, tmn, tmx)]
        self._status.fill(0)
        dev_outs = [cla.empty(q, shape, dt) for shape, dt in outs(n)]
        kernel(q, n, self.bvh.nodes.data, np.int32(self.num_triangles), self._tris.data,
               bufs[0].data, bufs[1].data, bufs[2].data, np.int32(smn), bufs[3].data,
               np.int32(smx), np.int32(n), *[b.data for b in dev_outs], self._status.data)
        return n, dev_outs, t0, t1, shift

    def _finish(self, dev_outs, t0, t1):
        q = self.queue
        q.finish()
        t2 = time.perf_counter()
        host = [b.get() for b in dev_outs]
        st = int(self._status.get()[0])
        t3 = time.perf_counter()
        self.last_timings = dict(prepare_ms=(t1 - t0) * 1e3, device_ms=(t2 - t1) * 1e3,
                                 readback_ms=(t3 - t2) * 1e3, total_ms=(t3 - t0) * 1e3)
        if st:
            raise BvhStackOverflowError(f"{st} ray(s) overflowed the traversal stack "
                                        f"(BVH_STACK_SIZE={self.stack_size})")
        return host

    def intersect(self, origins, directions, tmin=0.0, tmax=np.inf, t_dtype=np.float32):
        """Closest hit per ray: ``t (n,) float32`` (inf on a miss; ``t_dtype=np.float64``:
        float64, which keeps far rays' distances exact to float32 rounding of the part
        traced), ``tri (n,) int32`` (-1), ``bary (n, 3) float32`` (weights of the triangle's
        vertices 0, 1, 2; 0 on a miss).  Far ray origins are moved up to the mesh first
        (:func:`nif_cl.rt.rays.advance_far_origins`)."""
        if t_dtype not in (np.float32, np.float64):
            raise ValueError(f"t_dtype must be np.float32 or np.float64, got {t_dtype!r}")
        self.bvh.check_usable()
        n, outs, t0, t1, shift = self._launch(
            self._k_closest, origins, directions, tmin, tmax,
            lambda n: [((n,), np.float32), ((n,), np.int32), ((n, 3), np.float32)])
        if n == 0:
            return np.zeros(0, np.float32), np.zeros(0, np.int32), np.zeros((0, 3), np.float32)
        t, tri, bary = self._finish(outs, t0, t1)
        s = self.frame[1]
        if shift is not None:
            # t along the caller's ray: the far-origin shift added back in float64
            t = np.where(tri >= 0, t.astype(np.float64) + shift, np.inf)
            t = t / s if s != 1.0 else t
            return (t if t_dtype == np.float64 else t.astype(np.float32)), tri, bary
        if s != 1.0:
            t = (t.astype(np.float64) / s).astype(np.float32)   # exact: s is a power of 2
        return (t.astype(np.float64) if t_dtype == np.float64 else t), tri, bary

    def occluded(self, origins, directions, tmin=0.0, tmax=np.inf):
        """Whether each ray hits any triangle in ``(tmin, tmax)``: bool ``(n,)``."""
        self.bvh.check_usable()
        n, outs, t0, t1, _ = self._launch(self._k_any, origins, directions, tmin, tmax,
                                       lambda n: [((n,), np.uint8)])
        if n == 0:
            return np.zeros(0, bool)
        (h,) = self._finish(outs, t0, t1)
        return h.astype(bool)

    # ------------------------------------------------------------------ inspection
    @property
    def nbytes(self):
        """Device bytes: mesh (vertices, faces, leaf-ordered triangles) + BVH."""
        return int(self._verts.nbytes + self._faces.nbytes + self._tris.nbytes + self.bvh.nbytes)

    def stats(self):
        """BVH stats plus ``triangles``, ``vertices``, tracer ``build_ms``/``refit_ms``
        (whole tracer: upload, boxes, BVH, gather), ``bvh_build_ms``/``bvh_refit_ms`` and
        ``nbytes``."""
        s = self.bvh.stats()
        s["bvh_build_ms"] = s.pop("build_ms")
        s["bvh_refit_ms"] = s.pop("refit_ms")
        s["bvh_nbytes"] = s.pop("nbytes")
        s.update(triangles=self.num_triangles, vertices=self.num_vertices,
                 build_ms=self.build_ms, refit_ms=self.refit_ms, num_refits=self.num_refits,
                 nbytes=self.nbytes)
        return s


# =========================================================================== reference

#: the exact tracer's answers are a :class:`~nif_cl.rt.hits.HitRecord` (the model's type
#: too) with the extra entries ``tri``, ``bary`` and ``position``; the old name stays
TraceResult = HitRecord


_CACHE_MAX = 8
_tracer_cache: "OrderedDict[int, tuple]" = OrderedDict()


def clear_tracer_cache():
    """Drop every cached tracer (see :func:`trace_reference`)."""
    _tracer_cache.clear()


def _cached_tracer(mesh, vertices, faces, queue, rebuild):
    """One tracer per (mesh object, OpenCL context): refit for a new pose of the same faces,
    built anew when the faces or vertex count changed.  Entries are dropped when the mesh is
    garbage-collected (meshes that take no weak reference are held strongly; at most
    ``_CACHE_MAX`` entries, least recently used dropped first)."""
    q = runtime.get_queue(queue)
    key = id(mesh)
    entry = _tracer_cache.get(key)
    if entry is not None:
        ref, ctx, tracer = entry
        alive = ref() if callable(ref) else ref
        if (alive is mesh and ctx == q.context and tracer.num_vertices == vertices.shape[0]
                and np.array_equal(tracer.faces, faces)):
            _tracer_cache.move_to_end(key)
            tracer.refit(vertices)
            if rebuild:
                tracer.rebuild()
            return tracer
        del _tracer_cache[key]
    tracer = TriangleTracer(vertices, faces, queue=q)
    try:
        ref = weakref.ref(mesh, lambda _r, k=key: _tracer_cache.pop(k, None))
    except TypeError:
        ref = mesh
    _tracer_cache[key] = (ref, q.context, tracer)
    while len(_tracer_cache) > _CACHE_MAX:
        _tracer_cache.popitem(last=False)
    return tracer


def deformed_vertex_normals(rest_normals, jacobians):
    """Unit ``J^{-T} n`` per vertex (the normal of the deformed surface: the gradient of an
    implicit function transforms by the inverse transpose, and stays outward even where
    ``det J < 0``).  Raises ValueError where ``J`` is singular or not finite."""
    n = np.asarray(rest_normals, dtype=np.float64)
    J = np.asarray(jacobians, dtype=np.float64)
    if J.shape != n.shape + (3,):
        raise ValueError(f"jacobian must have shape {n.shape + (3,)}, got {J.shape}")
    det = np.linalg.det(J) if J.size else np.zeros(0)
    bad = ~np.isfinite(det) | (det == 0)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise ValueError(f"deformation Jacobian is singular or not finite at {idx.size} "
                         f"vertex(es); first at vertex {int(idx[0])}")
    m = np.linalg.solve(np.swapaxes(J, -1, -2), n[..., None])[..., 0]
    ln = np.linalg.norm(m, axis=-1, keepdims=True)
    return np.divide(m, ln, out=np.zeros_like(m), where=ln > 0)


def trace_reference(mesh, deformation, theta, origins, directions, tmin=0.0, tmax=np.inf,
                    queue=None, rebuild=False):
    """The exact answer for one pose: forward-deform the mesh vertices
    (``deformation.forward(mesh.vertices, theta)``), trace them with a
    :class:`TriangleTracer`, and shade the hits.

    The mesh is duck-typed (``.vertices``, ``.faces``, ``.vertex_normals``,
    ``.material_ids``, ``.albedo_at(tri, bary)``) and so is the deformation (``.forward``,
    ``.jacobian``); ``theta`` is one pose (1-D).  Shading normal: each rest vertex normal is
    transformed by ``J^{-T}`` of the deformation at that vertex
    (``deformation.jacobian(mesh.vertices, theta)``), normalized, interpolated with the hit's
    barycentrics and normalized again; if the mesh has no vertex normals
    (``vertex_normals is None``) the deformed triangle's geometric normal (right-handed in
    the face's vertex order) is used.  ``albedo = mesh.albedo_at(tri, bary)`` and
    ``material = mesh.material_ids[tri]`` on hits.

    The tracer is cached per mesh object: consecutive poses of the same mesh *refit* the
    BVH (topology of the first pose traced); ``rebuild=True`` rebuilds it for this pose.

    Returns a :class:`~nif_cl.rt.hits.HitRecord` (the model's type) with the extra entries
    ``tri``, ``bary`` and ``position``; ``t`` is float64 (far rays keep their precision).
    """
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces)
    th = np.asarray(theta, dtype=np.float64)
    if th.ndim > 1:
        raise ValueError(f"trace_reference traces one pose: theta must be 1-D, got shape {th.shape}")
    Vd = np.asarray(deformation.forward(V, th), dtype=np.float64)
    if Vd.shape != V.shape:
        raise ValueError(f"deformation.forward returned shape {Vd.shape}, expected {V.shape}")
    Fi = _check_faces(F, V.shape[0])
    tracer = _cached_tracer(mesh, _check_vertices(Vd), Fi, queue, rebuild)  # float64
    t, tri, bary = tracer.intersect(origins, directions, tmin, tmax, t_dtype=np.float64)
    n = t.shape[0]
    hit = tri >= 0
    normal = np.zeros((n, 3))
    albedo = np.zeros((n, 3))
    material = np.full(n, -1, dtype=np.int32)
    position = np.zeros((n, 3))
    if hit.any():
        ti = tri[hit].astype(np.int64)
        b = bary[hit].astype(np.float64)
        vn = getattr(mesh, "vertex_normals", None)
        if vn is not None:
            vn = np.asarray(vn, dtype=np.float64)
            if vn.shape != V.shape:
                raise ValueError(f"mesh.vertex_normals has shape {vn.shape}, expected {V.shape}")
            J = np.asarray(deformation.jacobian(V, th), dtype=np.float64)
            if J.shape != V.shape + (3,):
                raise ValueError(f"deformation.jacobian returned shape {J.shape}, expected "
                                 f"{V.shape + (3,)}")
            used = np.unique(Fi[ti])            # only vertices of hit triangles must be regular
            nd = np.zeros_like(vn)
            nd[used] = deformed_vertex_normals(vn[used], J[used])
            m = (b[:, :, None] * nd[Fi[ti]]).sum(axis=1)
        else:
            p = Vd[Fi[ti]]
            m = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        ln = np.linalg.norm(m, axis=1, keepdims=True)
        normal[hit] = np.divide(m, ln, out=np.zeros_like(m), where=ln > 0)
        albedo[hit] = np.asarray(mesh.albedo_at(ti, b), dtype=np.float64).reshape(-1, 3)
        material[hit] = np.asarray(mesh.material_ids)[ti]
        o = np.asarray(origins, dtype=np.float64)[hit]
        d = np.asarray(directions, dtype=np.float64)[hit]
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        position[hit] = o + t[hit, None].astype(np.float64) * d
    return HitRecord(hit=hit, t=t, normal=normal, albedo=albedo, material=material, tri=tri,
                     bary=bary, position=position)
