"""Composition of deformations (:class:`Compose`: ``y = d2(d1(x))``, parameters
concatenated, Jacobian by the chain rule)."""
from __future__ import annotations

import numpy as np

from .base import Deformation, Parameter, _register, deformation_from_json

__all__ = ["Compose"]


@_register
class Compose(Deformation):
    """``Compose(d1, d2, ...)``: apply ``d1``, then ``d2``, … (``y = d2(d1(x))``).

    Parameters are concatenated in order, renamed ``"{family}{i}.{name}"`` (``i`` the
    position, e.g. ``twist0.angle``, ``bend1.angle``).  Jacobian by the chain rule
    (``J = J_2(d1(x)) · J_1(x)``); the inverse applies the components' inverses in reverse
    order (each with its own check).  Identity pose: the components' identity poses, or
    ``None`` if one has none.
    """

    name = "compose"

    def __init__(self, *deformations):
        if len(deformations) == 1 and isinstance(deformations[0], (list, tuple)):
            deformations = tuple(deformations[0])
        if not deformations:
            raise ValueError("Compose needs at least one deformation")
        for i, d in enumerate(deformations):
            if not isinstance(d, Deformation):
                raise ValueError(f"Compose: argument {i} is not a Deformation ({d!r})")
        self.deformations = tuple(deformations)
        params, self._slices, o = [], [], 0
        for i, d in enumerate(self.deformations):
            for p in d.parameters:
                params.append(Parameter(f"{d.name}{i}.{p.name}", p.low, p.high, p.default))
            self._slices.append(slice(o, o + d.P))
            o += d.P
        self._parameters = tuple(params)

    def identity_theta(self):
        parts = [d.identity_theta() for d in self.deformations]
        if any(p is None for p in parts):
            return None
        return np.concatenate([np.asarray(p, dtype=np.float64) for p in parts])

    def _args(self):
        return {"deformations": [d.to_json() for d in self.deformations]}

    @classmethod
    def _from_args(cls, args):
        return cls(*[deformation_from_json(d) for d in args.get("deformations", [])])

    def _check_theta(self, th):
        for d, sl in zip(self.deformations, self._slices):
            d._check_theta(th[:, sl])

    def _forward(self, x, th):
        for d, sl in zip(self.deformations, self._slices):
            x = d._forward(x, th[:, sl])
        return x

    def _jacobian(self, x, th):
        J = None
        for d, sl in zip(self.deformations, self._slices):
            Jd = d._jacobian(x, th[:, sl])
            J = Jd if J is None else Jd @ J
            x = d._forward(x, th[:, sl])
        return J

    def _inverse(self, y, th, tol, max_iter):
        for d, sl in reversed(list(zip(self.deformations, self._slices))):
            y = d._inverse(y, th[:, sl], tol, max_iter)
        return y
