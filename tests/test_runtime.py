"""Runtime: device choice, program build/caching, errors, and every shipped kernel builds."""
import numpy as np
import pyopencl as cl
import pyopencl.array as cla
import pytest

from nif_cl import runtime


def test_info_reports_device(queue):
    inf = runtime.info(queue)
    for key in ("platform", "device", "opencl_version", "compute_units", "extensions"):
        assert key in inf
    assert inf["compute_units"] >= 1
    assert isinstance(inf["extensions"], list)


def test_caller_context_wins(queue):
    ctx = cl.Context(queue.context.devices)
    assert runtime.get_context(ctx) is ctx
    q2 = runtime.get_queue(ctx)
    assert q2.context == ctx
    assert runtime.get_queue(q2) is q2


def test_build_is_cached_and_defines_apply(queue):
    p1 = runtime.build_program(queue, "selftest.cl", {"SCALE": 2.0, "OFFSET": 1.0})
    p2 = runtime.build_program(queue, "selftest.cl", {"OFFSET": 1.0, "SCALE": 2.0})
    assert p1 is p2
    assert p1.kernel("affine") is p1.kernel("affine")  # fetched once
    p3 = runtime.build_program(queue, "selftest.cl", {"SCALE": 3.0})
    assert p3 is not p1
    x = np.arange(37, dtype=np.float32)
    xd = cla.to_device(queue, x)
    yd = cla.empty_like(xd)
    p1.affine(queue, (64,), None, xd.data, yd.data, np.int32(x.size))
    # exact: small integers times 2 plus 1 are exact in float32
    np.testing.assert_array_equal(yd.get(), 2 * x + 1)
    p3.affine(queue, (64,), None, xd.data, yd.data, np.int32(x.size))
    np.testing.assert_array_equal(yd.get(), 3 * x)


def test_cmpxchg_float_atomic(queue):
    prg = runtime.build_program(queue, "selftest.cl")
    x = np.ones(1000, dtype=np.float32)
    acc = cla.zeros(queue, 1, np.float32)
    prg.atomic_sum(queue, (1000,), None, cla.to_device(queue, x).data, acc.data, np.int32(1000))
    # exact: integer sums below 2^24 are exact in float32 in any order
    assert acc.get()[0] == 1000.0


def test_build_error_names_file_options_and_log(queue, tmp_path, monkeypatch):
    (tmp_path / "broken.cl").write_text("__kernel void f(__global float *x) { x[0] = undefined_thing; }\n")
    monkeypatch.setenv("NIF_CL_KERNEL_DIR", str(tmp_path))
    with pytest.raises(runtime.KernelBuildError) as ei:
        runtime.build_program(queue, "broken.cl", {"FOO": 3})
    msg = str(ei.value)
    assert "broken.cl" in msg and "-DFOO=3" in msg and "undefined_thing" in msg


def test_missing_kernel_file(queue):
    with pytest.raises(FileNotFoundError, match="nope.cl"):
        runtime.build_program(queue, "nope.cl")


def test_no_platform_error_says_how_to_install(monkeypatch):
    def boom():
        raise cl.LogicError("clGetPlatformIDs failed: PLATFORM_NOT_FOUND_KHR")

    monkeypatch.setattr(runtime.cl, "get_platforms", boom)
    with pytest.raises(runtime.NoOpenCLPlatformError, match=r"pip install \"pyopencl\[pocl\]\""):
        runtime._choose_device()


def test_every_shipped_kernel_builds(queue):
    """Builds every .cl file from wherever the installed package finds them."""
    files = runtime.kernel_files()
    assert len(files) >= 1
    for f in files:
        prg = runtime.build_program(queue, f.name)
        assert prg.program.kernel_names  # at least one kernel per file


def test_launcher_rounds_up_and_returns_the_event(queue):
    prg = runtime.build_program(queue, "selftest.cl", {"SCALE": 2.0, "OFFSET": 1.0})
    k = runtime.Launcher(prg, "affine", queue)
    assert 1 <= k.local_size <= 64
    x = np.arange(101, dtype=np.float32)          # not a multiple of the work-group size
    xd = cla.to_device(queue, x)
    yd = cla.zeros_like(xd)
    ev = k(queue, x.size, xd.data, yd.data, np.int32(x.size))
    assert isinstance(ev, cl.Event)
    ev.wait()
    np.testing.assert_array_equal(yd.get(), 2 * x + 1)   # exact: small integers
    assert k(queue, 0, xd.data, yd.data, np.int32(0)) is not None   # n = 0: one idle group
    fixed = runtime.Launcher(prg, "affine", queue, local_size=1)
    assert fixed.local_size == 1
    with pytest.raises(ValueError, match="local size 100000 for kernel 'affine' is outside"):
        runtime.Launcher(prg, "affine", queue, local_size=100000)


