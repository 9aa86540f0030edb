"""The built extension zip installs into a throwaway Blender user folder as a user's would."""

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parents[1]

INSTALL = r"""
import json, sys
import bpy, addon_utils
zip_path, checkpoint = sys.argv[1:3]
out = {}
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
name = "bl_ext.user_default.canor"
out["installed"] = list(addon_utils.check(name))  # FINISHED is reported even on failure: check
for _ in range(2):
    addon_utils.disable(name)
    out.setdefault("disabled", []).append(hasattr(bpy.types, "CANOR_OT_rig"))
    addon_utils.enable(name, default_set=True)
    out.setdefault("enabled", []).append(hasattr(bpy.types, "CANOR_OT_rig"))
import canor_core
out["canor_core"] = canor_core.__file__
for o in list(bpy.data.objects):  # (factory settings would disable the add-on)
    bpy.data.objects.remove(o)
bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2)
out["rig"] = list(bpy.ops.canor.rig(model=checkpoint))
out["blobs"] = sum(o.canor.role == "BLOB" for o in bpy.data.objects)
print("RESULT " + json.dumps(out))
"""


def test_built_zip_installs_enables_and_rigs(tmp_path, fitted):
    from canor_core import save_checkpoint

    manifest_before = (ROOT / "blender_manifest.toml").read_text()
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, str(ROOT / "build.py"), "--deps", "none", "--out", str(dist)], check=True,
                   capture_output=True)
    assert (ROOT / "blender_manifest.toml").read_text() == manifest_before  # only the staged copy lists wheels
    staged = tomllib.loads((dist / "stage" / "canor" / "blender_manifest.toml").read_text())
    assert staged["id"] == "canor" and staged["wheels"] == ["./wheels/canor-0.1.0-py3-none-any.whl"]
    (zip_path,) = dist.glob("canor-0.1.0-*.zip")

    checkpoint = save_checkpoint(tmp_path / "toy.safetensors", fitted[0], {})
    # As a user's Blender runs: no PYTHONPATH of the developer's (it would put a checkout's
    # canor_core before the bundled wheel this test checks the add-on imports).
    env = {**{k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
           "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}
    run = subprocess.run([sys.executable, "-c", INSTALL, str(zip_path), str(checkpoint)], env=env,
                         capture_output=True, text=True, cwd=tmp_path, timeout=600)
    lines = [ln for ln in run.stdout.splitlines() if ln.startswith("RESULT ")]
    assert run.returncode == 0 and lines, run.stdout[-2000:] + run.stderr[-2000:]
    out = json.loads(lines[-1][len("RESULT "):])
    assert out["installed"] == [True, True]
    assert out["disabled"] == [False, False] and out["enabled"] == [True, True]
    assert out["canor_core"].startswith(str(tmp_path / "blender_user"))  # from the bundled wheel
    assert out["rig"] == ["FINISHED"] and out["blobs"] == fitted[0].cfg.n_blobs


CLI = r"""
import contextlib, importlib, io, json, sys
from pathlib import Path
import bpy, addon_utils
zip_path, checkpoint, work = sys.argv[1:4]
work = Path(work)
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
api = importlib.import_module("bl_ext.user_default.canor.api")
cli = importlib.import_module("bl_ext.user_default.canor.cli")
import trimesh
from training.toy import toy_rest
mesh = toy_rest()
for fmt in ("ply", "glb"):
    mesh.export(str(work / f"toy.{fmt}"))
mesh.export(str(work / "toy_z_up.obj"))  # an OBJ of Blender's Z-up coordinates, as written (trimesh)
for o in list(bpy.data.objects):
    bpy.data.objects.remove(o)
obj = api.new_mesh_object(bpy.context.scene.collection, "toy", mesh.vertices, mesh.faces)
bpy.ops.wm.save_as_mainfile(filepath=str(work / "toy_scene.blend"))
# An OBJ as Blender exports it by default (turned Y-up, as OBJ files are): the command reads it
# as Blender's importer does, upright, so the poses of the rig made on the Z-up mesh fit it.
bpy.ops.wm.obj_export(filepath=str(work / "toy.obj"), export_materials=False)
root = api.rig_object(obj, checkpoint)
blob = next(c for c in root.children if c.canor.role == "BLOB")
scene = bpy.context.scene
for frame, dz in ((1, 0.0), (3, 0.1)):
    blob.location.z += dz
    blob.keyframe_insert("location", frame=frame)
scene.frame_start, scene.frame_end = 1, 3
poses = api.export_poses(scene, root, work / "poses.json")
wrong = json.loads(Path(poses).read_text())
for f in wrong["frames"]:
    f["pose"] = {k: v[:-1] for k, v in f["pose"].items()}
(work / "wrong.json").write_text(json.dumps(wrong))
# glTF is Y-up: Blender's importer turns it Z-up, so the .glb's object space is not the .obj's and
# its poses come from a rig of the imported .glb (those of the .obj are refused for it).
bpy.ops.wm.read_homefile(use_empty=True)
bpy.ops.import_scene.gltf(filepath=str(work / "toy.glb"))
glb_root = api.rig_object(next(o for o in bpy.context.scene.objects if o.type == "MESH"), checkpoint)
blob = next(c for c in glb_root.children if c.canor.role == "BLOB")
for frame, dz in ((1, 0.0), (3, 0.1)):
    blob.location.z += dz
    blob.keyframe_insert("location", frame=frame)
bpy.context.scene.frame_start, bpy.context.scene.frame_end = 1, 3
glb_poses = api.export_poses(bpy.context.scene, glb_root, work / "glb_poses.json")
(work / "not_a_mesh.obj").write_text("this is not a mesh\n")
(work / "corrupt.safetensors").write_bytes(b"\0" * 100)
out = {}

def run(name, mesh_file, model=checkpoint, poses_file=poses, extra=()):
    err = io.StringIO()
    folder = work / ("out_" + name)
    with contextlib.redirect_stderr(err):
        try:
            rc = cli.main(["--mesh", str(mesh_file), "--model", str(model), "--poses", str(poses_file),
                           "--out", str(folder), *extra])
        except BaseException as exc:
            rc = "raised " + type(exc).__name__ + ": " + str(exc)
    written = sorted(p.name for p in folder.iterdir()) if folder.exists() else []
    out[name] = {"rc": rc, "err": err.getvalue().strip().splitlines(), "written": written}

run("obj", work / "toy.obj")
run("ply", work / "toy.ply")
run("glb", work / "toy.glb", poses_file=glb_poses)
run("glb_with_obj_poses", work / "toy.glb")
run("blend", work / "toy_scene.blend", extra=("--object", "toy"))
run("missing", work / "nothing.obj")
run("not_a_mesh", work / "not_a_mesh.obj")
run("wrong_blobs", work / "toy.obj", poses_file=work / "wrong.json")
run("corrupt_model", work / "toy.obj", model=work / "corrupt.safetensors")
(work / "out_frames_taken" / "frames").mkdir(parents=True)
(work / "out_frames_taken" / "frames" / "toy_0003.obj").write_text("mine\n")
run("frames_taken", work / "toy.obj", extra=("--meshes", "obj"))
run("obj_z_up", work / "toy_z_up.obj", extra=("--up", "z", "--meshes", "obj"))  # a Z-up OBJ, said so
# ... not said: read Y-up, it lies down in the world, and the model fits it better as modelled,
# so it is rigged so (the rig's turn is the identity) and the poses fit it all the same.
run("obj_z_up_read_y_up", work / "toy_z_up.obj", extra=("--meshes", "obj"))
for name in ("obj_z_up", "obj_z_up_read_y_up"):  # the frames: in the axes the input was read with
    out[name]["frame_1"] = trimesh.load(work / f"out_{name}" / "frames" / "toy_z_up_0001.obj",
                                        process=False).vertices.tolist()
out["frames_taken"]["kept"] = (work / "out_frames_taken" / "frames" / "toy_0003.obj").read_text()
(work / "out_frames_blocked").mkdir()
(work / "out_frames_blocked" / "frames").write_text("a file where the frames folder goes\n")
run("frames_blocked", work / "toy.obj", extra=("--meshes", "obj"))
# --overwrite over a finished job, failing on the second frame file (a folder in its place): the
# first job's .blend is put back byte for byte, the new cache and the first frame file are gone.
run("restore", work / "toy.obj")
first = (work / "out_restore" / "toy_canor.blend").read_bytes()
out["restore_first"] = out["restore"]
(work / "out_restore" / "frames" / "toy_0002.obj").mkdir(parents=True)
run("restore", work / "toy.obj", extra=("--meshes", "obj", "--overwrite"))
out["restore"]["same_blend"] = (work / "out_restore" / "toy_canor.blend").read_bytes() == first
out["restore"]["frames"] = sorted(p.name for p in (work / "out_restore" / "frames").iterdir())
# --overwrite over a finished job that succeeds: the replaced .blend's cache goes with it.
run("again", work / "toy.obj")
out["again_first"] = out["again"]
run("again", work / "toy.obj", extra=("--overwrite",))
with contextlib.redirect_stdout(io.StringIO()):
    out["help"] = cli.main(["--help"])
print("RESULT " + json.dumps(out))
"""


def test_installed_cli_reposes_every_input_kind_and_refuses_bad_input(tmp_path, fitted):
    """``canor_repose`` as a user runs it: from the installed zip, where ``canor_blender`` is
    ``bl_ext.user_default.canor``, on mesh files Blender imports, trimesh reads, and .blend."""
    from canor_core import save_checkpoint

    dist = tmp_path / "dist"
    subprocess.run([sys.executable, str(ROOT / "build.py"), "--deps", "none", "--out", str(dist)], check=True,
                   capture_output=True)
    (zip_path,) = dist.glob("canor-0.1.0-*.zip")
    checkpoint = save_checkpoint(tmp_path / "toy.safetensors", fitted[0], {})
    work = tmp_path / "work"
    work.mkdir()
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user"), "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-c", CLI, str(zip_path), str(checkpoint), str(work)], env=env,
                         capture_output=True, text=True, cwd=tmp_path, timeout=900)
    lines = [ln for ln in run.stdout.splitlines() if ln.startswith("RESULT ")]
    assert run.returncode == 0 and lines, run.stdout[-2000:] + run.stderr[-2000:]
    out = json.loads(lines[-1][len("RESULT "):])
    for kind, stem in (("obj", "toy"), ("obj_z_up", "toy_z_up"), ("obj_z_up_read_y_up", "toy_z_up"), ("ply", "toy"),
                       ("glb", "toy"), ("blend", "toy_scene")):
        assert out[kind]["rc"] == 0, (kind, out[kind])
        assert f"{stem}_canor.blend" in out[kind]["written"] and any(n.endswith(".pc2") for n in out[kind]["written"])
    # A Z-up OBJ's frames come back in its own axes, said (--up z) or not (read Y-up, rigged as
    # modelled, written Y-up again): the rest frame lies on the input mesh.
    from scipy.spatial import cKDTree

    from training.toy import toy_rest

    rest = cKDTree(toy_rest().vertices)
    for kind in ("obj_z_up", "obj_z_up_read_y_up"):
        assert rest.query(np.array(out[kind]["frame_1"]))[0].max() < 0.01, kind
    for kind, message in (("missing", "mesh file not found"), ("not_a_mesh", "no triangle mesh"),
                          ("wrong_blobs", "blobs"), ("corrupt_model", "corrupt.safetensors"),
                          ("glb_with_obj_poses", "exported from a rig of another mesh")):
        assert out[kind]["rc"] == 1, (kind, out[kind])
        assert len(out[kind]["err"]) == 1 and out[kind]["err"][0].startswith("canor_repose: error:"), out[kind]
        assert message in out[kind]["err"][0], out[kind]
        assert out[kind]["written"] == [], out[kind]  # nothing written on bad input
    # A user's frame file is not replaced without --overwrite; a job that fails while writing
    # (here the frames folder is a file) leaves nothing behind, not even its .blend and cache.
    for kind, message, left in (("frames_taken", "pass --overwrite", ["frames"]),
                                ("frames_blocked", "File exists", ["frames"])):
        assert out[kind]["rc"] == 1 and len(out[kind]["err"]) == 1, (kind, out[kind])
        assert message in out[kind]["err"][0] and out[kind]["written"] == left, (kind, out[kind])
    assert out["frames_taken"]["kept"] == "mine\n"
    first, again = out["restore_first"], out["restore"]
    assert first["rc"] == 0 and again["rc"] == 1 and len(again["err"]) == 1, (first, again)
    assert again["same_blend"] and again["frames"] == ["toy_0002.obj"], again
    assert again["written"] == sorted([*first["written"], "frames"]), (first, again)  # the old cache, no new one
    first, again = out["again_first"], out["again"]
    assert first["rc"] == 0 and again["rc"] == 0, (first, again)
    caches = [[n for n in job["written"] if n.endswith(".pc2")] for job in (first, again)]
    assert len(caches[0]) == len(caches[1]) == 1 and caches[0] != caches[1], (first, again)  # no orphan
    assert again["written"] == ["toy_canor.blend", *caches[1]], again
    assert out["help"] == 0
