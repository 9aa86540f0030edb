"""A CANOR rig as a standard armature: the fit (canor_core.armature) and the add-on's
conversion, playback, removal and glTF export (bpy 5.0.1, headless)."""

from pathlib import Path

import numpy as np
import pytest
import torch

from canor_core import Rigger
from canor_core.armature import bone_frames, fit_rig_skin, sample_poses, skin
from canor_core.deform import skinning_weights
from training.toy import toy_rest

CHARACTERS = Path(__file__).resolve().parents[2] / "shared" / "data" / "quaternius" / "characters"


@pytest.fixture(scope="module")
def toy_rig(fitted):
    model, _ = fitted
    rigger = Rigger(model.eval())
    mesh = toy_rest()
    return rigger, rigger.rig((mesh.vertices, mesh.faces)), mesh


def test_a_bone_per_blob_reproduces_blob_skinning_exactly(toy_rig):
    """posed · rest⁻¹ of each bone is its blob's motion: with the kernels as weights, linear
    blend skinning is blob skinning, scale edits included."""
    rigger, rig, mesh = toy_rig
    pose = sample_poses(rig, 1, seed=3)[0]
    pose.scale[2] = (1.4, 1.4, 1.4)
    rest, posed = bone_frames(rig, rigger, pose)
    assert np.allclose(rest[:, 3], [0, 0, 0, 1]) and np.allclose(np.linalg.det(rest[:, :3, :3]), 1.0, atol=1e-5)
    weights = skinning_weights(torch.as_tensor(rig.normalization.to_normalized(mesh.vertices)), rig.blobs).numpy()
    skinned = rigger.tracker(rig, mesh.vertices, mesh.faces, iterations=0)(pose)
    assert np.abs(skin(mesh.vertices, weights, rest, posed) - skinned).max() < 1e-5 * rig.normalization.extent


def test_sampled_poses_stay_in_their_ranges(toy_rig):
    _, rig, _ = toy_rig
    rest = rig.rest_pose()
    radius = np.exp(np.log(rig.radii()).mean(1))
    for pose in sample_poses(rig, 20, seed=1):
        offset = np.linalg.norm(pose.location - rest.location, axis=1)
        assert (offset <= 0.5 * radius + 1e-9).all()
        cos_half = np.abs((pose.rotation * rest.rotation).sum(1))  # |<q, q0>| = cos(angle / 2)
        assert (2 * np.degrees(np.arccos(np.clip(cos_half, 0, 1))) <= 45 + 1e-6).all()


def test_fitted_weights_are_a_valid_skin_no_worse_than_the_kernels(toy_rig):
    rigger, rig, mesh = toy_rig
    fit = fit_rig_skin(rigger, rig, mesh.vertices, mesh.faces, n_poses=12, n_held_out=4, seed=0)
    w = fit.weights
    assert w.shape == (len(mesh.vertices), rig.n_blobs)
    assert (w >= 0).all() and np.allclose(w.sum(1), 1.0) and ((w > 0).sum(1) <= 4).all()
    assert not w[:, ~fit.bones].any()
    assert fit.chosen in fit.errors and fit.errors[fit.chosen]["rms"] <= fit.errors["kernel"]["rms"] + 1e-12
    e = fit.errors[fit.chosen]
    assert 0 < e["mean"] <= e["p95"] <= e["max"] < 0.2 * rig.normalization.extent
    # Smooth over the mesh: across an edge the weights differ far less than between random vertices.
    edges = mesh.edges_unique
    across = np.abs(w[edges[:, 0]] - w[edges[:, 1]]).sum(1).mean()
    rng = np.random.default_rng(0)
    pairs = rng.integers(0, len(w), size=(2000, 2))
    assert across < 0.5 * np.abs(w[pairs[:, 0]] - w[pairs[:, 1]]).sum(1).mean()


# ---------------------------------------------------------------- in Blender

bpy = pytest.importorskip("bpy")

import canor_blender  # noqa: E402
from canor_blender import api, skeleton  # noqa: E402
from canor_core import save_checkpoint  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def addon():
    if hasattr(bpy.types.Object, "canor"):  # left registered by another test module (demo.main)
        canor_blender.unregister()
    canor_blender.register()
    yield
    canor_blender.unregister()


@pytest.fixture(scope="module")
def checkpoint(fitted, tmp_path_factory):
    model, _ = fitted
    return str(save_checkpoint(tmp_path_factory.mktemp("ckpt") / "toy.safetensors", model, {"category": "toy"}))


