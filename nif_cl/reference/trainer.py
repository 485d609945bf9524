"""Float64 NumPy twin of one :class:`nif_cl.nn.field.NeuralField` training step: ψ forward,
flags, MLP forward + multi-task loss + backward, ψ backward, guarded Adam — composed from
the component twins (:mod:`.encoding`, :mod:`.mlp`, :mod:`.loss`, :mod:`.adam`).

The flat parameter layout is rebuilt here from the configs (block sizes from the twins,
the same ``ParameterLayout`` rules: blocks ``"encoding"``, ``"mlp"``, ``"loss"`` in that
order, 16-float alignment), so a test can cross-check it against the device model's.

Conventions shared with the device trainer (see :mod:`nif_cl.nn.field`):

* invalid point slots are zeroed before anything else (their features are 0 and they get no
  gradient); flags default to all ones and fill the ``n_flags`` columns after the encoding;
* a batch with a bad sample (non-finite used value etc., :func:`.loss.sample_ok`) has a NaN
  total, exactly like the kernel's flag, so the Adam guard skips that step; a non-finite
  gradient entry does the same;
* step ``k`` (0-based, skipped steps counted) uses ``optimizer.lr_at(k)`` from the config's
  schedule (:func:`.adam.schedule_of`).
"""
from __future__ import annotations

import numpy as np

from ..nn.params import ParameterLayout
from . import adam as ref_adam
from . import encoding as ref_enc
from . import mlp as ref_mlp

__all__ = ["reference_layout", "ReferenceTrainer"]


def reference_layout(config) -> ParameterLayout:
    """The flat layout of a ``FieldConfig``'s model, from the twins' block sizes."""
    net = config.resolved_network()
    lay = ParameterLayout()
    ne = ref_enc.n_params(config.encoding)
    lay.add("encoding", ne, None, [("encoding.tables", 0, ne, "hash_tables")])
    ml = ref_mlp.layout(net)
    parts = [("mlp.weights", 0, ml.n_weights, "mlp_weights")]
    if ml.bias:
        parts.append(("mlp.biases", ml.n_weights, ml.n_params - ml.n_weights, "mlp_biases"))
    lay.add("mlp", ml.n_params, None, parts)
    lay.add("loss", 5, None, [("loss.log_vars", 0, 5, "loss_log_vars")])
    return lay


class ReferenceTrainer:
    """Float64 trainer over the flat parameter vector ``params`` (``layout.n_params``
    floats, e.g. ``NeuralField.get_params()``), with its own Adam moments (zero at start)."""

    def __init__(self, config, params):
        self.config = config
        self.net = config.resolved_network()
        self.layout = reference_layout(config)
        p = np.asarray(params, dtype=np.float64).reshape(-1)
        if p.size != self.layout.n_params:
            raise ValueError(f"params must have {self.layout.n_params} floats, got {p.size}")
        self.params = p.copy()
        oc = config.optimizer
        decay = self.layout.group_mask(oc.weight_decay_groups) * float(oc.weight_decay)
        self.adam = ref_adam.AdamReference(p.size, oc.beta1, oc.beta2, oc.epsilon, decay=decay)
        self.step_count = 0

    def _block(self, name, a=None):
        b = self.layout[name]
        return (self.params if a is None else a)[b.offset:b.end]

    def inputs(self, points, valid=None, flags=None):
        """``(points float32 zeroed where invalid, valid bool, x (N, n_in) float64)``."""
        c = self.config
        p = np.array(points, dtype=np.float32)
        n = p.shape[0]
        v = np.ones((n, c.n_points), bool) if valid is None else np.asarray(valid).astype(bool)
        p[~v] = 0.0
        f = np.ones((n, c.n_flags)) if flags is None else np.asarray(flags, dtype=np.float64)
        feats = ref_enc.forward(self._block("encoding"), p, c.encoding, v)
        return p, v, np.concatenate([feats, f.reshape(n, c.n_flags)], axis=1)

    def forward_backward(self, points, valid, flags, targets, labels, weights=None):
        """Loss and the flat float64 gradient at the current parameters (no update).
        Returns ``(LossResult, grads (n,), total)``; ``total`` is NaN on a bad batch."""
        c = self.config
        p, v, x = self.inputs(points, valid, flags)
        r = ref_mlp.train_step(self._block("mlp"), self._block("loss"), self.net, c.loss, x,
                               targets, labels, weights)
        g = np.zeros_like(self.params)
        self._block("mlp", g)[:] = r["grad"]
        self._block("loss", g)[:] = r["grad_log_vars"]
        d_enc = r["d_inputs"][:, :c.n_encoded]
        self._block("encoding", g)[:] = ref_enc.backward(d_enc, p, c.encoding, v)
        res = r["loss"]
        total = res.total if res.n_bad == 0 else float("nan")
        return res, g, total

    def step(self, points, valid, flags, targets, labels, weights=None):
        """One guarded training step.  Returns a dict: ``loss`` (LossResult before the
        update), ``total`` (NaN when the batch is flagged), ``grads``, ``applied``, ``lr``."""
        res, g, total = self.forward_backward(points, valid, flags, targets, labels, weights)
        lr = ref_adam.schedule_of(self.config.optimizer, self.step_count)
        new, applied = self.adam.step(self.params, g, lr, loss=total)
        self.params = new
        self.step_count += 1
        return {"loss": res, "total": total, "grads": g, "applied": applied, "lr": lr}
