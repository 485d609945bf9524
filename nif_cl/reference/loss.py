"""Float64 NumPy twin of the multi-task loss inside ``cl/mlp.cl`` (see
:mod:`nif_cl.nn.loss` for the definitions, targets layout and the choices made).

Per sample ``s`` (weight ``w_s``, 1 without weights), with ``z`` the raw head outputs:

* occlusion (all good samples): ``BCE(z0, y) = max(z0,0) - z0*y + log1p(exp(-|z0|))``;
* distance (hits): ``d = relu(z1)`` or ``max_distance*sigmoid(z1)``; ``log_mse``:
  ``(log(d+eps) - log(D+eps))^2``; ``mse``: ``((d - D)/max_distance)^2`` (with a sigmoid
  head the target is clamped to ``[0, max_distance]``);
* normal (hits): ``1 - <n/sqrt(|n|^2+e^2), t/sqrt(|t|^2+e^2)>``;
* albedo (hits): ``mean_c |sigmoid(z_c) - t_c|``;
* material (hits): softmax cross-entropy of the ``M`` logits against the label.

``L_i = sum_s w_s l_i(s) / sum_s w_s`` over the samples task ``i`` counts on (all good
samples for occlusion, good hits for the others); a task with no such sample (zero
weight sum) contributes nothing to the total, and its ``s_i`` gets no gradient.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..nn.loss import N_HEAD_COLUMNS, OUTPUT_COLUMNS, TARGET_SLICES

# columns of the network's output row z and of the target row t (nif_cl.nn.loss)
_ZO, _ZD, _ZN, _ZA = (OUTPUT_COLUMNS[k] for k in ("occlusion", "distance", "normal", "albedo"))
_ZM = OUTPUT_COLUMNS["material"]
_TH, _TD, _TN, _TA = (TARGET_SLICES[k] for k in ("hit", "distance", "normal", "albedo"))

__all__ = ["TASKS", "KIND", "LossResult", "sample_ok", "per_sample", "loss_and_grad"]

TASKS = ("occlusion", "distance", "normal", "albedo", "material")
#: uncertainty-weighting factor k_i: 1 for classification, 0.5 for regression.
KIND = np.array([1.0, 0.5, 0.5, 0.5, 1.0])


@dataclass
class LossResult:
    L: np.ndarray          # (5,) task means
    terms: np.ndarray      # (5,) weighted contributions to the total
    total: float
    sum_w: float           # weight sum over good samples
    sum_w_hit: float       # weight sum over good hit samples
    n_bad: int             # samples excluded as bad
    dz: np.ndarray         # (N, n_out) dTotal/dz_out
    d_log_vars: np.ndarray  # (5,)
    per_sample: np.ndarray  # (N, 5) unweighted l_i(s), zero where not counted


def sample_ok(x, targets, labels, weights, n_materials):
    """The kernel's "good sample" test: every used value finite, weight >= 0, and on a
    hit (``targets[:,0] > 0.5``) a distance >= 0 and a label in ``[0, M)``."""
    x = np.asarray(x, dtype=np.float64)
    t = np.asarray(targets, dtype=np.float64)
    lab = np.asarray(labels)
    ok = np.isfinite(x).all(1) & np.isfinite(t[:, _TH])
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64)
        ok &= np.isfinite(w) & (w >= 0)
    with np.errstate(invalid="ignore"):
        hit = t[:, _TH] > 0.5
        hit_ok = (np.isfinite(t[:, _TD:_TA.stop]).all(1) & (t[:, _TD] >= 0) & (lab >= 0)
                  & (lab < n_materials))
    ok &= ~hit | hit_ok
    return ok


def _sigmoid(z):
    return 0.5 * (1.0 + np.tanh(0.5 * z))


def per_sample(z, targets, labels, net_cfg, loss_cfg):
    """Unweighted per-sample losses ``l (N,5)`` and their gradients ``g (N, n_out)`` with
    respect to the raw outputs, per task (``g[i]`` is task ``i``'s ``(N, n_out)``)."""
    z = np.asarray(z, dtype=np.float64)
    t = np.nan_to_num(np.asarray(targets, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    n, n_out = z.shape
    m = n_out - N_HEAD_COLUMNS
    lab = np.clip(np.asarray(labels).astype(np.int64), 0, m - 1)
    l = np.zeros((n, 5))
    g = np.zeros((5, n, n_out))
    # occlusion
    y = t[:, _TH]
    zo = z[:, _ZO]
    l[:, 0] = np.maximum(zo, 0) - zo * y + np.log1p(np.exp(-np.abs(zo)))
    g[0, :, _ZO] = _sigmoid(zo) - y
    # distance
    zd = z[:, _ZD]
    big_d = t[:, _TD]
    if net_cfg.distance_activation == "relu":
        d = np.maximum(zd, 0.0)
        dd = (zd > 0).astype(np.float64)
    else:
        sg = _sigmoid(zd)
        d = net_cfg.max_distance * sg
        dd = net_cfg.max_distance * sg * (1 - sg)
        big_d = np.clip(big_d, 0.0, net_cfg.max_distance)
    mode = loss_cfg.resolved_distance_loss(net_cfg.distance_activation)
    if mode == "log_mse":
        eps = loss_cfg.distance_eps
        r = np.log(d + eps) - np.log(np.maximum(big_d, 0.0) + eps)
        l[:, 1] = r * r
        g[1, :, _ZD] = 2 * r / (d + eps) * dd
    else:
        r = (d - big_d) / net_cfg.max_distance
        l[:, 1] = r * r
        g[1, :, _ZD] = 2 * r / net_cfg.max_distance * dd
    # normal
    e2 = loss_cfg.normal_eps ** 2
    nv = z[:, _ZN]
    nn = np.sqrt((nv * nv).sum(1) + e2)
    u = nv / nn[:, None]
    tv = t[:, _TN]
    tn = tv / np.sqrt((tv * tv).sum(1) + e2)[:, None]
    c = (u * tn).sum(1)
    l[:, 2] = 1 - c
    g[2, :, _ZN] = -(tn - c[:, None] * u) / nn[:, None]
    # albedo
    a = _sigmoid(z[:, _ZA])
    diff = a - t[:, _TA]
    l[:, 3] = np.abs(diff).mean(1)
    g[3, :, _ZA] = np.sign(diff) * a * (1 - a) / 3.0
    # material
    zl = z[:, _ZM]
    zmax = zl.max(1, keepdims=True)
    ex = np.exp(zl - zmax)
    se = ex.sum(1, keepdims=True)
    lse = (zmax + np.log(se))[:, 0]
    l[:, 4] = lse - zl[np.arange(n), lab]
    p = ex / se
    p[np.arange(n), lab] -= 1.0
    g[4, :, _ZM] = p
    return l, g


def loss_and_grad(z, targets, labels, log_vars, net_cfg, loss_cfg, weights=None, ok=None):
    """Batch loss terms and ``dTotal/dz``, ``dTotal/ds``; see the module docstring."""
    z = np.asarray(z, dtype=np.float64)
    n = z.shape[0]
    t = np.asarray(targets, dtype=np.float64)
    if ok is None:
        ok = np.ones(n, bool)
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    w = np.where(ok, np.nan_to_num(w), 0.0)
    with np.errstate(invalid="ignore"):
        hit = ok & (np.nan_to_num(t[:, _TH]) > 0.5)
    l, g = per_sample(z, targets, labels, net_cfg, loss_cfg)
    counted = np.stack([ok] + [hit] * 4, axis=1)  # (N,5)
    wc = np.where(counted, w[:, None], 0.0)
    sums = wc.sum(0)
    s = np.asarray(log_vars, dtype=np.float64)
    active = sums > 0
    big_l = np.where(active, (wc * l).sum(0) / np.where(active, sums, 1.0), 0.0)
    if loss_cfg.weighting == "uncertainty":
        prio = np.asarray(loss_cfg.task_priorities, dtype=np.float64)
        floor = np.asarray(loss_cfg.loss_floors, dtype=np.float64)
        with np.errstate(divide="ignore"):
            s_min = np.where(floor > 0, np.log(2 * KIND * floor), -np.inf)
        se = np.maximum(s, s_min)           # below its floor s_i is constant: gradient 0
        lam = prio * KIND * np.exp(-se)
        terms = np.where(active, lam * big_l + 0.5 * prio * se, 0.0)
        d_s = np.where(active & (s > s_min), -lam * big_l + 0.5 * prio, 0.0)
    else:
        lam = np.asarray(loss_cfg.fixed_weights, dtype=np.float64)
        terms = np.where(active, lam * big_l, 0.0)
        d_s = np.zeros(5)
    coef = np.where(active, lam / np.where(active, sums, 1.0), 0.0)  # (5,)
    dz = np.einsum("i,ni,inj->nj", coef, wc, g)
    return LossResult(L=big_l, terms=terms, total=float(terms.sum()), sum_w=float(sums[0]),
                      sum_w_hit=float(sums[1]), n_bad=int((~ok).sum()), dz=dz,
                      d_log_vars=d_s, per_sample=np.where(counted, l, 0.0))
