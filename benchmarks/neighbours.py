"""Nearest neighbours of the decoded field on the CPU: the full distance matrix and ``topk``
(what the decoder's local path and the support gate did before) against the k-d tree
(``canor_core.geometry.nearest_indices`` / ``nearest_distance``), in one run.

    python benchmarks/neighbours.py quadruped --points 100000 --repeats 3

A bundled model (or checkpoint) rigs the first test clip of its card and its field is
evaluated, in its last frame's pose, at uniform points (the size of the evaluation's IoU
query); the two neighbour searches alternate. Prints each one's times, the ratio of the
medians and how far the two fields differ (largest probability difference, and points whose
inside/outside flips). Compare ratios within one run, not times across machines.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import canor_core.decoder as decoder  # noqa: E402
import canor_core.inference as inference  # noqa: E402
from canor_core import Rigger  # noqa: E402
from canor_core.geometry import nearest_distance, nearest_indices  # noqa: E402
from training.evaluate import card_test_clips  # noqa: E402


def all_distances_indices(queries: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    with torch.no_grad():
        return torch.cdist(queries, points).topk(k, dim=-1, largest=False).indices


def all_distances_nearest(queries: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    return torch.cdist(queries, points).min(-1).values


SEARCHES = {"distances + topk": (all_distances_indices, all_distances_nearest),
            "k-d tree": (nearest_indices, nearest_distance)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", nargs="?", default="quadruped", help="bundled model name or checkpoint path")
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rigger = Rigger.load(args.model)
    sequences, _ = card_test_clips(args.model, rigger, None, 1, None)
    frames = sequences[0].frames
    rig = rigger.rig(frames[0].mesh)
    pose = rigger.pose_of(frames[-1].mesh, rig)
    decoded = rigger.decode(rig, pose)
    points = rig.normalization.to_object(np.random.default_rng(0).uniform(-0.8, 0.8, (args.points, 3)))
    times: dict[str, list[float]] = {name: [] for name in SEARCHES}
    fields: dict[str, np.ndarray] = {}
    try:
        for _ in range(args.repeats):
            for name, (indices, nearest) in SEARCHES.items():
                decoder.nearest_indices, inference.nearest_distance = indices, nearest
                start = time.perf_counter()
                fields[name] = rigger.occupancy(rig, points, decoded=decoded)
                times[name].append(time.perf_counter() - start)
    finally:
        decoder.nearest_indices, inference.nearest_distance = nearest_indices, nearest_distance
    print(f"{args.model}, clip {sequences[0].name}, {args.points} points, {args.threads} thread(s), "
          f"{rigger.field_draws} field draws, local path k = {rigger.cfg.local_k}")
    for name, runs in times.items():
        print(f"  {name:18s} " + " ".join(f"{t:.2f}" for t in runs) + f" s (median {statistics.median(runs):.2f})")
    base, tree = (fields[name] for name in SEARCHES)
    ratio = statistics.median(times["distances + topk"]) / statistics.median(times["k-d tree"])
    print(f"  ratio (distances / k-d tree): {ratio:.2f}; "
          f"largest probability difference {np.abs(base - tree).max():.2e}, "
          f"inside/outside flips {int(((base > 0.5) != (tree > 0.5)).sum())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
