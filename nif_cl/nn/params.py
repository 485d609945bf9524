"""One flat parameter buffer for a whole model, and the layout of its blocks.

The contract every trainable component (encoding, MLP, loss) follows
--------------------------------------------------------------------

* **One buffer.**  All trainable parameters of a model live in ONE flat ``float32`` device
  buffer ``params``; their gradients live in ONE flat ``float32`` buffer ``grads`` of the
  same size (same indexing).  There are no sub-buffers (``clCreateSubBuffer`` alignment
  rules differ between devices).
* **Blocks.**  A component owns one contiguous block ``[offset, offset + n_params)`` of both
  buffers.  Its kernels take the *whole* buffers plus an ``int offset`` (in floats, not
  bytes) and never touch anything outside their block.
* **Alignment.**  :class:`ParameterLayout` starts every block at a multiple of ``align``
  floats (default 16 floats = 64 bytes, one cache line / one ``float16`` vector), so a
  component may use ``vload16`` on ``params + offset``.  The gap floats between blocks are
  zero in ``params`` and stay zero (their gradient is never written, so Adam leaves them at
  zero); they belong to no block and no group.
* **Components.**  A component exposes ``n_params`` (int), its groups — either
  ``param_blocks`` (a tuple of ``(name, rel_offset, size, group)`` parts covering its block,
  offsets relative to the block start; e.g. an MLP's weights and biases) or ``param_group``
  (one group for the whole block) — and ``init_params(rng) -> np.ndarray`` (``float32``,
  shape ``(n_params,)``, drawn from the given ``numpy.random.Generator`` only, so a seed
  reproduces the model).  The layout of the floats *inside* a block is the component's own
  business (documented in its module).
* **Gradients accumulate.**  Backward kernels ADD into ``grads`` (``+=``); the trainer clears
  the buffer with :meth:`ParameterStore.zero_grad` (or ``Adam.zero_grad``) once per step.
* **Groups.**  Every float of a block belongs to one group (the block's, or its part's);
  the optimizer applies decoupled weight decay only to the groups its config lists.  Conventional names: ``"mlp_weights"`` (MLP weight
  matrices; biases, if any, may use ``"mlp_biases"``), ``"hash_tables"`` (grid features),
  ``"loss_log_vars"`` (the uncertainty weights ``s_i``).
* **Saving.**  ``ParameterLayout.to_json()`` / ``from_json()`` round-trip the layout, so a
  model file can store ``layout`` + the flat ``params`` array and reload it exactly.

Example::

    layout = ParameterLayout()
    layout.add_component("encoding", enc)            # group from enc.param_group
    layout.add_component("mlp", mlp)
    layout.add("loss", 5, "loss_log_vars")
    store = allocate_parameters(layout, {"encoding": enc, "mlp": mlp}, rng, queue,
                                initial={"loss": np.zeros(5, np.float32)})
    enc.forward(store.params, layout["encoding"].offset, points, inputs)
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Mapping

import numpy as np

__all__ = [
    "Block",
    "ParameterLayout",
    "ParameterStore",
    "allocate_parameters",
    "as_buffer",
]

DEFAULT_ALIGN = 16


def _check_name(kind: str, value) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{kind} must be a non-empty string, got {value!r}")
    return value


@dataclass(frozen=True)
class Block:
    """A named contiguous range ``[offset, offset + size)`` of the flat buffers.

    ``parts``: optional finer ``(name, rel_offset, size, group)`` ranges inside the block
    (offsets relative to the block start), e.g. an MLP's weights and biases in different
    groups.  When present they decide the group of each float (:meth:`ParameterLayout.group_mask`);
    ``group`` is then the group of the first part.
    """

    name: str
    offset: int
    size: int
    group: str
    parts: tuple = ()

    @property
    def end(self) -> int:
        return self.offset + self.size

    def to_dict(self) -> dict:
        d = {"name": self.name, "offset": self.offset, "size": self.size, "group": self.group}
        if self.parts:
            d["parts"] = [list(p) for p in self.parts]
        return d


def _parts(name: str, size: int, parts) -> tuple:
    """Validate ``parts`` (sequences or objects with name/offset/size/group)."""
    out = []
    for p in parts or ():
        if all(hasattr(p, a) for a in ("name", "offset", "size", "group")):
            t = (p.name, p.offset, p.size, p.group)
        else:
            t = tuple(p)
            if len(t) != 4:
                raise ValueError(f"block {name!r}: a part must be (name, offset, size, group), got {p!r}")
        pn, po, ps, pg = t
        _check_name("part name", pn)
        _check_name("group", pg)
        if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in (po, ps)):
            raise ValueError(f"block {name!r}: part {pn!r} offset/size must be integers")
        out.append((pn, int(po), int(ps), pg))
    out.sort(key=lambda t: t[1])
    end = 0
    for pn, po, ps, _ in out:
        if po < end or ps < 0 or po + ps > size:
            raise ValueError(f"block {name!r}: part {pn!r} [{po}, {po + ps}) overlaps another part "
                             f"or leaves the block of {size} floats")
        end = po + ps
    return tuple(out)


class ParameterLayout:
    """Named blocks of the flat parameter buffer (see the module docstring).

    Blocks are appended in order with :meth:`add`; each starts at the next multiple of
    ``align`` floats.  ``n_params`` is the total buffer length in floats (including the
    alignment gaps, and rounded up to ``align``).
    """

    def __init__(self, align: int = DEFAULT_ALIGN):
        if not isinstance(align, (int, np.integer)) or int(align) < 1:
            raise ValueError(f"align must be a positive integer number of floats, got {align!r}")
        self.align = int(align)
        self._blocks: list = []
        self._end = 0

    # ------------------------------------------------------------------ building
    def add(self, name: str, size: int, group: str | None = None, parts=()) -> Block:
        """Append a block of ``size`` floats in ``group``; returns it.

        ``parts``: optional ``(name, rel_offset, size, group)`` sub-ranges (see :class:`Block`);
        ``group`` defaults to the first part's group.
        """
        _check_name("block name", name)
        if name in self:
            raise ValueError(f"a block named {name!r} is already in the layout")
        if not isinstance(size, (int, np.integer)) or isinstance(size, bool) or int(size) < 0:
            raise ValueError(f"block {name!r}: size must be a non-negative integer, got {size!r}")
        pt = _parts(name, int(size), parts)
        if group is None:
            if not pt:
                raise ValueError(f"block {name!r}: give a group (or parts with groups)")
            group = pt[0][3]
        _check_name("group", group)
        offset = -(-self._end // self.align) * self.align
        if offset + int(size) > 2**31 - 1:
            raise ValueError(f"block {name!r}: the layout would exceed 2^31-1 floats "
                             "(kernels index the buffer with int offsets)")
        b = Block(name, int(offset), int(size), group, pt)
        self._blocks.append(b)
        self._end = b.end
        return b

    def add_component(self, name: str, component, group: str | None = None) -> Block:
        """Append a block sized ``component.n_params``.

        Its groups come from ``group`` if given (one group for the whole block), else from
        ``component.param_blocks`` (``(name, rel_offset, size, group)`` parts), else from
        ``component.param_group``.
        """
        size = int(component.n_params)
        if group is not None:
            return self.add(name, size, group)
        parts = getattr(component, "param_blocks", None)
        if parts:
            return self.add(name, size, None, parts)
        group = getattr(component, "param_group", None)
        if group is None:
            raise ValueError(f"component {name!r} has neither param_blocks nor param_group; pass group=")
        return self.add(name, size, group)

    # ------------------------------------------------------------------ queries
    @property
    def blocks(self) -> tuple:
        return tuple(self._blocks)

    @property
    def n_params(self) -> int:
        return -(-self._end // self.align) * self.align

    @property
    def groups(self) -> tuple:
        """Every group name used by a block or a part, in layout order."""
        seen = []
        for b in self._blocks:
            for g in ([p[3] for p in b.parts] if b.parts else [b.group]):
                if g not in seen:
                    seen.append(g)
        return tuple(seen)

    def __contains__(self, name) -> bool:
        return any(b.name == name for b in self._blocks)

    def __getitem__(self, name: str) -> Block:
        for b in self._blocks:
            if b.name == name:
                return b
        raise KeyError(f"no block named {name!r} in the layout (blocks: "
                       f"{[b.name for b in self._blocks]})")

    block = __getitem__

    def __iter__(self):
        return iter(self._blocks)

    def __len__(self):
        return len(self._blocks)

    def offset(self, name: str) -> int:
        return self[name].offset

    def blocks_in(self, groups) -> tuple:
        """The blocks whose (whole-block) group is in ``groups`` (a name or names)."""
        if isinstance(groups, str):
            groups = (groups,)
        groups = set(groups)
        return tuple(b for b in self._blocks if b.group in groups)

    def group_mask(self, groups) -> np.ndarray:
        """``bool (n_params,)``: True on the floats of blocks in ``groups``."""
        if isinstance(groups, str):
            groups = (groups,)
        groups = set(groups)
        m = np.zeros(self.n_params, dtype=bool)
        for b in self._blocks:
            if b.parts:
                for _, po, ps, pg in b.parts:
                    if pg in groups:
                        m[b.offset + po:b.offset + po + ps] = True
            elif b.group in groups:
                m[b.offset:b.end] = True
        return m

    def __eq__(self, other) -> bool:
        return (isinstance(other, ParameterLayout) and self.align == other.align
                and self.blocks == other.blocks)

    def __repr__(self) -> str:
        inner = ", ".join(f"{b.name}[{b.offset}:{b.end}]({b.group})" for b in self._blocks)
        return f"ParameterLayout(n_params={self.n_params}, align={self.align}, {inner})"

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict:
        return {"align": self.align, "n_params": self.n_params,
                "blocks": [b.to_dict() for b in self._blocks]}

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_dict(cls, d: Mapping) -> "ParameterLayout":
        lay = cls(align=int(d.get("align", DEFAULT_ALIGN)))
        for bd in d["blocks"]:
            b = lay.add(bd["name"], int(bd["size"]), bd["group"], bd.get("parts", ()))
            if "offset" in bd and int(bd["offset"]) != b.offset:
                raise ValueError(f"layout block {b.name!r}: stored offset {bd['offset']} "
                                 f"disagrees with the recomputed {b.offset}")
        if "n_params" in d and int(d["n_params"]) != lay.n_params:
            raise ValueError(f"layout: stored n_params {d['n_params']} disagrees with the "
                             f"recomputed {lay.n_params}")
        return lay

    @classmethod
    def from_json(cls, s: str) -> "ParameterLayout":
        return cls.from_dict(json.loads(s))

    # ------------------------------------------------------------------ host values
    def initial_values(self, components: Mapping, rng, initial: Mapping | None = None) -> np.ndarray:
        """The flat ``float32 (n_params,)`` host array of initial values.

        ``components[name].init_params(rng)`` fills block ``name``; ``initial[name]`` (an
        array) fills it instead when given.  Components are initialised in layout order, so
        the result depends only on the seed.  Every block must be covered.
        """
        initial = dict(initial or {})
        flat = np.zeros(self.n_params, dtype=np.float32)
        for b in self._blocks:
            if b.name in initial:
                vals = initial[b.name]
            elif b.name in components:
                vals = components[b.name].init_params(rng)
            else:
                raise ValueError(f"no initial values for block {b.name!r}: pass its component "
                                 "or an array in initial=")
            vals = np.asarray(vals, dtype=np.float32).reshape(-1)
            if vals.size != b.size:
                raise ValueError(f"block {b.name!r}: initial values have {vals.size} floats, "
                                 f"the block has {b.size}")
            flat[b.offset:b.end] = vals
        return flat


def as_buffer(a):
    """The ``pyopencl.Buffer`` behind a ``pyopencl.array.Array`` (or the buffer itself)."""
    import pyopencl as cl

    if isinstance(a, cl.MemoryObjectHolder):
        return a
    data = getattr(a, "data", None)
    if isinstance(data, cl.MemoryObjectHolder):
        if getattr(a, "offset", 0):
            raise ValueError("device arrays with a non-zero base offset are not supported; "
                             "pass the whole buffer and an offset argument instead")
        return data
    raise TypeError(f"expected a pyopencl Buffer or pyopencl.array.Array, got {type(a).__name__}")


class ParameterStore:
    """The device buffers of one model: ``params`` and ``grads`` (``pyopencl.array.Array``,
    ``float32 (layout.n_params,)``) with their layout."""

    def __init__(self, layout: ParameterLayout, params, grads, queue):
        self.layout = layout
        self.params = params
        self.grads = grads
        self.queue = queue

    @property
    def n_params(self) -> int:
        return self.layout.n_params

    def zero_grad(self, wait_for=None):
        """Enqueue ``grads[:] = 0``; returns the event (no host sync)."""
        import pyopencl as cl

        return cl.enqueue_fill_buffer(self.queue, self.grads.data, np.float32(0), 0,
                                      self.grads.nbytes, wait_for=wait_for)

    def get(self, name: str | None = None, which: str = "params") -> np.ndarray:
        """Host copy of one block (or the whole buffer) of ``params`` or ``grads``."""
        arr = {"params": self.params, "grads": self.grads}[which].get(queue=self.queue)
        if name is None:
            return arr
        b = self.layout[name]
        return arr[b.offset:b.end].copy()

    def set(self, name: str, values, which: str = "params"):
        """Overwrite one block of ``params`` (or ``grads``) from the host (synchronous)."""
        import pyopencl as cl

        b = self.layout[name]
        vals = np.ascontiguousarray(values, dtype=np.float32).reshape(-1)
        if vals.size != b.size:
            raise ValueError(f"block {name!r} has {b.size} floats, got {vals.size}")
        dst = {"params": self.params, "grads": self.grads}[which]
        cl.enqueue_copy(self.queue, dst.data, vals, dst_offset=4 * b.offset).wait()

    def set_all(self, values, which: str = "params"):
        vals = np.ascontiguousarray(values, dtype=np.float32).reshape(-1)
        if vals.size != self.n_params:
            raise ValueError(f"expected {self.n_params} floats, got {vals.size}")
        {"params": self.params, "grads": self.grads}[which].set(vals, queue=self.queue)


def allocate_parameters(layout: ParameterLayout, components: Mapping, rng, queue=None,
                        initial: Mapping | None = None) -> ParameterStore:
    """Allocate ``params`` (initialised by :meth:`ParameterLayout.initial_values`) and a
    zeroed ``grads`` on the device; returns a :class:`ParameterStore`."""
    import pyopencl.array as cla

    from .. import runtime

    q = runtime.get_queue(queue)
    host = layout.initial_values(components, rng, initial)
    n = max(layout.n_params, 1)  # zero-size buffers are invalid in OpenCL
    params = cla.zeros(q, n, np.float32)
    if layout.n_params:
        params.set(np.concatenate([host, np.zeros(n - host.size, np.float32)]), queue=q)
    grads = cla.zeros(q, n, np.float32)
    return ParameterStore(layout, params, grads, q)
