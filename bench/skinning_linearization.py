"""The linearization alone under skinning (issue 10): how well the voxel linearization of
``LinearBlendSkinning`` follows the exact skinned mesh, for each weight scheme.

    python bench/skinning_linearization.py [--resolution 32] [--poses 4] [--rays 8192]

For the bundled scenes (the teapot has several parts: body, lid, handle, spout) it samples
held-out poses of the default 3-bone chain and evaluation rays (``evaluate.sample_poses`` /
``sample_rays``), and compares the linearized ground truth (Traverser + GroundTruth over the
whole ray) with the exact skinned mesh (``trace_reference``): hit agreement, false hits,
false misses, normal error.  Weights: ``distance`` (the default: softmax of
``-dist(x, bone)^2 / (2 sigma^2)``, sigma = 0.25, smooth and normalized) and ``bbw``
(libigl's bounded biharmonic weights on a 13^3 lattice, interpolated trilinearly).
Writes ``bench/results/skinning_linearization.json``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from common import cpu_info, write_json  # noqa: E402
from nif_cl import data, runtime  # noqa: E402
from nif_cl.evaluation import evaluate as ev  # noqa: E402
from nif_cl.evaluation import metrics  # noqa: E402
from nif_cl.geometry import deform  # noqa: E402
from nif_cl.geometry.voxelize import voxelize  # noqa: E402
from nif_cl.rt.ground_truth import GroundTruth  # noqa: E402
from nif_cl.rt.trace import trace_reference  # noqa: E402
from nif_cl.rt.traverse import Traverser  # noqa: E402

KEYS = ("hit_accuracy", "false_hit_rate", "false_miss_rate", "normal_deg", "distance_mae_voxels")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", default="teapot,default,bunny")
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--poses", type=int, default=4)
    ap.add_argument("--rays", type=int, default=8192)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(HERE / "results" / "skinning_linearization.json"))
    args = ap.parse_args(argv)
    q = runtime.default_queue()
    R = args.resolution
    res = {"settings": vars(args), "device": runtime.device_name(q), "cpu": cpu_info(),
           "rows": {}}
    print(f"device: {res['device']}", flush=True)
    for scene in args.scenes.split(","):
        mesh, _ = data.load(scene).normalized(R)
        vox = voxelize(mesh, R)
        for wname in ("distance", "bbw"):
            fam = deform.LinearBlendSkinning(weights=wname)
            rng = np.random.default_rng(args.seed)
            poses, _ = ev.sample_poses(fam, args.poses, rng, voxels=vox)
            trav, gt = Traverser(vox, q), GroundTruth(vox, mesh, q)
            rows = []
            for th in poses:
                o, d, _ = ev.sample_rays(mesh, fam, th, vox, args.rays, rng)
                trav.set_pose(fam, th)
                lin = ev.linearized_reference(trav, gt, o, d)
                ex = trace_reference(mesh, fam, th, o, d, queue=q)
                rows.append(metrics.compare(lin, ex, R))
            m = {k: float(np.mean([r[k] for r in rows])) for k in KEYS}
            res["rows"][f"{scene}/{wname}"] = m
            print(f"{scene:>8} {wname:>8}: hit agreement {m['hit_accuracy']:.4f}, false hit "
                  f"{m['false_hit_rate']:.4f}, false miss {m['false_miss_rate']:.4f}, normal "
                  f"{m['normal_deg']:.2f} deg, distance {m['distance_mae_voxels']:.4f} vox",
                  flush=True)
    write_json(res, Path(args.out))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
