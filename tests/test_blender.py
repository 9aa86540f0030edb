"""The add-on against bpy 5.0.1, headless: operators, the Python API and the CLI command."""

import json
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from mathutils import Euler, Matrix, Vector  # noqa: E402

import canor_blender  # noqa: E402
from canor_blender import api, cache, preview  # noqa: E402
from canor_core import save_checkpoint  # noqa: E402
from canor_core.inference import Normalization  # noqa: E402
from training.toy import toy_rest  # noqa: E402


@pytest.fixture(scope="module")
def checkpoint(fitted, tmp_path_factory):
    model, _ = fitted
    return str(save_checkpoint(tmp_path_factory.mktemp("ckpt") / "toy.safetensors", model, {"category": "toy"}))


@pytest.fixture(scope="module", autouse=True)
def addon():
    if hasattr(bpy.types.Object, "canor"):  # left registered by another test module (demo.main)
        canor_blender.unregister()
    canor_blender.register()
    yield
    canor_blender.unregister()


@pytest.fixture
def scene(tmp_path):
    """An empty scene saved in tmp_path (caches go next to the .blend) holding the toy mesh."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    m = toy_rest()
    me = bpy.data.meshes.new("toy")
    me.from_pydata(m.vertices.tolist(), [], m.faces.tolist())
    me.update()
    obj = bpy.data.objects.new("toy", me)
    bpy.context.scene.collection.objects.link(obj)
    obj.location = (1.0, 2.0, 0.5)
    bpy.context.view_layer.objects.active = obj
    bpy.context.scene.frame_start, bpy.context.scene.frame_end = 1, 3
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    return bpy.context.scene, obj


def vertices(obj, evaluated=False) -> np.ndarray:
    if evaluated:
        obj = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    v = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.vertices.foreach_get("co", v)
    return v.reshape(-1, 3)


def move_blob(root, k, offset, frame=3):
    blob = api.blobs_of(root)[k]
    blob.keyframe_insert("location", frame=1)
    blob.location = np.asarray(blob.location) + offset
    blob.keyframe_insert("location", frame=frame)
    return blob


def test_register_and_unregister_twice():
    for _ in range(2):
        canor_blender.unregister()
        assert not hasattr(bpy.types.Object, "canor") and not hasattr(bpy.types, "CANOR_OT_rig")
        canor_blender.register()
    assert hasattr(bpy.types, "CANOR_OT_rig") and hasattr(bpy.types.Scene, "canor")


def test_rig_makes_one_empty_per_blob_with_its_transform(scene, checkpoint):
    sc, obj = scene
    assert bpy.ops.canor.rig(model=checkpoint) == {"FINISHED"}
    root = api.rig_of(obj)
    blobs = api.blobs_of(root)
    rigger, rig = api.load_rig(root)
    rest = rig.rest_pose()
    assert len(blobs) == rigger.cfg.n_blobs == len(root.children)
    assert np.allclose(np.asarray(root.matrix_world), np.asarray(obj.matrix_world))
    pose = api.read_pose(root)
    assert np.allclose(pose.location, rest.location, atol=1e-5)
    assert np.allclose(np.abs((pose.rotation * rest.rotation).sum(1)), 1.0, atol=1e-5)
    assert np.allclose(pose.scale, 1.0, atol=1e-5)
    radii = rig.radii()
    for k, b in enumerate(blobs):
        assert b.empty_display_type == "SPHERE" and b.name == f"toy blob {k:02d}"
        assert np.allclose(b.empty_display_size * np.asarray(b.scale), radii[k], rtol=1e-4)
    assert len({tuple(b.color) for b in blobs}) == len(blobs)
    # Moving the root moves the whole character: the empties and the mesh object.
    root.location.x += 1.0
    bpy.context.view_layer.update()
    assert np.isclose(obj.matrix_world.translation.x, 2.0, atol=1e-5)
    assert np.allclose(api.read_pose(root).location, rest.location, atol=1e-5)


def test_rig_with_other_meshes_selected_rigs_the_active_one_and_names_the_others(scene, checkpoint, capfd):
    """A character imported in pieces (a body and its horns): Rig rigs the active mesh, says
    which selected meshes it left out and how to rig them with it (join), and leaves them alone."""
    sc, obj = scene
    horns = api.new_mesh_object(sc.collection, "horns", vertices(obj) + 0.5, np.asarray(
        [tuple(p.vertices) for p in obj.data.polygons]))
    for o in (obj, horns):
        o.select_set(True)
    before = vertices(horns).copy()
    capfd.readouterr()
    assert bpy.ops.canor.rig(model=checkpoint) == {"FINISHED"}
    out = capfd.readouterr().out
    assert api.rig_of(obj) is not None and api.rig_of(horns) is None
    assert "rigged 'toy'" in out and "('horns') is not rigged" in out and "Object > Join" in out, out
    assert np.array_equal(vertices(horns), before) and not horns.modifiers and horns.parent is None
    # Alone, the same mesh rigs without the warning.
    api.remove_rig(api.rig_of(obj))
    horns.select_set(False)
    capfd.readouterr()
    assert bpy.ops.canor.rig(model=checkpoint) == {"FINISHED"}
    assert "not rigged" not in capfd.readouterr().out


def test_reset_pose_and_scale_edit(scene, checkpoint):
    sc, obj = scene
    root = api.rig_object(obj, checkpoint)
    b = api.blobs_of(root)[2]
    b.location.z += 0.2
    b.scale = np.asarray(b.scale) * 1.5
    pose = api.read_pose(root)
    assert np.allclose(pose.scale[2], 1.5, atol=1e-5)
    assert bpy.ops.canor.reset_pose() == {"FINISHED"}
    _, rig = api.load_rig(root)
    assert np.allclose(api.read_pose(root).location, rig.rest_pose().location, atol=1e-5)


def test_bake_keep_my_mesh_writes_a_pc2_that_plays(scene, checkpoint, tmp_path):
    sc, obj = scene
    rest = vertices(obj).copy()
    root = api.rig_object(obj, checkpoint)
    k = 3
    move_blob(root, k, (0.0, 0.0, 0.15))
    assert bpy.ops.canor.bake() == {"FINISHED"}
    files = list(tmp_path.glob("*.pc2"))
    assert len(files) == 1 and root.canor.rig_id in files[0].name
    frames, start, sampling = cache.read_pc2(files[0])
    assert frames.shape == (3, len(rest), 3) and start == 1 and sampling == 1
    mod = obj.modifiers[0]
    assert mod.type == "MESH_CACHE" and mod.frame_start == 1 and mod.filepath.startswith("//")
    assert mod.deform_mode == "OVERWRITE"  # no shape keys: the cache exactly
    sc.frame_set(1)
    at_rest = vertices(obj, evaluated=True)
    assert np.allclose(at_rest, frames[0], atol=1e-5)
    sc.frame_set(3)
    moved = vertices(obj, evaluated=True)
    assert np.allclose(moved, frames[2], atol=1e-5)
    # The mesh moved near the blob that moved, and hardly far from it.
    _, rig = api.load_rig(root)
    center = rig.rest_pose().location[k]
    d = np.linalg.norm(rest - center, axis=1)
    shift = np.linalg.norm(moved - at_rest, axis=1)
    assert shift[d < np.quantile(d, 0.05)].mean() > 0.05
    assert shift[d < np.quantile(d, 0.05)].mean() > 3 * shift[d > np.quantile(d, 0.7)].mean()
    assert np.array_equal(vertices(obj), rest)  # the mesh data itself is untouched


def test_shape_keys_keep_playing_on_the_baked_motion(scene, checkpoint, tmp_path):
    """A face's expressions live in shape keys: the bake carries them along (Mesh Cache in
    Integrate mode), and where no key acts the mesh is the cache."""
    sc, obj = scene
    rest = vertices(obj).copy()
    obj.shape_key_add(name="Basis")
    key = obj.shape_key_add(name="Lift", from_mix=False)
    lifted = rest[:, 0] > np.quantile(rest[:, 0], 0.9)  # one end of the toy
    for i in np.flatnonzero(lifted):
        key.data[int(i)].co.z += 0.05
    for frame, value in ((1, 0.0), (3, 1.0)):
        key.value = value
        key.keyframe_insert("value", frame=frame)
    sc.frame_set(3)  # the key at 1 when rigging: the rig reads the basis all the same
    assert np.array_equal(api.mesh_arrays(obj)[0], rest)
    root = api.rig_object(obj, checkpoint)
    _, rig = api.load_rig(root)
    assert np.allclose(rig.normalization.center, Normalization.of_points(rest).center, atol=1e-6)
    move_blob(root, 3, (0.0, 0.0, 0.15))
    frames, _, _ = cache.read_pc2(api.bake(sc, root))
    assert obj.modifiers[0].deform_mode == "INTEGRATE"
    sc.frame_set(1)  # the key at 0: the cache itself
    assert np.allclose(vertices(obj, evaluated=True), frames[0], atol=1e-5)
    sc.frame_set(3)  # the key at 1: the cache, and the key's lift where it acts
    offset = vertices(obj, evaluated=True) - frames[2]
    assert np.allclose(offset[~lifted], 0.0, atol=1e-5)
    lift = np.linalg.norm(offset[lifted], axis=1)  # carried in each face's frame: bent at the key's rim
    assert abs(np.median(lift) - 0.05) < 0.01 and lift.min() > 0.02


def test_shape_keys_play_only_where_blenders_integrate_mode_is_sound():
    """Integrate gives NaN at a corner in line with its neighbours (a mid-edge vertex): such a
    mesh, and a mesh without shape keys, is played with Overwrite."""
    bpy.ops.wm.read_factory_settings(use_empty=True)

    def mesh(verts, face, keys):
        me = bpy.data.meshes.new("m")
        me.from_pydata(verts, [], [face])
        obj = bpy.data.objects.new("m", me)
        bpy.context.scene.collection.objects.link(obj)
        if keys:
            obj.shape_key_add(name="Basis")
            obj.shape_key_add(name="Smile")
        return obj

    quad = [(0, 0, 0), (2, 0, 0), (2, 1, 0), (0, 1, 0)]
    mid_edge = [(0, 0, 0), (1, 0, 0), (2, 0, 0), (2, 1, 0), (0, 1, 0)]
    assert api.degenerate_corners(mesh(quad, range(4), False).data) == 0
    assert api.degenerate_corners(mesh(mid_edge, range(5), False).data) == 1
    assert api.cache_deform_mode(mesh(quad, range(4), False)) == "OVERWRITE"
    assert api.cache_deform_mode(mesh(quad, range(4), True)) == "INTEGRATE"
    assert api.cache_deform_mode(mesh(mid_edge, range(5), True)) == "OVERWRITE"


def test_rig_in_edit_mode_reads_the_mesh_as_edited(scene, checkpoint):
    import bmesh

    sc, obj = scene
    centre = vertices(obj).mean(0)
    bpy.ops.object.mode_set(mode="EDIT")
    bm = bmesh.from_edit_mesh(obj.data)
    for v in bm.verts:
        v.co.z += 1.0
    bmesh.update_edit_mesh(obj.data)
    root = api.rig_object(obj, checkpoint)  # the edits not yet written to the mesh data
    bpy.ops.object.mode_set(mode="OBJECT")
    _, rig = api.load_rig(root)
    assert np.allclose(vertices(obj).mean(0), centre + [0.0, 0.0, 1.0], atol=1e-5)
    blobs = rig.rest_pose().location
    assert abs(blobs[:, 2].mean() - vertices(obj)[:, 2].mean()) < 0.5 * np.ptp(vertices(obj), 0).max()


def test_a_copy_of_a_rigged_mesh_follows_its_own_rig_only(scene, checkpoint):
    """Shift D copies the rig's Child Of constraint: rigging the copy replaces it, so the copy
    follows its own rig and not the original's, and removing its rig leaves no constraint."""
    sc, obj = scene
    first = api.rig_object(obj, checkpoint)
    api.bake(sc, first)
    copy = obj.copy()
    copy.data = obj.data.copy()
    sc.collection.objects.link(copy)
    assert [c.target for c in copy.constraints] == [first]  # what Blender's duplicate does
    second = api.rig_object(copy, checkpoint)
    assert [(c.name, c.target) for c in copy.constraints] == [(api.FOLLOW_CONSTRAINT, second)]
    assert api.CACHE_MODIFIER in obj.modifiers and api.CACHE_MODIFIER not in copy.modifiers  # not its bake
    bpy.context.view_layer.update()
    before = np.asarray(copy.matrix_world).copy()
    first.location.x += 1.0
    bpy.context.view_layer.update()
    assert np.allclose(np.asarray(copy.matrix_world), before)  # the original's rig moves the original only
    second.location.x += 1.0
    bpy.context.view_layer.update()
    assert np.isclose(copy.matrix_world.translation.x, before[0, 3] + 1.0)
    api.remove_rig(second)
    assert len(copy.constraints) == 0 and [c.target for c in obj.constraints] == [first]


