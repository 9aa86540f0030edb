from pathlib import Path

import numpy as np
import pytest
import trimesh

from training.data import SampleSpec, load_mesh_category, split_mesh_sequences
from training.geometry import winding_inside
from training.mesh_io import MeshSequence, SequenceError, iter_category, read_anime, read_frame_folder, write_anime

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "quaternius"


def sphere_frames(n=3):
    base = trimesh.creation.icosphere(2, radius=0.3)
    verts = np.stack([base.vertices * [1 + 0.2 * t, 1, 1] for t in range(n)]).astype(np.float32)
    return verts, np.asarray(base.faces)


def test_anime_round_trip(tmp_path):
    verts, faces = sphere_frames()
    write_anime(tmp_path / "blob.anime", verts, faces)
    seq = read_anime(tmp_path / "blob.anime")
    assert seq.n_frames == 3 and np.allclose(seq.vertices, verts, atol=1e-6) and np.array_equal(seq.faces, faces)
    (tmp_path / "cut.anime").write_bytes((tmp_path / "blob.anime").read_bytes()[:-10])
    with pytest.raises(SequenceError, match="cut.anime"):
        read_anime(tmp_path / "cut.anime")


def test_frame_folder_and_category_skip_bad_items(tmp_path):
    verts, faces = sphere_frames()
    good = tmp_path / "cat" / "squash"
    good.mkdir(parents=True)
    for t in range(3):
        trimesh.Trimesh(verts[t], faces).export(good / f"frame_{t:03d}.obj")
    bad = tmp_path / "cat" / "broken"
    bad.mkdir()
    trimesh.Trimesh(verts[0], faces).export(bad / "a.obj")
    trimesh.creation.box().export(bad / "b.obj")  # another vertex count
    (tmp_path / "cat" / "junk.anime").write_bytes(b"xx")
    seq = read_frame_folder(good)
    assert seq.n_frames == 3 and seq.identity == "squash"
    messages = []
    seqs = list(iter_category(tmp_path / "cat", log=messages.append))
    assert [s.name for s in seqs] == ["squash"]
    assert any("b.obj" in m for m in messages) and any("junk.anime" in m for m in messages)


def test_nan_and_empty_sequences_are_rejected():
    with pytest.raises(SequenceError, match="NaN"):
        MeshSequence("x", "x", np.full((1, 4, 3), np.nan, np.float32), np.array([[0, 1, 2]])).validate()
    with pytest.raises(SequenceError, match="faces"):
        MeshSequence("x", "x", np.zeros((1, 4, 3), np.float32), np.zeros((0, 3), np.int64)).validate()


def test_winding_numbers_match_containment_and_survive_a_hole():
    sphere = trimesh.creation.icosphere(3, radius=0.5)
    pts = np.random.default_rng(0).uniform(-0.7, 0.7, (5000, 3))
    truth = np.linalg.norm(pts, axis=1) < 0.5
    off_surface = np.abs(np.linalg.norm(pts, axis=1) - 0.5) > 0.02
    assert (winding_inside(sphere, pts) == truth)[off_surface].all()
    holed = trimesh.Trimesh(sphere.vertices, sphere.faces[10:])  # ten faces missing: not watertight
    assert not holed.is_watertight
    assert (winding_inside(holed, pts) == truth)[off_surface].mean() > 0.99


