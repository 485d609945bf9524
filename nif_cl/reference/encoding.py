"""Float64 NumPy twin of ``cl/encoding.cl`` (ψ = φ∘γ forward and backward).

The convention is the one in :mod:`nif_cl.nn.encoding`.  Arithmetic is float64 except for the
cell choice: the coordinate is rounded to float32, clamped to ``[0,1]``, multiplied by the
resolution as ONE float32 product, and floored, exactly as the kernel does — so, given the
same float32 coordinate, the twin picks the same cell, vertices and table entries as the
device bit for bit, and the fractional offsets ``u`` are the same float32 values (the
subtraction ``pos - floor(pos)`` is exact).  Only the weights' products and the sums are
done in float64 here.  γ is float64 (``np.sin``), then rounded to float32 before the lookup,
as the device's γ points are float32.

The level geometry is recomputed here from the config fields (``base_resolution``,
``per_level_scale``, ``log2_hashmap_size``, …) rather than taken from the device module, so
the tests also cross-check it.
"""
from __future__ import annotations

import math

import numpy as np

PRIMES = (1, 2654435761, 805459861)


def levels(cfg):
    """``[(res, dense, n_entries, entry_offset)]`` per level (same rule as the device)."""
    T = 2 ** int(cfg.log2_hashmap_size)
    out, off = [], 0
    for l in range(int(cfg.n_levels)):
        res = max(1, int(math.floor(cfg.base_resolution * cfg.per_level_scale ** l + 1e-6)))
        dense = (res + 1) ** 3 <= T
        n = (res + 1) ** 3 if dense else T
        out.append((res, dense, n, off))
        off += n
    return out


def n_params(cfg) -> int:
    return sum(lv[2] for lv in levels(cfg)) * int(cfg.n_features_per_level)


def gamma(x, n_freq: int, freq_scale: float) -> np.ndarray:
    """``x (..., 3)`` → ``(..., 2F+1, 3)`` float64: ``x``, then ``(sin+1)/2``, ``(cos+1)/2``
    of ``c·2^k·x`` for ``k < F``, interleaved sin, cos per band."""
    x = np.asarray(x, dtype=np.float64)
    comps = [x]
    for k in range(int(n_freq)):
        a = float(np.float32(freq_scale)) * 2.0 ** k * x
        comps.append((np.sin(a) + 1.0) / 2.0)
        comps.append((np.cos(a) + 1.0) / 2.0)
    return np.stack(comps, axis=-2)


def vertex_index(ijk, res: int, dense: bool, log2_T: int) -> np.ndarray:
    """Entry index of integer vertices ``ijk (..., 3)`` in one level's table (int64)."""
    ijk = np.asarray(ijk, dtype=np.int64)
    if dense:
        s = res + 1
        return ijk[..., 0] + s * (ijk[..., 1] + s * ijk[..., 2])
    m32 = np.uint64(0xFFFFFFFF)
    u = ijk.astype(np.uint64)
    h = (u[..., 0] * np.uint64(PRIMES[0])) & m32
    h ^= (u[..., 1] * np.uint64(PRIMES[1])) & m32
    h ^= (u[..., 2] * np.uint64(PRIMES[2])) & m32
    return (h & np.uint64((1 << int(log2_T)) - 1)).astype(np.int64)


def cell(x, res: int):
    """Float32 cell choice: ``x (M, 3)`` → ``i0 (M,3) int64``, ``u (M,3) float64``."""
    x32 = np.asarray(x, dtype=np.float32)
    xc = np.minimum(np.maximum(x32, np.float32(0)), np.float32(1))
    pos = xc * np.float32(res)                      # one float32 product, as on the device
    fl = np.minimum(np.floor(pos), np.float32(res - 1))
    u = (pos - fl).astype(np.float64)              # exact in float32
    return fl.astype(np.int64), u


CORNERS = np.array([[c & 1, (c >> 1) & 1, c >> 2] for c in range(8)], dtype=np.int64)


def corners(x, res: int, dense: bool, log2_T: int):
    """Table entries ``idx (M, 8)`` and trilinear weights ``w (M, 8)`` (float64) of ``x (M,3)``."""
    i0, u = cell(x, res)
    ijk = i0[:, None, :] + CORNERS[None, :, :]
    idx = vertex_index(ijk, res, dense, log2_T)
    wsel = np.where(CORNERS[None, :, :] == 1, u[:, None, :], 1.0 - u[:, None, :])
    w = wsel[..., 0] * wsel[..., 1] * wsel[..., 2]
    return idx, w