def test_save_reload_and_bake_again_gives_the_same_cache(scene, checkpoint, tmp_path):
    sc, obj = scene
    root = api.rig_object(obj, checkpoint)
    move_blob(root, 1, (0.1, 0.0, 0.0))
    first = api.bake(sc, root)
    before = cache.read_pc2(first)[0]
    bpy.ops.wm.save_mainfile()
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "shot.blend"))
    sc = bpy.context.scene
    root = api.rig_of(bpy.data.objects["toy"])
    again = api.bake(sc, root)
    assert again == first
    assert np.allclose(cache.read_pc2(again)[0], before, atol=1e-6)


def test_a_parented_mesh_and_its_rig_move_with_the_parent_once(scene, checkpoint):
    """A mesh under a parent (the node empties of a glTF or FBX import): the root takes its place
    under the parent, so moving the parent moves the rig and the mesh together, the mesh once,
    not once by its parent and again by the rig's constraint; removing the rig puts the mesh back
    under its parent as it was, unless the user took the root off it. Where the mesh's own transform
    could not stand for its world matrix unparented (keyed, or sheared by its parent), the mesh keeps
    its parent, and the rig stays as it was before (unparented, placed like the mesh)."""
    sc, obj = scene
    node = bpy.data.objects.new("node", None)
    sc.collection.objects.link(node)
    node.matrix_world = Matrix.LocRotScale(Vector((0.5, -1.0, 2.0)), Euler((0.3, 0.2, 1.0)).to_quaternion(),
                                           Vector((2.0, 2.0, 2.0)))
    obj.parent, obj.matrix_parent_inverse = node, Matrix.Translation((0.1, 0.0, 0.0))
    bpy.context.view_layer.update()
    world0, basis0 = obj.matrix_world.copy(), obj.matrix_basis.copy()
    root = api.rig_object(obj, checkpoint)
    bpy.context.view_layer.update()
    assert root.parent == node and obj.parent is None
    assert np.allclose(obj.matrix_world, world0, atol=1e-5) and np.allclose(root.matrix_world, world0, atol=1e-5)
    blobs = api.blobs_of(root)
    blob0 = blobs[0].matrix_world.copy()
    rest = api.read_pose(root, blobs)
    move = Matrix.LocRotScale(Vector((1.0, 2.0, 0.0)), Euler((0.0, 0.0, 0.7)).to_quaternion(), Vector((1.0, 1.0, 1.0)))
    node.matrix_world = move @ node.matrix_world
    bpy.context.view_layer.update()
    assert np.allclose(obj.matrix_world, move @ world0, atol=1e-5)
    assert np.allclose(blobs[0].matrix_world, move @ blob0, atol=1e-5)
    assert np.allclose(api.read_pose(root, blobs).location, rest.location, atol=1e-5)  # the pose is the rig's own
    api.remove_rig(root)
    bpy.context.view_layer.update()
    assert obj.parent == node and len(obj.constraints) == 0
    assert obj.matrix_parent_inverse == Matrix.Translation((0.1, 0.0, 0.0)) and obj.matrix_basis == basis0
    assert np.allclose(obj.matrix_world, move @ world0, atol=1e-5)

    rigged_at = obj.matrix_world.copy()
    root = api.rig_object(obj, checkpoint)
    root.parent = None  # the user takes the rig off the parent: the mesh stays off it, where it was rigged
    api.remove_rig(root)
    bpy.context.view_layer.update()
    assert obj.parent is None and np.allclose(obj.matrix_world, rigged_at, atol=1e-5)

    obj.parent, obj.matrix_parent_inverse, obj.matrix_basis = node, Matrix.Identity(4), basis0
    obj.keyframe_insert("location", frame=1)  # keys relative to the parent
    for keyed in (True, False):
        if not keyed:
            obj.animation_data_clear()
            node.scale = (1.0, 3.0, 1.0)
            obj.rotation_euler = (0.0, 0.0, 0.5)  # a turn under a non-uniform scale: a sheared world matrix
        bpy.context.view_layer.update()
        world = obj.matrix_world.copy()
        root = api.rig_object(obj, checkpoint)
        bpy.context.view_layer.update()
        assert obj.parent == node and root.parent is None and np.allclose(obj.matrix_world, world, atol=1e-5)
        api.remove_rig(root)


