"""The input encoding ψ = φ∘γ (docs/design.md §10, paper §2.3, Eq. 1) on the OpenCL device.

γ — positional encoding
    ``2F+1`` 3-D points per input point, in this order: ``g = 0`` is ``x`` itself; for
    ``k < F``, ``g = 1+2k`` is ``(sin(c·2^k·x)+1)/2`` and ``g = 2+2k`` is
    ``(cos(c·2^k·x)+1)/2`` (componentwise), so every point lies in ``[0,1]^3``.  ``c`` is
    ``freq_scale`` (default π, as in PEPS; ``c = 1`` is the paper's literal Eq. 1).  ``F = 0``
    is the grid-only baseline.

φ — multi-resolution hash grid (Instant-NGP / tiny-cuda-nn style), ``L`` levels
    * Level ``l`` has integer resolution ``res_l = floor(N0 · b^l + 1e-6)`` (``N0`` =
      ``base_resolution``, ``b`` = ``per_level_scale``; the ``1e-6`` keeps e.g.
      ``b = 2^(1/3)`` from landing one below an integer) and ``(res_l+1)^3`` vertices at
      ``i/res_l``, ``i = 0..res_l`` per axis.
    * **Vertex convention** (identical in the kernel and the NumPy twin, in float32): the
      coordinate is clamped to ``[0,1]`` (NaN becomes 0 on the device; the host wrappers
      reject non-finite points), ``pos = x·res`` (one float32 product), ``i0 = min(floor(pos),
      res−1)``, ``u = pos − i0``.  The cell's vertices are ``i0`` and ``i0+1`` per axis, so
      ``x = 1.0`` lies in the last cell with ``u = 1`` and never indexes past ``res``.
    * Trilinear weights ``w_c = (dx? u : 1−u)(dy? v : 1−v)(dz? w : 1−w)``, corner
      ``c = dx + 2dy + 4dz`` (CONVENTIONS.md).
    * **Dense** levels — those with ``(res+1)^3 ≤ T`` — store exactly ``(res+1)^3`` entries
      indexed ``ix + (res+1)·(iy + (res+1)·iz)``.  **Hashed** levels store ``T = 2^log2_T``
      entries indexed ``(ix·1 ⊕ iy·2654435761 ⊕ iz·805459861) mod T`` in uint32 arithmetic.
    * Parameter block layout (floats, relative to the block offset): level ``l``'s table
      starts at entry ``level_offset[l]`` (levels back to back in order), entry ``e``'s
      features are contiguous: float ``(level_offset[l] + e)·Fdim + f``.  ``n_params =
      Fdim · Σ_l n_entries_l``.  Initial values are uniform in ``±init_scale`` (1e-4, tcnn).

ψ — every one of the ``2F+1`` points is looked up in the SAME grid.  Input ``points
    (N, P, 3)`` float32 (``P`` points per sample, e.g. the ``2K`` rest points of a window);
    output written into a row-major ``inputs (N, n_in_stride)`` float32 matrix starting at
    column ``col``: ``P·(2F+1)·L·Fdim`` columns ordered ``[point][gamma][level][feature]``,
    i.e. column ``col + ((p·(2F+1) + g)·L + l)·Fdim + f``.  Columns outside that range are not
    touched.  An optional ``valid (N, P)`` mask: an invalid point writes zeros and receives no
    gradient.

Backward receives ``d_inputs (N, n_in_stride)`` (dLoss/d input matrix) and ADDS the table
gradients into the flat ``grads`` buffer at the encoding's offset (see :mod:`nif_cl.nn.params`).
No gradient flows to the points (they are data, not parameters).

Gradient modes (``grad_mode``), because PoCL has no float atomics:
    * ``"atomic"`` — one work-item per point, compare-exchange float atomic adds
      (``atomic_add_float_global``) straight into ``grads``.
    * ``"private"`` — one work-item per compute unit (local size 1), each with a private
      copy of the gradient table (copy 0 is ``grads`` itself, the others in a scratch
      buffer), walking a contiguous chunk of the points with plain adds; a second kernel
      sums the copies into ``grads``.
    * ``"auto"`` (default) — ``"private"`` on CPU devices when the scratch copies fit in
      ``PRIVATE_SCRATCH_LIMIT`` bytes, else ``"atomic"`` (GPUs have many more threads than
      copies could serve, and large tables make the copies' zeroing and reduction costly).

    On a CPU the private-table backward is several times faster than the atomic one
    (README, "Measurements behind design choices"); hence "private" on CPUs.

Summation order differs between modes (and between runs in atomic mode), so gradients agree
to float32 rounding, not bit for bit.  The kernels assume an in-order queue (the default):
the private mode's scratch buffer is reused by the next backward call.

Float16 tables (``table_dtype = "float16"``, mixed precision as tiny-cuda-nn's hash grid)
    Training keeps the tables in float32 (the flat parameter buffer, Adam's master copy) and
    trains on them unchanged.  Queries read a float16 copy: the float32 values rounded to the
    nearest float16, ties to even (``vstore_half_rte``; NumPy ``astype(float16)``, the twin
    :func:`round_tables_half`), made by the ``tables_to_half`` kernel whenever the float32
    tables changed, read back exactly (``Encoding.half_decode``: integer operations on the
    16-bit patterns on CPUs, ``vload_half`` elsewhere; core OpenCL 1.2, no
    ``cl_khr_fp16``).  A value beyond ±65504 would overflow: the conversion raises
    ``FloatingPointError`` instead of answering with infinities.  The encoded features then
    go through the same float32 arithmetic, so a float16 query equals the float32 query of
    the rounded tables bit for bit.  Model bytes count 2 bytes per table value.

γ's sin/cos are an inline polynomial in the kernel (PoCL does not inline the builtins, which
kept the kernel scalar); measured within 2.1e-7 of float64 sin/cos of the same float32
argument after the ``(v+1)/2`` remap.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import runtime
from ..config import Config
from .params import as_buffer

__all__ = [
    "EncodingConfig",
    "Encoding",
    "LevelInfo",
    "assemble_window",
    "write_flags_host",
    "PRIMES",
    "PRIVATE_SCRATCH_LIMIT",
    "MAX_BAND_FREQUENCY",
    "TABLE_DTYPES",
    "HALF_DECODES",
    "round_tables_half",
]

PRIMES = (1, 2654435761, 805459861)
GRAD_MODES = ("auto", "atomic", "private")
#: table storage types for queries and their bytes per value (module docstring)
TABLE_DTYPES = {"float32": 4, "float16": 2}
#: how the forward kernel reads float16 tables (``Encoding(half_decode=...)``): "bits"
#: rebuilds the float32 from the 16-bit pattern with integer operations (cl/encoding.cl,
#: half_bits_to_vfloat), "vload_half" uses OpenCL's conversion; both exact
HALF_DECODES = ("bits", "vload_half")
#: "auto" picks "private" only while (copies-1)·n_params·4 bytes stays below this.
PRIVATE_SCRATCH_LIMIT = 256 * 2**20
#: Largest top-band frequency ``freq_scale · 2^(n_frequencies-1)`` (``freq_scale`` itself
#: when ``n_frequencies = 0``): 2^24.  The kernel computes it and the argument in float32 and
#: rounds ``argument · 2/π`` to an int for its quadrant, which stays exact far below 2^31;
#: beyond about 2^15 the float32 argument is already coarser than the period (the bands are
#: noise), so this bound only refuses configurations that cannot work.
MAX_BAND_FREQUENCY = float(2**24)


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_real(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


@dataclass(frozen=True)
class LevelInfo:
    """One grid level: resolution, dense or hashed, entries, first entry in the block."""

    resolution: int
    dense: bool
    n_entries: int
    entry_offset: int


@dataclass(frozen=True)
class EncodingConfig(Config):
    """Configuration of ψ = φ∘γ.  Defaults are the paper's (§3.2): F=3, L=2, N0=64, Fdim=3.

    Fields (defaults):
        n_frequencies (3): ``F`` (0…12), sinusoid bands of γ; 0 = grid-only (baseline).
        freq_scale (π): ``c`` in ``sin(c·2^k·x)``; 1.0 = the paper's literal formula.
            Finite, at least the smallest normal float32, and ``c·2^(F-1) <= 2^24``
            (:data:`MAX_BAND_FREQUENCY`).
        n_levels (2): ``L``.
        base_resolution (64): ``N0``.
        per_level_scale (2.0): ``b`` (≥ 1).
        n_features_per_level (3): ``Fdim``.
        log2_hashmap_size (16): ``T = 2^log2_hashmap_size`` entries per hashed level.
        init_scale (1e-4): tables start uniform in ``±init_scale`` (tcnn).
        grad_mode ("auto"): ``"auto" | "atomic" | "private"`` (module docstring).
        table_dtype ("float32"): how the tables are stored for queries: ``"float32"``, or
            ``"float16"`` (half the table bytes; module docstring, "Float16 tables").

    Dicts and JSON: :class:`nif_cl.config.Config`, tagged ``"otype": "PEHashGrid"``.
    """

    TYPE = "PEHashGrid"

    n_frequencies: int = 3
    freq_scale: float = math.pi
    n_levels: int = 2
    base_resolution: int = 64
    per_level_scale: float = 2.0
    n_features_per_level: int = 3
    log2_hashmap_size: int = 16
    init_scale: float = 1e-4
    grad_mode: str = "auto"
    table_dtype: str = "float32"

    def __post_init__(self):
        def need_int(name, lo, hi):
            v = getattr(self, name)
            if not _is_int(v) or not (lo <= int(v) <= hi):
                raise ValueError(f"EncodingConfig.{name} must be an integer in [{lo}, {hi}], got {v!r}")

        # F <= 12: c·2^11 ≈ 6434 keeps the float32 argument (and the kernel's exact
        # Cody-Waite reduction, q < 2^12) meaningful; higher bands are float32 noise.
        need_int("n_frequencies", 0, 12)
        need_int("n_levels", 1, 32)
        need_int("base_resolution", 1, 2**20)
        need_int("n_features_per_level", 1, 16)
        need_int("log2_hashmap_size", 1, 30)
        if not _is_real(self.freq_scale) or not math.isfinite(self.freq_scale) or self.freq_scale <= 0:
            raise ValueError(f"EncodingConfig.freq_scale must be a finite number > 0, got {self.freq_scale!r}")
        # the kernel gets c as a float32 define and its top band's frequency c·2^(F-1) in
        # float32: both must be finite (1e300 became "inff" and failed the build) and the
        # quadrant index round(c·2^(F-1)·x·2/π) must fit an int (MAX_BAND_FREQUENCY)
        top_band = float(self.freq_scale) * 2.0 ** max(int(self.n_frequencies) - 1, 0)
        if top_band > MAX_BAND_FREQUENCY:
            raise ValueError(f"EncodingConfig.freq_scale {self.freq_scale!r} is too large: "
                             f"freq_scale·2^(n_frequencies-1) = {top_band:.6g} exceeds "
                             f"{MAX_BAND_FREQUENCY:.0f} = 2^24 (MAX_BAND_FREQUENCY; "
                             f"n_frequencies = {self.n_frequencies})")
        if not np.float32(self.freq_scale) >= np.finfo(np.float32).tiny:
            raise ValueError(f"EncodingConfig.freq_scale {self.freq_scale!r} is below the "
                             f"smallest normal float32 ({np.finfo(np.float32).tiny:.8g}): the "
                             "kernel would see 0 or a subnormal")
        if (not _is_real(self.per_level_scale) or not math.isfinite(self.per_level_scale)
                or self.per_level_scale < 1.0):
            raise ValueError(f"EncodingConfig.per_level_scale must be a finite number >= 1, "
                             f"got {self.per_level_scale!r}")
        if not _is_real(self.init_scale) or not math.isfinite(self.init_scale) or self.init_scale < 0:
            raise ValueError(f"EncodingConfig.init_scale must be a finite number >= 0, got {self.init_scale!r}")
        if self.table_dtype not in TABLE_DTYPES:
            raise ValueError(f"EncodingConfig.table_dtype must be one of "
                             f"{tuple(TABLE_DTYPES)}, got {self.table_dtype!r}")
        if self.grad_mode not in GRAD_MODES:
            raise ValueError(f"EncodingConfig.grad_mode must be one of {GRAD_MODES}, got {self.grad_mode!r}")
        top = self.resolution(self.n_levels - 1)
        if top > 2**20:
            raise ValueError(f"EncodingConfig: the finest level's resolution {top} exceeds 2^20 "
                             "(lower n_levels, base_resolution or per_level_scale)")
        if self.n_params > 2**31 - 1:
            raise ValueError(f"EncodingConfig: {self.n_params} table floats exceed 2^31-1")

    # -------------------------------------------------------------- geometry
    def resolution(self, level: int) -> int:
        return max(1, int(math.floor(self.base_resolution * self.per_level_scale ** level + 1e-6)))

    @property
    def table_size(self) -> int:
        return 1 << self.log2_hashmap_size

    @property
    def levels(self) -> tuple:
        out, off = [], 0
        for l in range(self.n_levels):
            res = self.resolution(l)
            dense = (res + 1) ** 3 <= self.table_size
            n = (res + 1) ** 3 if dense else self.table_size
            out.append(LevelInfo(res, dense, n, off))
            off += n
        return tuple(out)

    @property
    def n_gamma(self) -> int:
        return 2 * self.n_frequencies + 1

    @property
    def n_features_per_point(self) -> int:
        """Output columns per input point: ``(2F+1)·L·Fdim``."""
        return self.n_gamma * self.n_levels * self.n_features_per_level

    def n_output_dims(self, n_points: int = 1) -> int:
        """Output columns per sample of ``n_points`` points."""
        return int(n_points) * self.n_features_per_point

    @property
    def n_entries(self) -> int:
        return sum(lv.n_entries for lv in self.levels)

    @property
    def n_params(self) -> int:
        return self.n_entries * self.n_features_per_level

    @property
    def table_value_bytes(self) -> int:
        """Bytes of one stored table value: 4 (``float32``) or 2 (``float16``)."""
        return TABLE_DTYPES[self.table_dtype]

    @property
    def table_nbytes(self) -> int:
        """Bytes of the tables as the queries read them: ``n_params · table_value_bytes``."""
        return self.n_params * self.table_value_bytes

    def defines(self) -> dict:
        lv = self.levels
        return {
            "N_FREQ": self.n_frequencies,
            "FREQ_SCALE": float(np.float32(self.freq_scale)),
            "N_LEVELS": self.n_levels,
            "N_FEAT": self.n_features_per_level,
            "LOG2_T": self.log2_hashmap_size,
            "LEVEL_RES": "{" + ",".join(str(v.resolution) for v in lv) + "}",
            "LEVEL_DENSE": "{" + ",".join(str(int(v.dense)) for v in lv) + "}",
            "LEVEL_OFFSET": "{" + ",".join(str(v.entry_offset) for v in lv) + "}",
        }


# ------------------------------------------------------------------------ host helpers

def round_tables_half(values) -> np.ndarray:
    """Float32 copy of ``values`` rounded to the nearest float16 (ties to even), as the
    ``tables_to_half`` kernel stores them; raises ``FloatingPointError`` where a finite value
    overflows the float16 range (±65504)."""
    a = np.asarray(values, dtype=np.float32)
    with np.errstate(over="ignore"):
        h = a.astype(np.float16)
    bad = ~np.isfinite(h) & np.isfinite(a)
    if bad.any():
        i = int(np.flatnonzero(bad.reshape(-1))[0])
        raise FloatingPointError(f"table value {a.reshape(-1)[i]!r} (index {i}) overflows "
                                 "float16 (|v| > 65504): use table_dtype='float32'")
    return h.astype(np.float32)


def assemble_window(r0, r1, valid=None):
    """The ``2K`` encoder points of a window, in ray order, and their validity.

    ``r0, r1 (N, K, 3)``: rest entry/exit points of the window's ``K`` segments;
    ``valid (N, K)`` (bool/uint8, default all valid): which slots hold a segment.
    Returns ``points (N, 2K, 3) float32`` ordered ``r0_0, r1_0, r0_1, r1_1, …`` with missing
    slots set to zero, and ``point_valid (N, 2K) uint8`` (each segment flag repeated for its
    two points).  The K segment flags themselves go to the MLP as extra input columns: see
    :func:`write_flags_host` and :meth:`Encoding.write_flags`.
    """
    r0 = np.asarray(r0)
    r1 = np.asarray(r1)
    if r0.ndim != 3 or r0.shape[2] != 3 or r1.shape != r0.shape:
        raise ValueError(f"r0 and r1 must both be (N, K, 3), got {r0.shape} and {r1.shape}")
    n, k, _ = r0.shape
    if valid is None:
        v = np.ones((n, k), dtype=bool)
    else:
        v = np.asarray(valid)
        if v.shape != (n, k):
            raise ValueError(f"valid must be (N, K) = {(n, k)}, got {v.shape}")
        v = v.astype(bool)
    pts = np.empty((n, 2 * k, 3), dtype=np.float32)
    pts[:, 0::2] = r0
    pts[:, 1::2] = r1
    pv = np.repeat(v, 2, axis=1)
    pts[~pv] = 0.0
    if not np.all(np.isfinite(pts)):
        bad = np.argwhere(~np.isfinite(pts).all(axis=2))[0]
        raise ValueError(f"non-finite rest point in a valid window slot (sample {bad[0]}, "
                         f"point {bad[1]})")
    return pts, pv.astype(np.uint8)


def write_flags_host(inputs: np.ndarray, valid, col: int) -> np.ndarray:
    """Write the ``K`` segment flags ``valid (N, K)`` as 0/1 floats into the host matrix
    ``inputs[:, col:col+K]`` (in place; returns ``inputs``)."""
    v = np.asarray(valid)
    if v.ndim != 2 or inputs.ndim != 2 or v.shape[0] != inputs.shape[0]:
        raise ValueError(f"valid must be (N, K) with N = inputs rows {inputs.shape[0]}, got {v.shape}")
    if not (0 <= col and col + v.shape[1] <= inputs.shape[1]):
        raise ValueError(f"flag columns [{col}, {col + v.shape[1]}) exceed the input width {inputs.shape[1]}")
    inputs[:, col:col + v.shape[1]] = v.astype(bool).astype(inputs.dtype)
    return inputs


# ------------------------------------------------------------------------ device encoding

class Encoding:
    """ψ = φ∘γ on an OpenCL device: parameter count, init, forward, backward.

    ``vector_width``: points per work-item of the forward kernel, processed with OpenCL vector
    types (1, 2, 4 or 8; default :meth:`cpu_vector_width` on CPU devices, 1 elsewhere);
    ``backward_vector_width`` the same for the backward kernels (default 1: the scatter is
    per lane anyway, and 1 is the fastest for the private-table mode on PoCL).
    ``local_size``: work-group size of the forward / atomic-backward kernels (default
    ``DEFAULT_LOCAL_SIZE`` = 64, clipped to the device limit; 16–256 run alike on PoCL).
    ``half_decode``: how float16 tables are read (:data:`HALF_DECODES`; default ``"bits"`` on
    CPU devices — PoCL's ``vload_half`` made the float16 forward 4–6× slower than the float32
    one there, ``"bits"`` 1.5× (``bench/bench_half_decode.py``) — and ``"vload_half"``
    elsewhere, where GPUs convert in hardware); both are exact, so the outputs do not
    depend on it.
    """

    param_group = "hash_tables"
    DEFAULT_LOCAL_SIZE = 64
    CPU_VECTOR_WIDTH = 8

    @classmethod
    def cpu_vector_width(cls, info) -> int:
        """Forward points per work-item on a CPU: ``CPU_VECTOR_WIDTH`` (8) where the device
        prefers 16-lane float vectors (AVX-512), 4 where it prefers 8 or fewer (AVX2), the
        fastest measured there (README, "Measurements behind design choices").  The outputs
        do not depend on it (per-lane arithmetic)."""
        pw = int(getattr(info, "preferred_float_vector_width", 16) or 16)
        return cls.CPU_VECTOR_WIDTH if pw >= 16 else 4

    def __init__(self, config: EncodingConfig | None = None, queue=None, local_size: int | None = None,
                 vector_width: int | None = None, backward_vector_width: int | None = None,
                 half_decode: str | None = None):
        self.config = config if config is not None else EncodingConfig()
        if not isinstance(self.config, EncodingConfig):
            raise TypeError(f"config must be an EncodingConfig, got {type(self.config).__name__}")
        self.queue = runtime.get_queue(queue)
        self.info = runtime.device_info(self.queue)
        if vector_width is None:
            vector_width = self.cpu_vector_width(self.info) if self.info.is_cpu else 1
        if backward_vector_width is None:
            backward_vector_width = 1
        for name, v in (("vector_width", vector_width), ("backward_vector_width", backward_vector_width)):
            if not _is_int(v) or v not in (1, 2, 4, 8):
                raise ValueError(f"{name} must be 1, 2, 4 or 8, got {v!r}")
        self.vector_width = int(vector_width)
        self.backward_vector_width = int(backward_vector_width)
        if half_decode is None:
            half_decode = "bits" if self.info.is_cpu else "vload_half"
        if half_decode not in HALF_DECODES:
            raise ValueError(f"half_decode must be one of {HALF_DECODES}, got {half_decode!r}")
        self.half_decode = half_decode
        defs = self.config.defines()
        self.program = runtime.build_program(self.queue, "encoding.cl", dict(
            defs, VEC=self.vector_width, HALF_BITS=int(half_decode == "bits")))
        self.program_bwd = runtime.build_program(self.queue, "encoding.cl",
                                                 dict(defs, VEC=self.backward_vector_width))
        ls = self.DEFAULT_LOCAL_SIZE if local_size is None else int(local_size)
        if ls < 1:
            raise ValueError(f"local_size must be >= 1, got {local_size!r}")
        self.local_size = ls = min(ls, self.info.max_work_group_size)
        q = self.queue
        self._k_fwd = runtime.Launcher(self.program, "encode_forward", q, local_size=ls)
        self._k_fwd_half = runtime.Launcher(self.program, "encode_forward_half", q, local_size=ls)
        self._k_to_half = runtime.Launcher(self.program, "tables_to_half", q, local_size=ls)
        self._k_bwd_atomic = runtime.Launcher(self.program_bwd, "encode_backward_atomic", q,
                                              local_size=ls)
        # the private-copies backward and its reduction: one work-item per work-group
        self._k_bwd_private = runtime.Launcher(self.program_bwd, "encode_backward_private", q,
                                               local_size=1)
        self._k_reduce = runtime.Launcher(self.program_bwd, "reduce_copies", q, local_size=1)
        self._k_flags = runtime.Launcher(self.program, "write_flags", q, local_size=ls)
        self._k_mid = runtime.Launcher(self.program, "window_midpoints", q, local_size=ls)
        self.n_copies = max(1, self.info.compute_units)
        self._scratch = None
        self._dummy_u8 = None

    # -------------------------------------------------------------- contract
    @property
    def n_params(self) -> int:
        return self.config.n_params

    @property
    def param_blocks(self) -> tuple:
        """One part: the whole block is grid tables (group ``"hash_tables"``)."""
        return (("encoding.tables", 0, self.n_params, self.param_group),)

    @property
    def levels(self) -> tuple:
        return self.config.levels

    def n_output_dims(self, n_points: int = 1) -> int:
        return self.config.n_output_dims(n_points)

    def init_params(self, rng) -> np.ndarray:
        """``float32 (n_params,)`` uniform in ``±init_scale`` from ``rng`` (a numpy Generator)."""
        s = self.config.init_scale
        return rng.uniform(-s, s, size=self.n_params).astype(np.float32)

    @property
    def grad_mode(self) -> str:
        """The backward mode this encoding uses on its device ("atomic" or "private")."""
        m = self.config.grad_mode
        if m != "auto":
            return m
        scratch = (self.n_copies - 1) * self.n_params * 4
        if self.info.is_cpu and scratch <= min(PRIVATE_SCRATCH_LIMIT, self.info.max_mem_alloc_size):
            return "private"
        return "atomic"

    # -------------------------------------------------------------- argument checks
    def _points(self, points):
        import pyopencl.array as cla

        if isinstance(points, cla.Array):
            if points.dtype != np.float32 or points.ndim != 3 or points.shape[2] != 3:
                raise ValueError(f"points must be a float32 (N, P, 3) array, got {points.dtype} {points.shape}")
            if not points.flags.c_contiguous:
                raise ValueError("device points must be C-contiguous")
            return points
        p = np.asarray(points)
        if p.ndim != 3 or p.shape[2] != 3:
            raise ValueError(f"points must be (N, P, 3), got shape {p.shape}")
        if not np.issubdtype(p.dtype, np.floating):
            raise ValueError(f"points must be floating point, got {p.dtype}")
        if not np.all(np.isfinite(p)):
            i = np.argwhere(~np.isfinite(p).all(axis=2))[0]
            raise ValueError(f"non-finite point (sample {i[0]}, point {i[1]}); mark padded slots "
                             "invalid and set them to 0 instead")
        return cla.to_device(self.queue, np.ascontiguousarray(p, dtype=np.float32))

    def _valid(self, valid, n, p):
        import pyopencl.array as cla

        if valid is None:
            if self._dummy_u8 is None:
                self._dummy_u8 = cla.zeros(self.queue, 1, np.uint8)
            return self._dummy_u8, 0
        if isinstance(valid, cla.Array):
            if valid.dtype != np.uint8 or valid.shape != (n, p):
                raise ValueError(f"valid must be a uint8 (N, P) = {(n, p)} array, got {valid.dtype} {valid.shape}")
            return valid, 1
        v = np.asarray(valid)
        if v.shape != (n, p):
            raise ValueError(f"valid must be (N, P) = {(n, p)}, got {v.shape}")
        return cla.to_device(self.queue, np.ascontiguousarray(v.astype(bool), dtype=np.uint8)), 1

    def _matrix(self, m, name, n, col, width):
        import pyopencl.array as cla

        if not isinstance(m, cla.Array):
            raise TypeError(f"{name} must be a pyopencl.array.Array (N, n_in_stride) float32")
        if m.dtype != np.float32 or m.ndim != 2 or not m.flags.c_contiguous:
            raise ValueError(f"{name} must be a C-contiguous float32 (N, n_in_stride) array, "
                             f"got {m.dtype} {m.shape}")
        if m.shape[0] != n:
            raise ValueError(f"{name} has {m.shape[0]} rows, points have {n} samples")
        if not _is_int(col) or col < 0 or col + width > m.shape[1]:
            raise ValueError(f"{name}: columns [{col}, {col}+{width}) do not fit its width {m.shape[1]}")
        if m.offset:
            raise ValueError(f"{name} must not be a view with a base offset")
        return m

    def _flat(self, a, name, offset, half_ok=False):
        import pyopencl as cl

        if isinstance(a, cl.MemoryObjectHolder):  # a raw Buffer: assumed float32
            size, dtype = a.size // 4, np.dtype(np.float32)
        else:
            size, dtype = a.size, a.dtype
        if dtype != np.float32 and not (half_ok and dtype == np.float16):
            raise ValueError(f"{name} must be float32{' or float16' if half_ok else ''}, "
                             f"got {dtype}")
        if not _is_int(offset) or offset < 0 or offset + self.n_params > size:
            raise ValueError(f"{name}: block [{offset}, {offset}+{self.n_params}) does not fit "
                             f"the buffer of {size} floats")
        return as_buffer(a)

    def _check_count(self, n, p):
        if n * p >= 2**31:
            raise ValueError(f"N·P = {n * p} points exceeds 2^31-1; split the batch")

    # -------------------------------------------------------------- passes
    def forward(self, params, offset, points, inputs, col=0, valid=None, wait_for=None):
        """Enqueue ψ for ``points (N,P,3)`` into ``inputs[:, col:col+n_output_dims(P)]``.

        ``params``: the model's flat float32 buffer (``pyopencl.array.Array`` or Buffer), or a
        float16 ``pyopencl.array.Array`` of tables (:meth:`to_half`; decoded as
        ``half_decode`` says);
        ``offset``: this encoding's block offset in values.  ``points`` and ``valid`` may be
        host arrays (checked: finite, shapes) or device arrays (shapes and dtypes checked;
        non-finite coordinates are not scanned for, they clamp as documented).  Returns the
        event (None when there is nothing to encode).
        """
        pts = self._points(points)
        n, p, _ = pts.shape
        self._check_count(n, p)
        pbuf = self._flat(params, "params", offset, half_ok=True)
        half = getattr(params, "dtype", None) == np.float16
        inp = self._matrix(inputs, "inputs", n, col, self.n_output_dims(p))
        vbuf, has_v = self._valid(valid, n, p)
        total = n * p
        if total == 0:
            return None
        items = -(-total // self.vector_width)
        return (self._k_fwd_half if half else self._k_fwd)(self.queue, items,
                           pbuf, np.int32(offset), pts.data, vbuf.data, np.int32(has_v),
                           inp.data, np.int32(inp.shape[1]), np.int32(col),
                           np.int32(n), np.int32(p), wait_for=wait_for)

    def to_half(self, params, offset, out=None):
        """The tables of block ``offset`` of the float32 ``params`` rounded to float16
        (module docstring): into ``out`` (a float16 ``pyopencl.array.Array`` of
        :attr:`n_params` values; allocated when None) and returned.  Waits for the kernel:
        raises ``FloatingPointError`` when a value overflows float16 (or was not finite)."""
        import pyopencl.array as cla

        pbuf = self._flat(params, "params", offset)
        if out is None:
            out = cla.empty(self.queue, self.n_params, np.float16)
        if not isinstance(out, cla.Array) or out.dtype != np.float16 or out.size != self.n_params:
            raise ValueError(f"out must be a float16 pyopencl array of {self.n_params} values")
        bad = cla.zeros(self.queue, 1, np.int32)
        self._k_to_half(self.queue, self.n_params, pbuf, np.int32(offset), out.data,
                        np.int32(self.n_params), bad.data)
        nbad = int(bad.get(queue=self.queue)[0])
        if nbad:
            raise FloatingPointError(f"{nbad} table values are not finite as float16 (beyond "
                                     "±65504, or not finite in float32): use "
                                     "table_dtype='float32'")
        return out

    def backward(self, grads, offset, points, d_inputs, col=0, valid=None, wait_for=None,
                 mode: str | None = None):
        """Enqueue the table gradients of ``sum(d_inputs * ψ)``, ADDED into ``grads`` at
        ``offset``.  ``mode`` overrides the resolved :attr:`grad_mode`.  Returns the event."""
        import pyopencl as cl

        mode = self.grad_mode if mode is None else mode
        if mode not in ("atomic", "private"):
            raise ValueError(f"mode must be 'atomic' or 'private', got {mode!r}")
        pts = self._points(points)
        n, p, _ = pts.shape
        self._check_count(n, p)
        gbuf = self._flat(grads, "grads", offset)
        d = self._matrix(d_inputs, "d_inputs", n, col, self.n_output_dims(p))
        vbuf, has_v = self._valid(valid, n, p)
        total = n * p
        if total == 0:
            return None
        q = self.queue
        common = (pts.data, vbuf.data, np.int32(has_v), d.data, np.int32(d.shape[1]),
                  np.int32(col), np.int32(n), np.int32(p))
        if mode == "atomic":
            items = -(-total // self.backward_vector_width)
            return self._k_bwd_atomic(q, items,
                                      gbuf, np.int32(offset), *common, wait_for=wait_for)
        copies = max(1, min(self.n_copies, -(-total // self.backward_vector_width)))
        nt = self.n_params
        scratch = self._scratch_buffer(copies - 1)
        evs = list(wait_for or [])
        if copies > 1:
            evs.append(cl.enqueue_fill_buffer(q, scratch, np.float32(0), 0,
                                              4 * nt * (copies - 1), wait_for=wait_for))
        ev = self._k_bwd_private(q, copies, gbuf, np.int32(offset), scratch,
                                 np.int32(nt), *common, wait_for=evs or None)
        if copies == 1:
            return ev
        nw = max(1, min(4 * self.n_copies, nt))
        chunk = -(-nt // nw)
        chunk = -(-chunk // 16) * 16
        nw = -(-nt // chunk)
        return self._k_reduce(q, nw, gbuf, np.int32(offset), scratch, np.int32(nt),
                              np.int32(copies - 1), np.int32(chunk), wait_for=[ev])

    def _scratch_buffer(self, n_extra):
        import pyopencl as cl

        need = max(1, n_extra * self.n_params) * 4
        if self._scratch is None or self._scratch.size < need:
            self._scratch = cl.Buffer(self.queue.context, cl.mem_flags.READ_WRITE, need)
        return self._scratch

    def write_flags(self, valid, inputs, col, wait_for=None):
        """Enqueue ``inputs[:, col:col+K] = valid (N, K)`` as 0/1 floats (window flags)."""
        import pyopencl.array as cla

        if isinstance(valid, cla.Array):
            if valid.dtype != np.uint8 or valid.ndim != 2:
                raise ValueError(f"valid must be a uint8 (N, K) array, got {valid.dtype} {valid.shape}")
            v = valid
        else:
            v = np.asarray(valid)
            if v.ndim != 2:
                raise ValueError(f"valid must be (N, K), got shape {v.shape}")
            v = cla.to_device(self.queue, np.ascontiguousarray(v.astype(bool), dtype=np.uint8))
        n, k = v.shape
        inp = self._matrix(inputs, "inputs", n, col, k)
        if n * k == 0:
            return None
        return self._k_flags(self.queue, n * k, v.data,
                             np.int32(k), inp.data, np.int32(inp.shape[1]), np.int32(col),
                             np.int32(n), wait_for=wait_for)

    def window_midpoints(self, points, valid, out_points, out_valid=None, wait_for=None):
        """Enqueue ``out_points (N, P + P/2, 3) =`` the DEVICE ``points (N, P, 3)`` (P even)
        followed by the midpoint of each consecutive pair (``FieldConfig.midpoints``; twin
        :func:`nif_cl.reference.encoding.window_midpoints`), and ``out_valid (N, P + P/2)``
        from ``valid (N, P)`` uint8 (both None: every point valid).  Returns the event."""
        n, p = int(points.shape[0]), int(points.shape[1])
        if p % 2 or points.dtype != np.float32 or out_points.dtype != np.float32:
            raise ValueError(f"window_midpoints needs float32 (N, P, 3) points with P even, "
                             f"got {points.dtype} {points.shape}")
        m = p + p // 2
        if tuple(out_points.shape) != (n, m, 3):
            raise ValueError(f"out_points must be ({n}, {m}, 3), got {out_points.shape}")
        has_v = valid is not None
        if has_v != (out_valid is not None):
            raise ValueError("valid and out_valid must both be given or both be None")
        if has_v and (tuple(valid.shape) != (n, p) or tuple(out_valid.shape) != (n, m)):
            raise ValueError(f"valid must be ({n}, {p}) and out_valid ({n}, {m}), got "
                             f"{valid.shape} and {out_valid.shape}")
        if n == 0:
            return None
        self._check_count(n, m)
        dummy = self._valid(None, n, p)[0].data
        vb = valid.data if has_v else dummy
        ob = out_valid.data if has_v else dummy
        return self._k_mid(self.queue, n * m, points.data, vb, np.int32(has_v), np.int32(n),
                           np.int32(p), out_points.data, ob, wait_for=wait_for)

    # -------------------------------------------------------------- conveniences (sync)
    def encode(self, params_host, points, valid=None) -> np.ndarray:
        """Host convenience: ψ of ``points`` with the host table ``params_host (n_params,)``;
        returns ``(N, n_output_dims(P)) float32``.  Synchronous; for tests and tools."""
        import pyopencl.array as cla

        ph = np.ascontiguousarray(params_host, dtype=np.float32).reshape(-1)
        if ph.size != self.n_params:
            raise ValueError(f"params_host must have {self.n_params} floats, got {ph.size}")
        pts = self._points(points)
        n, p, _ = pts.shape
        out = cla.zeros(self.queue, (n, self.n_output_dims(p)), np.float32)
        self.forward(cla.to_device(self.queue, ph), 0, pts, out, 0, valid)
        return out.get(queue=self.queue)
