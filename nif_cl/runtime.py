"""OpenCL runtime: device choice, program building and caching, device facts.

Device choice (first that applies):

1. a caller-supplied ``pyopencl.Context`` or ``pyopencl.CommandQueue``;
2. the ``PYOPENCL_CTX`` environment variable (pyopencl's own syntax, e.g. ``0:0``);
3. the PoCL CPU device ("Portable Computing Language" platform);
4. the first device of the first platform.

Programs are real ``.cl`` files in the package's kernel directory (top-level ``cl/`` in
the source tree, installed as ``nif_cl/cl``), specialized with ``-D`` defines and allowed
to ``#include`` the shared headers there.  Each (context, file, defines) is built once and
kept; kernels are fetched once per program (``prg.name`` builds a new kernel object at
every access on pyopencl, which costs ~130 µs a launch on PoCL).

There is no silent fallback to NumPy: without an OpenCL platform every entry point raises
:class:`NoOpenCLPlatformError`, which says how to install PoCL from pip.
"""
from __future__ import annotations

import hashlib
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

try:  # pyopencl is a hard dependency; keep the import error readable.
    import pyopencl as cl
except ImportError as exc:  # pragma: no cover - exercised only on broken installs
    raise ImportError(
        "nif_cl needs pyopencl; install it with PoCL (a CPU OpenCL driver) by "
        "`pip install \"pyopencl[pocl]\"`"
    ) from exc

__all__ = [
    "NoOpenCLPlatformError",
    "DeviceSelectionError",
    "KernelBuildError",
    "Program",
    "get_context",
    "get_queue",
    "default_queue",
    "build_program",
    "kernel_dir",
    "kernel_files",
    "info",
    "DeviceInfo",
    "device_info",
]

INSTALL_HINT = (
    "no OpenCL platform was found. Install the PoCL CPU driver from pip with "
    "`pip install \"pyopencl[pocl]\"` (it brings pocl-binary-distribution), or install "
    "your GPU vendor's OpenCL ICD, then check with `python -c \"import pyopencl as cl; "
    "print(cl.get_platforms())\"`."
)


class NoOpenCLPlatformError(RuntimeError):
    """No OpenCL platform or device could be found."""


class DeviceSelectionError(ValueError):
    """``PYOPENCL_CTX`` names no usable OpenCL device; the message gives its value and the
    available platforms and devices."""


class KernelBuildError(RuntimeError):
    """An OpenCL program failed to build; the message carries file, options and log."""


# --------------------------------------------------------------------------- device choice

_lock = threading.RLock()
_default_queue: "cl.CommandQueue | None" = None


def _platforms():
    try:
        plats = cl.get_platforms()
    except cl.LogicError as exc:  # PLATFORM_NOT_FOUND_KHR surfaces as LogicError
        raise NoOpenCLPlatformError(INSTALL_HINT) from exc
    if not plats:
        raise NoOpenCLPlatformError(INSTALL_HINT)
    return plats


def _choose_device() -> "cl.Device":
    plats = _platforms()
    for p in plats:
        if "portable computing language" in p.name.lower() or "pocl" in p.vendor.lower():
            devs = [d for d in p.get_devices() if d.type & cl.device_type.CPU]
            if devs:
                return devs[0]
    for p in plats:
        devs = p.get_devices()
        if devs:
            return devs[0]
    raise NoOpenCLPlatformError(INSTALL_HINT)


def get_context(ctx: "cl.Context | cl.CommandQueue | None" = None) -> "cl.Context":
    """The context to use: the caller's, else ``PYOPENCL_CTX``, else PoCL CPU, else first."""
    if isinstance(ctx, cl.CommandQueue):
        return ctx.context
    if isinstance(ctx, cl.Context):
        return ctx
    if ctx is not None:
        raise TypeError(f"expected a pyopencl Context or CommandQueue, got {type(ctx).__name__}")
    return default_queue().context