def test_a_mesh_stood_up_by_its_transform_is_rigged_upright(scene, checkpoint, tmp_path):
    """Blender's OBJ importer keeps a Y-up file's vertices as written and stands the object up
    by a quarter turn about X (checked here on a real import): the rig reads the mesh in its
    world orientation, so it gets the rig of the same mesh modelled upright, blob for blob in the
    world, and its bake and armature re-pose it as that one's do; the cache stays in the mesh's
    own object space, and the poses (rig space) are the upright mesh's."""
    from canor_blender import skeleton

    sc, upright = scene
    upright.location = (0.0, 0.0, 0.0)
    rest = vertices(upright).astype(np.float64)
    to_y_up = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # (x, y, z) -> (x, z, -y)
    import trimesh

    trimesh.Trimesh(rest @ to_y_up.T, np.asarray(toy_rest().faces), process=False).export(tmp_path / "toy_y_up.obj")
    bpy.ops.wm.obj_import(filepath=str(tmp_path / "toy_y_up.obj"))
    lying = bpy.context.selected_objects[0]
    assert np.allclose(vertices(lying), rest @ to_y_up.T, atol=1e-6)  # as written ...
    bpy.context.view_layer.update()
    world = np.asarray(lying.matrix_world)
    assert np.allclose(world[:3, :3] @ to_y_up, np.eye(3), atol=1e-6)  # ... and stood up by the object

    rigs = [api.rig_object(o, checkpoint) for o in (upright, lying)]
    assert np.allclose(api.rig_turn(rigs[0]), np.eye(3))
    assert np.allclose(api.rig_turn(rigs[1]), world[:3, :3], atol=1e-6)
    rigs_fit = rigs[0]["canor_fit"]
    assert rigs_fit == pytest.approx(rigs[1]["canor_fit"], abs=1e-3)
    assert "canor_reading" not in rigs[0] and rigs[1]["canor_reading"] == "upright"  # (said where it was a choice)
    bpy.context.view_layer.update()
    for a, b in zip(api.blobs_of(rigs[0]), api.blobs_of(rigs[1]), strict=True):
        assert np.allclose(a.matrix_world, b.matrix_world, atol=1e-4)
    for root in rigs:
        move_blob(root, 0, (0.0, 0.0, 0.15))
    api.export_poses(sc, rigs[0], tmp_path / "upright.json")
    api.read_poses(tmp_path / "upright.json", rigs[1])  # the upright mesh's poses fit the turned rig
    api.export_poses(sc, rigs[1], tmp_path / "turned.json")  # a poses file records its rig's turn
    assert np.array_equal(api.poses_turn(tmp_path / "turned.json"), api.rig_turn(rigs[1]))
    assert np.array_equal(api.poses_turn(tmp_path / "upright.json"), np.eye(3))
    doc = json.loads((tmp_path / "turned.json").read_text())
    doc["turn"] = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]  # a mirror, not a turn
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(api.RigError, match="signed axis permutation"):
        api.poses_turn(tmp_path / "bad.json")
    caches = [cache.read_pc2(api.bake(sc, root))[0] for root in rigs]
    # In the mesh's own object space (not the rig's): the rest frame lies where its vertices do.
    assert np.abs(caches[1][0] - vertices(lying)).max() < 0.01 < np.abs(caches[1][0] - rest).max()
    for f in (0, 2):
        assert np.allclose(caches[1][f] @ world[:3, :3].T, caches[0][f], atol=1e-4)  # the same, in the world
    assert np.abs(caches[0][2] - caches[0][0]).max() > 1e-3  # (the blob moved the mesh)
    for root in rigs:
        skeleton.convert_to_armature(sc, root, n_poses=8, n_held_out=2)
    sc.frame_set(3)
    posed = [vertices(o, evaluated=True) @ np.asarray(o.matrix_world)[:3, :3].T for o in (upright, lying)]
    assert np.allclose(posed[0], posed[1], atol=1e-4) and np.abs(posed[0] - rest).max() > 1e-3

    # The upright mesh laid down by its transform (for a shot): the model fits it better as
    # modelled, so it is rigged in its object space, as before.
    for root in rigs:
        api.remove_rig(root)
    upright.rotation_euler = (1.5708, 0.0, 0.0)
    bpy.context.view_layer.update()
    assert np.allclose(api.upright_turn(upright.matrix_world), world[:3, :3], atol=1e-4)  # a turn to try ...
    root = api.rig_object(upright, checkpoint)
    assert np.array_equal(api.rig_turn(root), np.eye(3)) and root["canor_reading"] == "as modelled"  # ... no turn
    assert root["canor_fit"] == pytest.approx(rigs_fit, abs=1e-3)

    # A turned mesh that keeps its parent (sheared by it) stays where it stands when rigged.
    node = bpy.data.objects.new("node", None)
    sc.collection.objects.link(node)
    node.scale = (1.0, 3.0, 1.0)
    lying.parent, lying.rotation_euler = node, (1.5708, 0.0, 0.5)  # a turn under a non-uniform scale: shear
    bpy.context.view_layer.update()
    before = np.asarray(lying.matrix_world).copy()
    root = api.rig_object(lying, checkpoint, turn=api.upright_turn(lying.matrix_world))
    bpy.context.view_layer.update()
    assert lying.parent == node and not np.array_equal(api.rig_turn(root), np.eye(3))
    assert np.allclose(np.asarray(lying.matrix_world), before, atol=1e-5)


