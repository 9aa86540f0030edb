"""Where the decoded rest pose is wrong: the distance of each misclassified point to the true
surface, on the gauges' identities and points (``training.gauges``).

    python benchmarks/rest_errors.py quadruped --identities 45 46 47

Errors close to the surface (a blurred boundary) call for sharper local geometry; errors far
from it (a missing part, a filled gap) for better blobs or a better grid.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from canor_core import Rigger  # noqa: E402
from canor_core.inference import Normalization  # noqa: E402
from training.gauges import gauge_sequences, rest_points  # noqa: E402
from training.procedural import CATEGORIES  # noqa: E402

BANDS = (0.005, 0.01, 0.02, 0.04)  # normalized units


def rest_errors(rigger: Rigger, seq, seed: int = 0) -> dict:
    source = seq.frames[0]
    vertices = np.asarray(source.mesh.vertices)
    norm = Normalization.of_points(vertices)
    rig = rigger.rig(source.mesh, seed=seed)
    pts = rest_points(rigger, rig, vertices, norm, seed=seed)
    pred, truth = rigger.occupancy(rig, pts) > 0.5, source.inside(pts)
    wrong = pred != truth
    surface = source.mesh.sample(1_000_000, seed=seed)  # about 0.001 apart: a floor well below the first band
    dist = cKDTree(surface).query(pts[wrong])[0] / norm.extent
    return {"iou": float((pred & truth).sum() / (pred | truth).sum()), "false_inside": int((pred & ~truth).sum()),
            "false_outside": int((~pred & truth).sum()), "median": float(np.median(dist)),
            **{f"within {b}": float((dist < b).mean()) for b in BANDS}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", help="a bundled model's name or a checkpoint of a procedural category")
    parser.add_argument("--category", default=None, help="procedural category (default: the checkpoint's)")
    parser.add_argument("--identities", type=int, nargs="+", default=[45, 46, 47])
    args = parser.parse_args(argv)
    rigger = Rigger.load(args.checkpoint)
    category = args.category or rigger.metadata.get("category")
    if category not in CATEGORIES:
        print(f"error: needs a procedural category ({', '.join(CATEGORIES)}); got {category!r} (--category)",
              file=sys.stderr)
        return 2
    sequences = gauge_sequences(category, args.identities, max_frames=1)  # the rest pose only
    rows = [(seq.name, rest_errors(rigger, seq)) for seq in sequences]
    keys = list(rows[0][1])
    print("| sequence | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for name, row in rows + [("mean", {k: float(np.mean([r[k] for _, r in rows])) for k in keys})]:
        print(f"| {name} | " + " | ".join(f"{row[k]:.4g}" for k in keys) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