def world_vertices(obj) -> np.ndarray:
    e = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    v = np.empty(len(e.data.vertices) * 3, np.float32)
    e.data.vertices.foreach_get("co", v)
    m = np.asarray(e.matrix_world)
    return v.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]


def object_vertices(obj) -> np.ndarray:
    v = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.vertices.foreach_get("co", v)
    return v.reshape(-1, 3)


def new_scene(tmp_path, vertices, faces, name="toy", frames=(1, 5)):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    me = bpy.data.meshes.new(name)
    me.from_pydata(np.asarray(vertices).tolist(), [], np.asarray(faces).tolist())
    me.update()
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    obj.location = (1.0, 2.0, 0.5)
    bpy.context.view_layer.objects.active = obj
    sc = bpy.context.scene
    sc.frame_start, sc.frame_end = frames
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    return sc, obj


def animate(root, blobs=(1, 3), end=5):
    """Turn and move two blobs and slide the root over the range."""
    for k, axis in zip(blobs, ((0.97, 0.24, 0.0, 0.0), (0.97, 0.0, 0.0, 0.24)), strict=False):
        b = api.blobs_of(root)[k]
        b.keyframe_insert("location", frame=1)
        b.keyframe_insert("rotation_quaternion", frame=1)
        b.location = np.asarray(b.location) + 0.3 * np.asarray(b.empty_display_size) * np.array([1.0, 0.0, 0.5])
        b.rotation_quaternion = axis
        b.keyframe_insert("location", frame=end)
        b.keyframe_insert("rotation_quaternion", frame=end)
    root.keyframe_insert("location", frame=1)
    root.location = np.asarray(root.location) + np.array([0.3, 0.0, 0.1])
    root.keyframe_insert("location", frame=end)


def baked_frames(sc, obj, frames) -> dict:
    out = {}
    for f in frames:
        sc.frame_set(f)
        out[f] = world_vertices(obj)
    return out


def check_armature_plays_the_bake(sc, root, obj, arm, frames, baked) -> float:
    """The armature-deformed mesh against the baked PC2, in world space, within the fit's
    error; returns the worst mean error over the frames."""
    import json

    fit = json.loads(arm["canor_fit"])
    e = fit["errors"][fit["chosen"]]
    worst = 0.0
    for f in frames:
        sc.frame_set(f)
        d = np.linalg.norm(world_vertices(obj) - baked[f], axis=1)
        assert d.mean() <= e["mean"] + 1e-6 and np.percentile(d, 95) <= e["p95"] + 1e-6, (f, d.mean(), e)
        worst = max(worst, float(d.mean()))
    return worst


def test_convert_plays_the_bake_and_remove_puts_everything_back(tmp_path, checkpoint):
    mesh = toy_rest()
    sc, obj = new_scene(tmp_path, mesh.vertices, mesh.faces)
    v0, groups0 = object_vertices(obj).copy(), len(obj.vertex_groups)
    root = api.rig_object(obj, checkpoint)
    animate(root)
    api.bake(sc, root)
    frames = range(1, 6)
    baked = baked_frames(sc, obj, frames)
    bpy.context.view_layer.objects.active = root
    assert bpy.ops.canor.convert_armature(poses=12) == {"FINISHED"}
    arm = skeleton.armature_of(root)
    assert arm is not None and api.rig_of(arm) == root and arm.type == "ARMATURE"
    bones = [b for b in arm.data.bones if b.name != skeleton.ROOT_BONE]
    assert all(b.parent.name == skeleton.ROOT_BONE and b.use_deform for b in bones)
    # Bone heads at the blob centres, axes the blobs'.
    rigger, rig = api.load_rig(root)
    rest = bone_frames(rig, rigger)[0]
    for b in bones:
        k = int(b.name.split()[-1])
        assert np.allclose(np.asarray(b.matrix_local)[:3, 3], rest[k][:3, 3], atol=1e-5)
        assert np.allclose(np.asarray(b.matrix_local)[:3, :3], rest[k][:3, :3], atol=1e-4)
    # One group per bone, at most 4 influences summing to 1, the modifier first, the rig's own
    # constraint and cache switched off, the mesh data untouched.
    assert sorted(g.name for g in obj.vertex_groups) == sorted(b.name for b in bones)
    for v in obj.data.vertices:
        w = [g.weight for g in v.groups]
        assert 1 <= len(w) <= 4 and abs(sum(w) - 1) < 1e-4
    assert obj.modifiers[0].name == skeleton.ARMATURE_MODIFIER and obj.modifiers[0].object == arm
    assert not obj.modifiers[api.CACHE_MODIFIER].show_viewport
    assert not obj.constraints[api.FOLLOW_CONSTRAINT].enabled
    assert np.array_equal(object_vertices(obj), v0)
    # The animation carried over: keys on every frame, the mesh where the bake put it.
    assert arm.animation_data.action is not None
    check_armature_plays_the_bake(sc, root, obj, arm, frames, baked)
    # A second conversion is refused; removing puts the bake back in charge, exactly.
    with pytest.raises(RuntimeError, match="already has an armature"):
        bpy.ops.canor.convert_armature(poses=12)
    assert bpy.ops.canor.remove_armature() == {"FINISHED"}
    assert skeleton.armature_of(root) is None and len(obj.vertex_groups) == groups0
    assert not any(o.type == "ARMATURE" for o in bpy.data.objects) and not bpy.data.armatures
    assert obj.modifiers[api.CACHE_MODIFIER].show_viewport and obj.constraints[api.FOLLOW_CONSTRAINT].enabled
    for f in frames:
        sc.frame_set(f)
        assert np.allclose(world_vertices(obj), baked[f], atol=1e-6)
    assert np.array_equal(object_vertices(obj), v0)


