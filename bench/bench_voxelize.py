"""Voxelization speed: exact SAT voxelization at resolutions 32, 64, 128.

    python bench/bench_voxelize.py [--out bench/results/voxelize.json] [--repeats 3]

Meshes: ``sphere_101k`` (``trimesh.creation.uv_sphere(count=[160, 160])``, 101 120
triangles, scaled into [0.05, 0.95]^3: the issue's "100 k-triangle mesh", built in code so
the number never depends on a data file), and, when ``nif_cl.data`` is present, the bundled
bunny (56 k) and the bunny subdivided once (224 k), normalized to the rest cube.

Voxelization runs on the host (NumPy + libigl), so the "device" is this machine's CPU; its
model and core count are printed and recorded.  Each time is the median of ``--repeats``
runs (wall clock, ``time.perf_counter``).  The last line printed is
``voxelize_r128_100k_s=<seconds>`` for ``sphere_101k`` at resolution 128 (target: ≤ 5 s on
the 2-core development machine).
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
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def meshes():
    import trimesh

    out = []
    m = trimesh.creation.uv_sphere(count=[160, 160])
    V = np.asarray(m.vertices)
    V = (V - V.min(0)) / (V.max(0) - V.min(0)).max() * 0.9 + 0.05
    out.append(("sphere_101k", V, np.asarray(m.faces, dtype=np.int64)))
    try:
        from nif_cl import data
        bunny = data.load("bunny")
    except Exception as exc:  # data module or file missing: report, keep the headline mesh
        print(f"(bunny skipped: {type(exc).__name__}: {exc})")
        return out
    nb, _ = bunny.normalized(128)
    out.append((f"bunny_{len(nb.faces) // 1000}k", nb.vertices, nb.faces))
    sv, sf = trimesh.remesh.subdivide(nb.vertices, nb.faces)
    out.append((f"bunny_subdiv_{len(sf) // 1000}k", np.asarray(sv), np.asarray(sf, dtype=np.int64)))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "voxelize.json"))
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--resolutions", default="32,64,128")
    args = p.parse_args(argv)
    from nif_cl.geometry.voxelize import voxelize

    res = [int(r) for r in args.resolutions.split(",")]
    cpu = cpu_model()
    info = {"device": f"host CPU: {cpu}", "cpu": cpu, "cpu_count": os.cpu_count(),
            "python": platform.python_version(), "numpy": np.__version__,
            "repeats": args.repeats, "meshes": []}
    print(f"device: host CPU ({cpu}, {os.cpu_count()} logical cores); numpy {np.__version__}")
    headline = None
    for name, V, F in meshes():
        entry = {"name": name, "n_triangles": int(len(F)), "results": []}
        for R in res:
            voxelize((V, F), min(R, 8))  # warm-up (imports, allocator)
            times = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                g = voxelize((V, F), R)
                times.append(time.perf_counter() - t)
            med = float(np.median(times))
            entry["results"].append({"resolution": R, "seconds": med, "all_seconds": times,
                                     "occupied": g.n_occupied, "pairs": int(g.tri_ids.size),
                                     "nbytes": g.nbytes})
            print(f"{name:>18s} ({len(F):7d} tris)  R={R:4d}  {med:7.3f} s  "
                  f"occupied {g.n_occupied:7d}  pairs {g.tri_ids.size:8d}")
            if name == "sphere_101k" and R == 128:
                headline = med
        info["meshes"].append(entry)
    from nif_cl.evaluation.images import atomic_path

    out = Path(args.out)
    with atomic_path(out) as tmp:          # a reader never sees a half-written file
        tmp.write_text(json.dumps(info, indent=2))
    print(f"wrote {out}")
    print(f"voxelize_r128_100k_s={headline if headline is not None else float('nan'):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
