"""The fused MLP (docs/design.md §11): config, parameters, inference and the fused training step.

Kernels: ``cl/mlp.cl``; float64 twin: :mod:`nif_cl.reference.mlp`; the loss it trains
with: :mod:`nif_cl.nn.loss`.

Network (``NetworkConfig``): ``n_in -> W -> ... -> W -> n_out`` with ``H`` hidden layers of
width ``W`` (ReLU), e.g. ``42 -> 64 -> 64 -> 64 -> 12`` is ``n_in=42, width=64,
hidden_layers=3, n_materials=4``.  ``H + 1`` weight matrices.  The last layer has no
activation; its ``n_out = 8 + M`` raw outputs are, in this order (the table is
:data:`nif_cl.nn.loss.OUTPUT_COLUMNS`; host code slices outputs with it):

====  =====================  =========================================================
col   head                   activation
====  =====================  =========================================================
0     occlusion logit        sigmoid at inference (probability of a hit in the window)
1     distance               ``relu`` (``proposed``) or ``max_distance * sigmoid``
2-4   normal                 none (raw; normalized in the loss and at inference)
5-7   albedo RGB             sigmoid
8..   material logits (M)    none (softmax cross-entropy in the loss; argmax at inference)
====  =====================  =========================================================

Choices where the paper and docs/design.md are silent:

* **Biases**: off by default (``bias=False``, as tiny-cuda-nn's fully fused MLP and LSNIF);
  with ``bias=True`` every layer has one, initialized to 0, in their own parameter block
  (group ``"mlp_biases"``, so weight decay on ``"mlp_weights"`` leaves them alone).
* **Init**: He/Kaiming uniform, ``U(-sqrt(6/fan_in), +sqrt(6/fan_in))`` for the ReLU
  layers and ``U(-sqrt(3/fan_in), +sqrt(3/fan_in))`` (gain 1) for the linear output layer,
  from the caller's seeded ``numpy.random.Generator``.  With the ReLU distance head, that
  head's weights are drawn non-negative (``|U(-b, b)|``): its input ``h_H`` is a ReLU
  output (``>= 0``), so the head then starts alive (``z >= 0``) for every input.  With a
  symmetric draw it started dead (``relu(z) = 0``, no gradient, the distance loss frozen)
  on all inputs in 17-33 % of seeds for inputs in ``[0, 1]`` (measured, 40 seeds, 8->32x2
  and 42->64x3).
* **Sigmoid distance head** (baseline): ``distance = max_distance * sigmoid(z)``, so both
  heads output distances in the same units; ``max_distance`` defaults to ``sqrt(3)``, the
  rest cube's diagonal.
* **Parameter layout** inside the MLP's block (offsets in floats from its start):
  layer-0 weights ``(n_in, W)`` row-major (``z = x @ W0``), hidden ``(W, W)`` row-major,
  output layer ``(n_out, W)`` row-major (stored transposed, each head's weights contiguous),
  then (with bias) hidden biases ``(H, W)`` and the output bias ``(n_out,)``.

Shared contract with the other components (encoding, optimizer): every trainable
parameter lives in ONE flat float32 device buffer ``params`` with a same-sized ``grads``;
the MLP owns ``[mlp_offset, mlp_offset + n_params)``, the loss's ``s_i`` their own 5
floats at ``loss_offset``; kernels get the whole buffers plus offsets (no sub-buffers;
any offset works, the kernels copy the block into an aligned scratch first).  The training
step adds into ``grads`` by default (the :mod:`nif_cl.nn.params` contract).  The MLP reads the first ``n_in`` columns of ``inputs (N, in_stride) float32`` (row-major)
and the training step writes ``d_inputs (N, d_stride)``'s first ``n_in`` columns
(dLoss/dinput, for the encoding's backward; other columns are left untouched).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pyopencl as cl
import pyopencl.array as cla

from .. import runtime
from ..config import Config
from .loss import (LOSS_OUT_SIZE, N_TARGET_COLUMNS, OUTPUT_COLUMNS, Loss, ParamBlock,
                   n_output_columns)

__all__ = ["NetworkConfig", "Network", "InferenceResult", "SUPPORTED_WIDTHS", "default_rows"]

SUPPORTED_WIDTHS = (16, 32, 64, 128)
_DIST_ACTS = ("relu", "sigmoid")
_MAX_N_IN = 1024  # private/local arrays of n_in floats per sample; far above any encoding here


def _int_field(name, v, lo, hi=None):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise ValueError(f"NetworkConfig.{name} must be an integer, got {v!r}")
    v = int(v)
    if v < lo or (hi is not None and v > hi):
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise ValueError(f"NetworkConfig.{name} must be {rng}, got {v}")
    return v


@dataclass(frozen=True)
class NetworkConfig(Config):
    """Fully fused MLP configuration.

    n_in:                input columns read from the input matrix (default 42).
    width:               hidden width ``W``, one of 16, 32, 64, 128 (default 64).
    hidden_layers:       ``H >= 1`` hidden layers (default 3).
    n_materials:         ``M >= 1`` material classes (default 1).
    distance_activation: ``"relu"`` (default, ``proposed``) or ``"sigmoid"`` (baseline).
    max_distance:        scale of the sigmoid distance head and of the ``"mse"`` distance
                         loss (default ``sqrt(3)``).
    bias:                biases on every layer (default False, as tiny-cuda-nn).

    Dicts and JSON: :class:`nif_cl.config.Config` (no type tag).
    """

    n_in: int = 42
    width: int = 64
    hidden_layers: int = 3
    n_materials: int = 1
    distance_activation: str = "relu"
    max_distance: float = math.sqrt(3.0)
    bias: bool = False

    def __post_init__(self):
        object.__setattr__(self, "n_in", _int_field("n_in", self.n_in, 1, _MAX_N_IN))
        w = _int_field("width", self.width, -2**31)
        if w not in SUPPORTED_WIDTHS:
            raise ValueError(f"NetworkConfig.width must be one of {SUPPORTED_WIDTHS}, got {w}")
        object.__setattr__(self, "width", w)
        object.__setattr__(self, "hidden_layers",
                           _int_field("hidden_layers", self.hidden_layers, 1, 64))
        object.__setattr__(self, "n_materials",
                           _int_field("n_materials", self.n_materials, 1, 4096))
        if self.distance_activation not in _DIST_ACTS:
            raise ValueError(f"NetworkConfig.distance_activation must be one of {_DIST_ACTS}, "
                             f"got {self.distance_activation!r}")
        try:
            md = float(self.max_distance)
        except (TypeError, ValueError):
            raise ValueError(f"NetworkConfig.max_distance must be a number, got {self.max_distance!r}") from None
        if not (math.isfinite(md) and md > 0):
            raise ValueError(f"NetworkConfig.max_distance must be finite and > 0, got {self.max_distance!r}")
        object.__setattr__(self, "max_distance", md)
        if not isinstance(self.bias, (bool, np.bool_)):
            raise ValueError(f"NetworkConfig.bias must be a bool, got {self.bias!r}")
        object.__setattr__(self, "bias", bool(self.bias))

    @property
    def n_out(self) -> int:
        """Output columns: ``8 + n_materials`` (:data:`nif_cl.nn.loss.OUTPUT_COLUMNS`)."""
        return n_output_columns(self.n_materials)

    @classmethod
    def baseline(cls, **kw) -> "NetworkConfig":
        """LSNIF's heads: a sigmoid distance normalized by ``max_distance``."""
        kw.setdefault("distance_activation", "sigmoid")
        return cls(**kw)

    def defines(self) -> dict:
        """``-D`` defines of ``cl/mlp.cl`` for this network."""
        return {
            "MLP_N_IN": self.n_in,
            "MLP_W": self.width,
            "MLP_H": self.hidden_layers,
            "MLP_M": self.n_materials,
            "MLP_HAS_BIAS": int(self.bias),
            "MLP_DIST_ACT": 0 if self.distance_activation == "relu" else 1,
            "MLP_MAX_DIST": float(self.max_distance),
        }

    def flops_per_sample(self) -> int:
        """Multiply-adds x 2 of one forward pass (for GFLOP/s figures)."""
        w, h = self.width, self.hidden_layers
        return 2 * (self.n_in * w + (h - 1) * w * w + w * self.n_out)


