"""How the encoder's forward reads float16 hash tables (``EncodingConfig.table_dtype``,
preset version 5), against the float32 read, on the device in use.

The paper's default encoding (F = 3, L = 2, N0 = 64, Fdim = 3, T = 2^16) on ``--points``
(65536) samples x 6 window points, random tables of the trained tables' scale; three
contenders run alternating (``--repeat`` rounds, each ``--inner`` launches, medians):

* ``float32``: ``encode_forward`` on the float32 tables;
* ``float16 bits``: ``encode_forward_half`` with ``half_decode="bits"`` (the float32
  rebuilt from the 16-bit pattern with integer operations; the default on CPU devices);
* ``float16 vload_half``: the same with OpenCL's ``vload_half``.

All three outputs are checked: the two float16 reads bit-identical to each other and to
the float32 kernel on the rounded tables.  Prints ``bits_vs_float32=`` and
``vload_half_vs_float32=`` (throughput ratios) and writes JSON (``--out``, default
``bench/results/half_decode.json``, atomically) with the device, CPU model and ISA.

    python bench/bench_half_decode.py [--points N] [--repeat K] [--inner M]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from common import med, print_device, timed, write_json  # noqa: E402
from nif_cl import runtime  # noqa: E402
from nif_cl.nn.encoding import Encoding, EncodingConfig, round_tables_half  # noqa: E402


def main(argv=None):
    import pyopencl.array as cla

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, default=65536, help="samples (x 6 points each)")
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--inner", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(HERE / "results" / "half_decode.json"))
    a = ap.parse_args(argv)
    out_path = Path(a.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    q = runtime.default_queue()
    dev, cpu = print_device(q)
    cfg = EncodingConfig()
    encs = {"float32": Encoding(cfg, q, half_decode="bits"),
            "float16 bits": Encoding(cfg, q, half_decode="bits"),
            "float16 vload_half": Encoding(cfg, q, half_decode="vload_half")}
    enc = encs["float32"]
    rng = np.random.default_rng(a.seed)
    # trained tables are mostly small (init 1e-4, then ~1e-3..1): log-uniform magnitudes
    tab = (rng.choice([-1.0, 1.0], enc.n_params) *
           10.0 ** rng.uniform(-5, 0, enc.n_params)).astype(np.float32)
    p32 = cla.to_device(q, tab)
    p16 = enc.to_half(p32, 0)
    N, P = a.points, 6
    pts = cla.to_device(q, rng.random((N, P, 3)).astype(np.float32))
    outs = {k: cla.empty(q, (N, enc.n_output_dims(P)), np.float32) for k in encs}
    tabs = {"float32": p32, "float16 bits": p16, "float16 vload_half": p16}

    def run(k):
        for _ in range(a.inner):
            encs[k].forward(tabs[k], 0, pts, outs[k])
        q.finish()

    for k in encs:          # builds and warm-up
        run(k)
    ref = enc.encode(round_tables_half(tab), pts.get())
    same = {k: bool(np.array_equal(outs[k].get(), ref)) for k in encs if k != "float32"}
    times = {k: [] for k in encs}
    for _ in range(a.repeat):
        for k in encs:
            times[k].append(timed(lambda: run(k))[0] / a.inner)
    ms = {k: 1e3 * med(v) for k, v in times.items()}
    pps = {k: N * P / (v / 1e3) for k, v in ms.items()}
    res = {"device": dev, "cpu": cpu, "settings": vars(a), "median_ms": ms,
           "points_per_s": pps, "identical_to_float32_on_rounded_tables": same,
           "bits_vs_float32": pps["float16 bits"] / pps["float32"],
           "vload_half_vs_float32": pps["float16 vload_half"] / pps["float32"],
           "runs_ms": {k: [1e3 * t for t in v] for k, v in times.items()}}
    print(" | ".join(f"{k} {ms[k]:.1f} ms" for k in encs) + f"; identical: {same}")
    print(f"bits_vs_float32={res['bits_vs_float32']:.3f}")
    print(f"vload_half_vs_float32={res['vload_half_vs_float32']:.3f}")
    write_json(res, out_path)
    print(f"wrote {out_path}")
    if not all(same.values()):
        raise SystemExit("the float16 reads differ from the float32 kernel on the rounded "
                         "tables")


if __name__ == "__main__":
    main()
