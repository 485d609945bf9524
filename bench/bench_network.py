"""Network speed: NeuralField training and inference samples/s beside the PyTorch peer, and
the fused MLP forward's GFLOP/s beside numpy's sgemm on the same matrix shapes.

    python bench/bench_network.py [--quick] [--out bench/results/network.json]

Model (the peer's, ``bench/peers/torch_nif.py``): hash grid L=2, N0=64, growth 2, Fdim=3,
T=2^16, looked up at 7 points per sample (one rest point through γ with F=3), MLP
42→64→64→64→12 (ReLU, no biases; 12 outputs = 8 heads + 4 material logits), batch 16384.

* **train**: one whole ``NeuralField`` step on device buffers (``enqueue_train_step``):
  zero grads, ψ forward, fused MLP forward + multi-task loss + backward, ψ backward into the
  hash tables, guarded Adam over all parameters.  Nothing is skipped; the loss is the full
  5-task uncertainty-weighted loss (the peer trains a plain MSE, i.e. does less work).
  The peer: ``zero_grad`` + forward + MSE + ``backward`` + ``torch.optim.Adam.step``.
* **infer**: ψ forward + MLP inference with all heads (``enqueue_infer``) vs the peer's
  forward under ``torch.inference_mode``.
* **mlp forward**: ``Network.infer`` on a ready (B, 42) input matrix (includes the weight
  packing kernel and the heads), FLOPs ``2·(42·64 + 2·64·64 + 64·12)`` per sample, beside
  ``numpy.matmul`` float32 with preallocated outputs on the same four shapes
  ((B,42)@(42,64), 2× (B,64)@(64,64), (B,64)@(64,12)).

Each round times every contender back to back (``--steps`` calls each; device work is
enqueued and synchronized once per contender per round); the figures are medians over
``--rounds`` interleaved rounds.  The last three lines printed are ``train_vs_torch=``,
``infer_vs_torch=`` and ``mlp_vs_sgemm=`` ratios (``null`` when torch is not installed).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "bench", ROOT / "bench" / "peers"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from common import med as med_of  # noqa: E402

BATCH = 16384


def build_field(queue):
    from nif_cl.nn.encoding import EncodingConfig
    from nif_cl.nn.field import FieldConfig, NeuralField

    cfg = FieldConfig(encoding=EncodingConfig(n_frequencies=3, n_levels=2, base_resolution=64,
                                              per_level_scale=2.0, n_features_per_level=3,
                                              log2_hashmap_size=16),
                      n_points=1, n_flags=0, width=64, hidden_layers=3, n_materials=4)
    f = NeuralField(cfg, queue, seed=0)
    assert f.n_in == 42 and f.network_config.n_out == 12
    return f


def device_data(queue, batch, seed=0):
    import pyopencl.array as cla

    rng = np.random.default_rng(seed)
    pts = rng.random((batch, 1, 3)).astype(np.float32)
    t = np.zeros((batch, 8), np.float32)
    t[:, 0] = rng.random(batch) < 0.5
    t[:, 1] = rng.uniform(0.01, 1.0, batch)
    nv = rng.normal(size=(batch, 3))
    t[:, 2:5] = nv / np.linalg.norm(nv, axis=1, keepdims=True)
    t[:, 5:8] = rng.random((batch, 3))
    lab = rng.integers(0, 4, batch).astype(np.int32)
    x = rng.random((batch, 42)).astype(np.float32) * 1e-2
    return {"points": cla.to_device(queue, pts), "targets": cla.to_device(queue, t),
            "labels": cla.to_device(queue, lab), "mlp_inputs": cla.to_device(queue, x)}


def torch_peer(batch, seed=0):
    """(train_step, infer, info) closures of the peer model, or None without torch."""
    try:
        import torch
        from torch_nif import closures
    except ImportError:
        return None
    train, infer = closures(batch, seed)
    return train, infer, {"torch_version": torch.__version__,
                          "torch_threads": torch.get_num_threads()}


def sgemm_chain(batch, rng):
    shapes = [(42, 64), (64, 64), (64, 64), (64, 12)]
    a = [rng.random((batch, k)).astype(np.float32) for k, _ in shapes]
    w = [rng.random(s).astype(np.float32) for s in shapes]
    out = [np.empty((batch, n), np.float32) for _, n in shapes]

    def run():
        for ai, wi, oi in zip(a, w, out):
            np.matmul(ai, wi, out=oi)

    flops = 2 * batch * sum(k * n for k, n in shapes)
    return run, flops


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="a short run (< 30 s)")
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "network.json"))
    p.add_argument("--rounds", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="calls per contender per round")
    p.add_argument("--batch", type=int, default=BATCH)
    args = p.parse_args(argv)
    rounds = args.rounds or (3 if args.quick else 9)
    steps = args.steps or (3 if args.quick else 6)
    if rounds < 1 or steps < 1 or args.batch < 16:
        p.error("--rounds and --steps must be >= 1, --batch >= 16")
    batch = args.batch

    from nif_cl import runtime
    from nif_cl.evaluation.images import atomic_path
    from nif_cl.nn.loss import Loss

    queue = runtime.default_queue()
    dev = runtime.device_name(queue)
    print(f"device: {dev} ({runtime.device_info(queue).compute_units} compute units); "
          f"host {platform.processor() or platform.machine()}, {os.cpu_count()} logical cores")
    field = build_field(queue)
    data = device_data(queue, batch)
    net = field.network
    flops_per_sample = net.config.flops_per_sample()

    def ours_train():
        for _ in range(steps):
            field.enqueue_train_step(data["points"], None, None, data["targets"], data["labels"])
        queue.finish()

    def ours_infer():
        for _ in range(steps):
            field.enqueue_infer(data["points"])
        queue.finish()

    mlp_out = {}

    def ours_mlp():
        for _ in range(steps):
            mlp_out["r"] = net.infer(field.store.params, data["mlp_inputs"],
                                     offset=field.layout["mlp"].offset)
        queue.finish()

    sgemm, sgemm_flops = sgemm_chain(batch, np.random.default_rng(1))

    def numpy_sgemm():
        for _ in range(steps):
            sgemm()

    peer = torch_peer(batch)
    contenders = {"ours_train": ours_train, "ours_infer": ours_infer, "ours_mlp": ours_mlp,
                  "numpy_sgemm": numpy_sgemm}
    if peer is not None:
        contenders["torch_train"] = lambda: [peer[0]() for _ in range(steps)]
        contenders["torch_infer"] = lambda: [peer[1]() for _ in range(steps)]
    else:
        print("torch not installed")

    for fn in contenders.values():  # warm-up: builds, first-enqueue compiles, allocations
        fn()
    lt = Loss.read(field._loss_out)
    if not lt.finite:
        raise SystemExit(f"benchmark training step is not finite: {lt}")

    times = {k: [] for k in contenders}
    for _ in range(rounds):
        for name, fn in contenders.items():
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) / steps)
    med = {k: med_of(v) for k, v in times.items()}
    if not field.last_step_finite or field.skipped_steps:
        raise SystemExit("the guard skipped benchmark steps: the timing would not be honest")

    res = {
        "device": dev,
        "device_info": runtime.device_info(queue).as_dict(),
        "host_cpu_count": os.cpu_count(),
        "numpy": np.__version__,
        "batch": batch,
        "rounds": rounds,
        "steps_per_round": steps,
        "model": {"encoding": field.config.encoding.to_dict(),
                  "network": field.network_config.to_dict(), "points_per_sample": 7,
                  "n_params": field.n_params, "nbytes": field.nbytes,
                  "encoding_grad_mode": field.grad_mode},
        "seconds_per_call_median": med,
        "seconds_per_call_all": times,
        "train_samples_per_s": batch / med["ours_train"],
        "infer_samples_per_s": batch / med["ours_infer"],
        "mlp_forward_gflops": flops_per_sample * batch / med["ours_mlp"] / 1e9,
        "sgemm_gflops": sgemm_flops / med["numpy_sgemm"] / 1e9,
        "notes": "ours: full multi-task loss + guarded Adam over hash tables, MLP and s_i; "
                 "torch peer: MSE loss + torch.optim.Adam. Medians of interleaved rounds.",
    }
    res["mlp_vs_sgemm"] = res["mlp_forward_gflops"] / res["sgemm_gflops"]
    if peer is not None:
        res.update(peer[2])
        res["torch_train_samples_per_s"] = batch / med["torch_train"]
        res["torch_infer_samples_per_s"] = batch / med["torch_infer"]
        res["train_vs_torch"] = res["train_samples_per_s"] / res["torch_train_samples_per_s"]
        res["infer_vs_torch"] = res["infer_samples_per_s"] / res["torch_infer_samples_per_s"]
    else:
        res["torch_version"] = None
        res["train_vs_torch"] = res["infer_vs_torch"] = None

    print(f"batch {batch}, {rounds} rounds x {steps} calls, medians:")
    print(f"  train  ours {res['train_samples_per_s'] / 1e3:9.1f} k samples/s"
          + (f"   torch {res['torch_train_samples_per_s'] / 1e3:9.1f} k" if peer else ""))
    print(f"  infer  ours {res['infer_samples_per_s'] / 1e3:9.1f} k samples/s"
          + (f"   torch {res['torch_infer_samples_per_s'] / 1e3:9.1f} k" if peer else ""))
    print(f"  MLP forward {res['mlp_forward_gflops']:7.1f} GFLOP/s   numpy sgemm "
          f"{res['sgemm_gflops']:7.1f} GFLOP/s (same shapes)")
    out = Path(args.out)
    with atomic_path(out) as tmp:
        tmp.write_text(json.dumps(res, indent=2, sort_keys=True))
    print(f"wrote {out}")

    def fmt(v):
        return "null" if v is None else f"{v:.3f}"

    print(f"train_vs_torch={fmt(res['train_vs_torch'])}")
    print(f"infer_vs_torch={fmt(res['infer_vs_torch'])}")
    print(f"mlp_vs_sgemm={fmt(res['mlp_vs_sgemm'])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