def test_launcher_is_safe_from_threads(queue):
    """Launchers of one kernel object share one lock (what makes set-arguments + enqueue
    atomic across threads), and two threads launching that kernel with different arguments
    many times each get their own results.  (Without the lock the race window is narrow:
    an unlocked variant of this loop showed no failure in 600 launches on PoCL, so the
    shared-lock assert is the part that fails if the guard is lost.)"""
    import threading

    prg = runtime.build_program(queue, "selftest.cl", {"SCALE": 2.0, "OFFSET": 1.0})
    a = runtime.Launcher(prg, "affine", queue)
    b = runtime.Launcher(prg, "affine", queue)
    assert a._lock is b._lock is prg.launch_lock("affine")
    assert prg.launch_lock("atomic_sum") is not a._lock
    n = 4096
    xs = [np.full(n, v, np.float32) for v in (3.0, 5.0)]
    bad = []

    def work(x):
        q = cl.CommandQueue(queue.context)
        k = runtime.Launcher(prg, "affine", q)
        xd = cla.to_device(q, x)
        for _ in range(200):
            yd = cla.zeros(q, n, np.float32)
            k(q, n, xd.data, yd.data, np.int32(n))
            if not np.array_equal(yd.get(), 2 * x + 1):
                bad.append(float(x[0]))

    ts = [threading.Thread(target=work, args=(x,)) for x in xs]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not bad


def test_launcher_driver_local(queue):
    """``local_size=DRIVER_LOCAL``: no work-group size, exactly ``max(n, 1)`` work-items."""
    prg = runtime.build_program(queue, "selftest.cl", {"SCALE": 2.0, "OFFSET": 1.0})
    k = runtime.Launcher(prg, "affine", queue, local_size=runtime.DRIVER_LOCAL)
    assert k.local_size is None
    x = np.arange(101, dtype=np.float32)
    xd = cla.to_device(queue, x)
    yd = cla.zeros_like(xd)
    k(queue, x.size, xd.data, yd.data, np.int32(x.size)).wait()
    np.testing.assert_array_equal(yd.get(), 2 * x + 1)
    with pytest.raises(ValueError, match="local_size must be"):
        runtime.Launcher(prg, "affine", queue, local_size="auto")


def _direct_launches(path):
    """``(line, what)`` for every kernel launch in ``path`` that bypasses
    :class:`nif_cl.runtime.Launcher`: ``enqueue_nd_range_kernel``, ``set_args``/``set_arg``,
    ``cl.Kernel(...)``, and calls shaped like pyopencl's ``kernel(queue, global, local,
    *args)``: a third argument that is a tuple literal, ``None`` or a name with "local" in
    it, with a tuple literal or a call (``gsz(n)``) as second argument or a tuple third
    (NumPy calls excepted).  A heuristic: a launch with both sizes in plain variables
    would pass it."""
    import ast

    tree = ast.parse(path.read_text(), str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr in (
                "enqueue_nd_range_kernel", "set_args", "set_arg"):
            out.append((node.lineno, node.attr))
        elif isinstance(node, ast.Name) and node.id == "enqueue_nd_range_kernel":
            out.append((node.lineno, node.id))
        elif isinstance(node, ast.Attribute) and node.attr == "Kernel" and \
                isinstance(node.value, ast.Name) and node.value.id in ("cl", "pyopencl"):
            out.append((node.lineno, "cl.Kernel"))
        elif isinstance(node, ast.Call) and len(node.args) >= 3:
            root = node.func
            while isinstance(root, ast.Attribute):
                root = root.value
            if isinstance(root, ast.Name) and root.id in ("np", "numpy"):
                continue
            a1, a2 = node.args[1], node.args[2]
            name2 = a2.attr if isinstance(a2, ast.Attribute) else getattr(a2, "id", "")
            local = isinstance(a2, ast.Tuple) or (isinstance(a2, ast.Constant) and
                                                  a2.value is None) or "local" in name2
            if local and (isinstance(a1, (ast.Tuple, ast.Call)) or isinstance(a2, ast.Tuple)):
                out.append((node.lineno, "kernel(queue, (global,), (local,), ...) call"))
    return sorted(dict(reversed(out)).items())   # one entry a line


def test_every_kernel_launch_goes_through_the_launcher():
    """Issue 12: all of nif_cl's kernel launches go through ``runtime.Launcher`` (which
    takes the kernel's launch lock, so launches are thread-safe); only runtime.py itself
    enqueues kernels."""
    from pathlib import Path

    import nif_cl

    pkg = Path(nif_cl.__file__).resolve().parent
    bad = []
    for path in sorted(pkg.rglob("*.py")):
        if path == pkg / "runtime.py":
            continue
        for line, what in _direct_launches(path):
            bad.append(f"{path.relative_to(pkg.parent)}:{line}: {what}")
    assert not bad, ("kernel launches outside nif_cl/runtime.py (use runtime.Launcher, "
                     "which sets the arguments and enqueues under the kernel's launch "
                     "lock):\n  " + "\n  ".join(bad))


def test_direct_launch_check_catches_the_old_forms(tmp_path):
    src = tmp_path / "old.py"
    src.write_text(
        "import numpy as np\n"
        "def f(cl, q, k, g, ls, a):\n"
        "    k(q, (g,), (ls,), a)\n"
        "    k(q, (g,), None, a)\n"
        "    k.set_args(a)\n"
        "    cl.enqueue_nd_range_kernel(q, k, (g,), (ls,))\n"
        "    np.where(a, (1, 2), (3, 4))\n"
        "    k(q, g, a, wait_for=None)\n"
        "    k(q, (g,), self._local, a)\n"
        "    k(q, gsz(g), (ls,), a)\n"
        "    cla.empty(q, (g, 3), np.float32)\n")
    assert sorted(ln for ln, _ in _direct_launches(src)) == [3, 4, 5, 6, 9, 10]
