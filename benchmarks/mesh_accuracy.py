"""How far the decoded mesh lies from the target under each way of meshing the same field.

    python benchmarks/mesh_accuracy.py animals --clips Stag/Idle Stag/Idle_Headlow
    python benchmarks/mesh_accuracy.py animals --clips Stag/Idle --resolutions 128 256
    python benchmarks/mesh_accuracy.py animals --clips Stag/Idle --steps 2 --fit

For each test clip of a model's card (``--clips``: those whose name contains one of them), each of
the card's targets is posed and decoded as the card's evaluation does it, its field meshed once a
resolution (coarse-to-fine with ``MESH_SLOPE``), and the marching-cubes vertices then placed in
several ways: where marching cubes' linear interpolation puts them, after ``--steps`` regula falsi
steps along their lattice edges (``canor_core.meshing.refine_on_edges``, what ``Rigger.repose``
does with ``MESH_EDGE_STEPS``), and after two Newton steps along the field's gradient (clamped
to half a cell; the alternative that leaves the lattice edges). Each mesh's CD-L1 and CD-L2 to the
target are measured on the surface samples of the card's protocol (``training.evaluate``).
The lattice spans the decoder's whole cube; with ``--fit``, also the cube fitted to the decoded
shape (``canor_core.meshing.fitted_bound``, what ``Rigger.repose`` meshes with ``MESH_FIT``).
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

from canor_core import Rigger  # noqa: E402
from canor_core.inference import MESH_SLOPE, Normalization, surface_samples  # noqa: E402
from canor_core.meshing import coarse_to_fine_lattice, fitted_bound, lattice_to_mesh  # noqa: E402
from training.evaluate import card_test_clips, target_frames  # noqa: E402
from training.metrics import CHAMFER_POINTS, chamfer  # noqa: E402


def newton(field, vertices: np.ndarray, steps: int, clamp: float) -> np.ndarray:
    """Vertices moved by Newton steps on the logits along their gradient, each coordinate's move
    clamped to ``clamp``. Shapes: (V, 3) -> (V, 3)"""
    x = torch.from_numpy(vertices.astype(np.float32))
    for _ in range(steps):
        x = x.detach().requires_grad_(True)
        with torch.enable_grad():
            f = field(x).to(x.device)
            (g,) = torch.autograd.grad(f.sum(), x)
        x = (x - (f / (g.pow(2).sum(1) + 1e-8))[:, None].detach() * g).clamp(x - clamp, x + clamp).detach()
    return x.numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="bundled model name or checkpoint file")
    parser.add_argument("--clips", nargs="*", help="test clips (name contains); default: the card's first")
    parser.add_argument("--resolutions", type=int, nargs="+", default=[128])
    parser.add_argument("--steps", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--fit", action="store_true", help="also mesh the cube fitted to the decoded shape")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rigger = Rigger.load(args.model)
    sequences, max_targets = card_test_clips(args.model, rigger, clips=args.clips, limit=None if args.clips else 1)
    if not sequences:
        sys.exit(f"no test clip of {args.model} matches {args.clips}")
    bound = rigger.cfg.half_extent
    means: dict[str, list[tuple[float, float]]] = {}
    for seq in sequences:
        source = seq.frames[0]
        norm = Normalization.of_points(np.asarray(source.mesh.vertices))
        rig = rigger.rig(source.mesh, seed=0)
        rows: dict[str, list[tuple[float, float]]] = {}
        seconds: dict[str, float] = {}
        for t in target_frames(len(seq.frames), max_targets):
            truth = norm.to_normalized(surface_samples(seq.frames[t].mesh, CHAMFER_POINTS, 2 + t))  # the card's draw
            pose = rigger.pose_of(seq.frames[t].mesh, rig, seed=0)
            with torch.no_grad():
                field = rigger.field(rigger.decode(rig, pose))
            for res, fit in [(res, fit) for res in args.resolutions for fit in (False, True)[:1 + args.fit]]:
                tag = f"{res}³{' fitted' if fit else ''}"
                t0 = time.perf_counter()
                with torch.no_grad():
                    side = (fitted_bound(field, res, bound, MESH_SLOPE)[0] or bound) if fit else bound
                    lattice = coarse_to_fine_lattice(field, res, side, lipschitz=MESH_SLOPE)
                plain = lattice_to_mesh(lattice)
                seconds[f"{tag} lattice"] = seconds.get(f"{tag} lattice", 0.0) + time.perf_counter() - t0
                variants = {f"{tag} linear": plain.vertices}
                for steps in args.steps:
                    t0 = time.perf_counter()
                    variants[f"{tag} {steps} edge steps"] = lattice_to_mesh(lattice, field, steps).vertices
                    seconds[f"{tag} {steps} edge steps"] = (seconds.get(f"{tag} {steps} edge steps", 0.0)
                                                            + time.perf_counter() - t0)
                variants[f"{tag} 2 Newton steps"] = newton(field, plain.vertices, 2, side / res)  # half a cell
                for name, verts in variants.items():
                    mesh = trimesh.Trimesh(rig.normalization.to_object(verts), plain.faces, process=False)
                    pred = norm.to_normalized(surface_samples(mesh, CHAMFER_POINTS, 3))  # the card's draw
                    c = chamfer(pred, truth)
                    rows.setdefault(name, []).append((c["cd_l1"], c["cd_l2"]))
        print(f"\n{seq.name} ({len(rows[next(iter(rows))])} targets; " +
              ", ".join(f"{k} {v:.1f} s" for k, v in seconds.items()) + ")")
        for name, values in rows.items():
            l1, l2 = np.mean(values, 0)
            means.setdefault(name, []).append((l1, l2))
            print(f"  {name:>29}: CD-L1 {l1:.5f}  CD-L2 {l2:.5f}")
    if len(sequences) > 1:
        print(f"\nmean of {len(sequences)} clips")
        for name, values in means.items():
            l1, l2 = np.mean(values, 0)
            print(f"  {name:>29}: CD-L1 {l1:.5f}  CD-L2 {l2:.5f}")


if __name__ == "__main__":
    main()
