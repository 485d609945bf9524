"""Linear BVH over axis-aligned boxes, built and refitted on the OpenCL device.

The tree is an LBVH (Karras 2012): 30-bit Morton codes of the box centroids (normalized to
the centroid bounds), a stable sort of the codes (ties by primitive index, so the tree is
deterministic), the Karras hierarchy from the sorted codes with duplicates split by the
rank-augmented key, and bottom-up bounds with an atomic visit counter per internal node.
The node layout in device memory is documented at the top of ``cl/bvh.cl``; kernels
traverse it with ``cl/bvh_traverse.h``.

API (embree/warp style)::

    bvh = Bvh.build(lowers, uppers, queue=None)   # (N,3) host arrays or device arrays
    bvh.refit(new_lowers, new_uppers)             # new pose, same primitives: bottom-up only
    bvh.refit()                                   # boxes already written into bvh.lowers/uppers
    bvh.rebuild()                                 # new topology from the current boxes
    bvh.stats()  -> dict(nodes, leaves, depth, sah_cost, build_ms, refit_ms, ...)
    bvh.nbytes
    t, prim = bvh.intersect_boxes(origins, directions, tmin=0.0, tmax=inf)
    hit = bvh.occluded_boxes(origins, directions, tmin=0.0, tmax=inf)

Choices made where the paper and docs/design.md are silent:

- **Input boxes.**  float64 host boxes are rounded *outward* to float32 (lower down, upper
  up, at most 2 ulp looser; see ``reference.bvh.conservative_float32``), so a stored box
  always contains the caller's box.  float32 host boxes and device
  arrays (``pyopencl.array.Array``, float32, C-contiguous, shape (N,3), same context) are used
  as they are.  A box must be finite with ``|x| <= 1e30`` (so float32 centroid sums cannot
  overflow) and ``lower <= upper``; flat boxes (``lower == upper`` on some axes) are fine.
  Bad boxes raise ``ValueError`` naming how many and the first index.  For device inputs the
  check runs on the device and costs one small read-back in ``refit`` (``validate=False``
  skips it); a refit that found bad boxes leaves the tree marked unusable (queries raise)
  until a good refit or rebuild.
- **Sort.**  ``sort="host"`` reads the codes back and uses NumPy's stable ``argsort``
  (then uploads the order and the sorted codes); ``sort="device"`` uses
  ``pyopencl.algorithm.RadixSort`` (stable LSD radix over 30 key bits; built once per
  context once).  ``"auto"`` (default) picks host on CPU devices, where the host sort is
  the faster at every size ``bench/bench_tracer.py`` measures (README, "Measurements
  behind design choices"), device otherwise (where the read-back would cross a bus).
- **Refit** runs only the bottom-up kernel (plus the upload when given host arrays) and, by
  default, waits for it (``sync=True``) so that ``refit_ms`` is the real time; with
  ``sync=False`` the work is only enqueued (in-order queue: later kernels see the result)
  and ``refit_ms`` is not measured (None); ``bench/bench_tracer.py`` times it.
- **N = 0** is allowed: every query misses.  **N = 1**: the root is the single leaf.
- ``sah_cost`` = (sum of internal-node areas + sum of leaf areas) / root area (traversal
  and intersection costs 1); ``depth`` = most edges from the root to a leaf.
"""
from __future__ import annotations

import time

import numpy as np
import pyopencl as cl
import pyopencl.array as cla

from .. import runtime
from ..reference import bvh as ref
from .rays import check_interval, prepare_rays  # noqa: F401  (re-exported: older imports)

__all__ = ["Bvh", "BvhStackOverflowError"]

_DEFAULT_STACK = 64


class BvhStackOverflowError(RuntimeError):
    """A traversal stack overflowed (only possible with a BVH_STACK_SIZE below the default
    or a tree not built by this module); the affected rays' answers are unreliable."""


# --------------------------------------------------------------------------- helpers

_sorters: dict = {}


def _radix_sorter(ctx):
    hit = _sorters.get(ctx.int_ptr)
    if hit is None or hit[0] != ctx:
        from pyopencl.algorithm import RadixSort

        srt = RadixSort(ctx, "uint *keys, int *values", key_expr="keys[i]",
                        sort_arg_names=["keys", "values"], key_dtype=np.uint32)
        hit = (ctx, srt)
        _sorters[ctx.int_ptr] = hit
    return hit[1]


