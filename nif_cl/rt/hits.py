"""The hit record: one type for the answers of every ray query in nif_cl.

:class:`HitRecord` is what the exact tracer (:func:`nif_cl.rt.trace.trace_reference`), the
model (:meth:`nif_cl.model.Model.intersect` / ``trace``) and the query engine return, and
what images are made from (:meth:`nif_cl.evaluation.render.Image.from_query`).  It is a
``dict`` of host arrays (``rec["t"]``, ``for k in rec``, ``dict(rec)`` work as before) that
also reads and writes its entries as attributes (``rec.t``).  Entries (``n`` rays):

* ``hit (n,) bool``; ``t (n,) float64`` distance along the unit ray, ``inf`` on a miss;
* ``normal (n, 3)`` deformed unit shading normal, 0 on a miss; ``albedo (n, 3)`` in
  ``[0, 1]``, 0 on a miss; ``material (n,) int32``, ``-1`` on a miss — absent from the
  records of ``shade=False`` queries;
* the exact tracer adds ``tri (n,) int32`` (``-1``), ``bary (n, 3) float32`` (weights of the
  triangle's vertices 0, 1, 2) and ``position (n, 3)`` (``o + t d``).

A miss is ``t = inf`` and id ``-1`` (CONVENTIONS).  Any-hit queries (``occluded``) return a
plain ``(n,) bool`` array, not a record.
"""
from __future__ import annotations

import numpy as np

__all__ = ["HitRecord", "SHADING_FIELDS"]

#: the entries every shaded record has, in this order
SHADING_FIELDS = ("hit", "t", "normal", "albedo", "material")


class HitRecord(dict):
    """Per-ray answers (module docstring): a dict with attribute access."""

    __slots__ = ()

    def __getattr__(self, name):
        try:
            return self[name]
        except KeyError:
            raise AttributeError(f"this HitRecord has no entry {name!r} (entries: "
                                 f"{', '.join(self)})") from None

    def __setattr__(self, name, value):
        self[name] = value

    def __repr__(self):
        n = len(self["hit"]) if "hit" in self else 0
        return f"HitRecord({n} rays, {int(np.count_nonzero(self.get('hit', ())))} hits; " \
               f"{', '.join(self)})"

    @classmethod
    def misses(cls, n: int, shade: bool = True) -> "HitRecord":
        """A record of ``n`` misses (``shade``: with the shading entries)."""
        rec = cls(hit=np.zeros(n, bool), t=np.full(n, np.inf))
        if shade:
            rec.update(normal=np.zeros((n, 3)), albedo=np.zeros((n, 3)),
                       material=np.full(n, -1, np.int32))
        return rec
