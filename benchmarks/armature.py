"""Armature-conversion benchmark: seconds to convert a rig into a skinned armature, by stage.

    python benchmarks/armature.py --model quadruped --res 115 --poses 32 --threads 2 --blender

Rigs the analytic toy quadruped (marching cubes at --res; 115 gives about 10k vertices) and
runs what "Convert to armature" runs: re-posing the mesh in every sampled pose with the rig's
tracker ("keep my mesh"), then the weight fit. With bpy importable (``--blender``), the whole
add-on conversion too (bones, vertex groups, modifier, keys on a 24-frame range). Prints each
stage's seconds with the pose count and the fit's held-out error beside them; the stages are
measured in one run, so compare their shares, not the seconds, across machines.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core import Rigger  # noqa: E402
from canor_core.armature import fit_skin, sample_poses  # noqa: E402
from canor_core.shapes import sdf_to_mesh, toy_quadruped_sdf  # noqa: E402


def blender_conversion(mesh, model: str, poses: int, held_out: int) -> tuple[float, dict]:
    """The add-on's whole conversion in a fresh scene. -> (seconds, the fit record)"""
    import bpy

    import canor_blender
    from canor_blender import api, skeleton

    canor_blender.register()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    me = bpy.data.meshes.new("toy")
    me.from_pydata(mesh.vertices.tolist(), [], mesh.faces.tolist())
    obj = bpy.data.objects.new("toy", me)
    scene = bpy.context.scene
    scene.collection.objects.link(obj)
    scene.frame_start, scene.frame_end = 1, 24
    root = api.rig_object(obj, model)
    t = time.perf_counter()
    arm = skeleton.convert_to_armature(scene, root, n_poses=poses, n_held_out=held_out, progress=lambda m: None)
    return time.perf_counter() - t, json.loads(arm["canor_fit"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="quadruped", help="bundled model name or checkpoint path")
    parser.add_argument("--res", type=int, default=115, help="marching-cubes resolution of the toy mesh")
    parser.add_argument("--poses", type=int, default=32, help="sampled poses the weights are fitted to")
    parser.add_argument("--held-out", type=int, default=8, help="more poses that measure the fit")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--blender", action="store_true", help="also time the add-on's whole conversion (bpy)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    mesh = sdf_to_mesh(toy_quadruped_sdf, res=args.res)
    rigger = Rigger.load(args.model)
    rig = rigger.rig(mesh)
    stages = {}
    t = time.perf_counter()
    move = rigger.tracker(rig, mesh.vertices, mesh.faces)
    stages["tracker setup (rest decode)"] = time.perf_counter() - t
    poses = sample_poses(rig, args.poses + args.held_out, seed=0)
    t = time.perf_counter()
    targets = [move(p) for p in poses]
    stages[f"re-pose {len(poses)} poses (keep my mesh)"] = time.perf_counter() - t
    t = time.perf_counter()
    fit = fit_skin(rig, rigger, mesh.vertices, mesh.faces, poses[:args.poses], targets[:args.poses],
                   poses[args.poses:], targets[args.poses:])
    stages["weight fit (3 priors + kernels)"] = time.perf_counter() - t
    total = sum(stages.values())
    print(f"toy mesh {len(mesh.vertices):,} vertices, model {args.model}, {args.threads} threads, "
          f"{args.poses} fit + {args.held_out} held-out poses")
    print("| stage | s | share |")
    print("|---|---|---|")
    for name, s in stages.items():
        print(f"| {name} | {s:.2f} | {s / total:.0%} |")
    print(f"| total | {total:.2f} | |")
    extent = rig.normalization.extent
    print(f"\nweights kept: {fit.chosen}; held-out vertex error (fraction of the mesh's size):")
    for name, e in fit.errors.items():
        print(f"  {name}: mean {e['mean'] / extent:.4f}, p95 {e['p95'] / extent:.4f}, max {e['max'] / extent:.4f}")
    if args.blender:
        seconds, record = blender_conversion(mesh, args.model, args.poses, args.held_out)
        print(f"\nadd-on conversion (bones, {record['bones']} vertex groups, modifier, 24 frames keyed): "
              f"{seconds:.2f} s in all ({seconds / total:.2f} × the core stages above)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