def _Launcher(prg, name, queue):
    """A kernel fetched once, with a work-group size read from the device
    (:class:`nif_cl.runtime.Launcher`)."""
    return runtime.Launcher(prg, name, queue)


def _is_device_array(a):
    return isinstance(a, cla.Array)


def _float4(v):
    v = np.asarray(v, dtype=np.float32)
    return cl.cltypes.make_float4(float(v[0]), float(v[1]), float(v[2]), 0.0)


# --------------------------------------------------------------------------- Bvh

class Bvh:
    """An LBVH on the device.  Make one with :meth:`build`."""

    def __init__(self, queue, num_prims, sort="auto", stack_size=_DEFAULT_STACK):
        if sort not in ("auto", "host", "device"):
            raise ValueError(f"sort must be 'auto', 'host' or 'device', got {sort!r}")
        stack_size = int(stack_size)
        if stack_size < 1:
            raise ValueError(f"stack_size must be >= 1, got {stack_size}")
        self.queue = runtime.get_queue(queue)
        self.num_prims = int(num_prims)
        info = runtime.device_info(self.queue)
        self.sort_method = ("host" if info.is_cpu else "device") if sort == "auto" else sort
        self.stack_size = stack_size
        defines = {} if stack_size == _DEFAULT_STACK else {"BVH_STACK_SIZE": stack_size}
        prg = runtime.build_program(self.queue, "bvh.cl", defines)
        q = self.queue
        self._k_bounds_partial = _Launcher(prg, "bvh_centroid_bounds", q)
        self._k_morton = _Launcher(prg, "bvh_morton", q)
        self._k_hier = _Launcher(prg, "bvh_hierarchy", q)
        self._k_bounds = _Launcher(prg, "bvh_bounds", q)
        self._k_qclosest = _Launcher(prg, "bvh_query_closest", q)
        self._k_qany = _Launcher(prg, "bvh_query_any", q)
        n = self.num_prims
        m = max(2 * n - 1, 1)
        nn = max(n, 1)
        ni = max(n - 1, 1)
        # owned device buffers (dummies of one element when empty: OpenCL has no 0-size buffers)
        self.lowers = cla.zeros(q, (nn, 3), np.float32)   # (N,3) current primitive boxes
        self.uppers = cla.zeros(q, (nn, 3), np.float32)
        self.nodes = cla.zeros(q, 8 * m, np.float32)      # 2 float4 per node
        self._codes = cla.zeros(q, nn, np.uint32)
        self._sorted_codes = cla.zeros(q, nn, np.uint32)
        self._order = cla.zeros(q, nn, np.int32)
        self._children = cla.zeros(q, 2 * ni, np.int32)
        self._parents = cla.zeros(q, m, np.int32)
        self._flags = cla.zeros(q, ni, np.uint32)
        self._bad = cla.zeros(q, 1, np.uint32)
        self._status = cla.zeros(q, 1, np.uint32)
        self.build_ms = None
        self.refit_ms = None
        self.num_refits = 0
        self._usable = True
        self._stats_cache = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def build(cls, lowers, uppers, queue=None, sort="auto", stack_size=_DEFAULT_STACK):
        """Build an LBVH over ``N`` boxes ``lowers``/``uppers`` (``(N,3)``; host arrays or
        float32 device arrays).  ``sort``: ``"auto"``, ``"host"`` or ``"device"`` (see the
        module docstring).  ``stack_size``: traversal stack of the query kernels."""
        t0 = time.perf_counter()
        if _is_device_array(lowers) or _is_device_array(uppers):
            dev = lowers if _is_device_array(lowers) else uppers
            q = runtime.get_queue(queue if queue is not None else dev.queue)
            n = cls._check_device_pair(q, lowers, uppers)
        else:
            q = runtime.get_queue(queue)
            lowers, uppers = cls._host_boxes(lowers, uppers, None)
            n = lowers.shape[0]
        bvh = cls(q, n, sort=sort, stack_size=stack_size)
        bvh._load_boxes(lowers, uppers)
        bvh._build_topology(t0)
        return bvh

    @staticmethod
    def _check_device_pair(q, lo, hi):
        for name, a in (("lowers", lo), ("uppers", hi)):
            if not _is_device_array(a):
                raise ValueError("lowers and uppers must both be host arrays or both device arrays")
            if a.dtype != np.float32 or a.ndim != 2 or a.shape[1] != 3 or not a.flags.c_contiguous:
                raise ValueError(f"device {name} must be a C-contiguous float32 (N, 3) array, "
                                 f"got {a.dtype} {a.shape}")
            if a.context != q.context:
                raise ValueError(f"device {name} belongs to another OpenCL context than the queue")
        if lo.shape != hi.shape:
            raise ValueError(f"lowers {lo.shape} and uppers {hi.shape} differ in shape")
        return lo.shape[0]

    @staticmethod
    def _host_boxes(lowers, uppers, n_expected):
        lo = np.asarray(lowers)
        hi = np.asarray(uppers)
        if n_expected is not None and (lo.shape != (n_expected, 3) or hi.shape != (n_expected, 3)):
            raise ValueError(f"refit needs boxes of shape ({n_expected}, 3) (the primitives the "
                             f"tree was built over), got {lo.shape} and {hi.shape}; use "
                             f"Bvh.build for a different set")
        ref.validate_boxes(lo, hi)
        if lo.dtype == np.float32 and hi.dtype == np.float32:
            return np.ascontiguousarray(lo), np.ascontiguousarray(hi)
        lo32, hi32 = ref.conservative_float32(lo, hi)
        return np.ascontiguousarray(lo32), np.ascontiguousarray(hi32)

    def _load_boxes(self, lo, hi):
        """Copy boxes (validated host float32 or checked device arrays) into our buffers."""
        if self.num_prims == 0:
            return False
        if _is_device_array(lo):
            self._check_device_pair(self.queue, lo, hi)
            if lo.shape[0] != self.num_prims:
                raise ValueError(f"refit needs ({self.num_prims}, 3) boxes, got {lo.shape}")
            cl.enqueue_copy(self.queue, self.lowers.data, lo.data, byte_count=lo.nbytes)
            cl.enqueue_copy(self.queue, self.uppers.data, hi.data, byte_count=hi.nbytes)
            return True   # unvalidated: the device checks
        # blocking writes: the host arrays may be temporaries
        cl.enqueue_copy(self.queue, self.lowers.data, lo, is_blocking=True)
        cl.enqueue_copy(self.queue, self.uppers.data, hi, is_blocking=True)
        return False

    def _build_topology(self, t0):
        q = self.queue
        n = self.num_prims
        self._stats_cache = None
        if n == 0:
            q.finish()
            self.build_ms = (time.perf_counter() - t0) * 1e3
            self._usable = True
            return
        # 1. centroid bounds and the box check (partial reduction, read back)
        groups = int(min(n, 256))
        chunk = (n + groups - 1) // groups
        groups = (n + chunk - 1) // chunk
        partial = cla.empty(q, 8 * groups, np.float32)
        pstats = cla.empty(q, 2 * groups, np.int32)
        self._k_bounds_partial(q, groups, self.lowers.data, self.uppers.data, np.int32(n),
                               np.int32(chunk), partial.data, pstats.data)
        part = partial.get().reshape(groups, 2, 4)
        st = pstats.get().reshape(groups, 2)
        nbad = int(st[:, 0].sum())
        if nbad:
            first = int(st[:, 1].min())
            self._usable = False
            raise ValueError(f"boxes: {nbad} bad box(es) (NaN, infinite, |x| > 1e30 or lower > "
                             f"upper); first at index {first}")
        smin = part[:, 0, :3].min(axis=0).astype(np.float32)
        smax = part[:, 1, :3].max(axis=0).astype(np.float32)
        scale = ref.scale_from_bounds(smin, smax)
        # 2. Morton codes
        self._k_morton(q, n, self.lowers.data, self.uppers.data, np.int32(n), _float4(smin),
                       _float4(scale), self._codes.data)
        # 3. stable sort (ties by primitive index)
        if self.sort_method == "host":
            codes = self._codes.get()
            order = np.argsort(codes, kind="stable").astype(np.int32)
            cl.enqueue_copy(q, self._order.data, order, is_blocking=True)
            cl.enqueue_copy(q, self._sorted_codes.data, np.ascontiguousarray(codes[order]),
                            is_blocking=True)
        else:
            srt = _radix_sorter(q.context)
            vals = cla.arange(q, n, dtype=np.int32)
            keys = self._codes[:n]
            (skeys, svals), _evt = srt(keys, vals, key_bits=30, queue=q)
            cl.enqueue_copy(q, self._sorted_codes.data, skeys.data, byte_count=4 * n)
            cl.enqueue_copy(q, self._order.data, svals.data, byte_count=4 * n)
        # 4. hierarchy, 5. bounds
        self._k_hier(q, n, self._sorted_codes.data, np.int32(n), self._children.data,
                     self._parents.data, self._flags.data)
        self._bad.fill(0)
        self._run_bounds()
        q.finish()
        self._usable = True
        self.build_ms = (time.perf_counter() - t0) * 1e3

    def _run_bounds(self):
        n = self.num_prims
        self._k_bounds(self.queue, n, self.lowers.data, self.uppers.data, np.int32(n),
                       self._order.data, self._children.data, self._parents.data,
                       self._flags.data, self.nodes.data, self._bad.data)

    # ------------------------------------------------------------------ refit / rebuild
    def refit(self, lowers=None, uppers=None, sync=True, validate=True):
        """New boxes for the same primitives: leaf boxes change, topology is kept, only the
        bottom-up kernel runs.  ``lowers``/``uppers``: ``(N,3)`` host or device arrays, or
        both None when the caller wrote the new boxes into :attr:`lowers`/:attr:`uppers`
        (device arrays owned by this Bvh).  ``sync``: wait and record ``refit_ms``.
        ``validate``: for device-side boxes, read the device's bad-box count back (one
        small transfer) and raise ``ValueError`` if any."""
        t0 = time.perf_counter()
        self._stats_cache = None
        if (lowers is None) != (uppers is None):
            raise ValueError("give both lowers and uppers, or neither")
        device_side = True
        if lowers is not None:
            if _is_device_array(lowers) or _is_device_array(uppers):
                self._load_boxes(lowers, uppers)
            else:
                lo, hi = self._host_boxes(lowers, uppers, self.num_prims)
                self._load_boxes(lo, hi)
                device_side = False
        if self.num_prims == 0:
            self.num_refits += 1
            self.refit_ms = (time.perf_counter() - t0) * 1e3 if sync else None
            return
        check = device_side and validate
        if check:
            self._bad.fill(0)
        self._run_bounds()
        self.num_refits += 1
        if check:
            nbad = int(self._bad.get()[0])
            if nbad:
                self._usable = False
                raise ValueError(f"refit: {nbad} bad box(es) (NaN, infinite or lower > upper) "
                                 f"in the device boxes; the BVH is unusable until a good refit")
        self._usable = True
        if sync:
            self.queue.finish()
            self.refit_ms = (time.perf_counter() - t0) * 1e3
        else:
            self.refit_ms = None

    def rebuild(self):
        """Rebuild the topology (codes, sort, hierarchy, bounds) from the current boxes."""
        t0 = time.perf_counter()
        self._build_topology(t0)

    # ------------------------------------------------------------------ inspection
    @property
    def order(self):
        """Device int32 array: ``order[j]`` = primitive of Morton rank ``j`` (leaf ``N-1+j``)."""
        return self._order

    @property
    def num_nodes(self):
        return max(2 * self.num_prims - 1, 0)

    @property
    def nbytes(self):
        """Device bytes held by this BVH (nodes, topology, codes, the primitive boxes)."""
        bufs = (self.lowers, self.uppers, self.nodes, self._codes, self._sorted_codes,
                self._order, self._children, self._parents, self._flags, self._bad, self._status)
        return int(sum(b.nbytes for b in bufs))

    @property
    def node_bytes(self):
        """Bytes a traversal reads: the node records only."""
        return int(self.nodes.nbytes)

    def to_host(self):
        """The tree as host arrays (the ``bvh_arrays`` dict of ``reference.bvh``), plus the
        current primitive boxes (``prim_lower``/``prim_upper``)."""
        n = self.num_prims
        if n == 0:
            z3 = np.zeros((0, 3), np.float32)
            return dict(num_prims=0, codes=np.zeros(0, np.uint32), order=np.zeros(0, np.int32),
                        sorted_codes=np.zeros(0, np.uint32), child=np.zeros((0, 2), np.int32),
                        parent=np.zeros(0, np.int32), lower=z3, upper=z3.copy(),
                        prim_lower=z3.copy(), prim_upper=z3.copy())
        m = 2 * n - 1
        nodes = self.nodes.get().reshape(m, 2, 4)
        lower = np.ascontiguousarray(nodes[:, 0, :3])
        upper = np.ascontiguousarray(nodes[:, 1, :3])
        a = nodes[:, 0, 3].view(np.int32)
        b = nodes[:, 1, 3].view(np.int32)
        child = self._children.get().reshape(-1, 2)[: n - 1].copy()
        order = self._order.get()[:n].copy()
        # the node records must agree with the side arrays
        if n > 1 and not (np.array_equal(a[: n - 1], child[:, 0]) and np.array_equal(b[: n - 1], child[:, 1])):
            raise AssertionError("internal node records disagree with the children array")
        if not (np.array_equal(a[n - 1:], order) and (b[n - 1:] == -1).all()):
            raise AssertionError("leaf node records do not hold (primitive, -1)")
        return dict(num_prims=n, codes=self._codes.get()[:n].copy(), order=order,
                    sorted_codes=self._sorted_codes.get()[:n].copy(), child=child,
                    parent=self._parents.get()[:m].copy(), lower=lower, upper=upper,
                    prim_lower=self.lowers.get(), prim_upper=self.uppers.get())

    def stats(self):
        """dict(nodes, leaves, depth, sah_cost, build_ms, refit_ms, num_refits, sort, nbytes).
        Reads the tree back (not for hot loops)."""
        if self._stats_cache is None:
            h = self.to_host()
            n = self.num_prims
            self._stats_cache = dict(
                nodes=self.num_nodes, leaves=n, depth=ref.tree_depth(h["child"], n),
                sah_cost=ref.sah_cost(h["lower"], h["upper"], n))
        out = dict(self._stats_cache)
        out.update(build_ms=self.build_ms, refit_ms=self.refit_ms, num_refits=self.num_refits,
                   sort=self.sort_method, nbytes=self.nbytes)
        return out

    def check_usable(self):
        if not self._usable:
            raise RuntimeError("this BVH holds bad boxes from a failed refit; refit or rebuild "
                               "it with valid boxes first")

    # ------------------------------------------------------------------ box queries
    def intersect_boxes(self, origins, directions, tmin=0.0, tmax=np.inf):
        """Closest primitive box along each ray: ``(t (n,) float32, prim (n,) int32)``;
        ``t`` is the entry distance ``max(t_near, tmin)`` (``tmin`` when the ray starts
        inside the box), inf/-1 on a miss.  Uses the conservative slab test of
        ``bvh_traverse.h`` (boxes enlarged by 2^-19 of their distance to the origin)."""
        self.check_usable()
        o, d, tmn, smn, tmx, smx = prepare_rays(origins, directions, tmin, tmax)
        n = o.shape[0]
        if n == 0:
            return np.zeros(0, np.float32), np.zeros(0, np.int32)
        q = self.queue
        bufs = [cla.to_device(q, x) for x in (o, d, tmn, tmx)]
        out_t = cla.empty(q, n, np.float32)
        out_p = cla.empty(q, n, np.int32)
        self._status.fill(0)
        self._k_qclosest(q, n, self.nodes.data, np.int32(self.num_prims), bufs[0].data,
                         bufs[1].data, bufs[2].data, np.int32(smn), bufs[3].data, np.int32(smx),
                         np.int32(n), out_t.data, out_p.data, self._status.data)
        t, p, st = out_t.get(), out_p.get(), int(self._status.get()[0])
        if st:
            raise BvhStackOverflowError(f"{st} ray(s) overflowed the traversal stack "
                                        f"(BVH_STACK_SIZE={self.stack_size})")
        return t, p

    def occluded_boxes(self, origins, directions, tmin=0.0, tmax=np.inf):
        """Whether each ray overlaps any primitive box in ``(tmin, tmax)``: bool ``(n,)``."""
        self.check_usable()
        o, d, tmn, smn, tmx, smx = prepare_rays(origins, directions, tmin, tmax)
        n = o.shape[0]
        if n == 0:
            return np.zeros(0, bool)
        q = self.queue
        bufs = [cla.to_device(q, x) for x in (o, d, tmn, tmx)]
        out = cla.empty(q, n, np.uint8)
        self._status.fill(0)
        self._k_qany(q, n, self.nodes.data, np.int32(self.num_prims), bufs[0].data, bufs[1].data,
                     bufs[2].data, np.int32(smn), bufs[3].data, np.int32(smx), np.int32(n),
                     out.data, self._status.data)
        h, st = out.get(), int(self._status.get()[0])
        if st:
            raise BvhStackOverflowError(f"{st} ray(s) overflowed the traversal stack "
                                        f"(BVH_STACK_SIZE={self.stack_size})")
        return h.astype(bool)