def get_queue(q: "cl.Context | cl.CommandQueue | None" = None) -> "cl.CommandQueue":
    """A command queue: the caller's queue, a new queue on the caller's context, or the default."""
    if isinstance(q, cl.CommandQueue):
        return q
    if isinstance(q, cl.Context):
        with _lock:
            hit = _context_queues.get(q.int_ptr)
            if hit is None or hit[0] != q:
                hit = (q, cl.CommandQueue(q))  # keep q alive so int_ptr stays unique
                _context_queues[q.int_ptr] = hit
            return hit[1]
    if q is not None:
        raise TypeError(f"expected a pyopencl Context or CommandQueue, got {type(q).__name__}")
    return default_queue()


_context_queues: dict = {}


def _device_listing(plats) -> str:
    out = []
    for pi, p in enumerate(plats):
        try:
            devs = p.get_devices()
        except cl.Error:
            devs = []
        names = ", ".join(f"{pi}:{di} {d.name.strip()}" for di, d in enumerate(devs))
        out.append(f"platform {pi} {p.name.strip()!r}: {names or 'no devices'}")
    return "; ".join(out)


def default_queue() -> "cl.CommandQueue":
    """The process-wide default queue (created on first use).  A ``PYOPENCL_CTX`` that
    matches no device (or whose context cannot be created) raises
    :class:`DeviceSelectionError` naming its value and the available devices."""
    global _default_queue
    with _lock:
        if _default_queue is None:
            env = os.environ.get("PYOPENCL_CTX")
            if env:
                plats = _platforms()
                try:
                    ctx = cl.create_some_context(interactive=False)
                except (cl.Error, ValueError, IndexError) as exc:
                    why = " ".join(str(exc).split()) or type(exc).__name__
                    raise DeviceSelectionError(
                        f"PYOPENCL_CTX={env!r} does not select an OpenCL device ({why}); "
                        f"available: {_device_listing(plats)}; set it to 'P:D' (platform "
                        "and device index) or unset it") from None
            else:
                ctx = cl.Context([_choose_device()])
            _default_queue = cl.CommandQueue(ctx)
        return _default_queue


# --------------------------------------------------------------------------- device facts

@dataclass(frozen=True)
class DeviceInfo:
    """Device limits read at run time (kernels must not assume PoCL's)."""

    platform: str
    platform_version: str
    device: str
    device_type: str
    opencl_version: str
    opencl_c_version: str
    compute_units: int
    max_work_group_size: int
    local_mem_size: int
    global_mem_size: int
    max_mem_alloc_size: int
    preferred_float_vector_width: int
    extensions: tuple
    is_cpu: bool

    @property
    def has_fp64(self) -> bool:
        return "cl_khr_fp64" in self.extensions

    @property
    def has_int64_atomics(self) -> bool:
        return "cl_khr_int64_base_atomics" in self.extensions

    @property
    def has_float_atomics(self) -> bool:
        return "cl_ext_float_atomics" in self.extensions

    def as_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["extensions"] = list(self.extensions)
        return d


_info_cache: dict = {}


def device_info(q: "cl.Context | cl.CommandQueue | None" = None) -> DeviceInfo:
    """Facts about the (first) device of the chosen context."""
    ctx = get_context(q)
    dev = ctx.devices[0]
    key = dev.int_ptr
    hit = _info_cache.get(key)
    if hit is None:
        hit = DeviceInfo(
            platform=dev.platform.name.strip(),
            platform_version=dev.platform.version.strip(),
            device=dev.name.strip(),
            device_type=cl.device_type.to_string(dev.type),
            opencl_version=dev.version.strip(),
            opencl_c_version=dev.opencl_c_version.strip(),
            compute_units=int(dev.max_compute_units),
            max_work_group_size=int(dev.max_work_group_size),
            local_mem_size=int(dev.local_mem_size),
            global_mem_size=int(dev.global_mem_size),
            max_mem_alloc_size=int(dev.max_mem_alloc_size),
            preferred_float_vector_width=int(dev.preferred_vector_width_float),
            extensions=tuple(sorted(dev.extensions.split())),
            is_cpu=bool(dev.type & cl.device_type.CPU),
        )
        _info_cache[key] = hit
    return hit


def info(q: "cl.Context | cl.CommandQueue | None" = None) -> dict:
    """Platform, device, OpenCL version, compute units, extensions, as a dict."""
    return device_info(q).as_dict()