def test_splits_hold_out_identities_and_longest_clips():
    def seq(name, n):
        return MeshSequence(name, name.split("/")[0], np.zeros((n, 4, 3), np.float32), np.array([[0, 1, 2]]))
    seqs = [seq("A/walk", 10), seq("A/run", 30), seq("A/idle", 20), seq("A/jump", 5), seq("B/walk", 7), seq("B/x", 3)]
    s = split_mesh_sequences(seqs, ["B"])
    assert [x.name for x in s["test"]] == ["A/run", "B/walk", "B/x"] and s["spare"] == []
    assert [x.name for x in s["val"]] == ["A/idle"] and [x.name for x in s["train"]] == ["A/walk", "A/jump"]
    with pytest.raises(ValueError, match="not in the data"):
        split_mesh_sequences(seqs, ["C"])
    # The paper's protocol: only unseen identities tested, their longest clips.
    s = split_mesh_sequences(seqs, ["B"], test_clips=1, seen_test=False)
    assert [x.name for x in s["test"]] == ["B/walk"]  # B/x is trained and tested on nowhere: spare
    assert [x.name for x in s["spare"]] == ["B/x"]
    assert [x.name for x in s["val"]] == ["A/run"] and [x.name for x in s["train"]] == ["A/idle", "A/walk", "A/jump"]
    with pytest.raises(ValueError, match="test identities"):
        split_mesh_sequences(seqs, [], seen_test=False)
    for bad in ({"test_clips": 0}, {"test_clips": -1}, {"test_clips": 1.5}, {"seen_test": "no"}):
        with pytest.raises(ValueError, match="test_clips|test_seen_clips"):
            split_mesh_sequences(seqs, ["B"], **bad)
    # Every identity's longest clip is one motion (a clip set on one rig): "longest" keeps that
    # motion out of training whole, "spread" lets the identities take turns over the motions.
    same = [seq(f"{who}/{what}", n) for who in "CDEF" for what, n in (("death", 40), ("idle", 20), ("walk", 10))]
    s = split_mesh_sequences(same, ["F"], seen_test=False)
    assert [x.name for x in s["val"]] == ["C/death", "D/death", "E/death"]
    assert not any("death" in x.name for x in s["train"])
    s = split_mesh_sequences(same, ["F"], seen_test=False, val_clips="spread")
    assert [x.name for x in s["val"]] == ["C/death", "D/idle", "E/walk"]
    assert [x.name for x in s["train"]] == ["C/idle", "C/walk", "D/death", "D/walk", "E/death", "E/idle"]
    assert [x.name for x in s["test"]] == ["F/death", "F/idle", "F/walk"]
    # An identity that lacks the motion whose turn it is validates the one validated least.
    gaps = [seq("C/death", 40), seq("C/idle", 20), seq("D/death", 40), seq("D/walk", 10), seq("F/death", 9)]
    s = split_mesh_sequences(gaps, ["F"], seen_test=False, val_clips="spread")
    assert [x.name for x in s["val"]] == ["C/death", "D/walk"] and "D/death" in [x.name for x in s["train"]]
    with pytest.raises(ValueError, match="val_clips"):
        split_mesh_sequences(same, ["F"], val_clips="random")
    only_b = [x for x in seqs if x.identity == "B"]  # what evaluation reads: the held-out files only
    assert [x.name for x in split_mesh_sequences(only_b, ["B"], 1, False, need_train=False)["test"]] == ["B/walk"]
    with pytest.raises(ValueError, match="no sequences left to train"):
        split_mesh_sequences(only_b, ["B"], 1, False)


def test_surface_tracks_follow_the_same_points_through_the_frames():
    """A mesh that turns and moves as a whole carries its tracks with it: every frame's tracks
    are the first frame's, turned and moved, and they lie on that frame's surface. A pair's
    source and target tracks are the same points in two frames (training.data.PairSampler)."""
    from canor_core.inference import Normalization
    from training.data import PairSampler, mesh_sequence_samples, surface_tracks

    base = trimesh.creation.box((0.4, 0.2, 0.1))
    turn = trimesh.transformations.rotation_matrix(0.7, [0, 0, 1])[:3, :3]
    verts = np.stack([base.vertices, base.vertices @ turn.T + [0.1, 0.0, 0.05]]).astype(np.float32)
    seq = MeshSequence("box/turn", "box", verts, np.asarray(base.faces))
    norm = Normalization.of_points(verts[0].astype(np.float64))
    tracks = surface_tracks(seq, norm, 300)  # (2, 300, 3)
    assert tracks.shape == (2, 300, 3)
    p0, p1 = norm.to_object(tracks[0]), norm.to_object(tracks[1])
    assert np.allclose(p1, p0 @ turn.T + [0.1, 0.0, 0.05], atol=1e-5)
    in_box = (p1 - [0.1, 0.0, 0.05]) @ turn  # back in the box's own frame: on one of its faces
    assert np.allclose(np.abs(in_box / [0.2, 0.1, 0.05]).max(1), 1.0, atol=1e-5)
    assert np.array_equal(surface_tracks(seq, norm, 300), tracks)  # seeded

    samples = mesh_sequence_samples(seq, SampleSpec(n_surface=512, n_uniform=512, n_near=512))
    samples.tracks = tracks
    batch = PairSampler([samples], n_points=128, n_queries=128, tracks=64).batch(6, alpha_ns=0.5)
    src = norm.to_object(batch["track_source"].double().numpy().reshape(-1, 3)).reshape(6, 64, 3)
    tgt = norm.to_object(batch["track_target"].double().numpy().reshape(-1, 3)).reshape(6, 64, 3)
    for a, b in zip(src, tgt, strict=True):  # the same points, in the same frame or carried to the other
        assert min(np.abs(b - a).max(), np.abs(b - (a @ turn.T + [0.1, 0.0, 0.05])).max(),
                   np.abs(a - (b @ turn.T + [0.1, 0.0, 0.05])).max()) < 1e-5
    samples.tracks = None
    with pytest.raises(ValueError, match="surface tracks"):
        PairSampler([samples], n_points=128, n_queries=128, tracks=64)