def test_remove_rig_restores_the_mesh_bit_for_bit(scene, checkpoint, capfd):
    sc, obj = scene
    v0, m0 = vertices(obj).copy(), np.asarray(obj.matrix_world).copy()
    mods0 = [m.name for m in obj.modifiers]
    root = api.rig_object(obj, checkpoint)
    move_blob(root, 0, (0.0, 0.1, 0.0))
    api.bake(sc, root)
    api.bake(sc, root, mode="REMESH", resolution=32)
    bpy.context.view_layer.objects.active = root
    capfd.readouterr()
    assert bpy.ops.canor.remove_rig() == {"FINISHED"}
    assert "keyframes of its 1 animated empties" in capfd.readouterr().out  # the animator is told
    bpy.context.view_layer.update()
    assert [o.name for o in bpy.data.objects] == ["toy"]
    assert [m.name for m in obj.modifiers] == mods0 and len(obj.constraints) == 0
    assert np.array_equal(vertices(obj), v0) and np.array_equal(vertices(obj, evaluated=True), v0)
    assert np.array_equal(np.asarray(obj.matrix_world), m0)


def test_neural_remesh_bake_plays_an_alembic_cache(scene, checkpoint, tmp_path):
    sc, obj = scene
    root = api.rig_object(obj, checkpoint)
    move_blob(root, 1, (0.0, 0.0, 0.2))
    assert bpy.ops.canor.bake(mode="REMESH") == {"FINISHED"}
    assert len(list(tmp_path.glob("*.abc"))) == 1 and not list(tmp_path.glob(".*partial*"))
    remesh = next(c for c in root.children if c.canor.role == "REMESH")
    assert remesh.modifiers[0].type == "MESH_SEQUENCE_CACHE"
    counts = []
    for f in (1, 3):
        sc.frame_set(f)
        counts.append(len(remesh.evaluated_get(bpy.context.evaluated_depsgraph_get()).data.vertices))
    assert min(counts) > 100 and counts[0] != counts[1]


def test_a_remesh_bake_of_a_still_range_plays_and_a_later_bake_updates_it(scene, checkpoint, tmp_path):
    """Nothing keyframed: every frame decodes the same mesh, which Alembic stores as one sample
    (a static mesh on import); the remesh still plays the file, and baking motion later updates it."""
    sc, obj = scene
    root = api.rig_object(obj, checkpoint)
    api.bake(sc, root, mode="REMESH", resolution=32)
    remesh = next(c for c in root.children if c.canor.role == "REMESH")
    assert [m.type for m in remesh.modifiers] == ["MESH_SEQUENCE_CACHE"]
    assert sorted(o.name for o in bpy.data.objects if o.canor.role == "NONE") == ["toy"]  # no stray import

    def counts():
        out = []
        for f in (1, 3):
            sc.frame_set(f)
            out.append(len(remesh.evaluated_get(bpy.context.evaluated_depsgraph_get()).data.vertices))
        return out

    still = counts()
    assert still[0] == still[1] > 100
    move_blob(root, 1, (0.0, 0.0, 0.2))
    api.bake(sc, root, mode="REMESH", resolution=32)
    assert next(c for c in root.children if c.canor.role == "REMESH") == remesh
    moved = counts()
    assert moved[0] == still[0] and moved[1] != still[1]


def rigged_animal_sample(tmp_path):
    """The bundled animals sample in a fresh scene of frames 1-3, saved, rigged with its model."""
    import trimesh

    from canor_core import bundled_models

    if "animals" not in bundled_models():
        pytest.skip("needs the bundled animals model")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sample = trimesh.load(bundled_models()["animals"].with_suffix(".sample.ply"), process=False)
    sc = bpy.context.scene
    obj = api.new_mesh_object(sc.collection, "animal", sample.vertices, sample.faces)
    sc.frame_start, sc.frame_end = 1, 3
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    return sc, api.rig_object(obj, "animals")


def test_a_remesh_bake_meshes_every_frame_on_one_lattice(tmp_path):
    """The lattice is fitted to the whole bake (the largest of the frames' fitted cubes), not to
    each frame: one fitted to each frame alone re-cuts the parts that stay still whenever a moving
    part changes the shape's extent, and they shimmer in playback."""
    sc, root = rigged_animal_sample(tmp_path)
    blobs = api.blobs_of(root)
    far = max(blobs, key=lambda b: Vector(b.location).length)  # the part farthest out goes farther
    move_blob(root, blobs.index(far), tuple(0.5 * np.asarray(far.location)))
    rigger, rig = api.load_rig(root)
    poses = []
    for f in (1, 3):
        sc.frame_set(f)
        poses.append(api.read_pose(root, blobs, update=False))
    bounds = [rigger.mesh_bound(rig, pose, 64) for pose in poses]
    assert bounds[0] < bounds[1]  # the moved part reaches out of the rest pose's cube
    shared = [rigger.repose(rig, pose, resolution=64, bound=bounds[1], fit=False) for pose in poses]
    own = rigger.repose(rig, poses[0], resolution=64)  # frame 1 fitted alone
    assert len(own.vertices) != len(shared[0].vertices)
    steps = list(api.bake_steps(sc, root, 1, 3, "REMESH", 64))
    assert [s.phase for s in steps] == [api.FITTING] * 3 + [api.FRAMES] * 3
    remesh = next(c for c in root.children if c.canor.role == "REMESH")
    for f, expected in zip((1, 3), shared, strict=True):
        sc.frame_set(f)
        baked = remesh.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
        assert len(baked.vertices) == len(expected.vertices) and len(baked.polygons) == len(expected.faces)


def test_a_frame_that_decodes_nothing_leaves_the_remesh_lattice_fitted(tmp_path, capfd):
    """A frame whose blobs were all moved out of the shape's reach decodes no surface: it is
    baked as an empty frame, the other frames keep the lattice fitted to them (not the whole
    cube), the progress runs once from 0 to 1 over both passes, and the bake warns, naming the
    empty frame."""
    sc, root = rigged_animal_sample(tmp_path)
    for blob in api.blobs_of(root):  # frame 2: every blob far away; frames 1 and 3: at rest
        rest = Vector(blob.location)
        for frame, where in ((1, rest), (2, rest + Vector((1000.0, 0.0, 0.0))), (3, rest)):
            blob.location = where
            blob.keyframe_insert("location", frame=frame)
    rigger, rig = api.load_rig(root)
    sc.frame_set(1)
    rest_pose = api.read_pose(root, api.blobs_of(root), update=False)
    fitted = rigger.mesh_bound(rig, rest_pose, 64)
    assert 0.0 < fitted < rigger.cfg.half_extent
    expected = rigger.repose(rig, rest_pose, resolution=64, bound=fitted, fit=False)
    generator, steps = api.bake_steps(sc, root, 1, 3, "REMESH", 64), []
    with pytest.raises(StopIteration) as done:
        while True:
            steps.append(next(generator))
    assert len(done.value.value) == 1 and "decoded no surface in frame 2," in done.value.value[0]
    shares = [s.share for s in steps]
    assert shares == sorted(shares) and shares[-1] == 1.0 and len(set(shares)) == len(shares)
    remesh = next(c for c in root.children if c.canor.role == "REMESH")
    counts = {}
    for f in (1, 2, 3):
        sc.frame_set(f)
        counts[f] = len(remesh.evaluated_get(bpy.context.evaluated_depsgraph_get()).data.vertices)
    assert counts[2] == 0 and counts[1] == counts[3] == len(expected.vertices)
    warned = []
    api.bake(sc, root, 1, 3, "REMESH", 32, progress=lambda step: None, warn=warned.append)
    assert warned == done.value.value
    sc.canor.resolution = 32
    capfd.readouterr()
    assert bpy.ops.canor.bake(frame_start=1, frame_end=2, mode="REMESH") == {"FINISHED"}
    assert "decoded no surface in frame 2," in capfd.readouterr().out