def device_name(q: "cl.Context | cl.CommandQueue | None" = None) -> str:
    """One line naming the device, for benchmark output."""
    d = device_info(q)
    return f"{d.device} ({d.platform} {d.platform_version}; {d.compute_units} CU)"


# --------------------------------------------------------------------------- kernel files

def kernel_dir() -> Path:
    """Where the ``.cl`` files are.

    ``NIF_CL_KERNEL_DIR`` wins; else the installed package data ``nif_cl/cl``; else the
    source tree's top-level ``cl/`` beside the package.
    """
    env = os.environ.get("NIF_CL_KERNEL_DIR")
    if env:
        p = Path(env)
        if not p.is_dir():
            raise FileNotFoundError(f"NIF_CL_KERNEL_DIR={env!r} is not a directory")
        return p
    here = Path(__file__).resolve().parent
    for cand in (here / "cl", here.parent / "cl"):
        if cand.is_dir() and any(cand.glob("*.cl")):
            return cand
    raise FileNotFoundError(
        f"nif_cl's OpenCL kernels were not found (looked in {here / 'cl'} and "
        f"{here.parent / 'cl'}); reinstall the package with `pip install .`"
    )


def kernel_files() -> list:
    """Every ``.cl`` file that ships with the package."""
    return sorted(kernel_dir().glob("*.cl"))


# --------------------------------------------------------------------------- programs

def _format_defines(defines: Mapping | None) -> list:
    opts = []
    for k, v in sorted((defines or {}).items()):
        if not str(k).isidentifier():
            raise ValueError(f"bad OpenCL define name {k!r}")
        if v is None or v is True:
            opts.append(f"-D{k}")
        elif v is False:
            continue
        elif isinstance(v, float):
            opts.append(f"-D{k}={v!r}f")
        else:
            opts.append(f"-D{k}={v}")
    return opts


class Program:
    """A built program with kernels fetched once and kept."""

    def __init__(self, program: "cl.Program", filename: str, options: list):
        self.program = program
        self.filename = filename
        self.options = options
        self._kernels: dict = {}
        self._launch_locks: dict = {}
        self._klock = threading.Lock()

    def launch_lock(self, name: str) -> "threading.Lock":
        """The lock that guards the arguments of kernel ``name`` (a ``cl.Kernel`` holds its
        arguments as shared state: two threads setting them at once would interleave);
        :class:`Launcher` takes it around set-arguments + enqueue."""
        with self._klock:
            lk = self._launch_locks.get(name)
            if lk is None:
                lk = self._launch_locks[name] = threading.Lock()
            return lk

    def kernel(self, name: str) -> "cl.Kernel":
        k = self._kernels.get(name)
        if k is None:
            with self._klock:
                k = self._kernels.get(name)
                if k is None:
                    try:
                        k = cl.Kernel(self.program, name)
                    except cl.Error as exc:
                        raise KernelBuildError(
                            f"kernel {name!r} not found in {self.filename} "
                            f"(options {' '.join(self.options)}): {exc}"
                        ) from exc
                    self._kernels[name] = k
        return k

    __getitem__ = kernel

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        return self.kernel(name)


_programs: dict = {}


def _read_with_includes(path: Path) -> str:
    """The source text plus every header it could include (for the cache key)."""
    text = path.read_text()
    hdrs = sorted(path.parent.glob("*.h")) + sorted(path.parent.glob("*.clh"))
    return text + "".join(h.read_text() for h in hdrs)


