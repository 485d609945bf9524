"""The model file: its format (:data:`MAGIC`, :data:`FORMAT_VERSION`), writing a model
(:func:`to_bytes`, :func:`write`) and reading one back, bounded and checked (:func:`read`,
:func:`decode`, :class:`ModelFileError`).  :class:`~nif_cl.model.Model`'s ``save``,
``load``, ``to_bytes`` and ``from_bytes`` are thin methods on top of these.

One file, little-endian::

    b"NIFCLMDL"  u32 format_version  u64 header_bytes  header (UTF-8 JSON)
    params (float32, header["params"]["count"] values)  sha256 of everything before (32 B)

The header holds the format version, the model and field configs, the deformation family
(``Deformation.to_json``), the voxel occupancy (``np.packbits``, base64), the number and
names of materials, the mesh normalization (``NormalizeTransform``), the parameter layout
and optional training info.  A model with a separate albedo field
(``ModelConfig.albedo_field``) stores that field's parameters after the main field's: the
header's ``params.count`` counts both, ``params.layout`` is the main field's and
``albedo_params`` (``count``, ``layout``, ``field_config``) the albedo field's; files
without ``albedo_params`` are models without one.  Float16 tables
(``EncodingConfig.table_dtype``) are stored as the float32 values of their float16 rounding
(exact), so such a file holds 2 bytes a table value more than ``Model.nbytes`` counts.  It
is written atomically (temp file + ``os.replace``).  Loading
checks, in order: size, magic, format version, declared sizes, checksum, then that the
configs rebuild a network with exactly the stored parameter layout; any failure raises
:class:`ModelFileError` (a ``ValueError``) saying what is wrong.
"""
from __future__ import annotations

import base64
import hashlib
import json
import math
import os
import stat
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..evaluation.images import atomic_path
from ..geometry.deform import deformation_from_json
from ..geometry.mesh import NormalizeTransform
from ..geometry.voxelize import VoxelGrid
from ..nn.field import FieldConfig
from ..nn.params import ParameterLayout
from .config import ModelConfig

__all__ = ["FORMAT_VERSION", "MAGIC", "ModelFileError", "ModelFile", "to_bytes", "write",
           "read", "decode"]

FORMAT_VERSION = 1
MAGIC = b"NIFCLMDL"
_PREFIX = struct.Struct("<8sIQ")   # magic, format version, header bytes
_DIGEST = 32


class ModelFileError(ValueError):
    """A model file that is not one, is truncated or corrupt, or does not match this code."""


#: what a malformed header value raises while it is decoded, or while the model it
#: describes is built (:func:`invalid_header` turns it into a :class:`ModelFileError`)
HEADER_ERRORS = (KeyError, TypeError, ValueError, AttributeError, IndexError,
                 OverflowError)


def invalid_header(name, exc) -> ModelFileError:
    """The :class:`ModelFileError` for ``exc`` (one of :data:`HEADER_ERRORS`), raised while the
    header of ``name`` was decoded or the model it describes was built."""
    what = f"missing field {exc}" if isinstance(exc, KeyError) else \
        f"{type(exc).__name__}: {exc}"
    return ModelFileError(f"{name}: the header does not describe a valid model "
                          f"({what})")