def window_midpoints(points, valid=None):
    """Twin of ``cl/encoding.cl: window_midpoints``: ``points (N, P, 3)`` (P even) →
    ``(N, P + P/2, 3)`` float32: the given points, then each consecutive pair's midpoint
    ``(p[2s] + p[2s+1]) · 0.5`` in float32 (the kernel's two roundings, so equal bit for
    bit); ``valid (N, P)`` → ``(N, P + P/2)`` bool (a midpoint valid when both ends are), or
    None when ``valid`` is None."""
    p = np.asarray(points, dtype=np.float32)
    if p.ndim != 3 or p.shape[2] != 3 or p.shape[1] % 2:
        raise ValueError(f"points must be (N, P, 3) with P even, got {p.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        mid = (p[:, 0::2] + p[:, 1::2]) * np.float32(0.5)
    out = np.concatenate([p, mid], axis=1)
    if valid is None:
        return out, None
    v = np.asarray(valid).astype(bool)
    return out, np.concatenate([v, v[:, 0::2] & v[:, 1::2]], axis=1)


def prior_sample(grid, points, resolution: int, valid=None) -> np.ndarray:
    """Twin of ``cl/prior.cl: prior_sample``: the dense grid ``grid ((Rp+1)^3,)`` (entry
    ``ix + (Rp+1)·(iy + (Rp+1)·iz)``) trilinearly at ``points (N, P, 3)`` → ``(N, P)``
    float64; NaN coordinates count as 0 (the kernel's clamp), invalid points give 0.  The
    cell choice is the hash grid's float32 one (:func:`cell`), weights and sum in float64."""
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 3 or pts.shape[2] != 3:
        raise ValueError(f"points must be (N, P, 3), got {pts.shape}")
    n, p, _ = pts.shape
    g = np.asarray(grid, dtype=np.float64).ravel()
    R = int(resolution)
    if g.size != (R + 1) ** 3:
        raise ValueError(f"grid must hold (R+1)^3 = {(R + 1) ** 3} values, got {g.size}")
    x = np.where(np.isnan(pts), np.float32(0), pts).reshape(-1, 3)
    idx, w = corners(x, R, True, 0)
    out = (w * g[idx]).sum(axis=1).reshape(n, p)
    if valid is not None:
        out = np.where(np.asarray(valid).astype(bool), out, 0.0)
    return out


def _points_and_mask(points, valid):
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 3 or pts.shape[2] != 3:
        raise ValueError(f"points must be (N, P, 3), got {pts.shape}")
    n, p, _ = pts.shape
    v = np.ones((n, p), dtype=bool) if valid is None else np.asarray(valid).astype(bool)
    return pts, v


def forward(table, points, cfg, valid=None) -> np.ndarray:
    """ψ in float64: ``table (n_params,)``, ``points (N,P,3)`` → ``(N, P·(2F+1)·L·Fdim)``,
    columns ``[point][gamma][level][feature]``; invalid points give zeros."""
    pts, v = _points_and_mask(points, valid)
    n, p, _ = pts.shape
    fd = int(cfg.n_features_per_level)
    lv = levels(cfg)
    tab = np.asarray(table, dtype=np.float64).reshape(-1)
    g = gamma(pts, cfg.n_frequencies, cfg.freq_scale)          # (N,P,G,3)
    G = g.shape[2]
    gflat = g.reshape(-1, 3).astype(np.float32)                 # device γ points are float32
    out = np.zeros((n * p * G, len(lv), fd))
    for l, (res, dense, _, off) in enumerate(lv):
        idx, w = corners(gflat, res, dense, cfg.log2_hashmap_size)
        ent = tab.reshape(-1, fd)[off + idx]                    # (M, 8, fd)
        out[:, l, :] = np.einsum("mc,mcf->mf", w, ent)
    out = out.reshape(n, p, G * len(lv) * fd)
    out[~v] = 0.0
    return out.reshape(n, -1)


def backward(d_out, points, cfg, valid=None) -> np.ndarray:
    """Gradient of ``sum(d_out * ψ)`` w.r.t. the table: ``(n_params,)`` float64.
    ``d_out (N, P·(2F+1)·L·Fdim)`` in the forward's column order."""
    pts, v = _points_and_mask(points, valid)
    n, p, _ = pts.shape
    fd = int(cfg.n_features_per_level)
    lv = levels(cfg)
    g = gamma(pts, cfg.n_frequencies, cfg.freq_scale)
    G = g.shape[2]
    d = np.asarray(d_out, dtype=np.float64).reshape(n, p, G, len(lv), fd).copy()
    d[~v] = 0.0
    d = d.reshape(n * p * G, len(lv), fd)
    gflat = g.reshape(-1, 3).astype(np.float32)
    grad = np.zeros((n_params(cfg) // fd, fd))
    for l, (res, dense, _, off) in enumerate(lv):
        idx, w = corners(gflat, res, dense, cfg.log2_hashmap_size)
        contrib = w[:, :, None] * d[:, None, l, :]               # (M, 8, fd)
        np.add.at(grad, (off + idx).reshape(-1), contrib.reshape(-1, fd))
    return grad.reshape(-1)
