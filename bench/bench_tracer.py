"""Benchmark of the exact reference tracer (nif_cl.rt.trace.TriangleTracer) and the LBVH.

Prints the device, then on a ~80-100 k triangle mesh (the bundled bunny when nif_cl.data
ships one, else an 81 920-triangle icosphere) with 1 M random rays (origins on a sphere of
twice the mesh's bounding radius, aimed at uniform points of its bounding box):

- tracer build ms (cold: first build in the process, kernels compiled; warm: rebuild),
  refit ms (deformed vertices), intersect and occluded Mrays/s (end to end from host arrays,
  and the device part: uploads + kernel + wait),
- LBVH refit ms over 5 k and 30 k boxes (host float32, host float64, boxes in place),
- the sort used by the build, host numpy argsort vs pyopencl RadixSort, at 5 k-100 k keys,
- when ``embreex`` is importable: the same rays through embreex (Embree 4, one call from
  one thread; and split over two Python threads), and the ratio.

Writes JSON (``--out``, default bench/results/tracer.json).  Medians over ``--repeat``
runs; the machine may be shared, so compare numbers from one run only.

    python bench/bench_tracer.py [--rays 1000000] [--repeat 5] [--out PATH] [--quick]
                                 [--mesh auto|icosphere|bunny] [--no-embree]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from nif_cl.evaluation.images import atomic_path  # noqa: E402
from nif_cl import runtime  # noqa: E402
from nif_cl.rt.bvh import Bvh  # noqa: E402
from nif_cl.rt.trace import TriangleTracer  # noqa: E402
from common import med  # noqa: E402


def load_mesh(which="auto"):
    """(name, vertices, faces): ``auto`` = a bundled bunny if nif_cl.data has one, else the
    81 920-triangle icosphere; ``icosphere`` forces the latter, ``bunny`` the former."""
    import trimesh

    if which == "icosphere":
        m = trimesh.creation.icosphere(subdivisions=6)
        return "icosphere(6)", np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
    try:
        import nif_cl.data as data

        ddir = Path(data.__file__).resolve().parent
        for pat in ("bunny*.obj", "bunny*.ply", "bunny*.off"):
            for f in sorted(ddir.glob(pat)):
                m = trimesh.load(str(f), force="mesh", process=False)
                if len(m.faces) >= 1000:
                    return f.name, np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
    except Exception as exc:  # a broken data file must not stop the benchmark
        print(f"(bundled bunny not usable: {exc})")
    if which == "bunny":
        raise SystemExit("no bundled bunny found in nif_cl.data")
    m = trimesh.creation.icosphere(subdivisions=6)
    return "icosphere(6)", np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def make_rays(rng, V, n):
    lo, hi = V.min(axis=0), V.max(axis=0)
    c = 0.5 * (lo + hi)
    r = 0.5 * np.linalg.norm(hi - lo)
    o = rng.normal(size=(n, 3))
    o = c + 2.0 * r * o / np.linalg.norm(o, axis=1, keepdims=True)
    tgt = lo + rng.random((n, 3)) * (hi - lo)
    return o, tgt - o


def timeit(fn, repeat):
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def bench_tracer(V, F, o, d, repeat, q):
    res = {}
    t0 = time.perf_counter()
    tr = TriangleTracer(V, F, queue=q)
    res["build_cold_ms"] = (time.perf_counter() - t0) * 1e3
    warm = []
    for _ in range(repeat):
        tr.rebuild()
        warm.append(tr.build_ms)
    res["rebuild_ms"] = med(warm)
    fresh = timeit(lambda: TriangleTracer(V, F, queue=q), repeat)
    res["build_ms"] = med(fresh)           # whole tracer build with kernels already compiled
    lo, hi = V.min(axis=0), V.max(axis=0)
    Vd = V * 1.02 + 0.01 * (hi - lo) * np.sin(4.0 * V[:, [1, 2, 0]])
    refits = []
    for i in range(repeat):
        tr.refit(Vd if i % 2 == 0 else V)
        refits.append(tr.refit_ms)
    res["refit_ms"] = med(refits)
    tr.refit(V)
    st = tr.stats()
    res.update(sah_cost=st["sah_cost"], depth=st["depth"], nbytes=st["nbytes"], sort=st["sort"])
    n = o.shape[0]
    for name, fn in (("intersect", tr.intersect), ("occluded", tr.occluded)):
        fn(o[:1000], d[:1000])              # first enqueue per kernel compiles again
        tot, dev = [], []
        out = None
        for _ in range(repeat):
            out = fn(o, d)
            tot.append(tr.last_timings["total_ms"])
            dev.append(tr.last_timings["device_ms"])
        res[f"{name}_ms"] = med(tot)
        res[f"{name}_device_ms"] = med(dev)
        res[f"{name}_mrays_s"] = n / (med(tot) * 1e-3) / 1e6
        res[f"{name}_device_mrays_s"] = n / (med(dev) * 1e-3) / 1e6
        if name == "intersect":
            res["hit_fraction"] = float((out[1] >= 0).mean())
            hits = out
        else:
            res["occluded_equals_hit"] = bool(np.array_equal(out, hits[1] >= 0))
    return res, hits


def bench_bvh_refit(q, repeat, sizes=(5000, 30000)):
    rng = np.random.default_rng(5)
    out = {}
    for n in sizes:
        c = rng.random((n, 3))
        lo64, hi64 = c, c + 0.01
        lo32, hi32 = lo64.astype(np.float32), hi64.astype(np.float32)
        b = Bvh.build(lo32, hi32, queue=q)
        r = {}
        for label, args, kw in (("host_float32", (lo32, hi32), {}), ("host_float64", (lo64, hi64), {}),
                                ("in_place", (), {}), ("in_place_no_validate", (), {"validate": False})):
            ms = []
            for _ in range(max(repeat, 20)):
                b.refit(*args, **kw)
                ms.append(b.refit_ms)
            r[label] = {"median_ms": med(ms), "min_ms": float(min(ms))}
        out[str(n)] = r
    return out


def bench_sort(q, repeat, sizes=(5000, 30000, 65536, 100000)):
    import pyopencl.array as cla

    from nif_cl.rt.bvh import _radix_sorter

    rng = np.random.default_rng(6)
    srt = _radix_sorter(q.context)
    out = {}
    for n in sizes:
        codes = rng.integers(0, 2 ** 30, size=n, dtype=np.uint32)
        dk = cla.to_device(q, codes)
        dv = cla.arange(q, n, dtype=np.int32)

        def host():
            c = dk.get()
            order = np.argsort(c, kind="stable").astype(np.int32)
            cla.to_device(q, order)
            cla.to_device(q, np.ascontiguousarray(c[order]))
            q.finish()

        def device():
            srt(dk, dv, key_bits=30, queue=q)
            q.finish()

        device()  # first call compiles
        h = timeit(host, max(repeat, 10))
        dv_ = timeit(device, max(repeat, 10))
        lo = np.random.default_rng(7).random((n, 3)).astype(np.float32)
        hi = lo + np.float32(0.01)
        builds = {}
        for s in ("host", "device"):
            b = Bvh.build(lo, hi, queue=q, sort=s)
            ms = []
            for _ in range(repeat):
                b.rebuild()
                ms.append(b.build_ms)
            builds[s] = med(ms)
        out[str(n)] = {"host_argsort_ms": med(h), "radix_sort_ms": med(dv_),
                       "build_ms_host_sort": builds["host"], "build_ms_device_sort": builds["device"]}
    return out


def bench_embree(V, F, o, d, repeat, hits):
    try:
        from embreex import rtcore_scene as rtcs
        from embreex.mesh_construction import TriangleMesh
    except ImportError as exc:
        return {"available": False, "reason": f"embreex not importable ({exc})"}
    import embreex

    res = {"available": True, "version": getattr(embreex, "__version__", "?")}
    tri = V[F].astype(np.float32)
    ms = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        sc = rtcs.EmbreeScene()
        TriangleMesh(sc, tri)
        sc.run(o[:1].astype(np.float32), d[:1].astype(np.float32))   # commits (builds) the scene
        ms.append((time.perf_counter() - t0) * 1e3)
    res["build_ms"] = med(ms)
    dn = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    o32 = o.astype(np.float32)
    n = o.shape[0]
    for name, query in (("intersect", "INTERSECT"), ("occluded", "OCCLUDED")):
        out = None
        ms = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            out = sc.run(o32, dn, query=query)
            ms.append((time.perf_counter() - t0) * 1e3)
        res[f"{name}_mrays_s_1call"] = n / (med(ms) * 1e-3) / 1e6
        if name == "intersect":
            res["prim_agreement"] = float(np.mean(np.asarray(out) == hits[1]))
        # two Python threads (scales only if embreex releases the GIL)
        half = n // 2
        with ThreadPoolExecutor(2) as ex:
            ms2 = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                list(ex.map(lambda s: sc.run(o32[s], dn[s], query=query),
                            [slice(0, half), slice(half, n)]))
                ms2.append((time.perf_counter() - t0) * 1e3)
        res[f"{name}_mrays_s_2threads"] = n / (med(ms2) * 1e-3) / 1e6
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rays", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=str(HERE / "results" / "tracer.json"))
    ap.add_argument("--quick", action="store_true", help="100 k rays, 2 repeats, small sort sizes")
    ap.add_argument("--no-embree", action="store_true")
    ap.add_argument("--mesh", choices=("auto", "icosphere", "bunny"), default="auto")
    args = ap.parse_args(argv)
    if args.quick:
        args.rays, args.repeat = min(args.rays, 100_000), 2
    q = runtime.default_queue()
    dev = runtime.device_name(q)
    print(f"device: {dev}")
    name, V, F = load_mesh(args.mesh)
    print(f"mesh: {name}, {len(F)} triangles, {len(V)} vertices; rays: {args.rays}")
    rng = np.random.default_rng(args.seed)
    o, d = make_rays(rng, V, args.rays)
    tr, hits = bench_tracer(V, F, o, d, args.repeat, q)
    print(f"tracer: build {tr['build_ms']:.1f} ms (cold {tr['build_cold_ms']:.0f} ms, rebuild "
          f"{tr['rebuild_ms']:.1f} ms), refit {tr['refit_ms']:.2f} ms, SAH {tr['sah_cost']:.1f}, "
          f"depth {tr['depth']}, {tr['nbytes'] / 2**20:.1f} MiB, sort={tr['sort']}")
    print(f"  intersect {tr['intersect_mrays_s']:.2f} Mrays/s end to end "
          f"({tr['intersect_device_mrays_s']:.2f} device part), hits {tr['hit_fraction']:.3f}")
    print(f"  occluded  {tr['occluded_mrays_s']:.2f} Mrays/s end to end "
          f"({tr['occluded_device_mrays_s']:.2f} device part), equals intersect hits: "
          f"{tr['occluded_equals_hit']}")
    sizes_refit = (5000,) if args.quick else (5000, 30000)
    br = bench_bvh_refit(q, args.repeat, sizes_refit)
    for n, r in br.items():
        print(f"bvh refit {n} boxes: " + ", ".join(f"{k} {v['median_ms']:.3f} ms (min {v['min_ms']:.3f})"
                                                  for k, v in r.items()))
    sizes_sort = (5000, 30000) if args.quick else (5000, 30000, 65536, 100000)
    srt = bench_sort(q, args.repeat, sizes_sort)
    for n, r in srt.items():
        print(f"sort {n} keys: host argsort {r['host_argsort_ms']:.2f} ms, RadixSort "
              f"{r['radix_sort_ms']:.2f} ms; build {r['build_ms_host_sort']:.2f} ms (host) vs "
              f"{r['build_ms_device_sort']:.2f} ms (device)")
    emb = {"available": False, "reason": "--no-embree"} if args.no_embree else \
        bench_embree(V, F, o, d, args.repeat, hits)
    if emb["available"]:
        emb["ratio_intersect_vs_1call"] = tr["intersect_mrays_s"] / emb["intersect_mrays_s_1call"]
        emb["ratio_intersect_vs_2threads"] = tr["intersect_mrays_s"] / emb["intersect_mrays_s_2threads"]
        emb["ratio_occluded_vs_2threads"] = tr["occluded_mrays_s"] / emb["occluded_mrays_s_2threads"]
        print(f"embreex {emb['version']}: build {emb['build_ms']:.1f} ms, intersect "
              f"{emb['intersect_mrays_s_1call']:.2f} Mrays/s (1 call), "
              f"{emb['intersect_mrays_s_2threads']:.2f} (2 threads); occluded "
              f"{emb['occluded_mrays_s_1call']:.2f} / {emb['occluded_mrays_s_2threads']:.2f}; "
              f"same primitive as ours on {100 * emb['prim_agreement']:.2f} % of rays")
        print(f"  ratio nif_cl/embreex: intersect {emb['ratio_intersect_vs_2threads']:.3f} "
              f"(vs 2 threads), {emb['ratio_intersect_vs_1call']:.3f} (vs 1 call); occluded "
              f"{emb['ratio_occluded_vs_2threads']:.3f}")
    else:
        print(f"embreex: {emb['reason']}")
    result = dict(device=dev, device_info=runtime.info(q), platform=platform.platform(),
                  python=sys.version.split()[0], mesh=name, triangles=int(len(F)),
                  rays=int(args.rays), repeat=args.repeat, tracer=tr, bvh_refit=br, sort=srt,
                  embreex=emb, time=time.strftime("%Y-%m-%d %H:%M:%S"),
                  load_average=os.getloadavg())
    out = Path(args.out)
    with atomic_path(out) as tmp:          # a reader never sees a half-written file
        tmp.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