def test_a_cancelled_bake_writes_nothing(scene, checkpoint, tmp_path):
    sc, obj = scene
    root = api.rig_object(obj, checkpoint)
    steps = api.bake_steps(sc, root, 1, 3)
    assert next(steps) == api.BakeStep(api.FRAMES, 1, 3, 1 / 3)
    steps.close()
    assert list(tmp_path.iterdir()) == [tmp_path / "shot.blend"] and len(obj.modifiers) == 0
    assert sc.frame_current == 1


def test_bad_selections_report_and_change_nothing(scene, checkpoint, tmp_path):
    sc, obj = scene
    names = lambda: sorted(o.name for o in bpy.data.objects)  # noqa: E731
    before = names()
    bpy.context.view_layer.objects.active = None
    with pytest.raises(RuntimeError, match="select a mesh object"):
        bpy.ops.canor.rig(model=checkpoint)
    empty = bpy.data.objects.new("empty mesh", bpy.data.meshes.new("empty"))
    sc.collection.objects.link(empty)
    bpy.context.view_layer.objects.active = empty
    with pytest.raises(RuntimeError, match="has no faces"):
        bpy.ops.canor.rig(model=checkpoint)
    bpy.context.view_layer.objects.active = obj
    with pytest.raises(RuntimeError, match="no such checkpoint file"):
        bpy.ops.canor.rig(model=str(tmp_path / "nope.safetensors"))
    with pytest.raises(RuntimeError, match="no bundled model named"):
        bpy.ops.canor.rig(model="unicorn")
    for no_model in (None, ""):  # from a script: one clear error, not an AttributeError
        with pytest.raises(api.RigError, match="model must be a bundled model's name"):
            api.rig_object(obj, no_model)
    sc.canor.model, sc.canor.checkpoint = "FILE", ""  # "Checkpoint file..." with none chosen
    with pytest.raises(RuntimeError, match="choose a checkpoint file"):
        bpy.ops.canor.rig()
    assert names() == sorted([*before, "empty mesh"]) and len(obj.constraints) == 0
    root = api.rig_object(obj, checkpoint)
    with pytest.raises(RuntimeError, match="already has a CANOR rig"):
        bpy.ops.canor.rig(model=checkpoint)
    bpy.data.objects.remove(api.blobs_of(root)[3])
    n = len(bpy.data.objects)
    with pytest.raises(RuntimeError, match="incomplete: blob empty 3"):
        bpy.ops.canor.bake()
    root.canor.rig_json = ""
    with pytest.raises(RuntimeError, match="lost its data"):
        bpy.ops.canor.reset_pose()
    assert len(bpy.data.objects) == n and not list(tmp_path.glob("*.pc2"))


def test_operator_and_python_api_give_the_same_result(scene, checkpoint, tmp_path):
    sc, obj = scene
    bpy.ops.canor.rig(model=checkpoint)
    a = api.rig_of(obj)
    move_blob(a, 2, (0.0, 0.0, 0.1))
    bpy.ops.canor.bake()
    by_operator = cache.read_pc2(next(tmp_path.glob(f"*{a.canor.rig_id}.pc2")))[0]
    poses = api.export_poses(sc, a, tmp_path / "poses.json")
    bpy.context.view_layer.objects.active = a
    bpy.ops.canor.remove_rig()
    b = api.rig_object(obj, checkpoint)
    assert json.loads(a_json := b.canor.rig_json)["blobs"] == json.loads(a_json)["blobs"]
    for frame, pose in api.read_poses(poses):
        api.set_pose(b, pose, frame)
    by_api = cache.read_pc2(api.bake(sc, b))[0]
    assert np.allclose(by_operator, by_api, atol=1e-5)


def test_preview_decodes_the_current_pose(scene, checkpoint):
    sc, obj = scene
    root = api.rig_object(obj, checkpoint)
    sc.canor.preview_resolution = 24
    shown = preview.update(sc, root)
    assert shown.parent == root and len(shown.data.polygons) > 10 and shown.hide_render
    preview.clear(root)
    assert all(c.canor.role != "PREVIEW" for c in root.children)


def exported_poses(sc, obj, checkpoint, path):
    """Rig ``obj``, move a blob at frame 2 and export frames 1-2 to ``path``. -> (root, path)"""
    root = api.rig_object(obj, checkpoint)
    move_blob(root, 2, (0.0, 0.1, 0.1), frame=2)
    sc.frame_end = 2
    return root, api.export_poses(sc, root, path)