# ------------------------------------------------------------------ writing
def _header(model) -> dict:
    """The header of ``model``'s file (a JSON-able dict; module docstring)."""
    vx = model.voxels
    af = getattr(model, "albedo_field", None)
    hdr = {
        "format": "nif_cl.Model",
        "format_version": FORMAT_VERSION,
        "config": model.config.to_dict(),
        "field_config": model.field_config.to_dict(),
        "deformation": model.deformation.to_json(),
        "transform": model.transform.to_json(),
        "n_materials": model.n_materials,
        "material_names": model.material_names,
        "mesh_name": None if model.mesh is None else getattr(model.mesh, "name", None),
        "seed": model.seed,
        "voxels": {"resolution": int(vx.resolution), "eps": float(vx.eps),
                   "solid": bool(vx.solid), "n_occupied": int(vx.n_occupied),
                   "n_triangles": -1 if vx.n_triangles is None else int(vx.n_triangles),
                   "occupancy_bits": base64.b64encode(
                       np.packbits(vx.occupancy.ravel()).tobytes()).decode("ascii")},
        "params": {"dtype": "float32", "byteorder": "little",
                   "count": int(model.field.buffer_size) + (
                       0 if af is None else int(af.buffer_size)),
                   "layout": model.field.layout.to_dict()},
        "training": _jsonable(model.training),
    }
    if af is not None:
        hdr["albedo_params"] = {"count": int(af.buffer_size), "layout": af.layout.to_dict(),
                                "field_config": model.albedo_field_config.to_dict()}
    return hdr


def to_bytes(model) -> bytes:
    """The bytes of ``model``'s file (module docstring)."""
    header = json.dumps(_header(model), sort_keys=True).encode("utf-8")
    parts = [model.field.query_params()]   # float16 tables: their rounded values (exact)
    if getattr(model, "albedo_field", None) is not None:
        parts.append(model.albedo_field.query_params())
    params = np.ascontiguousarray(np.concatenate(parts), dtype="<f4").tobytes()
    body = _PREFIX.pack(MAGIC, FORMAT_VERSION, len(header)) + header + params
    return body + hashlib.sha256(body).digest()


def write(model, path) -> Path:
    """Write ``model``'s file to ``path`` atomically (module docstring); returns the path."""
    p = Path(path)
    data = to_bytes(model)
    with atomic_path(p) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
    return p


