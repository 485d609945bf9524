"""Float64 NumPy twin of ``cl/mlp.cl``: the fully connected network, its heads, and the
fused training step (forward, multi-task loss, manual backprop).

Parameter layout of the MLP block (offsets in floats from the block's start; the same
layout as the kernel, see :class:`nif_cl.nn.network.NetworkConfig`):

* layer 0 weights ``(n_in, W)`` row-major (``z0 = x @ W0``),
* hidden layers ``l = 1..H-1``: ``(W, W)`` row-major (``z_l = h_l @ W_l``),
* output layer ``(n_out, W)`` row-major, i.e. stored *transposed* (``z_out = h_H @ Wout.T``:
  each head's weight vector is contiguous),
* then, only with ``bias=True``: hidden biases ``(H, W)`` and the output bias ``(n_out,)``.

ReLU is ``max(z, 0)`` on every hidden layer; the heads act on ``z_out`` (see :func:`heads`).
Everything here is vectorized over samples and computed in float64.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..nn.loss import OUTPUT_COLUMNS
from . import loss as ref_loss

__all__ = [
    "Layout",
    "layout",
    "unpack",
    "pack",
    "forward",
    "heads",
    "infer",
    "backward",
    "train_step",
    "total_loss",
]

#: Inference output columns (the kernel writes the same): p(hit), distance, normal xyz,
#: albedo rgb, then the ``M`` raw material logits.
N_FIXED_OUT = 8


@dataclass(frozen=True)
class Layout:
    n_in: int
    width: int
    hidden_layers: int
    n_out: int
    bias: bool
    w_offsets: tuple  # start of each of the H+1 weight matrices
    w_shapes: tuple   # stored shapes: (n_in,W), (W,W)..., (n_out,W)
    n_weights: int
    b_offsets: tuple  # start of each of the H+1 bias vectors (empty without bias)
    n_params: int


def layout(cfg) -> Layout:
    """Offsets of every weight matrix and bias vector inside the MLP block."""
    n_in, w, h, n_out = int(cfg.n_in), int(cfg.width), int(cfg.hidden_layers), int(cfg.n_out)
    shapes = [(n_in, w)] + [(w, w)] * (h - 1) + [(n_out, w)]
    offs, o = [], 0
    for s in shapes:
        offs.append(o)
        o += s[0] * s[1]
    n_weights = o
    b_offs = []
    if cfg.bias:
        for _ in range(h):
            b_offs.append(o)
            o += w
        b_offs.append(o)
        o += n_out
    return Layout(n_in, w, h, n_out, bool(cfg.bias), tuple(offs), tuple(shapes), n_weights,
                  tuple(b_offs), o)


def unpack(block, cfg):
    """``(weights, biases)`` as float64 matrices in *compute* form ``(fan_in, fan_out)``
    (the stored transposed output layer is transposed back); ``biases`` is ``None``
    without bias."""
    lay = layout(cfg)
    block = np.asarray(block, dtype=np.float64)
    if block.shape != (lay.n_params,):
        raise ValueError(f"MLP block has shape {block.shape}, expected ({lay.n_params},)")
    ws = []
    for i, (o, s) in enumerate(zip(lay.w_offsets, lay.w_shapes)):
        m = block[o:o + s[0] * s[1]].reshape(s)
        ws.append(m.T if i == lay.hidden_layers else m)
    bs = None
    if lay.bias:
        sizes = [lay.width] * lay.hidden_layers + [lay.n_out]
        bs = [block[o:o + n] for o, n in zip(lay.b_offsets, sizes)]
    return ws, bs


def pack(weights, biases, cfg) -> np.ndarray:
    """Inverse of :func:`unpack` (compute-form matrices -> flat float64 block)."""
    lay = layout(cfg)
    out = np.zeros(lay.n_params)
    for i, (o, s) in enumerate(zip(lay.w_offsets, lay.w_shapes)):
        m = np.asarray(weights[i], dtype=np.float64)
        m = m.T if i == lay.hidden_layers else m
        if m.shape != s:
            raise ValueError(f"weight {i} has shape {m.shape}, expected {s}")
        out[o:o + s[0] * s[1]] = m.ravel()
    if lay.bias:
        sizes = [lay.width] * lay.hidden_layers + [lay.n_out]
        for o, n, b in zip(lay.b_offsets, sizes, biases):
            out[o:o + n] = np.asarray(b, dtype=np.float64)
    return out


def forward(block, cfg, x):
    """Forward pass.  Returns ``(z_out (N, n_out), cache)``; ``cache['h']`` holds the
    layer inputs ``h_0 = x, h_1..h_H`` (post-ReLU)."""
    ws, bs = unpack(block, cfg)
    x = np.asarray(x, dtype=np.float64)
    hs = [x]
    a = x
    for l in range(cfg.hidden_layers):
        z = a @ ws[l]
        if bs is not None:
            z = z + bs[l]
        a = np.maximum(z, 0.0)
        hs.append(a)
    z_out = a @ ws[-1]
    if bs is not None:
        z_out = z_out + bs[-1]
    return z_out, {"h": hs, "ws": ws, "bs": bs}


def _sigmoid(z):
    return 0.5 * (1.0 + np.tanh(0.5 * z))


def heads(z_out, cfg):
    """Head activations, as the inference kernel writes them.

    Columns (:data:`nif_cl.nn.loss.OUTPUT_COLUMNS`): 0 occlusion probability
    ``sigmoid(z0)``; 1 distance (``relu(z1)``, or
    ``max_distance * sigmoid(z1)``); 2-4 normal ``n / |n|`` (a zero vector stays zero:
    ``n * rsqrt(max(|n|^2, 1e-20))``); 5-7 albedo ``sigmoid``; 8.. the raw material logits.
    Also returns the material argmax (first maximum) as int32.
    """
    c = OUTPUT_COLUMNS
    z = np.asarray(z_out, dtype=np.float64)
    out = np.empty_like(z)
    out[:, c["occlusion"]] = _sigmoid(z[:, c["occlusion"]])
    if cfg.distance_activation == "relu":
        out[:, c["distance"]] = np.maximum(z[:, c["distance"]], 0.0)
    else:
        out[:, c["distance"]] = cfg.max_distance * _sigmoid(z[:, c["distance"]])
    n = z[:, c["normal"]]
    out[:, c["normal"]] = n / np.sqrt(np.maximum((n * n).sum(1), 1e-20))[:, None]
    out[:, c["albedo"]] = _sigmoid(z[:, c["albedo"]])
    out[:, c["material"]] = z[:, c["material"]]
    mat = np.argmax(z[:, c["material"]], axis=1).astype(np.int32)
    return out, mat


def infer(block, cfg, x):
    """``(outputs (N, 8+M), material (N,) int32)`` of the network on ``x (N, n_in)``."""
    z, _ = forward(block, cfg, x)
    return heads(z, cfg)


def backward(cfg, cache, dz_out):
    """Manual backprop of ``dz_out (N, n_out)`` through the cached forward.

    Returns ``(grad_block (n_params,), d_x (N, n_in))`` with the gradient in the stored
    layout (transposed output layer)."""
    ws, bs, hs = cache["ws"], cache["bs"], cache["h"]
    hlay = cfg.hidden_layers
    gw = [None] * (hlay + 1)
    gb = [None] * (hlay + 1)
    d = np.asarray(dz_out, dtype=np.float64)
    for l in range(hlay, -1, -1):
        gw[l] = hs[l].T @ d
        gb[l] = d.sum(0)
        dh = d @ ws[l].T
        if l > 0:
            d = dh * (hs[l] > 0.0)
    return pack(gw, gb if bs is not None else None, cfg), dh


def train_step(block, log_vars, cfg, loss_cfg, x, targets, labels, weights=None):
    """Float64 twin of one fused training step (``Network.train_step``).

    Returns a dict: ``loss`` (the :class:`nif_cl.reference.loss.LossResult`),
    ``grad`` (MLP block gradient), ``grad_log_vars`` (5,), ``d_inputs`` (N, n_in).
    Samples the loss marks bad (non-finite used values, see :mod:`.loss`) contribute
    nothing, and their ``d_inputs`` rows are zero, exactly like the kernel.
    """
    x = np.asarray(x, dtype=np.float64)
    ok = ref_loss.sample_ok(x, targets, labels, weights, cfg.n_materials)
    xs = np.where(ok[:, None], x, 0.0)  # bad rows never reach the arithmetic
    z, cache = forward(block, cfg, xs)
    res = ref_loss.loss_and_grad(z, targets, labels, log_vars, cfg, loss_cfg, weights,
                                 ok=ok)
    grad, dx = backward(cfg, cache, res.dz)
    dx[~ok] = 0.0
    return {"loss": res, "grad": grad, "grad_log_vars": res.d_log_vars, "d_inputs": dx}


def total_loss(block, log_vars, cfg, loss_cfg, x, targets, labels, weights=None) -> float:
    """The batch total alone (for finite differences)."""
    ok = ref_loss.sample_ok(x, targets, labels, weights, cfg.n_materials)
    xs = np.where(ok[:, None], np.asarray(x, dtype=np.float64), 0.0)
    z, _ = forward(block, cfg, xs)
    return ref_loss.loss_and_grad(z, targets, labels, log_vars, cfg, loss_cfg, weights,
                                  ok=ok).total
