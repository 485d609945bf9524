"""The ``nif-cl`` command line: train, evaluate, render and inspect models.

    nif-cl train --mesh default --deformation twist --preset proposed --steps 2000 \\
        --resolution 32 --seed 0 --out model.nif
    nif-cl eval model.nif --mesh default --poses 8 --rays 4096 --json eval.json
    nif-cl render model.nif --pose 1.5 --out render/ --mesh default
    nif-cl render model.nif --keyframes="-3;3" --frames 24 --out anim/ --mesh default
    nif-cl info model.nif
    nif-cl device

``--mesh`` is a bundled scene name (``nif_cl.data.names()``) or a mesh file.  ``--device``
(before or after the subcommand) picks the OpenCL device: ``P:D`` (platform and device
index, pyopencl's syntax), ``P`` (first device of platform ``P``) or a case-insensitive
substring of ``"<platform> <device>"``; without it ``PYOPENCL_CTX`` and then
:mod:`nif_cl.runtime`'s default (PoCL CPU) apply.  Mistakes in the input (missing or
corrupt files, unknown scenes or deformations, poses of the wrong length, an ``--out``
that cannot be written, an image too large, …) print one line ``nif-cl: error: …`` on
stderr and exit with status 2.  ``train`` checks that ``--out`` can be written before it
trains; if the save still fails at the end, the model goes to a fallback file (named on
stderr) and the exit status is 1.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

#: ``train --preset-version`` choices: nif_cl.model.config.PRESET_VERSIONS (spelled out so
#: that building the parser imports no OpenCL; tests/test_cli.py checks they agree)
CLI_PRESET_VERSIONS = (1, 2, 3, 4, 5, 6, 7)

# CLI deformation names -> nif_cl.geometry.deform.FAMILIES keys (the family names are accepted too)
DEFORMATION_ALIASES = {
    "twist": "twist", "bend": "bend", "taper": "taper", "stretch": "stretch",
    "wave": "sine_wave", "sine_wave": "sine_wave", "sine-wave": "sine_wave",
    "skinning": "lbs", "lbs": "lbs", "identity": "identity",
}
CLI_DEFORMATIONS = ("twist", "bend", "taper", "stretch", "wave", "skinning")
#: ``render``: most pixels of one image (4096 x 4096).  A render holds every pixel's rays,
#: query results, reference, error maps and previews in memory at once, a few hundred
#: bytes a pixel (about 8 GiB at this bound).
from .evaluation.camera import MAX_RENDER_PIXELS  # noqa: E402  (one bound for Camera and the CLI)
from .evaluation.metrics import DEFAULT_HOLE_DEPTH_THRESHOLD, DEFAULT_HOLE_THRESHOLD  # noqa: E402


class UserError(ValueError):
    """A mistake in the command line or its inputs (one line, exit status 2)."""


# --------------------------------------------------------------------------- helpers

def _list_devices():
    import pyopencl as cl

    from . import runtime

    try:
        plats = cl.get_platforms()
    except cl.LogicError as exc:
        raise runtime.NoOpenCLPlatformError(runtime.INSTALL_HINT) from exc
    out = []
    for pi, p in enumerate(plats):
        for di, d in enumerate(p.get_devices()):
            out.append((pi, di, p.name.strip(), d.name.strip(), d))
    if not out:
        raise runtime.NoOpenCLPlatformError(runtime.INSTALL_HINT)
    return out


def resolve_device(spec: str):
    """``(platform_index, device_index, pyopencl.Device)`` for a ``--device`` spec."""
    devs = _list_devices()
    listing = "; ".join(f"{p}:{d} {pn} / {dn}" for p, d, pn, dn, _ in devs)
    s = str(spec).strip()
    m = re.fullmatch(r"(\d+)(?::(\d+))?", s)
    if m:
        p, d = int(m.group(1)), int(m.group(2) or 0)
        for pi, di, _, _, dev in devs:
            if (pi, di) == (p, d):
                return pi, di, dev
        raise UserError(f"--device {spec!r}: no OpenCL device {p}:{d}; available: {listing}")
    hits = [x for x in devs if s.lower() in f"{x[2]} {x[3]}".lower()]
    if not hits:
        raise UserError(f"--device {spec!r} matches no OpenCL device; available: {listing}")
    pi, di, _, _, dev = hits[0]
    return pi, di, dev


def select_device(spec):
    """Make ``spec``'s device the process default (``runtime.default_queue``) and return
    its queue; ``None`` keeps the default (``PYOPENCL_CTX``, else PoCL CPU)."""
    from . import runtime

    import pyopencl as cl

    if spec is None:
        try:
            return runtime.default_queue()
        except cl.Error as exc:  # e.g. a PYOPENCL_CTX that matches nothing
            env = os.environ.get("PYOPENCL_CTX")
            where = f"PYOPENCL_CTX={env!r}: " if env else ""
            raise UserError(f"{where}cannot create an OpenCL context ({exc}); see "
                            "`nif-cl device` and pyopencl's PYOPENCL_CTX syntax") from None

    pi, di, dev = resolve_device(spec)
    os.environ["PYOPENCL_CTX"] = f"{pi}:{di}"
    with runtime._lock:
        cur = runtime._default_queue
        if cur is not None and cur.device.int_ptr == dev.int_ptr:
            return cur
        # The default queue is module state of nif_cl.runtime; replacing it is how every
        # module that asks for "the default" gets the chosen device in this process.
        try:
            runtime._default_queue = cl.CommandQueue(cl.Context([dev]))
        except cl.Error as exc:
            raise UserError(f"--device {spec!r}: cannot create an OpenCL context ({exc})") \
                from None
        return runtime._default_queue


def load_mesh(spec: str):
    """A bundled scene by name, or a mesh file (in its own units)."""
    from . import data

    if spec in data.names():
        return data.load(spec)
    p = Path(spec)
    if p.is_file():
        return data.load(str(p))
    if p.exists():
        raise UserError(f"--mesh {spec!r} is not a file")
    raise UserError(f"--mesh {spec!r}: no such file and not a bundled scene "
                    f"(bundled: {', '.join(data.names())})")


def make_deformation(name: str):
    from .geometry import deform

    key = DEFORMATION_ALIASES.get(str(name).lower())
    if key is None or key not in deform.FAMILIES:
        raise UserError(f"unknown deformation {name!r}; choose one of "
                        f"{', '.join(CLI_DEFORMATIONS)}")
    return deform.FAMILIES[key]()


def _existing_file(path, what="model file"):
    p = Path(path)
    if not p.exists():
        raise UserError(f"{what} {str(path)!r} does not exist")
    if not p.is_file():
        raise UserError(f"{what} {str(path)!r} is not a file")
    return p


def check_writable(path, what="--out") -> Path:
    """``Path(path)`` after checking that a file can be written there, before any work:
    refuses an existing directory, an existing non-regular file (a device, a fifo) and an
    existing read-only file (no write bit: checked on the mode, since ``os.access`` says
    yes to root), creates missing parent folders, and probes the folder by creating and
    removing a temporary file.  Raises :class:`UserError` naming the path and the reason."""
    import stat
    import tempfile

    p = Path(path)
    if not p.name or p.name in (".", ".."):
        raise UserError(f"{what} {str(path)!r} is not a file name (e.g. model.nif)")
    try:
        st = os.stat(p)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise UserError(f"{what} {str(path)!r} cannot be written ({exc.strerror or exc})") \
            from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise UserError(f"{what} {str(path)!r} is a directory; give a file name "
                            "(e.g. model.nif)")
        if not stat.S_ISREG(st.st_mode):
            raise UserError(f"{what} {str(path)!r} exists and is not a regular file")
        if not st.st_mode & 0o222:
            raise UserError(f"{what} {str(path)!r} is read-only (mode "
                            f"{stat.S_IMODE(st.st_mode):04o}); remove it or pick another name")
    parent = p.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=f".{p.name}.probe.", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        why = exc.strerror or str(exc)
        if isinstance(exc, (FileExistsError, NotADirectoryError)):
            why = "a component of the folder is not a directory"
        raise UserError(f"{what} {str(path)!r} cannot be written: folder {str(parent)!r}: "
                        f"{why}") from None
    return p


def save_model(model, out: Path) -> Path:
    """``model.save(out)``; when that fails anyway (after :func:`check_writable` passed: the
    disk filled up, the folder went away, ...), the trained model is saved to a fallback
    file ``<stem>.unsaved-<time>-<pid><suffix>`` in the current folder, else in the system
    temporary folder, and a warning on stderr says where.  Returns the path written;
    raises :class:`UserError` if nothing could be written."""
    import tempfile

    try:
        model.save(str(out))
        return out
    except OSError as exc:
        err = exc
    name = (f"{out.stem or 'model'}.unsaved-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
            f"{out.suffix or '.nif'}")
    tried = []
    for folder in (Path.cwd(), Path(tempfile.gettempdir())):
        fb = folder / name
        if fb in tried:
            continue
        tried.append(fb)
        try:
            model.save(str(fb))
        except OSError:
            continue
        print(f"nif-cl: warning: could not write --out {str(out)!r} "
              f"({_one_line(err)}); saved the trained model to {fb} instead", file=sys.stderr)
        return fb
    raise UserError(f"could not write --out {str(out)!r} ({_one_line(err)}) nor a fallback "
                    f"file ({', '.join(str(t) for t in tried)})")


def load_model(path, queue, mesh=None):
    """``Model.load``; with ``mesh`` (a ``--mesh`` spec) the mesh is attached
    (``Model.attach_mesh`` checks that it voxelizes to the model's occupancy)."""
    from .model.model import Model

    model = Model.load(str(_existing_file(path)), queue=queue)
    if mesh is not None:
        model.attach_mesh(load_mesh(mesh))
    return model


def parse_pose(text, deformation, what="--pose"):
    """Comma-separated values, one per parameter of the family."""
    P = len(deformation.parameters)
    names = ", ".join(p.name for p in deformation.parameters) or "none"
    try:
        vals = [float(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise UserError(f"{what} {text!r}: not a comma-separated list of numbers") from None
    if len(vals) != P:
        raise UserError(f"{what} {text!r} has {len(vals)} value(s); the {deformation.name!r} "
                        f"family takes {P} ({names})")
    th = np.asarray(vals, np.float64)
    if not np.isfinite(th).all():
        raise UserError(f"{what} {text!r} has non-finite values")
    return th


def parse_keyframes(text, deformation):
    """``"a,b;c,d"``: poses separated by ``;``, values by ``,``."""
    frames = [f for f in str(text).split(";") if f.strip()]
    if len(frames) < 1:
        raise UserError("--keyframes needs at least one pose (poses separated by ';')")
    return np.stack([parse_pose(f, deformation, what=f"--keyframes pose {i}")
                     for i, f in enumerate(frames)])


def _camera_for(model, thetas, width, height, azimuth, elevation):
    from .evaluation.camera import Camera
    from .geometry.topology import VoxelTopology

    rest = VoxelTopology.of(model.voxels).used_rest_corners
    X = np.concatenate([np.asarray(model.deformation.forward(rest, th))
                        for th in np.atleast_2d(thetas)])
    return Camera.orbit(X.min(0), X.max(0), azimuth_deg=azimuth, elevation_deg=elevation,
                        width=width, height=height)


def parse_hole_threshold(text, option="--hole-threshold") -> float | None:
    """``--hole-threshold`` / ``--hole-depth-threshold``: a number in (0, 1), or ``none``
    (no hole pass / no depth-guided stage)."""
    if str(text).strip().lower() == "none":
        return None
    try:
        v = float(text)
    except ValueError:
        raise UserError(f"{option} {text!r} is neither a number nor 'none'") from None
    if not 0.0 < v < 1.0:
        raise UserError(f"{option} must be in (0, 1) or 'none', got {text!r}")
    return v


def _positive_int(text):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _nonneg_int(text):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {v}")
    return v


def _fmt(v):
    """Short number text; NaN / None (nothing to average) print as "-"."""
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return "-"
    if isinstance(v, float) and np.isinf(v):
        return "inf" if v > 0 else "-inf"
    if isinstance(v, int):
        return str(v)
    return f"{v:.4g}"


def metrics_table(result, columns=("vs_linearized", "vs_exact", "linearized_vs_exact")) -> str:
    """A short text table of an evaluation result's mean metrics."""
    from .evaluation.metrics import METRIC_NAMES

    cols = [c for c in columns if c in result]
    rows = [k for k in METRIC_NAMES if any(k in result[c] for c in cols)]
    w0 = max(len(r) for r in rows)
    ws = [max(len(c), 10) for c in cols]
    lines = ["  ".join([" " * w0] + [c.rjust(w) for c, w in zip(cols, ws)])]
    for r in rows:
        lines.append("  ".join([r.ljust(w0)] + [_fmt(result[c].get(r)).rjust(w)
                                                 for c, w in zip(cols, ws)]))
    return "\n".join(lines)


# --------------------------------------------------------------------------- commands

def _cmd_device(args) -> int:
    from . import runtime

    q = select_device(args.device)
    print(json.dumps(runtime.info(q), indent=2))
    return 0


def _cmd_train(args) -> int:
    import dataclasses

    from . import runtime
    from .model.model import PRESETS, Model, preset

    if args.preset not in PRESETS:
        raise UserError(f"unknown preset {args.preset!r}; choose one of {', '.join(PRESETS)}")
    out = check_writable(args.out)  # fail at once, not after training
    if args.checkpoint is not None:
        check_writable(args.checkpoint, "--checkpoint")
    deformation = make_deformation(args.deformation)
    mesh = load_mesh(args.mesh)
    q = select_device(args.device)
    if args.target_normal_deg is not None or args.target_distance_voxels is not None:
        return _train_autosize(args, mesh, deformation, q, out)
    from .training.trainer import TrainConfig, train

    overrides = {"resolution": args.resolution}
    if args.K is not None:
        overrides["segments_per_query"] = args.K
    cfg = preset(args.preset, version=args.preset_version, **overrides)
    model = Model(mesh, deformation, cfg, queue=q, seed=args.seed)
    tfields = {f.name for f in dataclasses.fields(TrainConfig)}
    tkw = {"steps": args.steps, "seed": args.seed, "progress": not args.no_progress}
    if args.batch_size is not None:
        tkw["batch_size"] = args.batch_size
    if args.validate_every is not None:
        tkw["validate_every"] = args.validate_every
    if args.checkpoint is not None and "checkpoint" in tfields:
        tkw["checkpoint"] = args.checkpoint
    if getattr(args, "lr_schedule", "preset") == "cosine":
        tkw["lr_schedule"] = "cosine"
    tcfg = TrainConfig(**{k: v for k, v in tkw.items() if k in tfields})
    t0 = time.perf_counter()
    report = train(model, tcfg)
    wall = time.perf_counter() - t0
    saved = save_model(model, out)
    print(f"trained {args.preset} on {args.mesh!r} under {deformation.name} at R={args.resolution} "
          f"for {args.steps} steps in {wall:.1f} s "
          f"({getattr(report, 'samples_per_s', float('nan')):.3g} samples/s) on "
          f"{runtime.device_name(q)}")
    hist = getattr(report, "history", None) or []
    if hist:
        last = hist[-1]
        num = {k: float(v) for k, v in last.items()
               if isinstance(v, (int, float)) and not isinstance(v, bool)}
        parts = [f"loss={_fmt(num['loss'])}"] if "loss" in num else []
        for pre, label in (("L_", "task losses"), ("s_", "learned s_i")):
            kv = [f"{k[len(pre):]}={_fmt(v)}" for k, v in num.items() if k.startswith(pre)]
            if kv:
                parts.append(f"{label}: " + " ".join(kv))
        if "lr" in num:
            parts.append(f"lr={_fmt(num['lr'])}")
        print("last step: " + "; ".join(parts))
    vals = getattr(report, "validations", None) or []
    if vals:
        v = vals[-1]
        m = (v.get("mean") or v.get("metrics") or v) if isinstance(v, dict) else {}
        keys = ("hit_accuracy", "distance_mae_voxels", "normal_deg")
        if all(k in m for k in keys):
            print("held-out validation (vs linearized): " +
                  ", ".join(f"{k}={_fmt(float(m[k]))}" for k in keys))
    rec = getattr(report, "recoveries", None) or []
    if rec:
        print(f"divergence recoveries: {len(rec)}")
    print(f"wrote {saved} ({saved.stat().st_size} bytes)")
    return 0 if saved == out else 1


def _train_autosize(args, mesh, deformation, q, out) -> int:
    """``nif-cl train --target-normal-deg X --target-distance-voxels Y``: the smallest model
    meeting the targets (:func:`nif_cl.training.autosize.autosize`; ``--steps`` and ``--batch-size``
    per trial), saved to ``--out``, reported beside the paper default."""
    from .training.autosize import autosize, default_train_config

    if args.target_normal_deg is None or args.target_distance_voxels is None:
        raise UserError("autosize needs both --target-normal-deg and --target-distance-voxels")
    if args.preset != "proposed":
        raise UserError(f"autosize searches configurations of the 'proposed' preset, not "
                        f"{args.preset!r}")
    tcfg = default_train_config(steps=args.steps, batch_size=args.batch_size or 4096,
                                seed=args.seed)
    res = autosize(mesh, deformation, args.target_normal_deg, args.target_distance_voxels,
                   train_config=tcfg, seed=args.seed, include_default=True, queue=q,
                   progress=print)
    saved = save_model(res.model, out)
    print(f"wrote {saved} ({saved.stat().st_size} bytes)")
    if saved != out:
        return 1
    return 0 if res.met else 3


def _cmd_eval(args) -> int:
    from .evaluation.evaluate import evaluate, write_json

    q = select_device(args.device)
    model = load_model(args.model, q, mesh=args.mesh)
    res = evaluate(model, poses=args.poses, n_rays=args.rays, seed=args.seed,
                   per_pose=not args.no_per_pose)
    print(f"{res['n_poses']} held-out poses x {res['n_rays_per_pose']} rays, "
          f"{res['deformation']}, R={res['resolution']}")
    print(metrics_table(res))
    print(f"rays_per_s {res['rays_per_s']:.4g} (model.trace: traversal + encoding + MLP)")
    print(f"device {res['device']}")
    if args.json:
        p = write_json(res, args.json)
        print(f"wrote {p}")
    return 0


def check_image_size(width, height):
    """Refuse a ``--width x --height`` image of more than :data:`MAX_RENDER_PIXELS`."""
    n = int(width) * int(height)
    if n > MAX_RENDER_PIXELS:
        raise UserError(f"--width {width} x --height {height} = {n} pixels is too large: at "
                        f"most {MAX_RENDER_PIXELS} pixels (4096x4096) per image, since a "
                        "render keeps a few hundred bytes per pixel in memory")


def _cmd_render(args) -> int:
    from .evaluation import metrics, render

    check_image_size(args.width, args.height)
    q = select_device(args.device)
    if args.keyframes is not None and args.pose is not None:
        raise UserError("give --pose or --keyframes, not both")
    hole = parse_hole_threshold(args.hole_threshold)
    hole_depth = parse_hole_threshold(args.hole_depth_threshold, "--hole-depth-threshold")
    model = load_model(args.model, q, mesh=args.mesh)
    deformation = model.deformation
    rest = model.mesh  # the rest-cube mesh when --mesh was given
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {args.out!r} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    R = int(model.voxels.resolution)
    if args.keyframes is not None:
        keys = parse_keyframes(args.keyframes, deformation)
        ts = np.linspace(0, 1, args.frames) if args.frames > 1 else np.zeros(1)
        cam = _camera_for(model, deformation.interpolate(keys, ts), args.width, args.height,
                          args.azimuth, args.elevation)
        t0 = time.perf_counter()
        r = render.render_animation(model, cam, keys, args.frames, out, mesh=rest, queue=q,
                                    hole_threshold=hole, hole_depth_threshold=hole_depth)
        print(f"rendered {args.frames} frames ({args.width}x{args.height}) in "
              f"{time.perf_counter() - t0:.1f} s; animated preview {out / 'frame.gif'}")
        print(f"wrote {len(r['files'])} files to {out}")
        return 0
    theta = (parse_pose(args.pose, deformation) if args.pose is not None
             else np.asarray(deformation.default_theta(), np.float64))
    cam = _camera_for(model, theta, args.width, args.height, args.azimuth, args.elevation)
    t0 = time.perf_counter()
    img = render.render(model, cam, theta, hole_threshold=hole,
                        hole_depth_threshold=hole_depth)
    dt = time.perf_counter() - t0
    filled = "" if hole is None else \
        f"; the hole pass filled {int(img.filled.sum())} isolated misses"
    print(f"rendered pose {np.round(theta, 4).tolist()} at {args.width}x{args.height} in "
          f"{dt:.2f} s ({args.width * args.height / dt:.3g} rays/s){filled}")
    if rest is not None:
        ref = render.render_reference(rest, deformation, theta, cam, queue=q)
        files = render.write_comparison(img, ref, out, "render", 1.0 / R)
        m = metrics.compare(img.as_query(), ref.as_query(), R)
        m.update(render.image_metrics(img, ref, 1.0 / R))
        print("image vs exact: " + ", ".join(
            f"{k}={_fmt(m[k])}" for k in ("hit_accuracy", "distance_mae_voxels", "normal_deg",
                                          "albedo_l1", "material_accuracy", "normal_deg_p95",
                                          "isolated_holes_per_million",
                                          "wrong_surface_per_million")))
    else:
        files = img.write(out, "render")
    print(f"wrote {len(files)} files to {out}")
    return 0


def _cmd_info(args) -> int:
    q = select_device(args.device)
    path = _existing_file(args.model)
    model = load_model(path, q, mesh=args.mesh)
    info = dict(model.info())  # configs, sizes, device (+ mesh and BVH bytes with a mesh)
    info["file"] = str(path)
    info["file_bytes"] = path.stat().st_size
    ref = info.get("reference_nbytes")
    if ref and ref.get("total"):
        info["model_vs_reference"] = float(info["nbytes"]) / float(ref["total"])
    else:
        info["reference_nbytes"] = None  # a model file holds no mesh: give --mesh
    print(json.dumps(info, indent=2, default=_json_default))
    return 0


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if hasattr(o, "to_dict"):
        return o.to_dict()
    return str(o)


# --------------------------------------------------------------------------- parser

def build_parser() -> argparse.ArgumentParser:
    examples = __doc__.split("\n\n")[1]
    p = argparse.ArgumentParser(
        prog="nif-cl", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Train, evaluate, render and inspect deformation-aware neural "
                    "intersection functions (nif_cl, OpenCL).",
        epilog="examples:\n" + examples)
    dev_help = ("OpenCL device: 'P:D' platform:device index, 'P', or a substring of the "
                "device name (default: PYOPENCL_CTX, else PoCL CPU)")
    p.add_argument("--device", default=None, help=dev_help)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--device", default=argparse.SUPPRESS, help=dev_help)
    sub = p.add_subparsers(dest="cmd", required=True)

    d = sub.add_parser("device", parents=[common],
                       help="print the OpenCL platform and device nif_cl uses")
    d.set_defaults(func=_cmd_device)

    t = sub.add_parser("train", parents=[common], help="train a model and save it")
    t.add_argument("--mesh", default="default", help="bundled scene name or mesh file")
    t.add_argument("--deformation", default="twist",
                   help=f"deformation family: {'|'.join(CLI_DEFORMATIONS)}")
    t.add_argument("--preset", default="proposed",
                   help="lsnif-static | deformed-baseline | proposed")
    t.add_argument("--preset-version", type=int, choices=CLI_PRESET_VERSIONS, default=1,
                   help="1 (default): the preset as always; 2: also encode each segment's "
                        "midpoint (more accurate, ~1.1x the query time) and, with K = 1, "
                        "the run-parity hit rule; 3: version 2 with the albedo task's "
                        "priority raised (learns textures; normals somewhat less accurate); "
                        "4: version 2 with a separate albedo field (learns textures without "
                        "costing the geometry; a larger model, ~0.93x the query speed); 5: "
                        "version 4 with float16 hash tables (the same training; the tables "
                        "queried as float16: half their bytes, smaller than version 2's "
                        "model); 6: version 5 with the distance prior (the rest mesh's "
                        "signed distance on a coarse grid as an input) and the normal task "
                        "weighed twice (more accurate normals and distances on real meshes)")
    t.add_argument("--steps", type=_positive_int, default=2000)
    t.add_argument("--resolution", "-R", type=_positive_int, default=32)
    t.add_argument("--seed", type=_nonneg_int, default=0)
    t.add_argument("--batch-size", type=_positive_int, default=None)
    t.add_argument("--K", type=_positive_int, default=None, help="segments per query window")
    t.add_argument("--validate-every", type=_nonneg_int, default=None,
                   help="held-out validation every N steps and at the end (0: never)")
    t.add_argument("--checkpoint", default=None, help="checkpoint file (written atomically)")
    t.add_argument("--lr-schedule", choices=("preset", "cosine"), default="preset",
                   help="learning-rate schedule: the preset's (constant) or a cosine decay "
                        "that ends with this run (TrainConfig.lr_schedule)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.add_argument("--out", required=True, help="model file to write (e.g. model.nif)")
    t.add_argument("--target-normal-deg", type=float, default=None,
                   help="autosize: smallest model with held-out normal error <= X deg vs the "
                   "exact mesh (with --target-distance-voxels; --steps per trial; "
                   "--resolution/--K are searched, not used); exit status 3 if not met")
    t.add_argument("--target-distance-voxels", type=float, default=None,
                   help="autosize: distance error <= Y voxels of R=32")
    t.set_defaults(func=_cmd_train)

    e = sub.add_parser("eval", parents=[common],
                       help="metrics on held-out poses vs linearized and exact references")
    e.add_argument("model")
    e.add_argument("--mesh", default=None,
                   help="the mesh the model was trained on (scene name or file)")
    e.add_argument("--poses", type=_positive_int, default=8)
    e.add_argument("--rays", type=_positive_int, default=4096, help="rays per pose")
    e.add_argument("--seed", type=_nonneg_int, default=0)
    e.add_argument("--json", default=None, help="write the result as JSON here (atomic)")
    e.add_argument("--no-per-pose", action="store_true", help="omit per-pose metrics")
    e.set_defaults(func=_cmd_eval)

    r = sub.add_parser("render", parents=[common], help="render a pose or an animation")
    r.add_argument("model")
    r.add_argument("--pose", default=None,
                   help="comma-separated parameters (default: the family default); a pose "
                   "starting with '-' needs --pose=-1,2")
    r.add_argument("--keyframes", default=None,
                   help="poses 'a,b;c,d' for an animation (--keyframes=-1;1 when it "
                   "starts with '-')")
    r.add_argument("--frames", type=_positive_int, default=24)
    r.add_argument("--out", required=True, help="output directory")
    r.add_argument("--width", type=_positive_int, default=256)
    r.add_argument("--height", type=_positive_int, default=256)
    r.add_argument("--azimuth", type=float, default=-60.0)
    r.add_argument("--elevation", type=float, default=20.0)
    r.add_argument("--mesh", default=None,
                   help="also render the exact deformed mesh and error maps")
    r.add_argument("--hole-threshold", default=str(DEFAULT_HOLE_THRESHOLD),
                   metavar="P|none",
                   help="the hole pass: isolated misses (>= 5 of 8 neighbours hit) are traced "
                   "again deciding at p(hit) > P (default: %(default)s); 'none': no pass, "
                   "every pixel its ray's "
                   "plain answer")
    r.add_argument("--hole-depth-threshold", default=str(DEFAULT_HOLE_DEPTH_THRESHOLD),
                   metavar="P|none",
                   help="the hole pass's depth-guided stage: an isolated miss left whose hit "
                   "neighbours lie within 1 voxel of depth is traced once more over those "
                   "depths (+- 1 voxel) deciding at p(hit) > P (default: %(default)s); "
                   "'none': no such stage")
    r.set_defaults(func=_cmd_render)

    i = sub.add_parser("info", parents=[common], help="configs, memory, device of a model")
    i.add_argument("model")
    i.add_argument("--mesh", default=None, help="the mesh, for mesh + BVH bytes")
    i.set_defaults(func=_cmd_info)
    return p


def _one_line(exc) -> str:
    text = str(exc).strip() or type(exc).__name__
    return " ".join(s.strip() for s in text.splitlines() if s.strip())


def main(argv=None) -> int:
    from . import runtime

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("nif-cl: interrupted", file=sys.stderr)
        return 130
    except runtime.KernelBuildError:
        raise  # a bug or a driver problem, not a user mistake: keep the build log
    except (ValueError, OSError, runtime.NoOpenCLPlatformError) as exc:
        print(f"nif-cl: error: {_one_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
