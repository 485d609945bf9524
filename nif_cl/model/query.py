"""The query engine: rays in, hits out, with every per-ray state on the OpenCL device
(docs/design.md §9, §13).  :class:`QueryEngine` serves :meth:`nif_cl.model.Model.trace` and
:meth:`~nif_cl.model.Model.occluded`.

A wavefront loop over the rays still undecided (``cl/query.cl``; float64 twin
:mod:`nif_cl.reference.query`).  Per chunk of rays: ``query_init`` sets every ray's
traversal state and output; then, while rays are active, one iteration is

1. ``query_advance``: each active ray's traversal continues (the exit-face rules of
   ``cl/hexahedron.h``, bit for bit the segments of :meth:`nif_cl.rt.traverse.Traverser.traverse`)
   by up to ``K`` segments, its next window, written straight as the encoder's inputs;
2. the field's encoding + fused MLP inference on those rows
   (:meth:`nif_cl.nn.field.NeuralField.enqueue_infer_into`, the training kernels' twins);
3. ``query_decide``: a window with ``p(hit) > hit_threshold`` (default 0.5) decides its
   ray — the hit's ``t`` rebuilt
   from the predicted distance (:meth:`nif_cl.rt.windows.Windows.reconstruct`'s rules, both
   distance spaces), kept when ``tmin < t < tmax``, and for :meth:`trace` its deformed normal
   (``J^{-T}`` of the rest normal, :func:`nif_cl.rt.windows.rest_to_deformed_normal`), albedo and
   material (with a separate albedo field the hit keeps its window, and the field is asked
   once per hit ray at the end of the chunk); an undecided ray whose traversal goes on is
   appended to the next active list (a device counter).

The host enqueues and reads a 16-byte counter block twice per iteration (the number of window
rows to infer, the next list's length, error counters) and the per-ray outputs once per chunk.  Every buffer is pooled in the engine
and reused across chunks, queries, sizes and poses (grown, never shrunk, at most ``chunk``
rays); nothing is allocated per iteration or per chunk.

Same answers as the host-window path it replaces (:func:`nif_cl.reference.query.query_windows`,
the path of earlier versions): the same segments and the same network inputs, hence the same
network outputs and decisions; on a device with ``cl_khr_fp64`` the reconstruction and the
normal transform run in double with the host formulas' operations in their order (tests:
equal to the host float64 path within 1e-12 on PoCL; 0 differences observed), without fp64 in
float (within float32 rounding: ``t`` within 1e-6 relative, normals within 1e-5).  One rule
differs from the segment-slot path: the traversal's step guard (``max_steps``) counts the
whole ray rather than each pass of ``max_segments`` slots; a ray that reaches it is counted
in ``stats["guard"]`` (the caller warns), never dropped silently.

``occluded`` uses the same windows and decisions, stops each ray at its first window with
``p(hit) > 0.5`` as :meth:`trace` does, and skips the shading (normal, albedo, material).

Not safe to share between threads: one engine owns its pooled buffers (the
:class:`~nif_cl.model.Model` that holds it serializes its queries with a lock).
"""
from __future__ import annotations

import time

import numpy as np
import pyopencl as cl
import pyopencl.array as cla

from .. import runtime
from ..nn.loss import N_HEAD_COLUMNS, OUTPUT_COLUMNS
from ..rt.hits import HitRecord
from ..rt.rays import prepare_rays
from ..rt.traverse import STATUS_GUARD, STATUS_STACK
from ..rt.windows import DISTANCE_SPACES, NORMAL_SPACES

__all__ = ["QueryEngine"]