# ------------------------------------------------------------------ reading
def read(path) -> bytes:
    """The bytes of the model file at ``path``, read bounded.

    The read is bounded: ``path`` must be a regular file (a device such as ``/dev/zero``,
    a fifo or a socket is refused before it is opened) of at most 4 GiB (``2**32`` bytes,
    far above any model this code builds); the fixed prefix is read and checked (magic,
    version, declared header size against the file size) before the rest, and no more
    than the file's size is read.  Any of these failures is a :class:`ModelFileError`; a
    missing file raises ``FileNotFoundError``."""
    max_bytes = 1 << 32
    p = Path(path)
    try:
        st = os.stat(p)
        if not stat.S_ISREG(st.st_mode):
            kind = "a directory" if stat.S_ISDIR(st.st_mode) else \
                "a device, fifo or socket"
            raise ModelFileError(f"{p}: not a model file: it is {kind}, not a regular file")
        if st.st_size > max_bytes:
            raise ModelFileError(f"{p}: {st.st_size} bytes is larger than any model file "
                                 f"(at most {max_bytes} bytes = 4 GiB)")
        with open(p, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(_PREFIX.size + _DIGEST)
            _parse(head, str(p), file_size=size)   # prefix checks only
            rest = max(0, min(size, max_bytes) - len(head)) + 1  # +1: a grown file is caught
            data = head + f.read(rest)
    except (FileNotFoundError, ModelFileError):
        raise
    except OSError as exc:
        raise ModelFileError(f"{p}: cannot read the model file ({exc})") from None
    return data


@dataclass(frozen=True, eq=False)
class ModelFile:
    """A checked model file, decoded (:func:`decode`): its ``header`` (dict) and ``params``
    (float32), and the parts a :class:`~nif_cl.model.Model` is built from: ``config``,
    ``deformation``, ``transform``, ``voxels``, ``n_materials``, ``material_names`` (None:
    the default names), ``seed``, ``training`` (dict or None) and the stored parameter
    ``layout`` (equal to the one the configs imply); with an albedo field its
    ``albedo_params`` and ``albedo_layout`` (else None), ``params`` then the main field's
    alone."""

    header: dict
    params: np.ndarray
    config: ModelConfig
    deformation: object
    transform: NormalizeTransform
    voxels: VoxelGrid
    n_materials: int
    material_names: list | None
    seed: int
    training: dict | None
    layout: ParameterLayout
    albedo_params: np.ndarray | None = None
    albedo_layout: ParameterLayout | None = None


def decode(data: bytes, name="model") -> ModelFile:
    """Check the bytes of a model file and decode them into a :class:`ModelFile`; every
    malformed part -- the framing, the checksum, a header field of the wrong type or value,
    configs that do not rebuild the stored layout -- raises :class:`ModelFileError` naming
    it (``name``: the file, first in every message).

    Nothing the header declares is built before it is checked: the parameter layout
    the configs imply is computed from the configs alone and must equal the stored
    layout, which must describe exactly the stored floats; only then is the network
    allocated.  Header values are range-checked too: ``voxels.resolution`` in
    ``[1, 2048]`` and equal to the config's, ``voxels.eps`` finite, ``>= 0`` and below
    half a voxel (as :func:`~nif_cl.geometry.voxelize.voxelize` requires),
    ``voxels.n_triangles >= -1``, ``transform.resolution`` an integer equal to the voxel
    resolution, ``transform.scale`` a number, ``seed >= 0``, ``n_materials >= 1``."""
    from types import SimpleNamespace

    from ..nn.encoding import Encoding
    from ..nn.prior import DistancePrior
    from ..nn.loss import Loss
    from ..nn.network import Network
    from ..reference import mlp as ref_mlp

    hdr, params = _parse(data, name)

    kinds = {dict: "a JSON object", int: "an integer", str: "a string",
             bool: "true or false", (int, float): "a number"}

    def need(v, kind, what):
        ok = (isinstance(v, kind) and not isinstance(v, bool)) if kind is not bool \
            else isinstance(v, bool)
        if not ok:
            raise ModelFileError(f"{name}: the header's {what} must be {kinds[kind]}, "
                                 f"got {v!r:.80}")
        return v

    def implied_layout(fc):
        """The layout ``NeuralField(fc)`` builds (encoding, mlp, loss blocks, in that
        order, with the components' own groups), from the configs alone: no buffer is
        allocated and no kernel is built."""
        net = fc.resolved_network()
        enc = SimpleNamespace(n_params=fc.encoding.n_params,
                              param_group=Encoding.param_group)
        enc.param_blocks = Encoding.param_blocks.fget(enc)
        ml = ref_mlp.layout(net)
        mlp = SimpleNamespace(n_params=ml.n_params, layout=ml, config=net)
        mlp.param_blocks = Network.param_blocks.fget(mlp)
        lay = ParameterLayout()
        lay.add_component("encoding", enc)
        lay.add_component("mlp", mlp)
        lay.add_component("loss", Loss(fc.loss))
        if fc.prior_resolution:
            lay.add("prior", (fc.prior_resolution + 1) ** 3, DistancePrior.param_group)
        return lay

    try:
        config = ModelConfig.from_dict(need(hdr["config"], dict, "config"))
        deformation = deformation_from_json(hdr["deformation"])
        trh = need(hdr["transform"], dict, "transform")
        need(trh["scale"], (int, float), "transform.scale")
        tres = need(trh["resolution"], int, "transform.resolution")
        transform = NormalizeTransform.from_json(trh)
        vxh = need(hdr["voxels"], dict, "voxels")
        R = need(vxh["resolution"], int, "voxels.resolution")
        if not 1 <= R <= 2048:
            raise ModelFileError(f"{name}: the header's voxel resolution {R} is outside "
                                 "[1, 2048]")
        if R != config.resolution:
            raise ModelFileError(f"{name}: the header's voxel resolution {R} differs from "
                                 f"the config's resolution {config.resolution}")
        if tres != R:
            raise ModelFileError(f"{name}: the header's transform.resolution {tres} "
                                 f"differs from the voxel resolution {R}")
        eps = float(need(vxh["eps"], (int, float), "voxels.eps"))
        if not (math.isfinite(eps) and eps >= 0 and eps * R < 0.5):
            raise ModelFileError(f"{name}: the header's voxels.eps {eps!r} must be finite, "
                                 f">= 0 and below half a voxel (1/(2R) = {0.5 / R:.6g})")
        nt = need(vxh.get("n_triangles", -1), int, "voxels.n_triangles")
        if nt < -1:
            raise ModelFileError(f"{name}: the header's voxels.n_triangles must be >= 0 "
                                 f"(or -1: unknown), got {nt}")
        solid = need(vxh["solid"], bool, "voxels.solid")
        n_occ = need(vxh["n_occupied"], int, "voxels.n_occupied")
        n_mat = need(hdr["n_materials"], int, "n_materials")
        if n_mat < 1:
            raise ModelFileError(f"{name}: the header's n_materials must be >= 1, got "
                                 f"{n_mat}")
        names = hdr.get("material_names")
        if names is not None and not (isinstance(names, list) and len(names) == n_mat
                                      and all(isinstance(x, str) for x in names)):
            raise ModelFileError(f"{name}: the header's material_names must be a list of "
                                 f"{n_mat} strings, got {names!r:.80}")
        seed = need(hdr.get("seed", 0), int, "seed")
        if seed < 0:
            raise ModelFileError(f"{name}: the header's seed must be >= 0, got {seed}")
        training = hdr.get("training")
        if training is not None:
            need(training, dict, "training")
        stored_field = FieldConfig.from_dict(need(hdr["field_config"], dict,
                                                  "field_config"))
        stored_layout = ParameterLayout.from_dict(need(hdr["params"]["layout"], dict,
                                                       "params.layout"))
        field_config = config.resolved_field(n_mat)
        layout = implied_layout(field_config)
        ah = hdr.get("albedo_params")
        albedo_config = config.resolved_albedo_field()
        albedo_layout = None
        if ah is not None:
            need(ah, dict, "albedo_params")
            a_count = need(ah["count"], int, "albedo_params.count")
            stored_albedo = FieldConfig.from_dict(need(ah["field_config"], dict,
                                                       "albedo_params.field_config"))
            albedo_layout = ParameterLayout.from_dict(need(ah["layout"], dict,
                                                           "albedo_params.layout"))
            if albedo_config is None:
                raise ModelFileError(f"{name}: the file holds albedo-field parameters but "
                                     "its config has no albedo field")
            if stored_albedo != albedo_config:
                raise ModelFileError(f"{name}: the stored albedo field config does not match "
                                     "the one this nif_cl builds from the model config")
            if implied_layout(albedo_config) != albedo_layout or \
                    albedo_layout.n_params != a_count:
                raise ModelFileError(f"{name}: the albedo field's stored layout does not "
                                     "match the albedo field this config builds")
        elif albedo_config is not None:
            raise ModelFileError(f"{name}: the config has an albedo field but the file holds "
                                 "no albedo_params")
    except ModelFileError:
        raise
    except HEADER_ERRORS as exc:
        raise invalid_header(name, exc) from None
    albedo_params = None
    if albedo_layout is not None:
        if albedo_layout.n_params > params.size:
            raise ModelFileError(f"{name}: the albedo field's {albedo_layout.n_params} floats "
                                 f"exceed the {params.size} stored")
        albedo_params = params[params.size - albedo_layout.n_params:]
        params = params[:params.size - albedo_layout.n_params]
    # check the declared network against the stored floats BEFORE building it
    if field_config != stored_field:
        raise ModelFileError(f"{name}: the stored field config does not match the one this "
                             "nif_cl builds from the model config")
    if stored_layout.n_params != params.size:
        raise ModelFileError(f"{name}: the stored parameter layout describes "
                             f"{stored_layout.n_params} floats, the file holds {params.size}")
    if layout != stored_layout:
        raise ModelFileError(f"{name}: the parameters ({params.size} floats) do not match "
                             f"the network this config builds ({layout.n_params})")
    if not np.isfinite(params).all():
        raise ModelFileError(f"{name}: the parameters hold non-finite values")
    try:
        bits = np.frombuffer(base64.b64decode(need(vxh["occupancy_bits"], str,
                                                   "voxels.occupancy_bits"),
                                              validate=True), dtype=np.uint8)
        if bits.size != (R ** 3 + 7) // 8:
            raise ModelFileError(f"{name}: the occupancy has {bits.size} bytes, resolution "
                                 f"{R} needs {(R ** 3 + 7) // 8}")
        occ = np.unpackbits(bits, count=R ** 3).astype(bool).reshape(R, R, R)
        voxels = VoxelGrid(R, occ, eps=eps, solid=solid,
                           n_triangles=None if nt < 0 else nt)
        if voxels.n_occupied != n_occ:
            raise ModelFileError(f"{name}: the occupancy has {voxels.n_occupied} voxels, the "
                                 f"header says {n_occ}")
    except ModelFileError:
        raise
    except HEADER_ERRORS as exc:
        raise invalid_header(name, exc) from None
    return ModelFile(header=hdr, params=params, config=config, deformation=deformation,
                     transform=transform, voxels=voxels, n_materials=n_mat,
                     material_names=names, seed=seed, training=training,
                     layout=stored_layout, albedo_params=albedo_params,
                     albedo_layout=albedo_layout)


def _parse(data: bytes, name: str, file_size=None):
    """Check a model file's framing and checksum; returns ``(header dict, params)``.

    With ``file_size`` (the size of the whole file), ``data`` may be just its first bytes:
    only the prefix is checked (size, magic, version, declared header size against
    ``file_size``) and ``None`` is returned."""
    n = len(data) if file_size is None else int(file_size)
    if n < _PREFIX.size + _DIGEST or len(data) < _PREFIX.size:
        raise ModelFileError(f"{name}: truncated or not a nif_cl model file ({n} bytes)")
    magic, version, hlen = _PREFIX.unpack_from(data, 0)
    if magic != MAGIC:
        raise ModelFileError(f"{name}: not a nif_cl model file (bad magic {magic!r})")
    if version != FORMAT_VERSION:
        raise ModelFileError(f"{name}: model file format version {version}, this nif_cl reads "
                             f"version {FORMAT_VERSION}")
    if _PREFIX.size + hlen + _DIGEST > n:
        raise ModelFileError(f"{name}: truncated: the header alone needs "
                             f"{_PREFIX.size + hlen + _DIGEST} bytes, the file has {n}")
    if file_size is not None:
        return None
    hdr = None
    count = None
    try:
        hdr = json.loads(data[_PREFIX.size:_PREFIX.size + hlen].decode("utf-8"))
        c = hdr["params"]["count"]
        if isinstance(c, int) and not isinstance(c, bool) and c >= 0:
            count = c
    except (ValueError, KeyError, TypeError, IndexError, UnicodeDecodeError, RecursionError):
        count = None
    if count is not None:
        want = _PREFIX.size + hlen + 4 * count + _DIGEST
        if n < want:
            raise ModelFileError(f"{name}: truncated: {n} bytes, the header describes {want}")
        if n > want:
            raise ModelFileError(f"{name}: {n - want} unexpected bytes after the end of the "
                                 "model (corrupt)")
    body, digest = data[:-_DIGEST], data[-_DIGEST:]
    if hashlib.sha256(body).digest() != digest:
        raise ModelFileError(f"{name}: checksum mismatch: the file is corrupt (sha256 of its "
                             "contents differs from the one stored in it)")
    if not isinstance(hdr, dict) or count is None:
        raise ModelFileError(f"{name}: the header is not a JSON object with a params count "
                             "(an integer >= 0)")
    if hdr.get("format") != "nif_cl.Model" or hdr.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(f"{name}: header format {hdr.get('format')!r} version "
                             f"{hdr.get('format_version')!r} does not match the file's")
    off = _PREFIX.size + hlen
    params = np.frombuffer(data, dtype="<f4", count=count, offset=off).astype(np.float32)
    return hdr, params


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, (np.bool_,)):
        return bool(v)
    return v
