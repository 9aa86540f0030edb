"""The main job: re-pose a bundled sample mesh into a short animation, headless.

    pip install -e '.[blender]' && python demo.py            # the first bundled model and its sample
    python demo.py --model animals --mesh my_animal.obj --out out/demo

Rigs the sample mesh with a bundled model through the Blender add-on's API, keyframes a few
edits of its blobs, bakes them onto the mesh (keep-my-mesh mode, PC2 + Mesh Cache modifier),
and writes into ``--out``. The edits are what an animator would make: for a humanoid (the
``characters`` model, or ``--edits humanoid``) an arm raised, a knee bent and the head
turned, each a rotation of the blobs on that limb about its joint; for a four-legged animal
(the ``quadruped`` model, or ``--edits quadruped``) a front leg raised, the head turned and a
hind leg swung back, the same way; for other shapes (``--edits generic``)
the lowest blob lifted, the highest turned, the most central one scaled up. Written:

* ``<mesh>_canor.blend``: the rig, its keyframes and the baked animation (open it in Blender);
* ``<mesh>_<rig>.pc2``: the mesh cache; ``frames/*.obj``: the re-posed mesh at the keyframes;
* ``poses.json``: the blob transforms per frame (``blender -b -c canor_repose --poses ...``);
* ``strip.png``: the source and the re-posed keyframes side by side, rendered with Cycles;
* with ``--armature``: the rig converted into a standard armature (``canor_blender.skeleton``),
  ``armature_strip.png`` (the same keyframes played by the armature) and
  ``bake_vs_armature.png`` (the bake above, the armature below), the rigged mesh exported
  as ``<mesh>_armature.glb``.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

KEYFRAMES = (1, 9, 17, 25)  # rest, then one edit per keyframe
# --edits auto: the edits each bundled model's blobs can make (the other models get generic ones).
AUTO_EDITS = {"animals": "quadruped", "characters": "humanoid", "quadruped": "quadruped"}


@dataclass
class Edit:
    """Blobs rotated rigidly about a joint: location p -> pivot + R (p - pivot), rotation q -> R q."""
    frame: int
    what: str
    blobs: list[int]
    pivot: np.ndarray  # (3,)
    axis: np.ndarray  # (3,) unit
    angle: float  # radians

    def rotation(self) -> np.ndarray:
        x, y, z = self.axis
        k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
        return np.eye(3) + np.sin(self.angle) * k + (1 - np.cos(self.angle)) * k @ k

    def moved(self, points: np.ndarray) -> np.ndarray:
        return self.pivot + (np.asarray(points) - self.pivot) @ self.rotation().T


def humanoid_edits(loc: np.ndarray, verts: np.ndarray) -> list[Edit]:
    """Raise the left arm, bend the right knee, turn the head, for a standing character
    (Z up, facing -Y, as Blender imports glTF; proportions measured on the Quaternius pack:
    legs below a quarter of the height, arms beside the body from 0.15 to 0.6 of it, the head
    above 0.62). Blobs (rest locations ``loc``, (K, 3)) are picked by where they sit on the
    mesh ``verts`` (V, 3), the shoulder is the top of the mesh's arm; an edit whose limb holds
    no blob is left out."""
    lo, hi = verts.min(0), verts.max(0)
    if hi[1] - lo[1] > hi[2] - lo[2]:
        raise ValueError("humanoid edits need a character standing along Z (Blender's up) where it is rigged; "
                         "this mesh is taller along Y (lying down: stand it up, or give the file's --up)")
    h, cx = hi[2] - lo[2], float(np.median(verts[:, 0]))
    half_width = float(np.abs(verts[:, 0] - cx).max())
    z = (loc[:, 2] - lo[2]) / h  # height fraction
    side = (loc[:, 0] - cx) / half_width  # -1 .. 1 across the body
    x_axis, y_axis, z_axis = np.eye(3)
    edits = []

    def toward(edit: Edit, tip: int, goal: np.ndarray) -> Edit:  # the sign that moves the tip toward goal
        return max((edit, replace(edit, angle=-edit.angle)), key=lambda e: float(e.moved(loc[tip]) @ goal))

    arm = np.flatnonzero((side > 0.45) & (z > 0.1) & (z < 0.65))
    v_side, v_z = (verts[:, 0] - cx) / half_width, (verts[:, 2] - lo[2]) / h
    arm_verts = verts[(v_side > 0.45) & (v_z > 0.1) & (v_z < 0.65)]
    if len(arm) and len(arm_verts):
        top = arm_verts[arm_verts[:, 2] >= np.quantile(arm_verts[:, 2], 0.95)]  # where the arm leaves the body
        shoulder = np.array([np.median(top[:, 0]), np.median(top[:, 1]), arm_verts[:, 2].max()])
        tip = int(arm[z[arm].argmin()])
        edits.append(toward(Edit(KEYFRAMES[1], "left arm raised 120°", arm.tolist(), shoulder, y_axis,
                                 np.radians(120)), tip, z_axis + x_axis))  # up and out, not across the body
    shin = np.flatnonzero((side < -0.05) & (side > -0.45) & (z < 0.14))
    if len(shin):
        knee = np.array([loc[shin, 0].mean(), loc[shin, 1].mean(), lo[2] + 0.14 * h])
        tip = int(shin[z[shin].argmin()])
        edits.append(toward(Edit(KEYFRAMES[2], "right knee bent 70°", shin.tolist(), knee, x_axis, np.radians(70)),
                            tip, y_axis))  # the foot goes back
    head = np.setdiff1d(np.flatnonzero((z > 0.62) & (np.abs(side) < 0.45)), arm)
    if len(head):
        neck = np.array([cx, loc[head, 1].mean(), lo[2] + 0.62 * h])
        edits.append(Edit(KEYFRAMES[3], "head turned 45°", head.tolist(), neck, z_axis, np.radians(45)))
    return edits


def legs_top(samples: np.ndarray) -> tuple[float, int]:
    """Where a standing animal's legs meet its body, as a fraction of its height, and its long
    horizontal axis (0: X, 1: Y). A horizontal slice through the legs crosses a few thin
    columns; one through the body fills most of the length: the legs end at the lowest slice
    whose surface ``samples`` (S, 3) cover over 60 % of the length (in 30 bins)."""
    lo, hi = samples.min(0), samples.max(0)
    long = int(np.argmax((hi - lo)[:2]))
    h = hi[2] - lo[2]
    for f in np.linspace(0.05, 0.9, 35):
        cut = samples[np.abs(samples[:, 2] - (lo[2] + f * h)) < 0.02 * h, long]
        if len(cut) >= 10 and (np.histogram(cut, bins=30, range=(lo[long], hi[long]))[0] > 0).mean() > 0.6:
            return float(f), long
    return 0.5, long


def quadruped_edits(loc: np.ndarray, samples: np.ndarray) -> list[Edit]:
    """Raise the left front leg, turn the head, swing the right hind leg back, for an animal
    standing on four legs (Z up, as Blender imports glTF; its length along X or Y). Measured
    on the surface ``samples`` (S, 3): the long axis, the head's end (the one under the
    highest 10 % of the surface), the legs' top (``legs_top``). A leg's blobs (rest locations
    ``loc``, (K, 3)) sit below a little over the legs' top, on its side (a fifth of the
    stance's half-width out), at its end and above its foot (within an eighth of the length of
    the lowest one); they turn about the leg's top, the foot forward and up, or back. The
    head's blobs sit on the centre line above the back (its top halfway to the tail), beyond
    the front feet; they turn about the vertical through their mean. An edit whose part
    holds no blob is left out."""
    lo, hi = samples.min(0), samples.max(0)
    top_f, long = legs_top(samples)
    h, side_axis = hi[2] - lo[2], 1 - long
    centre = 0.5 * (lo + hi)
    high = samples[samples[:, 2] >= np.quantile(samples[:, 2], 0.9)]
    ahead = 1.0 if np.median(high[:, long]) >= centre[long] else -1.0  # the head's end along the long axis
    forward, up = np.eye(3)[long] * ahead, np.eye(3)[2]
    left = np.cross(up, forward)  # the animal's left, facing forward
    leg_z = min(top_f + 0.05, 0.6)
    at_legs = samples[samples[:, 2] < lo[2] + leg_z * h]  # the width of the stance, not of antlers or ears
    half_width = float(np.abs(at_legs[:, side_axis] - centre[side_axis]).max())
    z = (loc[:, 2] - lo[2]) / h
    side = (loc - centre) @ left / half_width  # -1 (right) .. 1 (left)
    front = (loc - centre) @ forward  # along the length, + toward the head
    edits = []

    def toward(edit: Edit, tip: int, goal: np.ndarray) -> Edit:  # the sign that moves the tip toward goal
        return max((edit, replace(edit, angle=-edit.angle)), key=lambda e: float(e.moved(loc[tip]) @ goal))

    leg_z = min(top_f + 0.05, 0.6)
    feet = {}
    legs = (("left front leg raised 60°", 1, 1, KEYFRAMES[1], 60, forward + up),
            ("right hind leg swung back 45°", -1, -1, KEYFRAMES[3], 45, -forward))
    for name, at_side, at_end, frame, angle, goal in legs:
        leg = np.flatnonzero((z < leg_z) & (side * at_side > 0.2) & (front * at_end > 0))
        feet[at_end] = front[(z < leg_z) & (front * at_end > 0)]
        if not len(leg):
            continue
        foot = leg[z[leg].argmin()]
        leg = leg[np.abs(front[leg] - front[foot]) < 0.12 * (hi - lo)[long]]  # above the foot, not the belly
        pivot = loc[leg].mean(0)
        pivot[2] = lo[2] + leg_z * h
        tip = int(leg[z[leg].argmin()])
        edits.append(toward(Edit(frame, name, leg.tolist(), pivot, left, np.radians(angle)), tip, goal))
    front_feet = float(np.median(feet[1])) if len(feet[1]) else 0.0
    rump = samples[np.abs((samples - centre) @ forward + 0.25 * (hi - lo)[long]) < 0.1 * (hi - lo)[long]]
    back = (rump[:, 2].max() - lo[2]) / h  # the top of the back, halfway to the tail (clear of antlers)
    head = np.flatnonzero((z > back) & (np.abs(side) < 0.3) & (front > front_feet))
    if len(head):
        neck = centre + forward * float(front[head].mean())
        edits.append(Edit(KEYFRAMES[2], "head turned 45°", head.tolist(), neck, up, np.radians(45)))
    return sorted(edits, key=lambda e: e.frame)


def sample_mesh(model: str):
    """The bundled sample of a bundled model: ``<name>.sample.ply`` beside its checkpoint."""
    import trimesh

    from canor_core.inference import resolve_model

    path = resolve_model(model).with_suffix(".sample.ply")
    if not path.exists():
        raise SystemExit(f"error: model {model!r} has no bundled sample mesh ({path.name}); pass --mesh")
    return trimesh.load(path, process=False), path.stem.replace(".sample", "")


def edit_blobs(root, api, kind: str = "generic", verts: np.ndarray | None = None,
               samples: np.ndarray | None = None) -> None:
    """Keyframe three edits of the rest pose at KEYFRAMES (in the rig's space, where the blobs
    are: the mesh's object space, read upright, ``api.to_rig_space``): ``kind``
    "humanoid" (``humanoid_edits`` of the vertices ``verts``), "quadruped" (``quadruped_edits``
    of the surface ``samples``) or "generic". Humanoid and quadruped edits whose part holds no
    blob are left out; when none is left, the generic edits are made instead."""
    from mathutils import Matrix, Quaternion

    blobs = api.blobs_of(root)
    api.reset_pose(root)
    for b in blobs:
        for path in ("location", "rotation_quaternion", "scale"):
            b.keyframe_insert(path, frame=KEYFRAMES[0])
            b.keyframe_insert(path, frame=KEYFRAMES[-1] + 8)  # back to rest at the end
    loc = np.array([b.canor.rest_location[:] for b in blobs])
    edits = (humanoid_edits(loc, verts) if kind == "humanoid" else
             quadruped_edits(loc, samples) if kind == "quadruped" else [])
    if edits:
        steps = 4  # keys along the arc each way: location alone would cut the chord
        for edit in edits:
            for i in range(-steps, steps + 1):  # rest 8 frames before, the full turn at edit.frame, rest after
                part = replace(edit, angle=edit.angle * (1 - abs(i) / steps))
                turn = Matrix(part.rotation().tolist()).to_quaternion()
                for k in edit.blobs:
                    blobs[k].location = tuple(part.moved(loc[k]))
                    blobs[k].rotation_quaternion = turn @ Quaternion(blobs[k].canor.rest_rotation)
                    blobs[k].keyframe_insert("location", frame=edit.frame + 2 * i)
                    blobs[k].keyframe_insert("rotation_quaternion", frame=edit.frame + 2 * i)
        print("[demo] edits: " + "; ".join(f"{e.what} (blobs {', '.join(map(str, e.blobs))})" for e in edits))
        return
    if kind != "generic":
        print(f"[demo] no part of the {kind} edits holds a blob: generic edits instead")
    height = float(np.ptp(loc[:, 2])) or 1.0
    low, high = int(loc[:, 2].argmin()), int(loc[:, 2].argmax())
    middle = int(np.linalg.norm(loc - loc.mean(0), axis=1).argmin())
    lift = blobs[low]
    lift.location = (*lift.location[:2], lift.location[2] + 0.4 * height)
    lift.keyframe_insert("location", frame=KEYFRAMES[1])
    turn = blobs[high]
    turn.rotation_quaternion = Quaternion((0, 0, 1), 0.8) @ turn.rotation_quaternion
    turn.keyframe_insert("rotation_quaternion", frame=KEYFRAMES[2])
    grow = blobs[middle]
    grow.scale = tuple(1.5 * s for s in grow.scale)
    grow.keyframe_insert("scale", frame=KEYFRAMES[3])
    print(f"[demo] edits: blob {low} lifted by {0.4 * height:.3f}, blob {high} turned 46°, blob {middle} x1.5")


def render_strip(scene, obj, frames, path: Path, size: int = 240) -> np.ndarray:
    """Render the mesh object at each frame (Cycles, CPU) and put the images side by side.
    -> the strip's pixels (size, size · frames, 4), bottom row first"""
    import bpy

    cam = bpy.data.objects.new("demo camera", bpy.data.cameras.new("demo camera"))
    scene.collection.objects.link(cam)
    world = np.array([obj.matrix_world @ v.co for v in obj.data.vertices])
    lo, hi = world.min(0), world.max(0)
    center, extent = (lo + hi) / 2, float((hi - lo).max())
    cam.location = tuple(center + np.array([0.9, -1.25, 0.5]) * extent)
    track = cam.constraints.new("TRACK_TO")
    empty = bpy.data.objects.new("demo target", None)
    scene.collection.objects.link(empty)
    empty.location = tuple(center)
    track.target = empty
    sun = bpy.data.objects.new("demo sun", bpy.data.lights.new("demo sun", "SUN"))
    scene.collection.objects.link(sun)
    sun.rotation_euler = (0.7, 0.2, 0.5)
    scene.camera = cam
    if scene.world is None:
        scene.world = bpy.data.worlds.new("demo world")
    scene.world.color = (0.55, 0.6, 0.65)
    scene.render.engine = "CYCLES"
    scene.cycles.device, scene.cycles.samples = "CPU", 8
    scene.render.resolution_x = scene.render.resolution_y = size
    scene.render.image_settings.file_format = "PNG"
    for o in scene.objects:
        if o.type == "EMPTY":
            o.hide_render = True
    tiles = []
    for f in frames:
        scene.frame_set(f)
        scene.render.filepath = str(path.with_name(f".tile_{f}.png"))
        bpy.ops.render.render(write_still=True)
        img = bpy.data.images.load(scene.render.filepath)
        tiles.append(np.array(img.pixels[:], np.float32).reshape(size, size, 4))
        bpy.data.images.remove(img)
        Path(scene.render.filepath).unlink()
    strip = np.concatenate(tiles, axis=1)  # (size, size * n, 4), bottom row first as Blender stores it
    save_png(strip, path)
    for o in (cam, empty, sun):
        bpy.data.objects.remove(o)
    return strip


def save_png(pixels: np.ndarray, path: Path) -> None:
    """Write RGBA float pixels (bottom row first, as Blender stores images) as a PNG."""
    import bpy

    out = bpy.data.images.new(path.stem, pixels.shape[1], pixels.shape[0], alpha=True)
    out.pixels[:] = pixels.ravel()
    out.filepath_raw, out.file_format = str(path), "PNG"
    out.save()
    bpy.data.images.remove(out)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", help="bundled model name or checkpoint path (default: the first bundled)")
    parser.add_argument("--mesh", help="mesh file to re-pose: .blend, .glb, .gltf, .fbx, .obj, .ply, .stl or what "
                                       "trimesh reads (default: the model's bundled sample)")
    parser.add_argument("--up", choices=("y", "z"),
                        help="the --mesh file's up axis, for .obj, .ply and .stl (default: Blender's for the "
                             "format, Y for .obj, Z for .ply and .stl)")
    parser.add_argument("--object", help="the mesh object to rig in a --mesh file of several (.blend, .glb, ...)")
    parser.add_argument("--out", default="out/demo")
    parser.add_argument("--no-render", action="store_true", help="skip the PNG strip")
    parser.add_argument("--edits", choices=("auto", "humanoid", "quadruped", "generic"), default="auto",
                        help="which edits to keyframe (auto: humanoid for the characters model, quadruped for "
                             "the quadruped model, else generic)")
    parser.add_argument("--armature", action="store_true",
                        help="also convert the rig into an armature, render it and export a .glb")
    args = parser.parse_args(argv)
    try:
        import bpy
    except ImportError:
        raise SystemExit("error: the demo runs Blender as a module: pip install -e '.[blender]'") from None
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import canor_blender
    from canor_blender import api
    from canor_core import bundled_models
    from canor_core.inference import surface_samples

    model = args.model or next(iter(bundled_models()), None)
    if model is None:
        raise SystemExit("error: no bundled model; train one (python -m training.ship NAME ...) or pass --model")
    if (args.up or args.object) and not args.mesh:
        raise SystemExit("error: --up and --object are for a --mesh file")
    if args.up and Path(args.mesh).suffix.lower() not in canor_blender.cli.AXIS_IMPORTERS:
        raise SystemExit("error: --up is for .obj, .ply and .stl files")
    t0 = time.perf_counter()
    if not hasattr(bpy.types.Object, "canor"):  # (already registered when run from the tests)
        canor_blender.register()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if args.mesh:  # read as the batch command reads it (Blender's importers, their axes)
        try:
            obj = canor_blender.cli.mesh_to_rig(Path(args.mesh), args.object, args.up)
        except api.RigError as exc:
            raise SystemExit(f"error: {exc}") from None
        name = Path(args.mesh).stem  # the output's name, as the batch command's (not the object's)
    else:
        mesh, name = sample_mesh(model)
        obj = api.new_mesh_object(bpy.context.scene.collection, name, mesh.vertices, mesh.faces)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = KEYFRAMES[0], KEYFRAMES[-1] + 8
    bpy.context.preferences.filepaths.save_version = 0  # no .blend1 backups in the output
    bpy.ops.wm.save_as_mainfile(filepath=str(out / f"{name}_canor.blend"))
    try:
        root = api.rig_object(obj, model)
        vertices, faces = api.mesh_arrays(obj)
        vertices = api.to_rig_space(root, vertices)  # where the blobs are (a turned mesh is read upright)
        reading = f", read {root['canor_reading']}" if "canor_reading" in root else ""
        print(f"[demo] rigged '{name}' ({len(vertices):,} vertices) with model {model}{reading}: "
              f"{len(api.blobs_of(root))} blobs")
        kind = args.edits if args.edits != "auto" else AUTO_EDITS.get(model, "generic")
        try:
            edit_blobs(root, api, kind, vertices, surface_samples((vertices, faces), 20000, seed=0))
        except ValueError as exc:
            raise SystemExit(f"error: {exc}") from None
        api.export_poses(scene, root, out / "poses.json")
        cache = api.bake(scene, root)
    except api.RigError as exc:
        raise SystemExit(f"error: {exc}") from None
    bpy.ops.wm.save_mainfile()
    canor_blender.cli.write_frame_meshes(scene, obj, list(KEYFRAMES), out / "frames", "obj")
    strip = None if args.no_render else render_strip(scene, obj, KEYFRAMES, out / "strip.png")
    if args.armature:
        from canor_blender import skeleton

        try:
            skeleton.convert_to_armature(scene, root)
            skeleton.export_rigged(scene, root, out / f"{name}_armature.glb")
        except api.RigError as exc:
            raise SystemExit(f"error: {exc}") from None
        bpy.ops.wm.save_mainfile()
        if strip is not None:
            below = render_strip(scene, obj, KEYFRAMES, out / "armature_strip.png")
            save_png(np.concatenate([below, strip], axis=0), out / "bake_vs_armature.png")  # bake on top
    written = [f"{out / (name + '_canor.blend')}", cache.name, "frames/", "poses.json"]
    written += [] if args.no_render else ["strip.png"]
    written += [f"{name}_armature.glb"] + ([] if args.no_render else ["bake_vs_armature.png"]) if args.armature else []
    print(f"[demo] wrote {', '.join(written)} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
