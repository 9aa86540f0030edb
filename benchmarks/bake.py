"""Bake benchmark: seconds per baked frame of a ~10k-vertex mesh in both modes, headless.

    python benchmarks/bake.py                          # a tiny-preset model fitted to the toy
    python benchmarks/bake.py --checkpoint quadruped   # a bundled model or a checkpoint path

Rigs the analytic toy quadruped meshed to about 10k vertices, keyframes one blob, and
bakes the same frames three ways through the add-on's API: blob skinning only (no decoder,
the baseline), keep-my-mesh (skinning + surface tracking, PC2) and neural remesh
(marching cubes at --resolution, Alembic), the last two as the add-on runs them (the field of
``TRACK_DRAWS`` and ``FIELD_DRAWS`` of the rig's draws) and again with the two swapped. Then, as
the reference for real-time playback, the
rig converted into a Blender armature (``canor_blender.skeleton``) plays the same frames through
Blender's own Armature modifier (depsgraph evaluation of the deformed mesh per frame; the
conversion itself is not timed). Compare the ratios within one run.

A bake's one-time setup (loading the rig, the tracker's weights and edge structure, the
decoded rest surface) is reported apart from the per-frame cost: "s / frame" is the median
time between two frames of a bake (``api.bake_steps``; a neural remesh's two passes, fitting the
lattice and meshing, summed), "setup" the rest of the run, writing the cache included (the run's
time less its steps, each phase's first step counted as a median one: a phase of uneven steps
no longer makes it negative).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import bpy  # noqa: E402

import canor_blender  # noqa: E402
from canor_blender import api  # noqa: E402
from canor_core import PRESETS, CanorModel, save_checkpoint  # noqa: E402
from canor_core.shapes import sdf_to_mesh, toy_quadruped_sdf  # noqa: E402
from training.toy import fit_toy  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", help="bundled model name or checkpoint (default: a fitted tiny model)")
    parser.add_argument("--fit-steps", type=int, default=150)
    parser.add_argument("--frames", type=int, default=12, help="frames a bake (at least 2: a frame's time is "
                        "the median between two steps, the rest is setup)")
    parser.add_argument("--grid", type=int, default=112, help="toy meshing resolution (112: about 10k vertices)")
    parser.add_argument("--resolution", type=int, default=128, help="neural remesh resolution")
    args = parser.parse_args(argv)
    if args.frames < 2:
        parser.error(f"--frames must be at least 2 (got {args.frames}): one frame cannot be told apart from setup")
    torch.manual_seed(0)
    tmp = Path(tempfile.mkdtemp(prefix="canor_bench_"))
    checkpoint = args.checkpoint
    if checkpoint is None:
        model = CanorModel(PRESETS["tiny"])
        fit_toy(model, steps=args.fit_steps)
        checkpoint = str(save_checkpoint(tmp / "fitted.safetensors", model.eval(), {}))

    canor_blender.register()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    mesh = sdf_to_mesh(toy_quadruped_sdf, res=args.grid)
    me = bpy.data.meshes.new("toy")
    me.from_pydata(mesh.vertices.tolist(), [], mesh.faces.tolist())
    obj = bpy.data.objects.new("toy", me)
    scene = bpy.context.scene
    scene.collection.objects.link(obj)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp / "bench.blend"))
    root = api.rig_object(obj, checkpoint)
    blob = api.blobs_of(root)[0]
    blob.keyframe_insert("location", frame=1)
    blob.location.z += 0.1
    blob.keyframe_insert("location", frame=args.frames)
    rigger, rig = api.load_rig(root)
    print(f"mesh: {len(mesh.vertices):,} vertices, {len(mesh.faces):,} faces; model {checkpoint} "
          f"({sum(p.numel() for p in rigger.model.parameters()):,} parameters); {torch.get_num_threads()} threads")

    def per_frame(fn) -> tuple[float, float]:
        """-> (seconds a frame: the median time between two steps of each of the bake's phases,
        summed over its phases; setup: the rest of the run, writing the cache included: what the
        steps between two stamps did not take, less one median step for each phase's first)."""
        for _ in fn():  # warm-up (model load, first-call allocations)
            pass
        start = time.perf_counter()
        stamps: dict[str, list[float]] = {}
        for step in fn():
            stamps.setdefault(getattr(step, "phase", api.FRAMES), []).append(time.perf_counter())
        total = time.perf_counter() - start  # after the last frame: writing the cache
        frame = spent = 0.0
        for times in stamps.values():  # each phase has args.frames >= 2 steps
            steps = np.diff(times)
            median = float(np.median(steps))
            frame += median
            spent += float(steps.sum()) + median  # its steps, the first (before any stamp) as a median one
        return frame, total - spent

    def bake(mode: str):
        return lambda: api.bake_steps(scene, root, 1, args.frames, mode, args.resolution)

    def skinning():
        skin = rigger.tracker(rig, mesh.vertices, mesh.faces, iterations=0)
        blobs = api.blobs_of(root)  # once, as the bake does
        for f in range(1, args.frames + 1):
            scene.frame_set(f)
            skin(api.read_pose(root, blobs, update=False))
            yield f

    rows = [("blob skinning only (baseline)", per_frame(skinning))]
    rows.append((f"keep my mesh (tracked, PC2), field of {rigger.track_draws} draw(s)", per_frame(bake("KEEP"))))
    rows.append((f"neural remesh {args.resolution}³ (Alembic), field of {rigger.field_draws} draw(s)",
                 per_frame(bake("REMESH"))))
    # The same bakes with the other one's draws: what averaging costs (the paper's field is one draw's)
    saved = rigger.track_draws, rigger.field_draws
    rigger.track_draws, rigger.field_draws = saved[1], saved[0]
    rows.append((f"keep my mesh, field of {rigger.track_draws} draw(s)", per_frame(bake("KEEP"))))
    rows.append((f"neural remesh {args.resolution}³, field of {rigger.field_draws} draw(s)", per_frame(bake("REMESH"))))
    rigger.track_draws, rigger.field_draws = saved
    from canor_blender import skeleton

    skeleton.convert_to_armature(scene, root, 1, args.frames, n_poses=8, n_held_out=2, progress=lambda _: None)

    def play_armature():
        for f in range(1, args.frames + 1):
            scene.frame_set(f)
            evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
            co = np.empty(len(evaluated.data.vertices) * 3, np.float32)
            evaluated.data.vertices.foreach_get("co", co)
            yield f

    rows.append(("Blender Armature modifier (converted rig; reference)", per_frame(play_armature)))
    base = rows[0][1][0]
    print("| mode | s / frame | × baseline | setup (s) |\n|---|---|---|---|")
    for name, (sec, setup) in rows:
        print(f"| {name} | {sec:.3f} | {sec / base:.1f} | {setup:.2f} |")
    frames = api.cache.read_pc2(next(tmp.glob("*.pc2")))[0]
    print(f"PC2: {frames.shape[0]} frames x {frames.shape[1]:,} vertices; max move "
          f"{np.abs(frames[-1] - frames[0]).max():.3f} (object units)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
