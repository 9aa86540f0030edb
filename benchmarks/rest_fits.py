"""Every bundled model's fit (``canor_blender.models.rank_models``, Auto's score and the number
*Rig* warns below ``POOR_FIT``) on each bundled sample, a flat plane and a sheet-thin box.

    python benchmarks/rest_fits.py
    python benchmarks/rest_fits.py my_mesh.obj other.ply      # meshes of your own as well

One row a mesh, the models best first; the seconds are the whole ranking's.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_blender.models import POOR_FIT, rank_models  # noqa: E402
from canor_core import bundled_models  # noqa: E402


def meshes(extra: list[str]) -> dict[str, trimesh.Trimesh]:
    out = {f"{name} sample": trimesh.load(path.with_suffix(".sample.ply"), process=False)
           for name, path in bundled_models().items()}
    plane = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    out["flat plane (512 faces)"] = plane.subdivide_loop(4)
    out["sheet-thin box (1 x 1 x 0.0001)"] = trimesh.creation.box((1.0, 1.0, 1e-4))
    for path in extra:
        out[path] = trimesh.load(path, force="mesh", process=False)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("meshes", nargs="*", help="more mesh files to score")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"| mesh | fits, best first (Rig warns below {POOR_FIT}) | s |")
    print("|---|---|---|")
    for name, mesh in meshes(args.meshes).items():
        t0 = time.perf_counter()
        ranking = rank_models(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces))
        fits = ", ".join(f"{n} {s:.3f}" for n, s in ranking)
        print(f"| {name} | {fits} | {time.perf_counter() - t0:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
