"""The hit decision's operating curve: false misses against false hits per ``p(hit)`` threshold.

For each trained model (``--model path.nif --mesh name``, repeatable) the same held-out poses
and rays (:func:`nif_cl.evaluation.evaluate.evaluate`, ``--poses`` × ``--rays``, ``--seed``)
are answered once per threshold of ``--thresholds`` (``ModelConfig.hit_threshold``: a
query-time setting, the same trained network) and compared with the exact deformed mesh:
normal error, distance MAE (voxels), hit accuracy, false-miss and false-hit rates (and the
same against the linearized ground truth: ``--against``).
``--parity`` turns the run-parity rule on (as ``table_deformed`` does for recipes v3+);
``--table-dtype float16`` converts the tables first (preset versions 5 and 6 store float16
tables; the ``table_deformed`` cache stores float32).  Prints the device and CPU and writes
JSON (``--out``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import print_device, with_hit_threshold, with_parity_rule, write_json  # noqa: E402
from nif_cl import data, runtime  # noqa: E402
from nif_cl.evaluation import evaluate as ev  # noqa: E402
from nif_cl.model.model import Model  # noqa: E402

KEYS = ("normal_deg", "distance_mae_voxels", "hit_accuracy", "false_miss_rate",
        "false_hit_rate")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", action="append", required=True, help="a model file")
    ap.add_argument("--mesh", action="append", required=True,
                    help="the mesh each --model was trained on (a bundled name or a path)")
    ap.add_argument("--thresholds", default="0.5,0.4,0.3,0.25,0.2")
    ap.add_argument("--poses", type=int, default=8)
    ap.add_argument("--rays", type=int, default=8192)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parity", action="store_true")
    ap.add_argument("--table-dtype", default=None, choices=("float16",))
    ap.add_argument("--against", default="exact", choices=("exact", "linearized"),
                    help="the figures printed: against the exact deformed mesh, or against the "
                         "linearized ground truth the network was trained on (no exact mesh "
                         "needed: how a threshold can be chosen on validation poses, "
                         "--seed other than the evaluation's); the JSON holds both")
    ap.add_argument("--out", default=str(HERE / "results" / "threshold_sweep.json"))
    args = ap.parse_args(argv)
    if len(args.model) != len(args.mesh):
        raise SystemExit("give one --mesh per --model")
    thresholds = [float(x) for x in args.thresholds.split(",") if x.strip()]
    q = runtime.default_queue()
    dev, cpu = print_device(q)
    out = {"settings": vars(args), "device": dev, "cpu": cpu, "models": []}
    for path, mesh in zip(args.model, args.mesh):
        model = Model.load(path, queue=q, mesh=data.load(mesh))
        if args.parity:
            with_parity_rule(model)
        if args.table_dtype:
            model = model.with_table_dtype(args.table_dtype)
        rows = {}
        print(f"\n{path} ({mesh}; {args.poses} poses x {args.rays} rays, seed {args.seed}, vs "
              f"the {args.against} {'mesh' if args.against == 'exact' else 'ground truth'})")
        print("| threshold | normal ° | distance (vox) | hit accuracy | false miss | false hit |")
        print("|---|---|---|---|---|---|")
        for thr in thresholds:
            with_hit_threshold(model, thr)
            res = ev.evaluate(model, poses=args.poses, n_rays=args.rays, seed=args.seed)
            both = {a: {k: float(res[f"vs_{a}"][k]) for k in KEYS}
                    for a in ("exact", "linearized")}
            rows[f"{thr:g}"] = both
            e = both[args.against]
            print(f"| {thr:g} | {e['normal_deg']:.3f} | {e['distance_mae_voxels']:.4f} | "
                  f"{e['hit_accuracy']:.4f} | {100 * e['false_miss_rate']:.2f} % | "
                  f"{100 * e['false_hit_rate']:.2f} % |", flush=True)
        lin = {k: float(res["linearized_vs_exact"][k]) for k in KEYS}
        out["models"].append({"model": str(path), "mesh": mesh, "thresholds": rows,
                              "linearized_vs_exact": lin, "model_bytes": int(model.nbytes)})
        write_json(out, Path(args.out))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
