"""The fuzz properties of tests/test_fuzz.py, run longer on demand.

    python bench/fuzz.py --examples 2000 --seed 0            # every property
    python bench/fuzz.py --examples 500 --only rays,pose     # some of them

Imports the properties (``PROPERTIES``) and the hypothesis wrapper (``hypothesis_test``)
from ``tests/test_fuzz.py`` -- one copy of each property -- and runs each with
``--examples`` examples from seed ``--seed`` (not derandomized: a new seed explores new
inputs; the same seed repeats them).  Prints, per property, the number of examples run,
what the calls returned (results, error types, known defects skipped) and any failure
with its falsifying example (hypothesis shrinks it first), and writes a JSON summary
atomically to ``bench/results/fuzz.json`` (``--out``).  Exit status 1 when a property
failed.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
for p in (ROOT, ROOT / "tests"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

import test_fuzz as fz  # noqa: E402  (the properties live with the CI tests)

from nif_cl import runtime  # noqa: E402
from nif_cl.evaluation.images import atomic_path  # noqa: E402


def _failures(exc) -> list:
    """One entry per distinct failure (hypothesis raises an ExceptionGroup for several),
    each with hypothesis' notes (the falsifying example)."""
    subs = list(exc.exceptions) if isinstance(exc, BaseExceptionGroup) else [exc]
    out = []
    for e in subs:
        head = "".join(traceback.format_exception_only(type(e), e)).strip()
        notes = [str(n) for n in getattr(e, "__notes__", [])]
        tb = traceback.extract_tb(e.__traceback__)
        where = [f"{f.filename.replace(str(ROOT) + '/', '')}:{f.lineno} in {f.name}"
                 for f in tb[-4:]]
        out.append({"error": head.splitlines()[0][:2000], "notes": notes, "where": where})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=2000,
                    help="hypothesis examples per property (default 2000)")
    ap.add_argument("--seed", type=int, default=0, help="hypothesis seed (default 0)")
    ap.add_argument("--only", default="",
                    help=f"comma-separated properties (default all: {', '.join(fz.PROPERTIES)})")
    ap.add_argument("--out", default=str(HERE / "results" / "fuzz.json"),
                    help="JSON summary (default bench/results/fuzz.json)")
    args = ap.parse_args(argv)
    if args.examples < 1:
        ap.error("--examples must be >= 1")
    names = [n for n in args.only.split(",") if n] or list(fz.PROPERTIES)
    unknown = sorted(set(names) - set(fz.PROPERTIES))
    if unknown:
        ap.error(f"unknown properties {unknown}; known: {', '.join(fz.PROPERTIES)}")

    device = runtime.device_name()
    print(f"fuzz: {len(names)} properties x {args.examples} examples, seed {args.seed}; "
          f"device {device}", flush=True)
    summary = {"examples": args.examples, "seed": args.seed, "device": device,
               "date": time.strftime("%Y-%m-%d %H:%M:%S"), "properties": {}}
    failed = 0
    t_all = time.perf_counter()
    for name in names:
        p = fz.PROPERTIES[name]
        fz.STATS[name].clear()
        test = fz.hypothesis_test(p, max_examples=args.examples, seed=args.seed)
        t0 = time.perf_counter()
        try:
            test()
            status, fails = "passed", []
        except Exception as exc:         # a property failed: report it, go on with the rest
            status, fails = "FAILED", _failures(exc)
            failed += 1
        dt = time.perf_counter() - t0
        counts = dict(sorted(fz.STATS[name].items()))
        n = counts.pop("examples", 0)
        summary["properties"][name] = {"status": status, "examples": n, "seconds": round(dt, 2),
                                       "ci_examples": p.examples, "outcomes": counts,
                                       "failures": fails}
        print(f"{name:22s} {status:6s} {n:6d} examples {dt:7.1f} s", flush=True)
        for k, v in counts.items():
            print(f"{'':24s}{v:6d}  {k}")
        for f in fails:
            print(f"{'':24s}FAILURE: {f['error']}")
            for line in f["notes"]:
                for ln in line.splitlines():
                    print(f"{'':26s}{ln}")
            for w in f["where"]:
                print(f"{'':26s}at {w}")
    summary["seconds"] = round(time.perf_counter() - t_all, 1)
    summary["failed"] = failed
    out = Path(args.out)
    with atomic_path(out) as tmp:
        tmp.write_text(json.dumps(summary, indent=2, default=str) + "\n")
    print(f"{failed} of {len(names)} properties failed; {summary['seconds']} s; wrote {out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