def test_cli_command_reposes_a_mesh_file(checkpoint, tmp_path, scene, capsys):
    sc, obj = scene
    root, poses = exported_poses(sc, obj, checkpoint, tmp_path / "poses.json")
    toy_rest().export(tmp_path / "toy.ply")
    out = tmp_path / "out"
    args = ["--mesh", str(tmp_path / "toy.ply"), "--model", checkpoint, "--poses", str(poses),
            "--out", str(out), "--meshes", "obj"]
    assert canor_blender.cli.main(args) == 0
    assert (out / "toy_canor.blend").exists() and len(list(out.glob("*.pc2"))) == 1
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["toy_0001.obj", "toy_0002.obj"]
    frames = cache.read_pc2(next(out.glob("*.pc2")))[0]
    assert frames.shape[:2] == (2, len(toy_rest().vertices)) and not np.allclose(frames[0], frames[1])
    import trimesh

    for f, baked in zip((1, 2), frames, strict=True):  # every frame file: the mesh's vertices, in order
        written = trimesh.load(out / "frames" / f"toy_{f:04d}.obj", process=False).vertices
        assert np.allclose(written, baked[:, [0, 2, 1]] * (1.0, 1.0, -1.0), atol=1e-5)  # (written Y-up)
    # Its own output, already rigged, re-posed again: the rig is replaced in the command's copy
    # (it was refused: "already has a CANOR rig"), the input .blend is left as it was.
    before = (out / "toy_canor.blend").read_bytes()
    again = ["--mesh", str(out / "toy_canor.blend"), "--model", checkpoint, "--poses", str(poses),
             "--out", str(tmp_path / "again")]
    assert canor_blender.cli.main(again) == 0
    assert (tmp_path / "again" / "toy_canor_canor.blend").exists() and (out / "toy_canor.blend").read_bytes() == before
    assert np.allclose(cache.read_pc2(next((tmp_path / "again").glob("*.pc2")))[0], frames, atol=1e-5)
    # A mesh the rig made (its remesh), named with --object: one line naming the rig's mesh.
    root = next(o for o in bpy.data.objects if o.canor.role == "ROOT")
    made = api.new_mesh_object(bpy.context.scene.collection, "made", toy_rest().vertices, toy_rest().faces)
    made.canor.role, made.parent = "REMESH", root
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "made.blend"))
    assert canor_blender.cli.main(["--mesh", str(tmp_path / "made.blend"), "--object", "made", "--model", checkpoint,
                                   "--poses", str(poses), "--out", str(tmp_path / "made_out")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is made by the rig" in err[0] and "--object 'toy'" in err[0], err


def test_cli_reads_an_obj_as_blenders_importer_does_its_objects_joined(tmp_path):
    """The batch command reads an OBJ with Blender's importer (Y-up unless --up z), the
    objects of the file joined into one mesh named after it, or the one --object names."""
    from scipy.spatial import cKDTree

    from canor_blender import cli

    m = toy_rest()
    half = len(m.faces) // 2
    v = np.asarray(m.vertices)
    lines = [f"v {x:.6f} {z:.6f} {-y:.6f}" for x, y, z in v]  # written Y-up, as OBJ files are
    for name, faces in (("body", m.faces[:half]), ("tail", m.faces[half:])):
        lines += [f"o {name}"] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    (tmp_path / "two.obj").write_text("\n".join(lines) + "\n")
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.obj_import(filepath=str(tmp_path / "two.obj"))  # as File > Import leaves it ...
    active = bpy.context.view_layer.objects.active
    first = np.array([vert.co[:] for vert in active.data.vertices])
    for up, name in (("y", None), ("z", None), (None, "tail")):
        bpy.ops.wm.read_homefile(use_empty=True)
        obj = cli.load_mesh_object(tmp_path / "two.obj", name, up)
        meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
        bpy.context.view_layer.update()
        world = np.array([(obj.matrix_world @ vert.co)[:] for vert in obj.data.vertices])
        if name is None:
            assert meshes == [obj] and obj.name == "two" and len(obj.data.polygons) == len(m.faces)
            if up == "y":  # ... joined as Ctrl J joins it: into the active object, its vertices first
                joined = np.array([vert.co[:] for vert in obj.data.vertices])
                assert np.allclose(joined[:len(first)], first, atol=1e-6)
            # read Y-up it stands as the toy does; read Z-up it lies on its back (x, z, -y)
            expected = cKDTree(v if up == "y" else v[:, [0, 2, 1]] * [1, 1, -1])
            assert expected.query(world)[0].max() < 1e-5 and cKDTree(world).query(expected.data)[0].max() < 1e-5
        else:
            assert obj.name == "tail" and len(obj.data.polygons) == len(m.faces) - half and len(meshes) == 2
    (tmp_path / "words.obj").write_text("this is not a mesh\n")
    with pytest.raises(api.RigError, match="holds no triangle mesh"):
        cli.load_mesh_object(tmp_path / "words.obj", None)


def test_cli_reads_an_stl_welded_by_blenders_importer(tmp_path):
    """An STL stores a triangle soup (three corners per face): Blender's importer welds it into
    the connected mesh it was, read Z-up unless --up y; a file that is not an STL is one error.
    Formats trimesh reads (.off) hold one mesh: --object is refused for them."""
    from scipy.spatial import cKDTree

    from canor_blender import cli

    m = toy_rest()
    (tmp_path / "toy.stl").write_bytes(m.export(file_type="stl"))
    for up in (None, "y"):
        obj = cli.load_mesh_object(tmp_path / "toy.stl", None, up)
        bpy.context.view_layer.update()
        world = np.array([(obj.matrix_world @ vert.co)[:] for vert in obj.data.vertices])
        assert obj.name == "toy" and len(obj.data.polygons) == len(m.faces)
        assert len(world) == len(m.vertices)  # welded: one vertex per position, not 3 per face
        expected = np.asarray(m.vertices) if up is None else np.asarray(m.vertices)[:, [0, 2, 1]] * [1, -1, 1]
        assert cKDTree(expected).query(world)[0].max() < 1e-5
    (tmp_path / "empty.stl").write_bytes(b"")
    with pytest.raises(api.RigError, match="cannot read"):
        cli.load_mesh_object(tmp_path / "empty.stl", None)
    (tmp_path / "toy.off").write_text(m.export(file_type="off"))  # read by trimesh: one mesh
    assert len(cli.load_mesh_object(tmp_path / "toy.off").data.vertices) == len(m.vertices)
    with pytest.raises(api.RigError, match="--object is for"):
        cli.load_mesh_object(tmp_path / "toy.off", "Body")


def test_cli_obj_frames_keep_the_materials_and_a_users_mtl_is_not_replaced(tmp_path, scene):
    import trimesh

    from canor_blender import cli

    sc, obj = scene
    obj.data.materials.append(bpy.data.materials.new("skin"))
    made = []
    written = cli.write_frame_meshes(sc, obj, [1], tmp_path / "frames", "obj", made=made)
    assert [p.name for p in written] == ["toy_0001.obj"] and sorted(p.name for p in made) == ["toy_0001.mtl",
                                                                                          "toy_0001.obj"]
    assert "newmtl skin" in (tmp_path / "frames" / "toy_0001.mtl").read_text()
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.obj_import(filepath=str(written[0]))
    assert [s.material.name for s in bpy.context.view_layer.objects.active.material_slots] == ["skin"]
    # A mesh the animator locked and hid (to click the empties over it) is exported all the
    # same, and left locked, hidden and unselected, the frame as it was.
    bpy.ops.wm.read_homefile(use_empty=True)
    locked = api.new_mesh_object(bpy.context.scene.collection, "locked", toy_rest().vertices, toy_rest().faces)
    other = api.new_mesh_object(bpy.context.scene.collection, "other", toy_rest().vertices, toy_rest().faces)
    bpy.context.view_layer.objects.active = other
    other.select_set(True)
    locked.hide_select = True
    locked.hide_set(True)
    bpy.context.scene.frame_set(5)
    (path,) = cli.write_frame_meshes(bpy.context.scene, locked, [1], tmp_path / "locked", "ply")
    assert len(trimesh.load(path, process=False).vertices) == len(toy_rest().vertices)
    assert locked.hide_select and locked.hide_get() and not locked.select_get()
    assert bpy.context.view_layer.objects.active == other and other.select_get()
    assert bpy.context.scene.frame_current == 5
    (tmp_path / "frames" / "toy_0001.obj").unlink()  # the .mtl alone is a user's file too
    with pytest.raises(api.RigError, match="toy_0001.mtl exists"):
        cli._refuse_taken_frames("toy", [1], tmp_path / "frames", "obj")


def test_cli_glb_frames_come_back_upright_through_blenders_importer(checkpoint, tmp_path, scene):
    """glTF is Y-up: a .glb frame imported with Blender's own importer lies where the baked
    frame is (it lay on its back when written in Blender's Z-up object space), named as the object."""
    from scipy.spatial import cKDTree

    sc, obj = scene
    _, poses = exported_poses(sc, obj, checkpoint, tmp_path / "poses.json")
    toy_rest().export(tmp_path / "toy.ply")
    out = tmp_path / "out"
    assert canor_blender.cli.main(["--mesh", str(tmp_path / "toy.ply"), "--model", checkpoint, "--poses", str(poses),
                                   "--out", str(out), "--meshes", "glb"]) == 0
    baked = cache.read_pc2(next(out.glob("*.pc2")))[0][1]  # frame 2
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(out / "frames" / "toy_0002.glb"))
    (imported,) = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    co = np.array([(imported.matrix_world @ v.co)[:] for v in imported.data.vertices])
    assert imported.name == "toy" and len(co) >= len(np.unique(baked.round(6), axis=0))
    assert cKDTree(baked).query(co)[0].max() < 1e-5 and cKDTree(co).query(baked)[0].max() < 1e-5


@pytest.mark.parametrize("change, message", [
    ({"--poses": "missing.json"}, "poses file not found"),
    ({"--mesh": "missing.obj"}, "mesh file not found"),
    ({"--model": "unicorn"}, "no bundled model named"),
    ({"--mode": "sideways"}, "invalid choice"),
    ({}, "the pose has 8 blobs"),
    ({"--out": "poses.json"}, "is a file; give a folder"),
])
def test_cli_command_fails_with_one_line_on_bad_input(checkpoint, tmp_path, capsys, change, message):
    (tmp_path / "poses.json").write_text(json.dumps({"format": "canor-poses", "version": 1, "frames": [
        {"frame": 1, "pose": {"location": [[0, 0, 0]] * 8, "rotation": [[1, 0, 0, 0]] * 8}}]}))
    toy_rest().export(tmp_path / "toy.ply")
    opts = {"--mesh": str(tmp_path / "toy.ply"), "--model": checkpoint, "--poses": str(tmp_path / "poses.json"),
            "--out": str(tmp_path / "out")}
    opts.update({k: (str(tmp_path / v) if k in ("--poses", "--mesh", "--out") else v) for k, v in change.items()})
    assert canor_blender.cli.main([x for kv in opts.items() for x in kv]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("canor_repose: error:") and message in err[0]


def skin_with_a_bone(sc, obj, offset=(0.5, 0.0, 0.0)) -> bpy.types.Object:
    """Deform ``obj`` by an armature the way a skinned glTF import does (an Armature parent and
    modifier, every vertex on one bone), its bone posed ``offset`` away. -> the armature"""
    arm = bpy.data.objects.new("skeleton", bpy.data.armatures.new("skeleton"))
    sc.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    bone = arm.data.edit_bones.new("bone")
    bone.head, bone.tail = (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)
    bpy.ops.object.mode_set(mode="OBJECT")
    arm.pose.bones["bone"].location = offset
    group = obj.vertex_groups.new(name="bone")
    group.add(list(range(len(obj.data.vertices))), 1.0, "REPLACE")
    obj.modifiers.new("Armature", "ARMATURE").object = arm
    obj.parent, obj.parent_type = arm, "ARMATURE"
    bpy.context.view_layer.objects.active = obj
    return arm


def test_a_skinned_mesh_is_refused_by_rig_and_freed_of_its_armature_by_the_cli(checkpoint, tmp_path, scene,
                                                                                 capsys):
    sc, obj = scene
    root, poses = exported_poses(sc, obj, checkpoint, tmp_path / "poses.json")
    api.remove_rig(root)
    rest = vertices(obj)
    skin_with_a_bone(sc, obj)
    assert np.abs(vertices(obj, evaluated=True) - rest).max() > 0.4  # the bone moves the mesh
    n = len(bpy.data.objects)
    with pytest.raises(RuntimeError, match="deformed by its Armature modifier 'Armature' and armature parent "
                       "'skeleton'.*remove the Armature modifier .* and clear the armature parent"):
        bpy.ops.canor.rig(model=checkpoint)
    assert len(bpy.data.objects) == n and len(obj.constraints) == 0
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "skinned.blend"))
    out = tmp_path / "out"
    args = ["--mesh", str(tmp_path / "skinned.blend"), "--object", "toy", "--model", checkpoint,
            "--poses", str(poses), "--out", str(out), "--meshes", "ply"]
    capsys.readouterr()
    assert canor_blender.cli.main(args) == 0
    assert "toy: dropped its Armature modifier 'Armature' and armature parent 'skeleton'" in capsys.readouterr().out
    import trimesh

    first = trimesh.load(out / "frames" / "toy_0001.ply", process=False)  # the rest pose: the mesh as it is,
    assert np.abs(np.asarray(first.vertices) - (rest + (1.0, 2.0, 0.5))).max() < 1e-4  # where it stands (world)
    assert not [m for m in bpy.data.objects["toy"].modifiers if m.type == "ARMATURE"]


