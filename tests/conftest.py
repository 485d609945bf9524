"""Shared fixtures.

``queue`` (and ``ctx``) is parametrized over every OpenCL device the machine has (pyopencl's
``pytest_generate_tests_for_pyopencl`` pattern): tests that take it run once per device, the
device's name in the test id.  The device nif_cl chooses by default (PoCL CPU unless
``PYOPENCL_CTX`` says otherwise) comes first and uses the process-wide default queue, so on a
one-device machine nothing changes.  ``NIF_CL_TEST_DEVICES=default`` restricts the run to
that device.  Tests that build objects without a queue use the default device.

:func:`require` skips a test on a device that lacks a capability, naming what is missing.
"""
import os

import numpy as np
import pytest


def _test_devices():
    """(id, device) pairs: the default device first, then every other device of every
    platform (each once)."""
    import pyopencl as cl

    from nif_cl import runtime

    default = runtime.default_queue().device
    out = [(_device_id(default), default)]
    if os.environ.get("NIF_CL_TEST_DEVICES", "all").strip().lower() == "default":
        return out
    for p in cl.get_platforms():
        for d in p.get_devices():
            if d.int_ptr != default.int_ptr:
                out.append((_device_id(d), d))
    return out


def _device_id(dev):
    name = " ".join(dev.name.split())
    return f"{dev.platform.name.split()[0]}:{name}"[:60]


def pytest_generate_tests(metafunc):
    if "queue" in metafunc.fixturenames or "ctx" in metafunc.fixturenames:
        devs = _test_devices()
        metafunc.parametrize("_device", [d for _, d in devs], ids=[i for i, _ in devs],
                             indirect=True, scope="session")


@pytest.fixture(scope="session")
def _device(request):
    return request.param


_queues = {}


@pytest.fixture(scope="session")
def queue(_device):
    import pyopencl as cl

    from nif_cl import runtime

    q = runtime.default_queue()
    if _device.int_ptr == q.device.int_ptr:
        return q
    if _device.int_ptr not in _queues:
        _queues[_device.int_ptr] = cl.CommandQueue(cl.Context([_device]))
    return _queues[_device.int_ptr]


@pytest.fixture(scope="session")
def ctx(queue):
    return queue.context


def require(queue_or_none, capability: str):
    """Skip the calling test when the device (``None``: the default one) lacks
    ``capability`` (``"fp64"``), naming the device and what is missing."""
    from nif_cl import runtime

    info = runtime.device_info(queue_or_none)
    have = {"fp64": info.has_fp64}
    if capability not in have:
        raise ValueError(f"unknown capability {capability!r}; known: {sorted(have)}")
    if not have[capability]:
        pytest.skip(f"device {info.device!r} lacks {capability} (cl_khr_fp64): the test checks "
                    "the double-precision path")


@pytest.fixture
def rng():
    """A seeded generator; tests that need their own seed make one."""
    return np.random.default_rng(12345)


def pytest_report_header(config):
    try:
        from nif_cl import runtime

        names = ", ".join(i for i, _ in _test_devices())
        return (f"nif_cl device: {runtime.device_name()} ; devices for per-device tests: {names}"
                f" ; kernels from {runtime.kernel_dir()}")
    except Exception as exc:  # the header must not hide the real failure in a test
        return f"nif_cl device: unavailable ({exc})"
