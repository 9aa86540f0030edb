"""Surface-tracking benchmark: seconds per frame of "keep my mesh" for several models, one run.

    python benchmarks/track.py quadruped old_quadruped.safetensors --threads 2

Rigs the analytic toy quadruped (marching cubes at --res) with each model and times the
tracker (blob skinning + two Newton steps onto the decoded surface) over a few poses, the
models alternating so machine load hits them alike. Compare the ratio, not the seconds.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core import Rigger  # noqa: E402
from canor_core.shapes import sdf_to_mesh, toy_quadruped_sdf  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", nargs="+", help="bundled model names or checkpoint paths")
    parser.add_argument("--res", type=int, default=96, help="marching-cubes resolution of the toy mesh")
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    mesh = sdf_to_mesh(toy_quadruped_sdf, res=args.res)
    runs = []
    for name in args.models:
        rigger = Rigger.load(name)
        rig = rigger.rig(mesh)
        move = rigger.tracker(rig, mesh.vertices, mesh.faces)
        pose = rig.rest_pose()
        move(pose)  # warm-up
        runs.append({"name": name, "move": move, "pose": pose, "times": [],
                     "params": rigger.model.num_parameters()})
    for _ in range(args.frames):
        for run in runs:
            run["pose"].location[3] += 0.01 * np.ptp(mesh.vertices, 0).max()
            t = time.perf_counter()
            run["move"](run["pose"])
            run["times"].append(time.perf_counter() - t)
    print(f"toy mesh {len(mesh.vertices):,} vertices, {args.threads} threads, {args.frames} frames")
    print("| model | params | s / frame | × first |")
    print("|---|---|---|---|")
    first = float(np.median(runs[0]["times"]))
    for run in runs:
        t = float(np.median(run["times"]))
        print(f"| {run['name']} | {run['params']:,} | {t:.3f} | {t / first:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