def default_rows(width: int, float_vector_width: int = 16) -> int:
    """Samples per work-item: as many as keep the ``rows x width/16`` float16 accumulators
    within 16 vector registers of the device's preferred float vector width (a float16 is
    one 512-bit register, two 256-bit ones): with 16 lanes (AVX-512) 8 for W<=32, 4 for
    W=64, 2 for W=128; with 8 lanes (AVX2) half that (measured: README, "Measurements
    behind design choices"); the outputs are bit-identical for any row count (each row's
    sums run in the same order)."""
    lanes = 16 if int(float_vector_width) >= 16 else max(1, int(float_vector_width))
    return max(1, min(8, 16 * lanes // int(width)))


class InferenceResult(NamedTuple):
    outputs: cla.Array    # (N, 8+M) float32
    material: cla.Array   # (N,) int32 argmax, -1 on a non-finite row
    nonfinite: cla.Array  # (1,) int32 rows whose inputs were not finite


# --------------------------------------------------------------------------- buffers

def _buffer(x, name, dtype, min_elems, queue, allow_host=False):
    """The ``cl.Buffer`` behind ``x`` (a ``pyopencl.array.Array`` of ``dtype``, a
    ``cl.Buffer``, or with ``allow_host`` a numpy array that is copied), checked to hold at
    least ``min_elems`` elements.  Returns ``(buffer, keepalive)``."""
    dtype = np.dtype(dtype)
    if isinstance(x, cla.Array):
        if x.dtype != dtype:
            raise ValueError(f"{name} must be {dtype.name}, got {x.dtype.name}")
        if not x.flags.c_contiguous:
            raise ValueError(f"{name} must be C-contiguous")
        if x.size < min_elems:
            raise ValueError(f"{name} holds {x.size} elements, needs at least {min_elems}")
        if x.offset:
            raise ValueError(f"{name} must not be a view with an offset (pass offsets explicitly)")
        return x.data, x
    if isinstance(x, cl.Buffer):
        if x.size < min_elems * dtype.itemsize:
            raise ValueError(f"{name} buffer has {x.size} bytes, needs at least {min_elems * dtype.itemsize}")
        return x, x
    if allow_host and isinstance(x, np.ndarray):
        if x.dtype != dtype:
            raise ValueError(f"{name} must be {dtype.name}, got {x.dtype.name} (convert it first)")
        if x.size < min_elems:
            raise ValueError(f"{name} holds {x.size} elements, needs at least {min_elems}")
        a = cla.to_device(queue, np.ascontiguousarray(x))
        return a.data, a
    kinds = "a pyopencl.array.Array or cl.Buffer" + (" or numpy array" if allow_host else "")
    raise TypeError(f"{name} must be {kinds}, got {type(x).__name__}")


def _n_rows(x, n, name):
    if n is not None:
        n = int(n)
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        return n
    shape = getattr(x, "shape", None)
    if not shape:
        raise ValueError(f"pass n: cannot tell the sample count from {name} ({type(x).__name__})")
    return int(shape[0])


def _row_stride(x, given, min_stride, name):
    if given is not None:
        s = int(given)
    else:
        shape = getattr(x, "shape", None)
        s = int(shape[1]) if shape is not None and len(shape) == 2 else min_stride
    if s < min_stride:
        raise ValueError(f"{name} row stride {s} is smaller than the {min_stride} columns needed")
    return s


class Network:
    """The fused MLP on one OpenCL queue.

    ``infer`` and ``train_step`` enqueue their kernels and return device arrays without
    waiting.  Scratch buffers (transposed weights, per-work-group partial gradients) are
    kept on the object, so one ``Network`` must not run two steps concurrently on
    different queues.

    Work sizes (read at run time from ``runtime.device_info``; overridable):

    * ``infer_group_size``: work-group size of ``mlp_infer`` (default 64, capped by the
      kernel's limit); ``infer_rows``: samples per work-item (default
      :func:`default_rows` for the device's preferred float vector width: each weight load
      serves that many samples).
    * ``train_tile``: samples per training work-group (default 64), halved until the
      tile's local memory and the kernel's work-group limit fit the device;
      ``train_rows``: samples per work-item (default :func:`default_rows`), so a group
      has ``train_tile / train_rows`` work-items.
    * ``train_groups``: work-groups of the training kernel (default ``4 x compute units``,
      at most one per tile); each keeps a partial gradient of ``n_params`` floats.
    """

    def __init__(self, config: NetworkConfig | None = None, queue=None, *,
                 infer_group_size: int | None = None, infer_rows: int | None = None,
                 train_tile: int | None = None, train_rows: int | None = None,
                 train_groups: int | None = None):
        if config is None:
            config = NetworkConfig()
        if not isinstance(config, NetworkConfig):
            raise TypeError(f"expected a NetworkConfig, got {type(config).__name__}")
        self.config = config
        self.queue = runtime.get_queue(queue)
        self.device = runtime.device_info(self.queue)
        from ..reference import mlp as _ref

        self.layout = _ref.layout(config)
        auto_rows = default_rows(config.width)
        # inference: sized for this device's vector registers (bit-identical outputs for any
        # row count); training keeps the 16-lane rule (its per-group gradient sums follow
        # the tile's row layout, so results stay those of earlier versions)
        infer_rows = (default_rows(config.width, self.device.preferred_float_vector_width)
                      if infer_rows is None else infer_rows)
        train_rows = auto_rows if train_rows is None else train_rows
        if infer_rows not in (1, 2, 4, 8):
            raise ValueError(f"infer_rows must be 1, 2, 4 or 8, got {infer_rows}")
        self.infer_rows = int(infer_rows)
        if train_rows not in (1, 2, 4, 8):
            raise ValueError(f"train_rows must be 1, 2, 4 or 8, got {train_rows}")
        self.train_rows = int(train_rows)
        self._infer_group_size = infer_group_size
        self._train_tile_req = train_tile
        self._train_groups = train_groups
        self._infer_prg = None
        self._train = {}  # LossConfig -> built training program, tile, kernels, work sizes
        self._scratch = {}
        self._own_loss_out = None

    # ------------------------------------------------------------------ parameters
    @property
    def n_params(self) -> int:
        return self.layout.n_params

    @property
    def n_weights(self) -> int:
        return self.layout.n_weights

    @property
    def param_blocks(self) -> tuple:
        """``(name, offset, size, group)`` blocks, offsets relative to the MLP's start."""
        blocks = [ParamBlock("mlp.weights", 0, self.layout.n_weights, "mlp_weights")]
        if self.config.bias:
            blocks.append(ParamBlock("mlp.biases", self.layout.n_weights,
                                     self.layout.n_params - self.layout.n_weights, "mlp_biases"))
        return tuple(blocks)

    def init_params(self, rng) -> np.ndarray:
        """He/Kaiming-uniform weights (gain 1 on the output layer; the ReLU distance
        head's weights non-negative, see the module docstring), zero biases; float32."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError("init_params needs a seeded numpy.random.Generator "
                            "(e.g. numpy.random.default_rng(0))")
        lay = self.layout
        out = np.zeros(lay.n_params, np.float32)
        for i, (o, shp) in enumerate(zip(lay.w_offsets, lay.w_shapes)):
            last = i == lay.hidden_layers
            fan_in = shp[1] if last else shp[0]  # output layer stored (n_out, W)
            bound = math.sqrt((3.0 if last else 6.0) / fan_in)
            out[o:o + shp[0] * shp[1]] = rng.uniform(-bound, bound, shp[0] * shp[1])
        if self.config.distance_activation == "relu":
            # stored (n_out, W): the distance head's row of the output layer
            o = lay.w_offsets[-1] + OUTPUT_COLUMNS["distance"] * lay.width
            out[o:o + lay.width] = np.abs(out[o:o + lay.width])
        return out

    # ------------------------------------------------------------------ programs
    def _max_wg(self, kernel) -> int:
        dev = self.queue.device
        return int(kernel.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE, dev))

    def _infer_program(self):
        if self._infer_prg is None:
            defs = dict(self.config.defines(), MLP_ROWS=self.infer_rows)
            prg = runtime.build_program(self.queue, "mlp.cl", defs)
            wg = self._infer_group_size or 64
            wg = max(1, min(int(wg), self._max_wg(prg.kernel("mlp_infer")),
                            self.device.max_work_group_size))
            pk_wg = max(1, min(64, self._max_wg(prg.kernel("mlp_pack"))))
            k = runtime.Launcher(prg, "mlp_infer", self.queue, local_size=wg)
            kp = runtime.Launcher(prg, "mlp_pack", self.queue, local_size=pk_wg)
            self._infer_prg = (prg, k, wg, kp, pk_wg)
        return self._infer_prg

    def packed_sizes(self) -> tuple:
        """``(PK_INFER, PK_TRAIN)``: floats of the packed weight scratch (see cl/mlp.cl)."""
        c = self.config
        w, h = c.width, c.hidden_layers
        n_out_pad = -(-c.n_out // 16) * 16
        n_in_pad = -(-c.n_in // 16) * 16
        pk_wo = c.n_in * w + (h - 1) * w * w
        pk_infer = pk_wo + w * n_out_pad + h * w + n_out_pad
        pk_train = pk_infer + c.n_out * w + w * n_in_pad + (h - 1) * w * w
        return pk_infer, pk_train

    def _pack(self, kp, pbuf, offset, n_pack, wait_for=None):
        """Launch the ``mlp_pack`` launcher ``kp`` (its work-group size is the tuned
        ``pk_wg``) over ``n_pack`` floats; returns ``(packed, event)``."""
        packed = self._get_scratch("packed", self.packed_sizes()[1])
        ev = kp(self.queue, n_pack, pbuf, np.int32(offset), packed.data, np.int32(n_pack),
                wait_for=wait_for)
        return packed, ev

    def local_bytes(self, tile: int) -> int:
        """Local memory of one training work-group of ``tile`` samples."""
        c = self.config
        # A0 + AH + DZ + ZT + TT + weight, hit mask, label + LS (see mlp_train)
        return 4 * tile * (c.n_in + 2 * c.hidden_layers * c.width + c.n_out + 8 + 3 + 8)

    def _train_program(self, loss: Loss):
        key = loss.config
        hit = self._train.get(key)
        if hit is not None:
            return hit
        dev = self.device
        rows = self.train_rows
        min_tile = max(16, rows)  # the loss runs 16 samples at a time
        tile = int(self._train_tile_req or 64)
        if tile < min_tile or tile & (tile - 1):
            raise ValueError(f"train_tile must be a power of two >= {min_tile} "
                             f"(16 and train_rows={rows}), got {tile}")
        budget = dev.local_mem_size - 1024  # headroom for the driver's own use

        def fits(tl):
            return self.local_bytes(tl) <= budget and tl // rows <= dev.max_work_group_size

        while tile > min_tile and not fits(tile):
            if self._train_tile_req:
                raise ValueError(f"train_tile={tile} needs {self.local_bytes(tile)} B of local "
                                 f"memory and {tile // rows} work-items; the device offers "
                                 f"{dev.local_mem_size} B / {dev.max_work_group_size}")
            tile //= 2
        if not fits(tile):
            raise ValueError(f"the network needs {self.local_bytes(tile)} B of local memory "
                             f"for a tile of {tile} samples; the device has {dev.local_mem_size} B")
        while True:
            defs = dict(self.config.defines(), MLP_WG=tile // rows, MLP_TROWS=rows,
                        **loss.defines(self.config))
            prg = runtime.build_program(self.queue, "mlp.cl", defs)
            k = prg.kernel("mlp_train")
            lm = int(k.get_work_group_info(cl.kernel_work_group_info.LOCAL_MEM_SIZE,
                                           self.queue.device))
            if self._max_wg(k) >= tile // rows and lm <= dev.local_mem_size:
                break
            if tile == min_tile or self._train_tile_req:
                raise ValueError(f"mlp_train cannot run with a tile of {tile} on "
                                 f"{dev.device} (kernel limit {self._max_wg(k)} work-items, "
                                 f"{lm} B local)")
            tile //= 2
        prep_wg = max(1, min(256, self._max_wg(prg.kernel("mlp_prepare")),
                             dev.max_work_group_size))
        red_wg = max(1, min(64, self._max_wg(prg.kernel("mlp_reduce"))))
        pk_wg = max(1, min(64, self._max_wg(prg.kernel("mlp_pack"))))
        # launchers with the work-group sizes of train_step: pack pk_wg, prepare one group
        # of prep_wg, train tile // rows, reduce red_wg, finalize a single work-item
        sizes = {"mlp_pack": pk_wg, "mlp_prepare": prep_wg, "mlp_train": tile // rows,
                 "mlp_reduce": red_wg, "mlp_finalize": 1}
        kernels = {name: runtime.Launcher(prg, name, self.queue, local_size=ls)
                   for name, ls in sizes.items()}
        hit = {"prg": prg, "tile": tile, "k": kernels, "prep_wg": prep_wg, "red_wg": red_wg,
               "pk_wg": pk_wg}
        self._train[key] = hit
        return hit

    def _get_scratch(self, name, n_elems, dtype=np.float32):
        a = self._scratch.get(name)
        if a is None or a.size < n_elems:
            a = cla.empty(self.queue, max(int(n_elems), 1), dtype)
            self._scratch[name] = a
        return a

    # ------------------------------------------------------------------ inference
    def infer(self, params, inputs, n=None, *, offset: int = 0, in_stride=None,
              outputs=None, material=None, nonfinite=None, wait_for=None) -> InferenceResult:
        """Network outputs after the heads' activations for ``n`` samples.

        params:   flat float32 parameter buffer; the MLP block starts at ``offset``.
        inputs:   ``(N, in_stride)`` float32 (device array, cl.Buffer, or numpy, copied);
                  columns ``[0, n_in)`` are read.
        outputs:  optional ``(N, 8+M)`` float32 destination; material ``(N,)`` int32;
                  nonfinite ``(1,)`` int32 counter (zeroed here).
        Returns ``InferenceResult(outputs, material, nonfinite)``; columns of ``outputs``:
        p(hit), distance, unit normal xyz, albedo rgb, the M raw material logits.
        Nothing is waited for.
        """
        c = self.config
        q = self.queue
        n = _n_rows(inputs, n, "inputs")
        stride = _row_stride(inputs, in_stride, c.n_in, "inputs")
        offset = int(offset)
        if offset < 0:
            raise ValueError(f"offset must be >= 0, got {offset}")
        pbuf, _pk = _buffer(params, "params", np.float32, offset + self.n_params, q)
        ibuf, _ik = _buffer(inputs, "inputs", np.float32, (n - 1) * stride + c.n_in, q,
                            allow_host=True)
        if outputs is None:
            outputs = cla.empty(q, (n, c.n_out), np.float32)
        obuf, _ = _buffer(outputs, "outputs", np.float32, n * c.n_out, q)
        if material is None:
            material = cla.empty(q, n, np.int32)
        mbuf, _ = _buffer(material, "material", np.int32, n, q)
        if nonfinite is None:
            nonfinite = cla.empty(q, 1, np.int32)
        nbuf, _ = _buffer(nonfinite, "nonfinite", np.int32, 1, q)
        _check_offset(offset + self.n_params)
        prg, k, wg, kp, pk_wg = self._infer_program()
        items = -(-n // self.infer_rows)
        ev0 = cl.enqueue_fill_buffer(q, nbuf, np.int32(0), 0, 4, wait_for=wait_for)
        packed, ev1 = self._pack(kp, pbuf, offset, self.packed_sizes()[0], [ev0])
        k(q, items, packed.data, ibuf, np.int32(stride), np.int32(n), obuf, mbuf, nbuf,
          wait_for=[ev1])
        return InferenceResult(outputs, material, nonfinite)

    # ------------------------------------------------------------------ training
    def train_step(self, loss: Loss, params, grads, inputs, targets, labels, *, n=None,
                   mlp_offset: int = 0, loss_offset: int, in_stride=None, weights=None,
                   d_inputs=None, d_stride=None, write_d_inputs: bool = True,
                   loss_out=None, accumulate: bool = True, wait_for=None):
        """One fused forward + loss + backward over ``n`` samples (no host sync).

        Adds (the contract of :mod:`nif_cl.nn.params`: backward kernels add, the trainer
        zeroes ``grads`` once per step) the MLP gradient into
        ``grads[mlp_offset : mlp_offset + n_params]`` and the ``s_i`` gradients into
        ``grads[loss_offset : loss_offset + 5]``; with ``accumulate=False`` it overwrites
        those two blocks instead (no zeroing pass needed).  Writes
        ``d_inputs[:, :n_in]`` (dLoss/dinput; always overwritten) if
        ``write_d_inputs`` (allocated ``(N, n_in)`` when not given); the loss terms into
        ``loss_out`` (``LOSS_OUT_SIZE`` float32, allocated once and reused when not given;
        layout :data:`nif_cl.nn.loss.LOSS_OUT`).  ``targets (N, 8)`` float32, ``labels (N,)``
        int32, optional ``weights (N,)`` float32 (see :mod:`nif_cl.nn.loss`).  Host (numpy)
        targets/labels/weights are validated with :func:`nif_cl.nn.loss.check_targets` first,
        raising ValueError; device data is checked by the kernel (bad samples flagged).

        Returns ``(loss_out, d_inputs)`` (``d_inputs`` is None without ``write_d_inputs``).
        """
        from .loss import check_targets

        if not isinstance(loss, Loss):
            raise TypeError(f"loss must be a nif_cl.nn.loss.Loss, got {type(loss).__name__}")
        c = self.config
        q = self.queue
        n = _n_rows(inputs, n, "inputs")
        stride = _row_stride(inputs, in_stride, c.n_in, "inputs")
        mlp_offset, loss_offset = int(mlp_offset), int(loss_offset)
        if mlp_offset < 0 or loss_offset < 0:
            raise ValueError("mlp_offset and loss_offset must be >= 0")
        if (loss_offset < mlp_offset + self.n_params and mlp_offset < loss_offset + loss.n_params):
            raise ValueError(f"the loss block [{loss_offset}, {loss_offset + loss.n_params}) "
                             f"overlaps the MLP block [{mlp_offset}, {mlp_offset + self.n_params})")
        host = [isinstance(a, np.ndarray) for a in (targets, labels)] + \
            ([isinstance(weights, np.ndarray)] if weights is not None else [])
        if all(host):
            t_h = np.asarray(targets)
            check_targets(t_h[:n] if t_h.ndim == 2 else t_h, np.asarray(labels)[:n],
                          c.n_materials, None if weights is None else np.asarray(weights)[:n])
        need = max(mlp_offset + self.n_params, loss_offset + loss.n_params)
        pbuf, _pk = _buffer(params, "params", np.float32, need, q)
        gbuf, _gk = _buffer(grads, "grads", np.float32, need, q)
        ibuf, _ik = _buffer(inputs, "inputs", np.float32, (n - 1) * stride + c.n_in, q,
                            allow_host=True)
        tbuf, _tk = _buffer(targets, "targets", np.float32, n * N_TARGET_COLUMNS, q,
                            allow_host=True)
        lbuf, _lk = _buffer(labels, "labels", np.int32, n, q, allow_host=True)
        if weights is not None:
            wbuf, _wk = _buffer(weights, "weights", np.float32, n, q, allow_host=True)
            has_w = 1
        else:
            wbuf, has_w = tbuf, 0  # never read
        if write_d_inputs:
            if d_inputs is None:
                d_inputs = cla.empty(q, (n, c.n_in), np.float32)
            ds = _row_stride(d_inputs, d_stride, c.n_in, "d_inputs")
            dbuf, _dk = _buffer(d_inputs, "d_inputs", np.float32, (n - 1) * ds + c.n_in, q)
        else:
            d_inputs, ds, dbuf = None, c.n_in, tbuf  # never written
        if loss_out is None:
            if self._own_loss_out is None:
                self._own_loss_out = cla.zeros(q, LOSS_OUT_SIZE, np.float32)
            loss_out = self._own_loss_out
        obuf, _ok = _buffer(loss_out, "loss_out", np.float32, LOSS_OUT_SIZE, q)
        _check_offset(need)

        t = self._train_program(loss)
        tile, ks = t["tile"], t["k"]
        n_tiles = -(-n // tile)
        groups = int(self._train_groups or 4 * max(1, self.device.compute_units))
        groups = max(1, min(groups, n_tiles))
        np_mlp = self.n_params
        p_stride = -(-np_mlp // 16) * 16  # PARTIAL_STRIDE in cl/mlp.cl
        coef = self._get_scratch("coef", 8)
        flags = self._get_scratch("flags", 4, np.int32)
        partial = self._get_scratch("partial", groups * p_stride)
        partial_loss = self._get_scratch("partial_loss", groups * 8)

        i32 = np.int32
        packed, ev = self._pack(ks["mlp_pack"], pbuf, mlp_offset, self.packed_sizes()[1],
                                wait_for)
        pw = t["prep_wg"]
        # one work-group of pw work-items
        ev = ks["mlp_prepare"](q, pw, pbuf, i32(loss_offset), ibuf, i32(stride), tbuf, lbuf,
                               wbuf, i32(has_w), i32(n), coef.data, flags.data,
                               cl.LocalMemory(8 * pw), wait_for=[ev])
        wg = tile // self.train_rows
        # groups work-groups of wg work-items
        ev = ks["mlp_train"](q, groups * wg, packed.data, ibuf, i32(stride), tbuf, lbuf, wbuf,
                             i32(has_w), i32(n), i32(n_tiles), coef.data, partial.data,
                             partial_loss.data, dbuf, i32(ds), i32(1 if write_d_inputs else 0),
                             wait_for=[ev])
        ev = ks["mlp_reduce"](q, np_mlp, partial.data, i32(groups), gbuf, i32(mlp_offset),
                              i32(int(accumulate)), flags.data, wait_for=[ev])
        ks["mlp_finalize"](q, 1, pbuf, i32(loss_offset), partial_loss.data, i32(groups),
                           coef.data, flags.data, gbuf, i32(int(accumulate)), obuf,
                           wait_for=[ev])
        return loss_out, d_inputs

    def train_tile(self, loss: Loss) -> int:
        """The training tile (work-group size) chosen for ``loss`` on this device."""
        return self._train_program(loss)["tile"]

    def __repr__(self):
        return f"Network({self.config!r}, n_params={self.n_params})"


def _check_offset(end):
    if end >= 2 ** 31:
        raise ValueError(f"parameter offsets up to {end} exceed the kernels' 32-bit int offsets")