def test_remove_rig_also_removes_its_armature(tmp_path, checkpoint):
    mesh = toy_rest()
    sc, obj = new_scene(tmp_path, mesh.vertices, mesh.faces)
    m0 = np.asarray(obj.matrix_world).copy()
    root = api.rig_object(obj, checkpoint)
    animate(root)
    shares = []
    skeleton.convert_to_armature(sc, root, n_poses=8, n_held_out=2, fraction=shares.append)
    # The progress bar: rising from the first re-pose to the last keyed frame, ending full.
    n_frames = sc.frame_end - sc.frame_start + 1
    assert shares == sorted(shares) and 0.0 < shares[0] and shares[-1] == 1.0
    assert len(shares) >= 10 + 1 + n_frames  # every pose re-posed (at least 10), the skin, every frame
    api.remove_rig(root)
    assert [o.name for o in bpy.data.objects] == ["toy"] and not bpy.data.armatures
    assert len(obj.vertex_groups) == 0 and len(obj.modifiers) == 0 and len(obj.constraints) == 0
    bpy.context.view_layer.update()
    assert np.array_equal(np.asarray(obj.matrix_world), m0)


def test_an_armature_deleted_by_hand_is_cleaned_up_by_remove(tmp_path, checkpoint):
    mesh = toy_rest()
    sc, obj = new_scene(tmp_path, mesh.vertices, mesh.faces)
    root = api.rig_object(obj, checkpoint)
    mine = obj.vertex_groups.new(name="CANOR my own group")  # the user's: must survive
    skeleton.convert_to_armature(sc, root, n_poses=4, n_held_out=1)
    bpy.data.objects.remove(skeleton.armature_of(root))  # the X key, not Remove armature
    skeleton.remove_armature(root)
    assert [g.name for g in obj.vertex_groups] == [mine.name]
    assert skeleton.ARMATURE_MODIFIER not in obj.modifiers and obj.constraints[api.FOLLOW_CONSTRAINT].enabled


def test_convert_refuses_a_mesh_outside_the_view_layer_and_changes_nothing(tmp_path, checkpoint):
    mesh = toy_rest()
    sc, obj = new_scene(tmp_path, mesh.vertices, mesh.faces)
    root = api.rig_object(obj, checkpoint)
    hidden = bpy.data.collections.new("excluded")
    sc.collection.children.link(hidden)
    for o in (obj, root, *api.blobs_of(root)):
        for c in list(o.users_collection):
            c.objects.unlink(o)
        hidden.objects.link(o)
    bpy.context.view_layer.layer_collection.children["excluded"].exclude = True
    with pytest.raises(api.RigError, match="not in the view layer"):
        skeleton.convert_to_armature(sc, root, n_poses=4, n_held_out=1)
    assert not bpy.data.armatures and len(obj.vertex_groups) == 0 and len(obj.modifiers) == 0