@pytest.mark.skipif(not (DATA / "animals" / "Fox.glb").exists(), reason="shared data not present")
def test_animated_glb_clips_through_blender(tmp_path):
    cat = tmp_path / "animals"
    cat.mkdir()
    (cat / "Fox.glb").symlink_to(DATA / "animals" / "Fox.glb")
    data, meshes = load_mesh_category(cat, frame_step=8, max_frames=3, cache_dir=tmp_path / "cache",
                                      spec=SampleSpec(n_surface=256, n_uniform=256, n_near=256), log=lambda m: None)
    names = [s.name for split in meshes.values() for s in split]
    assert "Fox/Walk" in names and len(names) == 12  # one sequence per clip, nothing else
    walk = next(s for split in meshes.values() for s in split if s.name == "Fox/Walk")
    assert walk.vertices.shape[1] == 3752  # the Fox mesh without the bone-display Icosphere
    assert np.abs(walk.vertices[1] - walk.vertices[0]).max() > 1e-3  # clips are evaluated per frame
    # The skin's dominant bones, for blob sanity: every vertex weighted, legs told apart.
    assert walk.labels.shape == (3752,) and (walk.labels >= 0).all()
    used = {walk.label_names[i] for i in np.unique(walk.labels)}
    assert len(used) >= 12 and {"Head", "BackLeg.L", "BackLeg.R"} <= used, used
    pools = data.splits["train"][0]
    assert 0 < pools.near_occ.mean() < 1 and pools.grid_occ.max() > 0.3
    # Preprocessed in two processes: the same pools, in the same order, and cached as well.
    two, _ = load_mesh_category(cat, frame_step=8, max_frames=3, cache_dir=tmp_path / "cache2", workers=2,
                                spec=SampleSpec(n_surface=256, n_uniform=256, n_near=256), log=lambda m: None)
    for split, seqs in data.splits.items():
        assert [s.name for s in two.splits[split]] == [s.name for s in seqs]
        for a, b in zip(seqs, two.splits[split], strict=True):
            assert np.array_equal(a.near, b.near) and np.array_equal(a.near_occ, b.near_occ)
    assert len(list((tmp_path / "cache2").rglob("*.npz"))) == len(names)


def test_animated_blend_file_gives_one_sequence_per_action(tmp_path):
    bpy = pytest.importorskip("bpy")
    from training.mesh_io import read_animated_file

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_cube_add(size=1.0)
    cube = bpy.context.active_object
    actions = []
    for name, axis in (("Up", 2), ("Side", 0)):
        cube.animation_data_clear()
        cube.location = (0, 0, 0)
        cube.keyframe_insert("location", frame=1)
        cube.location[axis] = 1.0
        cube.keyframe_insert("location", frame=5)
        cube.animation_data.action.name = name
        actions.append(cube.animation_data.action)
        cube.animation_data.action.use_fake_user = True
    path = tmp_path / "cube.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    seqs = {s.name: s for s in read_animated_file(path)}
    assert set(seqs) == {"cube/Up", "cube/Side"}
    up, side = seqs["cube/Up"], seqs["cube/Side"]
    assert up.n_frames == 5 and up.vertices.shape[1] == 8 and len(up.faces) == 12
    assert np.allclose(up.vertices[-1] - up.vertices[0], [0, 0, 1], atol=1e-5)  # clips do not blend
    assert np.allclose(side.vertices[-1] - side.vertices[0], [1, 0, 0], atol=1e-5)


@pytest.mark.skipif(not (DATA / "animals" / "Fox.glb").exists(), reason="shared data not present")
def test_census_tells_a_whole_body_from_a_file_missing_a_part():
    from training.census import census

    row = census(DATA / "animals" / "Fox.glb", ["Head", "BackLeg.L", "BackLeg.R"])
    assert row["whole"] and row["clips"] == 12 and row["vertices"] == 3752 and min(row["parts"].values()) > 20
    assert not census(DATA / "animals" / "Fox.glb", ["Head", "Wing.L"])["whole"]