class QueryEngine:
    """Device-resident queries of one traverser (voxels + pose) and one field.

    ``QueryEngine(traverser, field, K, distance_space="rest", normal_space="rest",
    chunk=None, local_size=64, force_float=False, hit_threshold=0.5, parity=False)``:
    ``traverser`` a
    :class:`~nif_cl.rt.traverse.Traverser` with ONE pose set (its corners, BVH and topology are
    read at each :meth:`run`, so a new pose needs nothing here); ``field`` a
    :class:`~nif_cl.nn.field.NeuralField` on the traverser's queue (or any object with
    ``infer(points, point_valid, flags)``: then each iteration's inputs go to the host and its
    outputs come back, for test oracles); ``K`` segments per window; ``chunk`` rays per
    wavefront (the pool's size; default :meth:`default_chunk`: as many as fit
    ``POOL_BYTES``, at most ``MAX_CHUNK``); ``force_float`` builds the float path on an fp64
    device; ``hit_threshold`` the p(hit) that decides a window (0.5); ``parity`` the run-parity
    rule (:mod:`nif_cl.rt.parity`, K = 1 only; off by default); ``albedo_field``: None (the
    albedo comes from ``field``'s head) or a second field with the same window inputs (a
    model's separate albedo field, :attr:`nif_cl.model.config.ModelConfig.albedo_field`;
    anything with ``infer(points, point_valid, flags)``): in a shaded query each hit keeps
    its deciding window (``QUERY_KEEP_WINDOW``) and, per chunk, the albedo field is asked
    once per hit ray at those windows.
    """

    #: default pool budget (bytes) and the largest default chunk: each iteration has a
    #: fixed cost (launches, two reads), so fewer, larger wavefronts are faster (README,
    #: "Measurements behind design choices")
    POOL_BYTES = 256 << 20
    MAX_CHUNK = 1 << 18

    def __init__(self, traverser, field, K, distance_space="rest", normal_space="rest", *,
                 chunk=None, local_size=64, force_float=False, hit_threshold=0.5,
                 parity=False, albedo_field=None):
        if isinstance(hit_threshold, bool) or not isinstance(hit_threshold, (int, float)) or \
                not 0.0 < float(hit_threshold) < 1.0:
            raise ValueError(f"hit_threshold must be a number in (0, 1), got {hit_threshold!r}")
        if distance_space not in DISTANCE_SPACES:
            raise ValueError(f"distance_space must be one of {DISTANCE_SPACES}, got "
                             f"{distance_space!r}")
        if normal_space not in NORMAL_SPACES:
            raise ValueError(f"normal_space must be one of {NORMAL_SPACES}, got "
                             f"{normal_space!r}")
        if isinstance(K, bool) or not isinstance(K, (int, np.integer)) or not 1 <= K <= 64:
            raise ValueError(f"K must be an integer in [1, 64], got {K!r}")
        if chunk is not None and (isinstance(chunk, bool) or
                                  not isinstance(chunk, (int, np.integer)) or chunk < 1):
            raise ValueError(f"chunk must be a positive integer or None, got {chunk!r}")
        if not isinstance(parity, (bool, np.bool_)):
            raise ValueError(f"parity must be True or False, got {parity!r}")
        if parity and int(K) != 1:
            raise ValueError(f"the parity rule needs K = 1 windows, got K = {K}")
        if albedo_field is not None and not hasattr(albedo_field, "infer"):
            raise TypeError("albedo_field must be a NeuralField (or have infer(points, "
                            "point_valid, flags))")
        #: the separate albedo field, or None
        self.albedo_field = albedo_field
        self.traverser = traverser
        self.field = field
        self.queue = q = traverser.queue
        self.K = int(K)
        #: the run-parity rule (nif_cl.rt.parity) is on
        self.parity = bool(parity)
        self.distance_space = distance_space
        self.normal_space = normal_space
        info = runtime.device_info(q)
        self.double = bool(info.has_fp64 and not force_float)
        self.real = np.float64 if self.double else np.float32
        defines = dict(getattr(traverser, "defines", {}))   # the traversal's own knobs
        defines.update({"QUERY_K": self.K, "QUERY_DIST_REST": int(distance_space == "rest"),
                        "QUERY_NORMAL_REST": int(normal_space == "rest")})
        #: p(hit) above which a window decides its ray, as the float32 the kernel compares
        self.hit_threshold = float(np.float32(hit_threshold))
        if self.hit_threshold != 0.5:
            defines["QUERY_HIT_THRESHOLD"] = self.hit_threshold
        if force_float:
            defines["QUERY_FORCE_FLOAT"] = 1
        if albedo_field is not None:
            defines["QUERY_KEEP_WINDOW"] = 1
        self._labels = None
        if self.parity:
            defines["QUERY_PARITY"] = 1
            from ..rt.parity import cell_labels

            lab = cell_labels(traverser.voxels.occupancy)
            self._labels = cla.to_device(q, np.ascontiguousarray(lab.ravel(), np.uint8))
        prg = runtime.build_program(q, "query.cl", defines)
        # one work-group size for the three kernels: local_size clamped to all their limits
        names = ("query_init", "query_advance", "query_decide")
        self.local_size = min(runtime.Launcher(prg, k, q, max_local=int(local_size)).local_size
                              for k in names)
        self._k_init, self._k_adv, self._k_dec = (
            runtime.Launcher(prg, k, q, local_size=self.local_size) for k in names)
        self._device_net = (getattr(field, "queue", None) is q
                            and hasattr(field, "enqueue_infer_into"))
        self.chunk = self.default_chunk() if chunk is None else int(chunk)
        self._cap = 0
        self._b = {}
        self.n_allocations = 0   # times the pool was (re)allocated
        self._counters_host = np.zeros(4, np.int32)
        self.last_stats = {}

    # ------------------------------------------------------------------ pool
    def _n_out(self) -> int:
        """Columns of a row of the ``net`` buffer: the network's whole output row on the
        device path, its head columns alone (no material logits: the oracle writes the
        material id) on the host path."""
        return int(self.field.network_config.n_out) if self._device_net else N_HEAD_COLUMNS

    def row_bytes(self) -> int:
        """Pooled bytes per ray (the buffers of :meth:`_pool`)."""
        K, rb = self.K, np.dtype(self.real).itemsize
        n_in = int(self.field.n_in) if self._device_net else 1
        n_out = self._n_out()
        net_real = 0 if self._device_net else 4 * rb
        par = (4 + 4 + rb + 3 * rb + 12 + 4 + 8) if self.parity else 0
        keep = (K * 24 + 4) * (2 if self.parity else 1) if self.albedo_field is not None else 0
        return (24 + 8 + 2 * rb + 8 + 40 + 4 + K * 36 + 4 + K * 24 + K * 3
                + 4 * n_in + 4 * n_out + 4 + net_real + 1 + rb + 3 * rb + 12 + 4 + par + keep)

    def default_chunk(self) -> int:
        """Rays per wavefront by default: ``POOL_BYTES // row_bytes()`` (at least 4096), at
        most ``MAX_CHUNK``."""
        return int(max(4096, min(self.MAX_CHUNK, self.POOL_BYTES // self.row_bytes())))

    def _pool(self, n):
        """Buffers for ``n`` rays (grown to the next power of two, at most ``chunk``)."""
        if n <= self._cap:
            return self._b
        cap = min(self.chunk, 1 << max(10, int(n - 1).bit_length()))
        cap = max(cap, n)
        q, K, R = self.queue, self.K, self.real
        f = self.field
        n_in = int(f.n_in) if self._device_net else 1
        n_out = self._n_out()
        mk = lambda size, dt: cla.empty(q, max(int(size), 1), dt)   # noqa: E731
        self._b = {
            "o": mk(3 * cap, np.float32), "d": mk(3 * cap, np.float32),
            "tmin32": mk(cap, np.float32), "tmax32": mk(cap, np.float32),
            "tmin": mk(cap, R), "tmax": mk(cap, R),
            "rows": mk(cap, np.int32), "rows2": mk(cap, np.int32),
            "st_i": mk(5 * cap, np.int32), "st_f": mk(5 * cap, np.float32),
            "w_ray": mk(cap, np.int32),
            "w_voxel": mk(cap * K, np.int32), "w_t0": mk(cap * K, np.float32),
            "w_t1": mk(cap * K, np.float32), "w_r0": mk(cap * K * 3, np.float32),
            "w_r1": mk(cap * K * 3, np.float32), "w_n": mk(cap, np.int32),
            "points": mk(cap * 2 * K * 3, np.float32), "point_valid": mk(cap * 2 * K, np.uint8),
            "flags": mk(cap * K, np.uint8),
            "inputs": mk(cap * n_in, np.float32), "net": mk(cap * n_out, np.float32),
            "net_material": mk(cap, np.int32), "nonfinite": mk(1, np.int32),
            "net_real": mk(4 * cap if not self._device_net else 1, R),
            "counters": mk(4, np.int32),
            "hit": mk(cap, np.uint8), "t": mk(cap, R), "normal": mk(3 * cap, R),
            "albedo": mk(3 * cap, np.float32), "material": mk(cap, np.int32),
        }
        pc = cap if self.parity else 1     # the parity rule's state (nif_cl.rt.parity)
        self._b.update({
            "w_pin": mk(pc, np.int32), "w_pout": mk(pc, np.int32),
            "pr_lab": mk(pc, np.int32), "pr_best": mk(pc, np.float32),
            "cand_t": mk(pc, R), "cand_n": mk(3 * pc, R),
            "cand_alb": mk(3 * pc, np.float32), "cand_mat": mk(pc, np.int32)})
        kc = cap if self.albedo_field is not None else 1   # the hits' windows
        kp = kc if self.parity else 1
        self._b.update({
            "o_win": mk(6 * K * kc, np.float32), "o_wn": mk(kc, np.int32),
            "cand_win": mk(6 * K * kp, np.float32), "cand_wn": mk(kp, np.int32)})
        if self._labels is None:
            self._b["labels"] = mk(1, np.uint8)
        self._cap = cap
        self.n_allocations += 1
        return self._b

    @property
    def pool_rays(self) -> int:
        """Rays the pooled buffers hold now (0 before the first query)."""
        return self._cap

    @property
    def pool_nbytes(self) -> int:
        return int(sum(a.nbytes for a in self._b.values()))

    # ------------------------------------------------------------------ queries
    def run(self, origins, directions, tmin, tmax, shade=True, profile=False) -> HitRecord:
        """Query rays (float64 host arrays: ``origins, directions (n,3)``, unit directions,
        ``tmin, tmax (n,)``) in the traverser's pose.  Returns a
        :class:`~nif_cl.rt.hits.HitRecord` of host arrays ``hit (n,) bool``,
        ``t (n,)`` float64 (inf on a miss), and with ``shade`` ``normal (n,3)`` (0 on a miss),
        ``albedo (n,3)`` (0), ``material (n,) int32`` (−1); :attr:`last_stats` holds
        ``rays``, ``chunks``, ``iterations``, ``windows`` (window rows inferred: rays whose
        traversal yielded no further window are not), ``guard`` (rays
        stopped by the step guard), ``total_s`` and, with ``profile`` (a sync after every
        stage: slower), ``advance_s``, ``network_s``, ``decide_s``."""
        tr = self.traverser
        if tr.n_poses != 1:
            raise RuntimeError("the query engine needs exactly one pose set on its traverser")
        o = np.asarray(origins, dtype=np.float64)
        d = np.asarray(directions, dtype=np.float64)
        n = o.shape[0]
        t0 = np.broadcast_to(np.asarray(tmin, dtype=np.float64), (n,))
        t1 = np.broadcast_to(np.asarray(tmax, dtype=np.float64), (n,))
        out = HitRecord.misses(n, shade)
        st = dict(rays=int(n), chunks=0, iterations=0, windows=0, guard=0,
                  advance_s=0.0, network_s=0.0, decide_s=0.0)
        tt = time.perf_counter()
        for a in range(0, n, self.chunk):
            b = min(n, a + self.chunk)
            self._chunk(o[a:b], d[a:b], t0[a:b], t1[a:b], out, a, shade, st, profile)
        st["total_s"] = time.perf_counter() - tt
        if not profile:
            for k in ("advance_s", "network_s", "decide_s"):
                st.pop(k)
        self.last_stats = st
        return out

    def _chunk(self, o, d, t0, t1, out, base, shade, st, profile):
        q, tr, K = self.queue, self.traverser, self.K
        n = o.shape[0]
        b = self._pool(n)
        o32, d32, tmin32, s0, tmax32, s1 = prepare_rays(o, d, t0, t1)
        tmin32 = np.broadcast_to(tmin32, (n,)) if s0 == 0 else tmin32
        tmax32 = np.broadcast_to(tmax32, (n,)) if s1 == 0 else tmax32
        R = self.real
        keep = [np.ascontiguousarray(o32.ravel()), np.ascontiguousarray(d32.ravel()),
                np.ascontiguousarray(tmin32, np.float32), np.ascontiguousarray(tmax32, np.float32),
                np.ascontiguousarray(t0, R), np.ascontiguousarray(t1, R)]
        # keep the events with the host arrays until the first sync (pyopencl waits for a
        # dropped non-blocking copy's event)
        keep += [cl.enqueue_copy(q, b[name].data, h, is_blocking=False)
                 for name, h in zip(("o", "d", "tmin32", "tmax32", "tmin", "tmax"), list(keep))]
        cl.enqueue_fill_buffer(q, b["counters"].data, np.int32(0), 0, 16)
        self._k_init(q, n, np.int32(n), b["rows"].data, b["tmin32"].data,
                     b["st_i"].data, b["st_f"].data, b["hit"].data, b["t"].data,
                     b["normal"].data, b["albedo"].data, b["material"].data,
                     b["pr_lab"].data, b["pr_best"].data)
        labels = (self._labels if self._labels is not None else b["labels"]).data
        rows, nxt = b["rows"], b["rows2"]
        N, Rres = tr.n_occupied, tr.resolution
        f = self.field
        n_out = self._n_out()
        cnt = self._counters_host
        m = n
        while m > 0:
            ta = time.perf_counter()
            cl.enqueue_fill_buffer(q, b["counters"].data, np.int32(0), 0, 8)
            self._k_adv(q, m, np.int32(m), rows.data, np.int32(tr.max_steps),
                        np.int32(N), np.int32(Rres), tr._d_corners.data, tr._d_nbr.data,
                        tr._d_occ.data, tr._d_skip.data, tr._d_nodes.data, tr._d_packed.data,
                        b["o"].data, b["d"].data, b["tmax32"].data, b["st_i"].data,
                        b["st_f"].data, b["w_ray"].data, b["w_voxel"].data, b["w_t0"].data,
                        b["w_t1"].data, b["w_r0"].data, b["w_r1"].data, b["w_n"].data,
                        b["points"].data, b["point_valid"].data, b["flags"].data,
                        b["counters"].data, labels, b["w_pin"].data, b["w_pout"].data)
            cl.enqueue_copy(q, cnt, b["counters"].data, is_blocking=True)
            st["iterations"] += 1
            w = int(cnt[1])          # window rows: the rays that have a next window
            if w == 0:
                break
            tb = time.perf_counter()
            net = b["net"][:w * n_out].reshape(w, n_out)
            if self._device_net:
                f.enqueue_infer_into(
                    b["points"][:w * 2 * K * 3].reshape(w, 2 * K, 3),
                    b["point_valid"][:w * 2 * K].reshape(w, 2 * K),
                    b["flags"][:w * K].reshape(w, K),
                    b["inputs"][:w * f.n_in].reshape(w, f.n_in), net,
                    b["net_material"][:w], b["nonfinite"])
            else:
                self._host_infer(b, w, n_out)
            if profile:
                q.finish()
            tc = time.perf_counter()
            self._k_dec(q, w, np.int32(w), b["w_ray"].data, nxt.data,
                        b["counters"].data, b["nonfinite"].data, b["st_i"].data,
                        b["w_voxel"].data, b["w_t0"].data, b["w_t1"].data, b["w_r0"].data,
                        b["w_r1"].data, b["w_n"].data, b["net"].data, np.int32(n_out),
                        b["net_material"].data, b["net_real"].data,
                        np.int32(0 if self._device_net else 1), b["tmin"].data, b["tmax"].data,
                        np.int32(1 if shade else 0), np.int32(Rres), tr._d_corners.data,
                        tr._d_occ.data, b["hit"].data, b["t"].data, b["normal"].data,
                        b["albedo"].data, b["material"].data, b["w_pin"].data,
                        b["w_pout"].data, b["pr_lab"].data, b["pr_best"].data,
                        b["cand_t"].data, b["cand_n"].data, b["cand_alb"].data,
                        b["cand_mat"].data, b["o_win"].data, b["o_wn"].data,
                        b["cand_win"].data, b["cand_wn"].data)
            cl.enqueue_copy(q, cnt, b["counters"].data, is_blocking=True)
            if profile:
                st["advance_s"] += tb - ta
                st["network_s"] += tc - tb
                st["decide_s"] += time.perf_counter() - tc
            st["windows"] += w
            m = int(cnt[0])
            rows, nxt = nxt, rows
        del keep
        if cnt[2]:
            raise ValueError(f"non-finite rest point in a valid window slot ({int(cnt[2])} "
                             "slots)")
        if cnt[3]:
            raise FloatingPointError(f"{int(cnt[3])} samples gave non-finite network inputs "
                                     "(are the parameters finite?)")
        hit = np.empty(n, np.uint8)
        t = np.empty(n, R)
        st_i = np.empty(5 * n, np.int32)
        evs = [cl.enqueue_copy(q, hit, b["hit"].data, is_blocking=False),
               cl.enqueue_copy(q, t, b["t"].data, is_blocking=False),
               cl.enqueue_copy(q, st_i, b["st_i"].data, is_blocking=False)]
        if shade:
            nrm = np.empty(3 * n, R)
            mat = np.empty(n, np.int32)
            evs += [cl.enqueue_copy(q, nrm, b["normal"].data, is_blocking=False),
                    cl.enqueue_copy(q, mat, b["material"].data, is_blocking=False)]
            if self.albedo_field is None:     # else the albedo field answers (below)
                alb = np.empty(3 * n, np.float32)
                evs.append(cl.enqueue_copy(q, alb, b["albedo"].data, is_blocking=False))
        cl.wait_for_events(evs)
        status = st_i.reshape(n, 5)[:, 4]
        nstack = int(np.count_nonzero(status & STATUS_STACK))
        if nstack:
            raise RuntimeError(f"{nstack} rays overflowed the BVH traversal stack (their "
                               "answers are unreliable)")
        st["guard"] += int(np.count_nonzero(status & STATUS_GUARD))
        st["chunks"] += 1
        sl = slice(base, base + n)
        out["hit"][sl] = hit.astype(bool)
        out["t"][sl] = t
        if shade:
            out["normal"][sl] = nrm.reshape(n, 3)
            out["material"][sl] = mat
            out["albedo"][sl] = (alb.reshape(n, 3) if self.albedo_field is None else
                                 self._albedo_of_hits(b, n, hit.astype(bool)))

    def _albedo_of_hits(self, b, n, hit):
        """``(n, 3)``: the albedo field's answers at the hits' kept windows (0 on misses)."""
        q, K = self.queue, self.K
        out = np.zeros((n, 3))
        h = np.flatnonzero(hit)
        if h.size == 0:
            return out
        win = np.empty(6 * K * n, np.float32)
        wn = np.empty(n, np.int32)
        cl.wait_for_events([cl.enqueue_copy(q, win, b["o_win"].data, is_blocking=False),
                            cl.enqueue_copy(q, wn, b["o_wn"].data, is_blocking=False)])
        pts = win.reshape(n, 2 * K, 3)[h]          # r0_0, r1_0, r0_1, ...: the encoder's order
        slot = np.arange(K)[None, :] < wn[h, None]
        valid = np.repeat(slot, 2, axis=1).astype(np.uint8)
        out[h] = self.albedo_field.infer(pts, valid, slot.astype(np.uint8))["albedo"]
        return out

    def _host_infer(self, b, m, n_out):
        """The iteration's inputs to the host, ``field.infer``, outputs back (test oracles)."""
        q, K = self.queue, self.K
        pts = b["points"][:m * 2 * K * 3].get(queue=q).reshape(m, 2 * K, 3)
        pv = b["point_valid"][:m * 2 * K].get(queue=q).reshape(m, 2 * K)
        fl = b["flags"][:m * K].get(queue=q).reshape(m, K)
        r = self.field.infer(pts, pv, fl)
        col = OUTPUT_COLUMNS
        z = np.zeros((m, n_out), np.float32)
        z[:, col["occlusion"]] = r["hit_probability"]
        z[:, col["distance"]] = r["distance"]
        z[:, col["normal"]] = r["normal"]
        z[:, col["albedo"]] = r["albedo"]
        cl.enqueue_copy(q, b["net"].data, z, is_blocking=True)
        # the oracle's distance and normal at its own precision (up to float64 on an fp64
        # device), as the host path used them: query.cl's own "net_real" rows
        # [distance, nx, ny, nz], not network output columns
        zr = np.empty((m, 4), self.real)
        zr[:, 0] = r["distance"]
        zr[:, 1:4] = r["normal"]
        cl.enqueue_copy(q, b["net_real"].data, zr, is_blocking=True)
        cl.enqueue_copy(q, b["net_material"].data,
                        np.ascontiguousarray(r["material"], np.int32), is_blocking=True)
        cl.enqueue_fill_buffer(q, b["nonfinite"].data, np.int32(0), 0, 4)
