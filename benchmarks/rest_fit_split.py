"""The decoded rest pose on identities a model trained on and on held-out ones: capacity or
generalization?

    python benchmarks/rest_fit_split.py characters
    python benchmarks/rest_fit_split.py runs/grow4/train/checkpoint.safetensors --limit 8

For each identity of the model's validation split (identities it trained on; their validation
clip is unseen, their shape is not) and of its test split (identities held out), the first
frame of its first clip is rigged and decoded in its own pose, and scored as Auto scores a mesh
(``Rigger.rest_iou`` at ``rest_fit_points``: 8,192 points of the padded bounding box, inside by
winding number), with where its wrong points lie (their share within 0.005, 0.01 and 0.02 of
the true surface: a blurred boundary, or a part missed or filled). Every re-pose is capped by
this; a low score on trained identities says the decoder cannot hold the shapes (capacity), a
gap to the held-out ones says it does not carry them over (generalization). Real categories
(``data_dir``) only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core import Rigger  # noqa: E402
from canor_core.inference import rest_fit_points, surface_samples  # noqa: E402
from training.evaluate import run_test_sequences  # noqa: E402
from training.metrics import volumetric_iou  # noqa: E402

NEAR = (0.005, 0.01, 0.02)  # normalized units


def rest_fit(rigger: Rigger, mesh, seed: int = 0) -> tuple[float, np.ndarray]:
    """Decoded rest IoU of one mesh, as Auto reads it, and the distance of each point the decoder
    gets wrong to the true surface (normalized units; nearest of 100,000 surface samples)."""
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    points, inside = rest_fit_points(vertices, faces, seed=seed)
    rig = rigger.rig((vertices, faces), seed=seed)
    occupied = rigger.occupancy(rig, points) > 0.5
    wrong = occupied != inside
    surface = surface_samples(mesh, 100_000, seed)[:, :3]
    distance = cKDTree(surface).query(points[wrong])[0] / rig.normalization.extent if wrong.any() else np.zeros(0)
    return volumetric_iou(occupied, inside), distance


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="bundled model name or checkpoint")
    parser.add_argument("--limit", type=int, default=None, help="at most this many identities a split")
    parser.add_argument("--n-points", type=int, default=None,
                        help="surface samples the model reads (default: as trained; no weight depends on it)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rigger = Rigger.load(args.model)
    if args.n_points:
        rigger.cfg = rigger.model.cfg = rigger.cfg.replace(n_points=args.n_points)
    tc = rigger.metadata["train_config"]
    if not tc.get("data_dir"):
        print(f"error: {args.model} was trained on procedural data; this reads real identities", file=sys.stderr)
        return 2
    means, near = {}, {}
    for split, label in (("val", "trained on"), ("test", "held out")):
        first = {}
        for seq in run_test_sequences(tc, log=lambda *_: None, split=split):
            first.setdefault(seq.name.split("/")[0], seq.frames[0].mesh)
        names = sorted(first)[:args.limit]
        fits = [rest_fit(rigger, first[n]) for n in names]
        scores = [s for s, _ in fits]
        means[label] = float(np.mean(scores))
        far = np.concatenate([d for _, d in fits])
        near[label] = [float(np.mean(far < r)) if len(far) else 1.0 for r in NEAR]
        print(f"{label} ({split} split, {len(names)}): " + ", ".join(f"{n} {s:.3f}" for n, s in zip(names, scores,
                                                                                                   strict=True)))
    print("mean rest IoU: " + ", ".join(f"{k} {v:.3f}" for k, v in means.items()))
    print("points the decoder gets wrong, share within " + "/".join(str(r) for r in NEAR) + " of the surface: "
          + ", ".join(f"{k} " + "/".join(f"{v:.2f}" for v in shares) for k, shares in near.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
