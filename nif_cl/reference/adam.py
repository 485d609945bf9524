"""Float64 NumPy twin of ``cl/adam.cl`` and of the host-side learning-rate schedule.

Written from the formulas in :mod:`nif_cl.nn.optim`'s docstring, independently of that module,
so the tests cross-check both.
"""
from __future__ import annotations

import math

import numpy as np


def lr_schedule(k: int, lr: float, schedule: str = "constant", decay_rate: float = 0.33,
                decay_interval: int = 10000, decay_start: int = 0, warmup_steps: int = 0,
                total_steps: int = 0, min_lr_factor: float = 0.0) -> float:
    """Learning rate of the step with 0-based index ``k``."""
    if schedule == "constant":
        out = lr
    elif schedule == "exponential":
        n = max(0, k - decay_start) // decay_interval
        out = lr * decay_rate ** n
    elif schedule == "cosine":
        s = (k - warmup_steps) / float(total_steps - warmup_steps)
        s = min(max(s, 0.0), 1.0)
        lo = min_lr_factor * lr
        out = lo + (lr - lo) * 0.5 * (1.0 + math.cos(math.pi * s))
    else:
        raise ValueError(f"unknown schedule {schedule!r}")
    if warmup_steps > 0:
        out *= min(1.0, (k + 1) / warmup_steps)
    return out


def schedule_of(cfg, k: int) -> float:
    """:func:`lr_schedule` with the fields of an ``OptimizerConfig``-like object."""
    return lr_schedule(k, cfg.learning_rate, cfg.schedule, cfg.decay_rate, cfg.decay_interval,
                       cfg.decay_start, cfg.warmup_steps, cfg.total_steps, cfg.min_lr_factor)


class AdamReference:
    """Float64 Adam with bias correction, decoupled weight decay on a mask, and the guard.

    ``decay`` is a per-parameter array of weight-decay coefficients (0 where none).
    """

    def __init__(self, n: int, beta1=0.9, beta2=0.99, eps=1e-15, decay=None):
        self.m = np.zeros(n)
        self.v = np.zeros(n)
        self.beta1, self.beta2, self.eps = float(beta1), float(beta2), float(eps)
        self.decay = np.zeros(n) if decay is None else np.asarray(decay, dtype=np.float64)
        self.applied = 0
        self.skipped = 0

    def step(self, params, grads, lr: float, loss=None):
        """Returns ``(new_params, applied)``; ``params`` is not modified in place."""
        p = np.asarray(params, dtype=np.float64)
        g = np.asarray(grads, dtype=np.float64)
        if not np.all(np.isfinite(g)) or (loss is not None and not np.isfinite(loss)):
            self.skipped += 1
            return p.copy(), False
        self.applied += 1
        t = self.applied
        self.m = self.beta1 * self.m + (1 - self.beta1) * g
        self.v = self.beta2 * self.v + (1 - self.beta2) * g * g
        mhat = self.m / (1 - self.beta1 ** t)
        vhat = self.v / (1 - self.beta2 ** t)
        new = p - lr * self.decay * p - lr * mhat / (np.sqrt(vhat) + self.eps)
        return new, True