def build_program(q, filename: str, defines: Mapping | None = None,
                  extra_options: tuple = ()) -> Program:
    """Build ``cl/<filename>`` with ``-D`` defines, once per (context, source, defines).

    ``-I<kernel dir>`` is passed so files may ``#include "common.h"``.  A failure raises
    :class:`KernelBuildError` naming the file, the options and the build log.
    """
    ctx = get_context(q)
    kdir = kernel_dir()
    path = kdir / filename
    if not path.is_file():
        raise FileNotFoundError(f"OpenCL source {filename!r} not found in {kdir}")
    source = path.read_text()
    opts = _format_defines(defines) + list(extra_options)
    key_src = hashlib.sha1(_read_with_includes(path).encode()).hexdigest()
    key = (ctx.int_ptr, str(path), key_src, tuple(opts))
    with _lock:
        prg = _programs.get(key)
        if prg is not None:
            return prg
        # Quote nothing: pyopencl passes options to the driver as one string.
        all_opts = opts + [f"-I{kdir}", "-cl-std=CL1.2"]
        try:
            built = cl.Program(ctx, source).build(options=all_opts)
        except cl.RuntimeError as exc:
            log = str(exc)  # pyopencl puts the driver's build log in the message
            raise KernelBuildError(
                f"building {path} failed\n  options: {' '.join(all_opts)}\n  build log:\n{log}"
            ) from exc
        except cl.Error as exc:
            raise KernelBuildError(
                f"building {path} failed\n  options: {' '.join(all_opts)}\n  error: {exc}"
            ) from exc
        prg = Program(built, str(path), all_opts)
        _programs[key] = prg
        return prg


# --------------------------------------------------------------------------- launching

#: ``Launcher(..., local_size=DRIVER_LOCAL)``: let the driver choose the work-group size
DRIVER_LOCAL = "driver"


class Launcher:
    """One kernel of a built :class:`Program`, launched over ``n`` work-items in 1-D.

    ``Launcher(program, name, queue, local_size=None, max_local=64)``: the work-group size is
    ``local_size`` when given (it must not exceed the kernel's limit on the device), else
    ``min(max_local, the kernel's and the device's limits)``, read at run time.
    ``launcher(queue, n, *args, wait_for=None)`` sets the arguments and enqueues
    ``round_up(max(n, 1), local)`` work-items (kernels check ``gid < n``) and returns the
    ``cl.Event``.  Setting the arguments and enqueueing happen under the kernel's
    :meth:`Program.launch_lock`, so launchers of one kernel may be used from several threads.
    Arguments are anything ``cl.Kernel.set_args`` takes (buffers, NumPy scalars,
    ``cl.LocalMemory``).

    Extension: ``local_size=DRIVER_LOCAL`` (the string ``"driver"``) passes no work-group
    size (``local_work_size = NULL``: the driver picks it) and enqueues exactly
    ``max(n, 1)`` work-items; :attr:`local_size` is then ``None``.  (The Adam kernels use it
    off the CPU, where they run one parameter per work-item.)
    """

    def __init__(self, program: Program, name: str, queue, local_size: int | None = None,
                 max_local: int = 64):
        self.name = name
        self.kernel = program.kernel(name)
        self._lock = program.launch_lock(name)
        q = get_queue(queue)
        kmax = int(self.kernel.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE,
                                                   q.device))
        if isinstance(local_size, str):
            if local_size != DRIVER_LOCAL:
                raise ValueError(f"local_size must be an int, None or {DRIVER_LOCAL!r}, got "
                                 f"{local_size!r}")
            self.local_size = None
        elif local_size is None:
            self.local_size = int(max(1, min(int(max_local), kmax,
                                             device_info(q).max_work_group_size)))
        else:
            self.local_size = int(local_size)
            if not 1 <= self.local_size <= kmax:
                raise ValueError(f"local size {self.local_size} for kernel {name!r} is outside "
                                 f"[1, {kmax}] (the kernel's limit on {q.device.name})")

    def __call__(self, queue, n: int, *args, wait_for=None) -> "cl.Event":
        ls = self.local_size
        if ls is None:   # DRIVER_LOCAL
            g, local = max(int(n), 1), None
        else:
            g, local = round_up(max(int(n), 1), ls), (ls,)
        with self._lock:
            self.kernel.set_args(*args)
            return cl.enqueue_nd_range_kernel(queue, self.kernel, (g,), local,
                                              wait_for=wait_for)


# --------------------------------------------------------------------------- small helpers

def round_up(n: int, m: int) -> int:
    """``n`` rounded up to a multiple of ``m``."""
    return ((int(n) + m - 1) // m) * m


def to_device(q, a, dtype=None):
    """Copy a host array to a new ``pyopencl.array.Array`` (contiguous, given dtype)."""
    import pyopencl.array as cla

    a = np.ascontiguousarray(a, dtype=dtype)
    return cla.to_device(get_queue(q), a)