def test_poses_made_for_another_model_or_mesh_are_refused(checkpoint, tmp_path, scene, capsys):
    sc, obj = scene
    root, poses = exported_poses(sc, obj, checkpoint, tmp_path / "poses.json")
    other_model = json.loads(poses.read_text())
    other_model["model_id"] = "0123456789abcdef"  # what a poses file of another checkpoint records
    for item in other_model["frames"]:
        item["pose"]["location"] = (np.asarray(item["pose"]["location"]) + 0.2).tolist()
    (tmp_path / "other_model.json").write_text(json.dumps(other_model))
    bpy.context.view_layer.objects.active = root

    def placed():
        sc.frame_set(2)
        return np.array([b.matrix_basis for b in api.blobs_of(root)])
    before = placed()
    with pytest.raises(RuntimeError, match="another model"):
        bpy.ops.canor.import_poses(filepath=str(tmp_path / "other_model.json"))
    assert np.array_equal(placed(), before)
    n = len(api.blobs_of(root))
    one_less = json.loads(poses.read_text())["rest"][:-1]  # a poses file of a rig of one blob fewer
    for key, value, message in [("seed", 7, "seed 7"), ("rest", [[0.0, 0.0]], "not the rest centres"),
                                ("rest", {"x": 1}, "not the rest centres"), ("rest", "abc", "not the rest centres"),
                                ("rest", one_less, f"rest centres of {n - 1} blobs, rig '{root.name}' has {n}:")]:
        (tmp_path / "bad.json").write_text(json.dumps(json.loads(poses.read_text()) | {key: value}))
        with pytest.raises(RuntimeError, match=message):
            bpy.ops.canor.import_poses(filepath=str(tmp_path / "bad.json"))
    assert np.array_equal(placed(), before)
    assert bpy.ops.canor.import_poses(filepath=str(poses)) == {"FINISHED"}  # its own poses fit
    moved = toy_rest()
    moved.vertices += (0.3, 0.0, 0.0)  # the same shape elsewhere in its object space: another mesh
    moved.export(tmp_path / "moved.ply")
    toy_rest().export(tmp_path / "toy.ply")
    for mesh, poses_file, message in [("moved.ply", "poses.json", "another mesh"),
                                      ("toy.ply", "other_model.json", "another model")]:
        args = ["--mesh", str(tmp_path / mesh), "--model", checkpoint, "--poses", str(tmp_path / poses_file),
                "--out", str(tmp_path / "out")]
        assert canor_blender.cli.main(args) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0]
        assert not (tmp_path / "out").exists()


def test_live_preview_decodes_in_a_worker_and_shows_on_the_main_thread(scene, checkpoint):
    import time

    sc, obj = scene
    root = api.rig_object(obj, checkpoint)
    sc.canor.preview_resolution = 24
    preview._schedule(root)  # what the depsgraph / frame handlers do (timers never fire headless)
    preview._state["due"] = time.monotonic()  # skip the debounce delay
    deadline = time.monotonic() + 60
    while preview._tick() is not None and time.monotonic() < deadline:
        time.sleep(0.02)  # the timer's next call
    shown = next(c for c in root.children if c.canor.role == "PREVIEW")
    assert len(shown.data.polygons) > 10 and preview._state["job"] is None
    preview.detach()
    preview.attach()


def test_zero_and_mirrored_scale_keyframes_bake_finite_meshes(scene, checkpoint, tmp_path):
    sc, obj = scene
    root = api.rig_object(obj, checkpoint)
    zero, mirror = api.blobs_of(root)[:2]
    for blob, value in ((zero, (0.0, 0.0, 0.0)), (mirror, (-1.0, 1.0, 1.0))):
        rest = tuple(blob.scale)
        blob.keyframe_insert("scale", frame=1)
        blob.scale = tuple(r * v for r, v in zip(rest, value, strict=True))
        blob.keyframe_insert("scale", frame=3)
    path = api.bake(sc, root, mode="KEEP")
    frames = cache.read_pc2(path)[0]
    assert frames.shape[0] == 3 and np.isfinite(frames).all()
    assert not np.allclose(frames[0], frames[2])  # the zeroed part did shrink


