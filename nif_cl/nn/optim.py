"""Adam on the device over the model's one flat parameter buffer (docs/design.md §11).

One kernel updates every block of the flat ``params`` buffer (MLP weights, hash tables, loss
log-variances; see :mod:`nif_cl.nn.params`).  Choices (tiny-cuda-nn defaults where it has one):

* Adam with bias correction: ``m ← β1·m + (1−β1)·g``, ``v ← β2·v + (1−β2)·g²``,
  ``p ← p − lr·wd·p − lr·m̂/(√v̂ + ε)`` with ``m̂ = m/(1−β1^t)``, ``v̂ = v/(1−β2^t)``;
  ``β1 = 0.9``, ``β2 = 0.99``, ``ε = 1e−15`` (tcnn), ``lr = 1e−2`` (Instant-NGP's value for
  hash grids + small MLPs).
* Decoupled weight decay (AdamW style, the ``lr·wd·p`` term, using the *scheduled* lr and the
  parameter value before the step) only on the blocks whose group is listed in
  ``weight_decay_groups`` (default ``("mlp_weights",)``); ``weight_decay = 0`` by default.
* Learning-rate schedule, evaluated on the host for each call of :meth:`Adam.step` from the
  0-based number ``k`` of ``step()`` calls before it (skipped steps count: the host never
  waits for the device to know):

  - ``"constant"``: ``lr``;
  - ``"exponential"``: ``lr · decay_rate^floor(max(0, k − decay_start) / decay_interval)``;
  - ``"cosine"``: ``lr_min + (lr − lr_min)·(1 + cos(π·s))/2`` with
    ``s = clip((k − warmup_steps)/(total_steps − warmup_steps), 0, 1)`` and
    ``lr_min = min_lr_factor·lr``;
  - every schedule is multiplied by a linear warm-up ``min(1, (k+1)/warmup_steps)`` when
    ``warmup_steps > 0``.
* Non-finite guard: before the update a kernel scans ``grads`` (and the loss scalar when
  given, a float on the device) for NaN/Inf and flags the step in a device int; the update
  kernel then leaves params and moments untouched.  No host sync per step.  The bias
  correction counts only applied steps (kept on the device).  :meth:`Adam.last_step_was_finite`
  and :attr:`Adam.skipped_steps` read the flag (a sync).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import runtime
from ..config import Config
from .params import ParameterLayout, ParameterStore, as_buffer

__all__ = ["OptimizerConfig", "Adam", "SCHEDULES"]

SCHEDULES = ("constant", "exponential", "cosine")


def _real(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


@dataclass(frozen=True)
class OptimizerConfig(Config):
    """Adam configuration (defaults in the module docstring).

    Fields: ``learning_rate`` (1e-2), ``beta1`` (0.9), ``beta2`` (0.99), ``epsilon`` (1e-15),
    ``weight_decay`` (0.0), ``weight_decay_groups`` (``("mlp_weights",)``), ``schedule``
    (``"constant" | "exponential" | "cosine"``), ``decay_rate`` (0.33), ``decay_interval``
    (10000), ``decay_start`` (0), ``warmup_steps`` (0), ``total_steps`` (0; cosine needs it
    > ``warmup_steps``), ``min_lr_factor`` (0.0).  Numbers may be Python or numpy scalars;
    they are stored as Python ``float`` (float fields) and ``int`` (integer fields), so
    :meth:`to_json` always works.  Dicts and JSON: :class:`nif_cl.config.Config`, tagged
    ``"otype": "Adam"``.
    """

    TYPE = "Adam"

    learning_rate: float = 1e-2
    beta1: float = 0.9
    beta2: float = 0.99
    epsilon: float = 1e-15
    weight_decay: float = 0.0
    weight_decay_groups: tuple = ("mlp_weights",)
    schedule: str = "constant"
    decay_rate: float = 0.33
    decay_interval: int = 10000
    decay_start: int = 0
    warmup_steps: int = 0
    total_steps: int = 0
    min_lr_factor: float = 0.0

    def __post_init__(self):
        groups = self.weight_decay_groups
        if isinstance(groups, str):
            groups = (groups,)
        try:
            groups = tuple(groups)
        except TypeError:
            raise ValueError(f"OptimizerConfig.weight_decay_groups must be a list of group names, "
                             f"got {self.weight_decay_groups!r}") from None
        if not all(isinstance(g, str) and g for g in groups):
            raise ValueError(f"OptimizerConfig.weight_decay_groups must hold non-empty strings, got {groups!r}")
        object.__setattr__(self, "weight_decay_groups", groups)

        def need(name, ok, what):
            v = getattr(self, name)
            if not ok(v):
                raise ValueError(f"OptimizerConfig.{name} must be {what}, got {v!r}")
            if _int(v) and isinstance(getattr(type(self), name), int):
                object.__setattr__(self, name, int(v))     # numpy ints -> int
            elif _real(v):
                object.__setattr__(self, name, float(v))   # numpy floats / ints -> float

        fin = lambda v: _real(v) and math.isfinite(v)  # noqa: E731
        need("learning_rate", lambda v: fin(v) and v > 0, "a finite number > 0")
        need("beta1", lambda v: fin(v) and 0 <= v < 1, "in [0, 1)")
        need("beta2", lambda v: fin(v) and 0 <= v < 1, "in [0, 1)")
        need("epsilon", lambda v: fin(v) and v > 0, "a finite number > 0")
        need("weight_decay", lambda v: fin(v) and v >= 0, "a finite number >= 0")
        need("schedule", lambda v: v in SCHEDULES, f"one of {SCHEDULES}")
        need("decay_rate", lambda v: fin(v) and 0 < v <= 1, "in (0, 1]")
        need("decay_interval", lambda v: _int(v) and v >= 1, "an integer >= 1")
        need("decay_start", lambda v: _int(v) and v >= 0, "an integer >= 0")
        need("warmup_steps", lambda v: _int(v) and v >= 0, "an integer >= 0")
        need("total_steps", lambda v: _int(v) and v >= 0, "an integer >= 0")
        need("min_lr_factor", lambda v: fin(v) and 0 <= v <= 1, "in [0, 1]")
        if self.schedule == "cosine" and self.total_steps <= self.warmup_steps:
            raise ValueError(f"OptimizerConfig: schedule 'cosine' needs total_steps > warmup_steps "
                             f"(got total_steps={self.total_steps}, warmup_steps={self.warmup_steps})")

    def lr_at(self, k: int) -> float:
        """Learning rate of the step with 0-based index ``k`` (module docstring)."""
        if not _int(k) or k < 0:
            raise ValueError(f"step index must be an integer >= 0, got {k!r}")
        lr = float(self.learning_rate)
        if self.schedule == "exponential":
            lr *= float(self.decay_rate) ** (max(0, k - self.decay_start) // self.decay_interval)
        elif self.schedule == "cosine":
            s = (k - self.warmup_steps) / (self.total_steps - self.warmup_steps)
            s = min(1.0, max(0.0, s))
            lo = self.min_lr_factor * lr
            lr = lo + (lr - lo) * 0.5 * (1.0 + math.cos(math.pi * s))
        if self.warmup_steps > 0:
            lr *= min(1.0, (k + 1) / self.warmup_steps)
        return lr


class Adam:
    """Adam over one flat parameter buffer (module docstring).

    ``Adam(config, store)`` with a :class:`~nif_cl.nn.params.ParameterStore` (then
    :meth:`step` and :meth:`zero_grad` use its buffers by default), or
    ``Adam(config, layout, queue)`` with a :class:`~nif_cl.nn.params.ParameterLayout` and
    buffers passed to each call.
    """

    def __init__(self, config: OptimizerConfig | None, layout, queue=None):
        import pyopencl.array as cla

        self.config = config if config is not None else OptimizerConfig()
        if not isinstance(self.config, OptimizerConfig):
            raise TypeError(f"config must be an OptimizerConfig, got {type(self.config).__name__}")
        self.store = None
        if isinstance(layout, ParameterStore):
            self.store = layout
            queue = layout.queue if queue is None else queue
            layout = layout.layout
        if not isinstance(layout, ParameterLayout):
            raise TypeError(f"expected a ParameterLayout or ParameterStore, got {type(layout).__name__}")
        self.layout = layout
        self.queue = runtime.get_queue(queue)
        self.info = runtime.device_info(self.queue)
        self.n = layout.n_params
        if self.n < 1:
            raise ValueError("the parameter layout is empty: nothing to optimize")
        prg = runtime.build_program(self.queue, "adam.cl")
        q = self.queue
        self.m = cla.zeros(q, self.n, np.float32)
        self.v = cla.zeros(q, self.n, np.float32)
        self._state = cla.to_device(q, np.array([-1, 0], dtype=np.int32))
        self._dummy = cla.zeros(q, 1, np.float32)
        self._attempts = 0
        # decay segments: runs of equal weight decay tiling [0, n)
        unknown = [g for g in self.config.weight_decay_groups if g not in layout.groups]
        self.unknown_decay_groups = tuple(unknown)  # allowed (a model may lack a group); kept for inspection
        mask = layout.group_mask(self.config.weight_decay_groups)
        wd = np.where(mask, np.float32(self.config.weight_decay), np.float32(0)).astype(np.float32)
        change = np.flatnonzero(np.diff(wd)) + 1
        ends = np.concatenate([change, [self.n]]).astype(np.int32)
        starts = np.concatenate([[0], change])
        self._seg_end = cla.to_device(q, ends)
        self._seg_wd = cla.to_device(q, wd[starts].astype(np.float32))
        self._n_seg = int(ends.size)
        # work split: contiguous chunks on CPUs, one float per work-item elsewhere
        if self.info.is_cpu:
            nw = max(1, 4 * self.info.compute_units)
            chunk = -(-self.n // nw)
            self._chunk = max(16, -(-chunk // 16) * 16)
        else:
            self._chunk = 1
        self._items = -(-self.n // self._chunk)
        # CPU: one work-item per work-group, so the few chunk owners spread over the cores;
        # elsewhere the driver picks the work-group size
        local = 1 if self.info.is_cpu else runtime.DRIVER_LOCAL
        self._k_check = runtime.Launcher(prg, "adam_check", q, local_size=local)
        self._k_update = runtime.Launcher(prg, "adam_update", q, local_size=local)
        b1, b2 = float(self.config.beta1), float(self.config.beta2)
        self._consts = (np.float32(b1), np.float32(b2), np.float32(1.0 - b1), np.float32(1.0 - b2),
                        np.float32(math.log(b1) if b1 > 0 else -np.inf),
                        np.float32(math.log(b2) if b2 > 0 else -np.inf),
                        np.float32(self.config.epsilon))

    # -------------------------------------------------------------- buffers
    def _bufs(self, params, grads):
        if params is None or grads is None:
            if self.store is None:
                raise ValueError("pass params and grads (this Adam was made from a layout, not a store)")
            params = self.store.params if params is None else params
            grads = self.store.grads if grads is None else grads
        for name, a in (("params", params), ("grads", grads)):
            size = a.size // 4 if not hasattr(a, "dtype") else a.size
            if hasattr(a, "dtype") and a.dtype != np.float32:
                raise ValueError(f"{name} must be float32, got {a.dtype}")
            if size < self.n:
                raise ValueError(f"{name} holds {size} floats, the layout needs {self.n}")
        return as_buffer(params), as_buffer(grads)

    # -------------------------------------------------------------- API
    @property
    def step_count(self) -> int:
        """Number of :meth:`step` calls (applied or skipped)."""
        return self._attempts

    def lr_at(self, k: int) -> float:
        return self.config.lr_at(k)

    @property
    def current_lr(self) -> float:
        """The learning rate the next :meth:`step` will use."""
        return self.config.lr_at(self._attempts)

    def step(self, params=None, grads=None, loss=None, wait_for=None):
        """Enqueue one guarded Adam step; returns the update's event (no host sync).

        ``loss``: optional device scalar (``pyopencl.array.Array`` float32, element 0 is read)
        checked with the gradients.
        """
        pbuf, gbuf = self._bufs(params, grads)
        if loss is None:
            lbuf, has_loss = self._dummy.data, 0
        else:
            if getattr(loss, "dtype", np.float32) != np.float32:
                raise ValueError(f"loss must be a float32 device scalar, got {loss.dtype}")
            lbuf, has_loss = as_buffer(loss), 1
        k = self._attempts
        if k >= 2**31 - 2:
            raise OverflowError("step counter exceeds int32")
        lr = self.config.lr_at(k)
        q = self.queue
        ev = self._k_check(q, self._items, gbuf, np.int32(self.n), lbuf,
                           np.int32(has_loss), self._state.data, np.int32(k),
                           np.int32(self._chunk), wait_for=wait_for)
        ev = self._k_update(q, self._items, pbuf, gbuf, self.m.data, self.v.data,
                            np.int32(self.n), self._state.data, np.int32(k), np.float32(lr),
                            *self._consts, self._seg_end.data, self._seg_wd.data,
                            np.int32(self._n_seg), np.int32(self._chunk), wait_for=[ev])
        self._attempts += 1
        return ev

    def zero_grad(self, grads=None, wait_for=None):
        """Enqueue ``grads[:] = 0`` (the store's grads by default); returns the event."""
        import pyopencl as cl

        if grads is None:
            if self.store is None:
                raise ValueError("pass grads (this Adam was made from a layout, not a store)")
            grads = self.store.grads
        buf = as_buffer(grads)
        return cl.enqueue_fill_buffer(self.queue, buf, np.float32(0), 0, 4 * self.n, wait_for=wait_for)

    def _read_state(self):
        return self._state.get(queue=self.queue)

    def last_step_was_finite(self) -> bool:
        """False when the latest :meth:`step` was skipped for NaN/Inf (syncs with the device).
        True before any step."""
        if self._attempts == 0:
            return True
        return int(self._read_state()[0]) != self._attempts - 1

    @property
    def skipped_steps(self) -> int:
        """How many steps were skipped for non-finite gradients or loss (syncs)."""
        return int(self._read_state()[1])

    @property
    def applied_steps(self) -> int:
        """How many steps changed the parameters (the ``t`` of the bias correction; syncs)."""
        return self._attempts - self.skipped_steps

    # -------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """Host copy of everything needed to resume: moments, counters, config, layout."""
        st = self._read_state()
        return {
            "config": self.config.to_dict(),
            "layout": self.layout.to_dict(),
            "m": self.m.get(queue=self.queue).copy(),
            "v": self.v.get(queue=self.queue).copy(),
            "step_count": int(self._attempts),
            "bad_attempt": int(st[0]),
            "skipped_steps": int(st[1]),
        }

    def load_state_dict(self, d: dict) -> None:
        """Restore :meth:`state_dict` output (the layout must match; the config is not changed)."""
        lay = ParameterLayout.from_dict(d["layout"]) if isinstance(d.get("layout"), dict) else d.get("layout")
        if lay is not None and lay != self.layout:
            raise ValueError("optimizer state was saved for a different parameter layout")
        m = np.ascontiguousarray(d["m"], dtype=np.float32).reshape(-1)
        v = np.ascontiguousarray(d["v"], dtype=np.float32).reshape(-1)
        if m.size != self.n or v.size != self.n:
            raise ValueError(f"optimizer moments have {m.size}/{v.size} floats, the layout has {self.n}")
        steps, skipped = int(d["step_count"]), int(d["skipped_steps"])
        bad = int(d.get("bad_attempt", -1))
        if steps < 0 or not (0 <= skipped <= steps) or bad >= steps:
            raise ValueError(f"inconsistent optimizer counters: step_count={steps}, "
                             f"skipped_steps={skipped}, bad_attempt={bad}")
        self.m.set(m, queue=self.queue)
        self.v.set(v, queue=self.queue)
        self._state.set(np.array([bad, skipped], dtype=np.int32), queue=self.queue)
        self._attempts = steps
