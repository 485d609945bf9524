"""One base for the configuration dataclasses (issue 12): dict and JSON round trips,
unknown-key errors and the type tag, written once.

A config class is a frozen dataclass that inherits :class:`Config`::

    @dataclass(frozen=True)
    class EncodingConfig(Config):
        TYPE = "PEHashGrid"          # the dict's "otype" tag; None (the default): no tag
        n_levels: int = 2
        ...
        def __post_init__(self): ...  # the class's own validation, as before

Contract (every config class, nothing to override):

* :meth:`Config.to_dict` writes every dataclass field under its name, as JSON types:
  a nested config as its own ``to_dict()``, a tuple or list as a list (elementwise), a
  dict elementwise, a path (``os.PathLike``) as its string, anything else (numbers,
  strings, bools, None) as it is.  A class whose ``TYPE`` is a string also writes
  ``"otype": TYPE``; a class whose ``TYPE`` is None writes no tag.  These are exactly the
  dicts the hand-written methods wrote before this base (model files keep their bytes):
  ``EncodingConfig`` ("PEHashGrid"), ``OptimizerConfig`` ("Adam") and ``FieldConfig``
  ("NeuralField") are tagged, the other configs are not (a tag on them would make every
  new model file unreadable by the nif_cl versions before it, at the same format
  version).
* :meth:`Config.from_dict` takes any mapping.  The ``"otype"`` key is optional (dicts
  written without it still load); a tag other than ``TYPE`` raises ``ValueError`` ("not a
  <TYPE> config ..."), and so does any tag given to an untagged class.  Any other key that
  is not a field raises ``ValueError`` naming the class, the unknown keys and the known
  fields.  Missing fields take their defaults.  A field whose annotation names a
  :class:`Config` subclass (``FieldConfig``, ``NetworkConfig | None``, ...) is rebuilt
  with that class's ``from_dict`` when its value is a mapping (None and config instances
  pass through); a field annotated ``tuple`` gets a list value as a tuple.  Everything
  else goes to the constructor as it is, so ``__post_init__`` validates the values.
* :meth:`Config.to_json` is ``json.dumps(to_dict(), sort_keys=True)``;
  :meth:`Config.from_json` takes that string (``str`` or ``bytes``) or the dict itself.
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import types
import typing
from collections.abc import Mapping
from typing import ClassVar

__all__ = ["Config", "TAG"]

#: The dict key of the type tag.
TAG = "otype"

_MISSING = object()
_FIELD_KINDS: dict = {}   # class -> {field name: (nested Config class or None, is_tuple)}


def _plain(v):
    """``v`` as JSON types (the :meth:`Config.to_dict` rules)."""
    if isinstance(v, Config):
        return v.to_dict()
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, os.PathLike):
        return os.fspath(v)
    return v


def _a(word: str) -> str:
    return f"{'an' if word[:1].lower() in 'aeiou' else 'a'} {word}"


def _split_union(s: str) -> list:
    """``"A | B[C | D] | None"`` -> ``["A", "B[C | D]", "None"]`` (top-level ``|`` only)."""
    parts, depth, cur = [], 0, []
    for ch in s:
        if ch in "[(":
            depth += 1
        elif ch in "])":
            depth -= 1
        if ch == "|" and depth == 0:
            parts.append("".join(cur).strip())
            cur = []
        else:
            cur.append(ch)
    parts.append("".join(cur).strip())
    return parts


def _annotation_types(ann, namespace) -> list:
    """The types a field annotation allows (a union's members), evaluated in the defining
    module's namespace; parts that do not evaluate are left out.  String annotations
    (``from __future__ import annotations``) are split by hand, so ``X | None`` works on
    Python 3.9 too."""
    if isinstance(ann, str):
        out = []
        for part in _split_union(ann):
            if part == "None":
                out.append(type(None))
                continue
            try:
                out.extend(_annotation_types(eval(part, dict(namespace)), namespace))
            except Exception:          # a name only known to type checkers: not ours
                pass
        return out
    origin = typing.get_origin(ann)
    if origin is typing.Union or (hasattr(types, "UnionType") and origin is types.UnionType):
        return [t for a in typing.get_args(ann) for t in _annotation_types(a, namespace)]
    return [ann]


def _field_kinds(cls) -> dict:
    kinds = _FIELD_KINDS.get(cls)
    if kinds is None:
        kinds = {}
        for f in dataclasses.fields(cls):
            owner = next((k for k in cls.__mro__
                          if f.name in vars(k).get("__annotations__", {})), cls)
            namespace = vars(sys.modules[owner.__module__])
            allowed = _annotation_types(f.type, namespace)
            nested = [t for t in allowed if isinstance(t, type) and issubclass(t, Config)]
            is_tuple = any(t is tuple or typing.get_origin(t) is tuple for t in allowed)
            kinds[f.name] = (nested[0] if nested else None, is_tuple)
        _FIELD_KINDS[cls] = kinds
    return kinds


class Config:
    """Mixin of the frozen config dataclasses: ``to_dict`` / ``from_dict`` / ``to_json`` /
    ``from_json`` (module docstring for the contract)."""

    #: The ``"otype"`` tag ``to_dict`` writes and ``from_dict`` checks; None: no tag.
    TYPE: ClassVar[str | None] = None

    def to_dict(self) -> dict:
        """Every field as JSON types (nested configs as dicts, tuples as lists), plus the
        ``"otype"`` tag when the class has one."""
        d = {} if self.TYPE is None else {TAG: self.TYPE}
        for f in dataclasses.fields(self):
            d[f.name] = _plain(getattr(self, f.name))
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d):
        """The config of a :meth:`to_dict` dict (module docstring): the tag is optional,
        a wrong tag or an unknown key raises ``ValueError``, nested configs are rebuilt."""
        name = cls.__name__
        if not isinstance(d, Mapping):
            raise ValueError(f"{name}.from_dict needs a dict, got {type(d).__name__}")
        d = dict(d)
        tag = d.pop(TAG, _MISSING)
        if tag is not _MISSING:
            if cls.TYPE is None:
                raise ValueError(f"not {_a(name)} dict: it has the tag {TAG} = {tag!r}, and "
                                 f"{name} dicts have none")
            if tag != cls.TYPE:
                raise ValueError(f"not {_a(cls.TYPE)} config ({TAG} {tag!r}; {_a(name)} "
                                 f"dict has {TAG} = {cls.TYPE!r} or no tag)")
        kinds = _field_kinds(cls)
        bad = sorted(set(d) - set(kinds), key=str)
        if bad:
            raise ValueError(f"unknown {name} field(s) {bad}; known: {sorted(kinds)} "
                             f"(unknown {name} keys are an error, not ignored: a typo, or a "
                             "config of another class or version)")
        for key, (nested, is_tuple) in kinds.items():
            if key not in d:
                continue
            v = d[key]
            if nested is not None and isinstance(v, Mapping):
                d[key] = nested.from_dict(v)
            elif is_tuple and isinstance(v, list):
                d[key] = tuple(v)
        return cls(**d)

    @classmethod
    def from_json(cls, s):
        """From :meth:`to_json`'s string (``str`` / ``bytes``) or the dict itself."""
        if isinstance(s, (str, bytes, bytearray)):
            s = json.loads(s)
        return cls.from_dict(s)