def test_a_nan_scale_stops_the_bake_naming_frame_and_empty_and_keeps_the_old_cache(scene, checkpoint, tmp_path):
    import time

    sc, obj = scene
    root = api.rig_object(obj, checkpoint)
    path = api.bake(sc, root, mode="KEEP")
    before = path.read_bytes()
    blob = api.blobs_of(root)[2]
    blob.keyframe_insert("scale", frame=1)
    blob.scale = (float("nan"), 1.0, 1.0)  # what a broken driver gives
    blob.keyframe_insert("scale", frame=3)
    with pytest.raises(api.RigError) as info:
        api.bake(sc, root, mode="KEEP")
    message = str(info.value)
    assert "\n" not in message and "frame 2:" in message and blob.name in message  # NaN from frame 2 on
    assert path.read_bytes() == before and len(list(tmp_path.glob("*.pc2"))) == 1
    # The live preview says why in the status bar and keeps running.
    sc.frame_set(3)
    preview._schedule(root)
    preview._state["due"] = time.monotonic()
    assert preview._tick() is None and blob.name in preview._state["message"]
    sc.frame_set(1)
    preview._schedule(root)
    preview._state["due"] = time.monotonic()
    deadline = time.monotonic() + 60
    while preview._tick() is not None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert preview._state["message"] is None and any(c.canor.role == "PREVIEW" for c in root.children)


def test_a_mirror_reads_as_the_unmirrored_empty_and_a_zero_axis_keeps_its_rotation(scene, checkpoint):
    from mathutils import Quaternion

    sc, obj = scene
    root = api.rig_object(obj, checkpoint)
    blob = api.blobs_of(root)[1]
    rest = api.read_pose(root)
    blob.scale = (-blob.scale[0], blob.scale[1], blob.scale[2])  # Blender's usual mirror
    mirrored = api.read_pose(root)
    assert np.allclose(mirrored.location, rest.location, atol=1e-6)
    assert np.allclose(np.abs((mirrored.rotation * rest.rotation).sum(1)), 1.0, atol=1e-6)  # same rotation
    assert np.allclose(mirrored.effective_scale(), rest.effective_scale(), atol=1e-6)
    turn = Quaternion((0.0, 0.0, 1.0), 0.5)
    blob.rotation_mode = "QUATERNION"
    blob.rotation_quaternion = turn @ blob.matrix_basis.to_quaternion()
    expected = api.read_pose(root).rotation[1]
    blob.scale = (0.0, blob.scale[1], blob.scale[2])  # a slip of the S key on one axis
    zeroed = api.read_pose(root)
    assert abs(abs(np.dot(zeroed.rotation[1], expected)) - 1.0) < 1e-6
    assert zeroed.effective_scale()[1, 0] == pytest.approx(0.05)


def test_undo_after_rig_and_after_bake_leaves_a_consistent_scene(scene, checkpoint, tmp_path):
    """bpy in background mode keeps no undo stack (``ed.undo``'s poll fails without a window),
    so the test does what Blender's global undo does: it restores the file's data as it was
    before the operator (``revert_mainfile`` of the state saved just before it). Everything an
    operator changes lives in that data, so what comes back must be whole and work again."""
    sc, obj = scene
    assert bpy.ops.canor.rig(model=checkpoint) == {"FINISHED"}
    bpy.ops.wm.revert_mainfile()  # undo Rig
    assert [o.name for o in bpy.data.objects] == ["toy"]
    obj = bpy.data.objects["toy"]
    assert len(obj.constraints) == 0 and api.rig_of(obj) is None
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.canor.rig(model=checkpoint) == {"FINISHED"}  # and again
    root = api.rig_of(obj)
    move_blob(root, 2, (0.0, 0.0, 0.1))
    bpy.ops.wm.save_mainfile()
    assert bpy.ops.canor.bake() == {"FINISHED"}
    (pc2,) = tmp_path.glob("*.pc2")
    bpy.ops.wm.revert_mainfile()  # undo Bake: the modifier goes, the file stays (nothing points at it)
    obj = bpy.data.objects["toy"]
    root = api.rig_of(obj)
    assert api.CACHE_MODIFIER not in obj.modifiers and len(api.blobs_of(root)) == len(root.children)
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.canor.bake() == {"FINISHED"}  # bakes again onto the same file
    assert list(tmp_path.glob("*.pc2")) == [pc2]
    mod = obj.modifiers[api.CACHE_MODIFIER]
    assert Path(bpy.path.abspath(mod.filepath)) == pc2
    sc = bpy.context.scene
    sc.frame_set(3)
    assert np.allclose(vertices(obj, evaluated=True), cache.read_pc2(pc2)[0][2], atol=1e-5)


def test_auto_rigs_each_bundled_sample_with_its_own_model(tmp_path):
    """Model "Auto": each bundled model's sample mesh (a category it trained on) is rigged by
    that model, chosen by rest fit, and every score is kept for the panel."""
    import trimesh

    from canor_core import bundled_models

    names = list(bundled_models())
    if len(names) < 2:
        pytest.skip("needs two bundled models")
    for name in names:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        m = trimesh.load(bundled_models()[name].with_suffix(".sample.ply"), process=False)
        obj = api.new_mesh_object(bpy.context.scene.collection, name, m.vertices, m.faces)
        bpy.context.view_layer.objects.active = obj
        bpy.context.scene.canor.model = "AUTO"
        assert bpy.ops.canor.rig() == {"FINISHED"}
        root = api.rig_of(obj)
        scores = json.loads(root["canor_model_scores"])
        assert root.canor.model == name == scores[0][0], scores
        assert sorted(n for n, _ in scores) == sorted(names) and all(0 <= s <= 1 for _, s in scores)


def test_rig_warns_when_the_model_does_not_reproduce_the_mesh(capfd, tmp_path):
    """A flat plane has no inside: Rig still builds the rig, but warns with its fit, which it
    keeps on the root, and so does the batch command; the bundled animal sample, a solid mesh,
    rigs without a warning."""
    import trimesh

    from canor_blender import models
    from canor_core import bundled_models

    if "animals" not in bundled_models():
        pytest.skip("needs the bundled animals model")
    sample = trimesh.load(bundled_models()["animals"].with_suffix(".sample.ply"), process=False)
    grid = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]]).subdivide_loop(4)
    for name, mesh, poor in (("plane", grid, True), ("animal", sample, False)):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        obj = api.new_mesh_object(bpy.context.scene.collection, name, mesh.vertices, mesh.faces)
        bpy.context.view_layer.objects.active = obj
        capfd.readouterr()
        assert bpy.ops.canor.rig(model="animals") == {"FINISHED"}
        out = capfd.readouterr().out
        fit = api.rig_of(obj)["canor_fit"]
        assert (fit < models.POOR_FIT) == poor, fit
        assert ("does not reproduce this mesh" in out) == poor, out
        assert f"fit {fit:.2f} of 1" in out if poor else f"rigged '{name}'" in out
        if poor:  # the batch command says it too, and still re-poses the plane
            sc = bpy.context.scene
            sc.frame_start = 1
            api.remove_rig(api.rig_of(obj))
            _, poses = exported_poses(sc, obj, "animals", tmp_path / "plane_poses.json")
            mesh.export(tmp_path / "plane.ply")
            capfd.readouterr()
            args = ["--mesh", str(tmp_path / "plane.ply"), "--model", "animals", "--poses", str(poses),
                    "--out", str(tmp_path / "out")]
            assert canor_blender.cli.main(args) == 0
            assert "plane: warning: the model does not reproduce this mesh" in capfd.readouterr().out
