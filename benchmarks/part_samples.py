"""What the encoder sees of each part: surface samples, blobs and how well the blobs hold it.

    python benchmarks/part_samples.py characters
    python benchmarks/part_samples.py characters --temperature 2   # every token's attention sharpened
    python benchmarks/part_samples.py animals --parts '^(Front|Back)(Upper|Lower)Leg\\.[LR]$|^Head$|^Body$'

For the first test source of each test identity of a bundled model's card (parts from the skin,
each vertex's dominant bone: measurement only), per part:

* **samples**: its share of the surface samples the encoder reads (``n_points``, uniform by
  area), the share it would get from one sample per occupied 0.02-wide cell of the
  normalized box (from 40,000 area samples; sampling by space instead of area), and from the
  outer surface only (those of 40,000 area samples with the outside within 0.005 along their
  normal, either way, by winding number: layered shells such as hair over a skull left out);
* **blobs**: the blob centres nearest to it (the card's "parts holding a blob");
* **reach**: the mean distance of its samples to the nearest blob centre, and its half
  thickness there (a ray cast inward along each sample's normal to the far side of the mesh,
  Blender's BVH tree; normalized units);
* the attention's spread: the effective number of points a token attends to, 1 / Σ w².

The question it answers: where the surface-reach term (``lambda_reach``) and the attention put
blobs, and why a limb segment goes without one (docs/experiments/2026-12-14-characters.md).
"""

from __future__ import annotations

import argparse
import re
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core import Rigger  # noqa: E402
from canor_core.inference import Normalization, surface_samples  # noqa: E402
from training.evaluate import run_test_sequences  # noqa: E402
from training.geometry import winding_inside  # noqa: E402

BAR = r"^(UpperArm|LowerArm|UpperLeg|LowerLeg)\.[LR]$|^Head$|^Torso$"
CELL = 0.02
OUTER = 0.005  # normalized units


def half_thickness(mesh, samples: np.ndarray) -> np.ndarray:
    """Half the distance from each sample (object space, with outward normals) to the mesh
    along its inward normal (NaN where the ray leaves the mesh). Shapes: (N, 6) -> (N,)"""
    from mathutils import Vector
    from mathutils.bvhtree import BVHTree

    tree = BVHTree.FromPolygons([tuple(v) for v in np.asarray(mesh.vertices, float)],
                                [tuple(t) for t in np.asarray(mesh.faces).tolist()])
    out = np.full(len(samples), np.nan)
    for i, (p, n) in enumerate(zip(samples[:, :3], samples[:, 3:6], strict=True)):
        hit = tree.ray_cast(Vector(p - 1e-5 * n), Vector(-n))
        if hit[0] is not None:
            out[i] = 0.5 * hit[3]
    return out


def by_space(mesh, norm: Normalization, n: int, seed: int) -> np.ndarray:
    """``n`` samples, one per occupied cell of side CELL (normalized), from 40,000 by area."""
    dense = surface_samples(mesh, 40_000, seed)[:, :3]
    _, first = np.unique(np.floor(norm.to_normalized(dense) / CELL).astype(np.int64), axis=0, return_index=True)
    return dense[np.random.default_rng(seed).choice(first, min(n, len(first)), replace=False)]


def outer(mesh, norm: Normalization, seed: int) -> np.ndarray:
    """Of 40,000 samples by area (object space), those on the outer surface: the outside is within
    ``OUTER`` (normalized) of the sample along its normal, on one side or the other."""
    dense = surface_samples(mesh, 40_000, seed, normals=True)
    step = OUTER * norm.extent * dense[:, 3:6]
    keep = ~winding_inside(mesh, dense[:, :3] + step) | ~winding_inside(mesh, dense[:, :3] - step)
    return dense[keep, :3]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="bundled model name or checkpoint (its card's test split is read)")
    parser.add_argument("--parts", default=BAR, help="regular expression of the part names to report")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--temperature", type=float, default=1.0,
                        help="scale the codebook by this (sharpens every token's attention by it; 1: as trained)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rigger = Rigger.load(args.model)
    rigger.model.encoder.codebook.data *= args.temperature
    sequences = run_test_sequences(rigger.metadata["train_config"], log=lambda *_: None)
    sources = {}
    for seq in sequences:
        sources.setdefault(seq.name.rsplit("/", 1)[0], seq.frames[0])
    wanted = re.compile(args.parts)
    print("| identity | part | samples (area) | samples (space) | samples (outer) | blobs | reach to a centre "
          "| half thickness |")
    print("|---|---|---|---|---|---|---|---|")
    totals: dict[str, list] = {}
    for name, frame in sources.items():
        if frame.part_names is None:
            print(f"error: {name} has no ground-truth parts", file=sys.stderr)
            return 2
        mesh, names = frame.mesh, frame.part_names
        norm = Normalization.of_points(np.asarray(mesh.vertices))
        samples = surface_samples(mesh, rigger.cfg.n_points, args.seed, normals=True)
        points = torch.from_numpy(norm.samples_to_normalized(
            samples if rigger.cfg.point_normals else samples[:, :3]).astype(np.float32))[None]
        with torch.no_grad():
            encoded = rigger.model.encode(points)
        centres = encoded["blobs"].x[0].numpy()
        W = encoded["attention"][0]
        spread = float((1.0 / (W ** 2).sum(-1)).mean())
        reach = np.linalg.norm(points[0, :, None, :3].numpy() - centres[None], axis=-1).min(1)
        thick = half_thickness(mesh, samples) / norm.extent
        part = np.array([names[i] for i in frame.part_of(samples[:, :3])])
        space = Counter(names[i] for i in frame.part_of(by_space(mesh, norm, rigger.cfg.n_points, args.seed)))
        shell = Counter(names[i] for i in frame.part_of(outer(mesh, norm, args.seed)))
        blobs = Counter(names[i] for i in frame.part_of(norm.to_object(centres)))
        for p in (p for p in names if wanted.search(p)):
            m = part == p
            row = [m.mean(), space[p] / sum(space.values()), shell[p] / sum(shell.values()), blobs[p],
                   reach[m].mean() if m.any() else np.nan, np.nanmean(thick[m]) if m.any() else np.nan]
            totals.setdefault(p, []).append(row)
            print(f"| {name} | {p} | {row[0]:.3f} | {row[1]:.3f} | {row[2]:.3f} | {row[3]} | {row[4]:.3f} "
                  f"| {row[5]:.3f} |")
        print(f"| {name} | (attention spread: {spread:.0f} of {rigger.cfg.n_points} points a token) | | | | | | |")
    print("\n| part (mean of identities) | samples (area) | samples (space) | samples (outer) | blobs "
          "| reach to a centre | half thickness |")
    print("|---|---|---|---|---|---|---|")
    for p, rows in totals.items():
        r = np.nanmean(np.array(rows, float), 0)
        print(f"| {p} | {r[0]:.3f} | {r[1]:.3f} | {r[2]:.3f} | {r[3]:.1f} | {r[4]:.3f} | {r[5]:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