def test_convert_refuses_a_vertex_group_it_would_overwrite(tmp_path, checkpoint):
    mesh = toy_rest()
    sc, obj = new_scene(tmp_path, mesh.vertices, mesh.faces)
    root = api.rig_object(obj, checkpoint)
    mine = obj.vertex_groups.new(name=skeleton.bone_name(0))
    mine.add([0, 1, 2], 0.5, "REPLACE")
    with pytest.raises(api.RigError, match="already has a vertex group 'CANOR blob 00'"):
        skeleton.convert_to_armature(sc, root, n_poses=4, n_held_out=1)
    assert [g.name for g in obj.vertex_groups] == [skeleton.bone_name(0)] and obj.vertex_groups[0].weight(1) == 0.5
    assert skeleton.armature_of(root) is None and not bpy.data.armatures and len(obj.modifiers) == 0


def test_exported_gltf_reimports_with_its_skin_and_animation(tmp_path, checkpoint):
    mesh = toy_rest()
    sc, obj = new_scene(tmp_path, mesh.vertices, mesh.faces)
    root = api.rig_object(obj, checkpoint)
    animate(root)
    arm = skeleton.convert_to_armature(sc, root, n_poses=8, n_held_out=2)
    n_bones = len(arm.data.bones)
    sc.frame_set(3)
    posed = world_vertices(obj)
    with pytest.raises(api.RigError, match=r"\.glb or \.fbx"):
        skeleton.export_rigged(sc, root, tmp_path / "rigged.obj")
    # An action the user tried on this armature and left in the file is not exported.
    own = arm.animation_data.action
    arm.animation_data.action = bpy.data.actions.new("leftover")
    arm.pose.bones[skeleton.bone_name(0)].keyframe_insert("location", frame=1)
    arm.animation_data.action.use_fake_user = True
    arm.animation_data.action = own
    path = skeleton.export_rigged(sc, root, tmp_path / "rigged.glb")
    fbx = skeleton.export_rigged(sc, root, tmp_path / "rigged.fbx")
    assert obj.parent is None and path.stat().st_size > 0  # the export-time parenting is undone
    assert not list(tmp_path.glob(".*partial*"))

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(path))
    arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    # (the importer adds an unlinked "Icosphere" as the bones' display shape)
    meshes = [o for o in bpy.data.objects if o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers)]
    assert len(arms) == 1 and len(meshes) == 1 and meshes[0].modifiers[0].object == arms[0]
    assert len(arms[0].data.bones) == n_bones
    imported = meshes[0]
    for v in imported.data.vertices:
        assert 1 <= len([g for g in v.groups if g.weight > 0]) <= 4
    action = arms[0].animation_data.action
    assert tuple(round(x) for x in action.frame_range) == (1, 5)
    assert [a.name for a in bpy.data.actions] == [action.name]  # the rig's animation only, no leftovers
    sc = bpy.context.scene
    sc.frame_set(3)
    got = world_vertices(imported)  # glTF splits vertices by normal: compare as point sets
    from scipy.spatial import cKDTree

    assert cKDTree(posed).query(got)[0].max() < 1e-3 * np.ptp(posed, 0).max()

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.fbx(filepath=str(fbx))
    arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    assert len(arms) == 1 and len(arms[0].data.bones) == n_bones and arms[0].animation_data.action is not None


@pytest.mark.skipif(not (CHARACTERS / "Witch.glb").exists(), reason="shared data not present")
def test_a_real_characters_armature_plays_its_bake(tmp_path):
    """A glTF character (9,798 vertices at 3,800 positions) rigged with a bundled model."""
    from training.mesh_io import read_animated_file

    seq = read_animated_file(CHARACTERS / "Witch.glb", max_frames=1)[0]
    sc, obj = new_scene(tmp_path, seq.vertices[0], seq.faces, name="Witch", frames=(1, 4))
    root = api.rig_object(obj, "animals")
    animate(root, blobs=(0, 5), end=4)
    api.bake(sc, root)
    baked = baked_frames(sc, obj, range(1, 5))
    arm = skeleton.convert_to_armature(sc, root, n_poses=16, n_held_out=4)
    check_armature_plays_the_bake(sc, root, obj, arm, range(1, 5), baked)
    # Copies of a vertex (split normals, seams) carry one weight row: they cannot come apart.
    v = object_vertices(obj)
    _, first, group = np.unique(v, axis=0, return_index=True, return_inverse=True)
    names = [g.name for g in obj.vertex_groups]
    W = np.zeros((len(v), len(names)))
    for i, vert in enumerate(obj.data.vertices):
        for g in vert.groups:
            W[i, g.group] = g.weight
    assert np.allclose(W, W[first[group.ravel()]], atol=1e-6)
