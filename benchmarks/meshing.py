"""Which slope bound coarse-to-fine meshing needs to find every part a model decodes.

    python benchmarks/meshing.py animals --clips Stag/Walk
    python benchmarks/meshing.py characters quadruped fish laptop --draws 1
    python benchmarks/meshing.py animals characters quadruped --preview --threads 1
    python benchmarks/meshing.py animals characters quadruped --bake --threads 1 --repeats 2

Coarse-to-fine meshing (``canor_core.meshing``) refines the cells whose corners disagree about
inside/outside; a part thinner than a coarse cell (a leg, an antler, a forearm: the 128³ default
starts from 32³, cells of 0.047 normalized units) can fall between the coarse samples and is lost.
With a bound on the logits' slope (``lipschitz``, logits per normalized unit) a cell is also
refined when a corner is close enough to the level for the surface to pass between the corners.

Per model, one decoded shape (the last target of the first test clip of its card, or of
``--clips``, posed as the card's evaluation poses it) is evaluated on the dense lattice once; every
variant is then run against that lattice (the same points, looked up), so the counts are exact:
the queries it makes (share of the dense lattice's) and the cells the surface crosses on the dense
lattice that it misses (their corners are not all exact, so marching cubes misplaces or drops the
surface there). ``canor_core.inference.MESH_SLOPE`` is the bound the add-on and the cards use.
The lattice spans the decoder's whole cube; ``--fit``: the cube fitted to the decoded shape, as
``Rigger.repose`` meshes it (``MESH_FIT``).

``--preview``: instead, the live preview's cost: ``Rigger.repose`` of each model's bundled sample
at rest, at the preview's resolution and draws, with sign changes only, with ``MESH_SLOPE``, with
``MESH_SLOPE`` and the root-finding of ``MESH_EDGE_STEPS``, and with both on the lattice fitted to
the decoded shape (``MESH_FIT``, what ``Rigger.repose`` does by default; median seconds of ``--repeats``
alternating runs; compare the ratios, not the absolute times). ``--bake``: the same at
``--resolution`` with the model's field draws, as the neural remesh bake runs it.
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
from canor_core.inference import MESH_EDGE_STEPS, MESH_SLOPE  # noqa: E402
from canor_core.meshing import coarse_to_fine_lattice, crossing_cells, dense_lattice, fitted_bound  # noqa: E402
from training.evaluate import card_test_clips, target_frames  # noqa: E402


def lookup_field(values: np.ndarray, bound: float):
    """The dense lattice as a field on its own points (the points coarse-to-fine asks for)."""
    res = values.shape[0] - 1
    table = torch.from_numpy(values)

    def field(p: torch.Tensor) -> torch.Tensor:
        i = torch.round((p + bound) / (2 * bound) * res).long()
        return table[i[:, 0], i[:, 1], i[:, 2]]
    return field


def time_repose(models: list[str], repeats: int, bake: bool, resolution: int) -> None:
    """``Rigger.repose`` of each model's sample at rest: the live preview's (``bake`` False: its
    resolution and draws) or the neural remesh bake's (``resolution``, the Rigger's field draws),
    with sign changes only, with ``MESH_SLOPE``, with ``MESH_SLOPE`` and ``MESH_EDGE_STEPS``, and
    with both on the fitted lattice (``MESH_FIT``, the default)."""
    import statistics

    import trimesh

    from canor_core.inference import MODELS_DIR

    if bake:
        draws, what = None, "remesh bake"
    else:
        from canor_blender.preview import PREVIEW_DRAWS, PREVIEW_FIT  # the add-on's preview (imports bpy)
        from canor_blender.props import PREVIEW_RESOLUTION
        draws, resolution = PREVIEW_DRAWS, PREVIEW_RESOLUTION
        what = f"preview (the add-on's: {'fitted' if PREVIEW_FIT else 'the whole'} lattice)"
    steps = f"slope {MESH_SLOPE:g}, {MESH_EDGE_STEPS} edge steps"
    variants = {"sign changes only": {"slope": None, "edge_steps": 0, "fit": False},
                f"slope {MESH_SLOPE:g}": {"slope": MESH_SLOPE, "edge_steps": 0, "fit": False},
                steps: {"slope": MESH_SLOPE, "edge_steps": MESH_EDGE_STEPS, "fit": False},
                f"{steps}, fitted lattice": {"slope": MESH_SLOPE, "edge_steps": MESH_EDGE_STEPS, "fit": True}}
    shown = draws if draws is not None else "the model's"
    print(f"{what}: {resolution}³, {shown} draw(s), {torch.get_num_threads()} thread(s)")
    for model in models:
        rigger = Rigger.load(model)
        rig = rigger.rig(trimesh.load(MODELS_DIR / f"{model}.sample.ply", process=False))
        times: dict[str, list[float]] = {name: [] for name in variants}
        for _ in range(repeats):
            for name, options in variants.items():
                t0 = time.perf_counter()
                rigger.repose(rig, resolution=resolution, draws=draws, **options)
                times[name].append(time.perf_counter() - t0)
        medians = {name: statistics.median(t) for name, t in times.items()}
        plain = medians["sign changes only"]
        print(f"  {model}: " + ", ".join(f"{name} {t:.3f} s ({t / plain:.2f} x)" for name, t in medians.items()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", nargs="+", help="bundled model names or checkpoint files")
    parser.add_argument("--clips", nargs="*", help="test clips to take the shape from (name contains)")
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--slopes", type=float, nargs="+", default=[8.0, 16.0, MESH_SLOPE, 48.0])
    parser.add_argument("--draws", type=int, default=None, help="field draws (default: the Rigger's)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--fit", action="store_true", help="the lattice fitted to the decoded shape (MESH_FIT)")
    parser.add_argument("--preview", action="store_true", help="time the live preview instead")
    parser.add_argument("--bake", action="store_true", help="time the remesh bake's repose instead")
    parser.add_argument("--repeats", type=int, default=4)
    args = parser.parse_args()
    if args.preview and args.bake:
        parser.error("--preview and --bake time different things: pass one")
    torch.set_num_threads(args.threads)
    if args.preview or args.bake:
        time_repose(args.models, args.repeats, args.bake, args.resolution)
        return
    print(f"resolution {args.resolution}; MESH_SLOPE = {MESH_SLOPE:g}")
    for model in args.models:
        rigger = Rigger.load(model)
        sequences, max_targets = card_test_clips(model, rigger, clips=args.clips, limit=None if args.clips else 1)
        if not sequences:
            sys.exit(f"no test clip of {model} matches {args.clips}")
        seq = sequences[0]
        target = target_frames(len(seq.frames), max_targets)[-1]
        rig = rigger.rig(seq.frames[0].mesh, seed=0)
        pose = rigger.pose_of(seq.frames[target].mesh, rig, seed=0)
        bound = rigger.cfg.half_extent
        t0 = time.perf_counter()
        with torch.no_grad():
            decoded = rigger.field(rigger.decode(rig, pose, args.draws))
            if args.fit:  # the lattice Rigger.repose meshes (MESH_FIT)
                bound = fitted_bound(decoded, args.resolution, bound, MESH_SLOPE)[0] or bound
            dense = dense_lattice(decoded, args.resolution, bound)
        truth = crossing_cells(torch.from_numpy(dense.values)).numpy()
        print(f"\n{model} {seq.name} frame {target}, cube of half-side {bound:.4f}: {truth.sum()} surface cells, "
              f"logits "
              f"{dense.values.min():.1f} .. {dense.values.max():.1f} (dense lattice {time.perf_counter() - t0:.0f} s)")
        field = lookup_field(dense.values, bound)
        for slope in [None, *args.slopes]:
            lattice = coarse_to_fine_lattice(field, args.resolution, bound, lipschitz=slope)
            missed = int((truth & ~crossing_cells(torch.from_numpy(lattice.values)).numpy()).sum())
            name = "sign change only" if slope is None else f"slope {slope:g}"
            print(f"  {name:>17}: {lattice.n_queries / dense.n_queries:6.1%} of the dense queries, "
                  f"{missed:5d} surface cells missed ({missed / max(int(truth.sum()), 1):.2%})")


if __name__ == "__main__":
    main()
