"""Inference benchmark: encode, decode, and dense vs coarse-to-fine meshing on this CPU.

    python benchmarks/inference.py                      # default config, briefly fitted toy
    python benchmarks/inference.py --checkpoint m.safetensors --mesh shape.obj

Without a checkpoint, the default-size network is fitted for about a minute to the analytic
toy quadruped (training.toy) so that it decodes a surface of realistic complexity (the query counts of
coarse-to-fine meshing depend on the surface, so an untrained network would flatter it).
Times are medians of repeated runs; compare ratios within one run, not across machines.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core import CanorConfig, CanorModel, Rigger  # noqa: E402
from canor_core.inference import MESH_SLOPE  # noqa: E402
from canor_core.meshing import coarse_to_fine_lattice, dense_lattice, lattice_to_mesh  # noqa: E402
from training.toy import fit_toy, toy_rest  # noqa: E402


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def timed(fn, repeats: int):
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", help="benchmark this checkpoint instead of the fitted default model")
    parser.add_argument("--mesh", help="mesh file to rig (default: the analytic toy quadruped)")
    parser.add_argument("--fit-steps", type=int, default=150, help="fitting steps without a checkpoint")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    if args.checkpoint:
        rigger = Rigger.load(args.checkpoint)
        source = f"checkpoint {args.checkpoint}"
    else:
        model = CanorModel(CanorConfig())
        t0 = time.perf_counter()
        fit_toy(model, args.fit_steps, lr=1e-3)
        rigger = Rigger(model)
        source = f"default config, fitted {args.fit_steps} steps to the toy ({time.perf_counter() - t0:.0f} s)"
    cfg = rigger.cfg
    mesh = trimesh.load(args.mesh, force="mesh") if args.mesh else toy_rest()

    print(f"model: {source}; {rigger.model.num_parameters():,} parameters; "
          f"d={cfg.dim}, blobs={cfg.n_blobs}, encoder blocks={cfg.encoder_blocks}, k={cfg.knn}, "
          f"decoder layers={cfg.decoder_layers}, heads={cfg.n_heads}")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads\n")

    rig = rigger.rig(mesh)
    points = torch.from_numpy(rig.points)[None]
    with torch.no_grad():
        rigger.model.encode(points)  # warm-up
        t_enc, _ = timed(lambda: rigger.model.encode(points), args.repeats)
        t_dec, _ = timed(lambda: rigger.decode(rig), args.repeats)
        one = Rigger(rigger.model, model_id=rigger.model_id, support=rigger.support, draws=1)
        t_rig1, _ = timed(lambda: one.rig(mesh), args.repeats)
        t_rig, _ = timed(lambda: rigger.rig(mesh), args.repeats)
    print(f"encode {cfg.n_points} points: {t_enc * 1000:.1f} ms")
    print(f"rig the mesh (surface sampling + encoder): {t_rig1 * 1000:.1f} ms with 1 draw, "
          f"{t_rig * 1000:.1f} ms with {rigger.draws} (Rigger.draws)")
    print(f"decode blobs -> grid tokens: {t_dec * 1000:.1f} ms  (peak RSS {peak_rss_mb():.0f} MB)\n")

    bound = cfg.half_extent
    print("| resolution | method | occupancy queries | decode + mesh (s) | peak RSS (MB) |")
    print("|---|---|---|---|---|")
    results = {}
    methods = {"coarse_to_fine": partial(coarse_to_fine_lattice, lipschitz=MESH_SLOPE),  # Rigger.repose
               "coarse_to_fine, sign changes only": coarse_to_fine_lattice, "dense": dense_lattice}
    for res in (64, 128):
        for method, lattice_fn in methods.items():
            repeats = args.repeats if method != "dense" or res == 64 else 1

            def run(lattice_fn=lattice_fn, res=res):
                with torch.no_grad():
                    lattice = lattice_fn(rigger.field(rigger.decode(rig)), res, bound)
                    return lattice, lattice_to_mesh(lattice)

            seconds, (lattice, out) = timed(run, repeats)
            results[res, method] = (seconds, lattice, out)
            print(f"| {res}³ | {method} | {lattice.n_queries:,} | {seconds:.3f} | {peak_rss_mb():.0f} |")
    print()
    for res in (64, 128):
        t_d, lat_d, mesh_d = results[res, "dense"]
        for method in methods:
            if method == "dense":
                continue
            t_c, lat_c, mesh_c = results[res, method]
            a, b = lat_c.values > 0, lat_d.values > 0
            iou = (a & b).sum() / max((a | b).sum(), 1)
            same = mesh_c.vertices.shape == mesh_d.vertices.shape and np.array_equal(mesh_c.faces, mesh_d.faces)
            detail = (f"identical faces, max vertex difference {np.abs(mesh_c.vertices - mesh_d.vertices).max():.1e}"
                      if same else f"{int((a != b).sum())} of {a.size:,} lattice points on the other side")
            print(f"{res}³ {method}: {lat_d.n_queries / lat_c.n_queries:.1f}x fewer queries and "
                  f"{t_d / t_c:.1f}x faster than dense; inside/outside IoU vs dense {iou:.4f}; {detail}; "
                  f"{len(mesh_c.faces):,} faces")
    return 0


if __name__ == "__main__":
    sys.exit(main())
