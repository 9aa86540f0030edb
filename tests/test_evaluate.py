import json

import numpy as np
import pytest
import torch
import trimesh

from canor_core import Blobs, Rigger
from canor_core.deform import blob_skinning
from canor_core.inference import Normalization
from training.evaluate import (
    evaluate,
    evaluate_sequence,
    keep_beats_baselines,
    keep_below_skinning,
    keep_paragraph,
    markdown_table,
    procedural_test_sequences,
)


def blobs(x, r=None):
    K = len(x)
    return Blobs(x=torch.tensor([x], dtype=torch.float32),
                 r=torch.tensor([r or [[1.0, 0, 0, 0]] * K], dtype=torch.float32),
                 s=torch.full((1, K, 1), 0.2), o=torch.ones(1, K), f=torch.zeros(1, K, 2))


def test_blob_skinning_follows_rigid_blob_motions():
    verts = np.random.default_rng(0).uniform(-0.5, 0.5, (200, 3))
    rest = blobs([[-0.3, 0, 0], [0.3, 0, 0]])
    assert np.allclose(blob_skinning(verts, rest, rest), verts, atol=1e-6)
    moved = blobs([[-0.2, 0, 0], [0.4, 0, 0]])  # both blobs shift by +0.1 x
    assert np.allclose(blob_skinning(verts, rest, moved), verts + [0.1, 0, 0], atol=1e-6)
    # Rotating both blobs 90° about z about their own centers moves a point at a center nowhere.
    q = [0.7071068, 0, 0, 0.7071068]
    turned = blobs([[-0.3, 0, 0], [0.3, 0, 0]], [q, q])
    out = blob_skinning(np.array([[-0.3, 0.0, 0.0], [-0.3, 0.1, 0.0]]), rest, turned)
    assert np.allclose(out[0], [-0.3, 0, 0], atol=1e-3)
    assert np.allclose(out[1], [-0.4, 0, 0], atol=2e-2)  # dominated by the left blob: turned about it


def test_evaluation_protocol_runs_and_reports_every_method(model):
    sequences = procedural_test_sequences("laptop", 5, sequences_per_identity=1, max_frames=3, mesh_res=64)
    assert len(sequences) == 1 and len(sequences[0].frames) == 3
    result = evaluate(Rigger(model), sequences, max_targets=2, resolution=32, log=lambda *a: None)
    row = result["sequences"][sequences[0].name]
    for method in ("canor", "source_unchanged", "blob_skinning", "keep_my_mesh"):
        assert row[method]["targets"] == 2
        assert 0 <= row[method]["iou"] <= 1 and row[method]["cd_l1"] >= row[method]["cd_l2"] >= 0
    # The laptop's lid moves: the unchanged source is a real but imperfect guess.
    assert 0.2 < row["source_unchanged"]["iou"] < 0.999
    table = markdown_table(result)
    assert table.count("\n") == 4 and "**mean**" in table and "keep my mesh IoU" in table
    assert 0 <= row["keep_my_mesh"]["folds"] < 0.01 and result["mean"]["keep_my_mesh"]["folds"] >= 0
    json.dumps(result)


def test_a_bake_that_moves_nothing_scores_exactly_what_blob_skinning_scores(model):
    # The two deformations share the source's faces: scored on one draw of surface samples, their
    # difference is what the bake moved, not sampling noise (which alone put 1e-5 of CD-L1
    # between identical meshes and counted the bake "worse than skinning" on such clips).
    seq = procedural_test_sequences("laptop", 5, sequences_per_identity=1, max_frames=3, mesh_res=64)[0]
    methods = ("blob_skinning", "keep_my_mesh")
    skin_only = evaluate_sequence(Rigger(model), seq, 2, 32, methods=methods, tracker_options={"iterations": 0})
    for key in ("iou", "cd_l1", "cd_l2"):  # equal up to float32 round trips through object space
        assert np.isclose(skin_only["keep_my_mesh"][key], skin_only["blob_skinning"][key], rtol=1e-5, atol=0), key
    tracked = evaluate_sequence(Rigger(model), seq, 2, 32, methods=methods)
    assert tracked["blob_skinning"] == skin_only["blob_skinning"]
    assert tracked["keep_my_mesh"]["cd_l1"] != skin_only["keep_my_mesh"]["cd_l1"]  # the tracker moved it
    # Another draw of the metric (``metric_seed``), the rig and the poses unchanged: new numbers,
    # and still one draw for both, so the bake that moves nothing still ties.
    redrawn = evaluate_sequence(Rigger(model), seq, 2, 32, methods=methods, tracker_options={"iterations": 0},
                                metric_seed=7)
    assert redrawn["blob_skinning"]["cd_l1"] != skin_only["blob_skinning"]["cd_l1"]
    for key in ("iou", "cd_l1", "cd_l2"):
        assert np.isclose(redrawn["keep_my_mesh"][key], redrawn["blob_skinning"][key], rtol=1e-5, atol=0), key


def test_iou_points_are_drawn_per_target_in_a_tight_box_holding_every_shape_whatever_is_measured(model, monkeypatch):
    """DESIGN.md: IoU at points uniform in the padded union of the shapes' boxes (the cube's
    expectation, far less noise), the same points for every method and whichever are measured."""
    import training.evaluate as ev
    from training.metrics import BOX_PAD, union_box_points

    drawn = []

    def spy(*sets, **kw):
        drawn.append((sets, union_box_points(*sets, **kw)))
        return drawn[-1][1]
    monkeypatch.setattr(ev, "union_box_points", spy)
    seq = procedural_test_sequences("laptop", 5, sequences_per_identity=1, max_frames=3, mesh_res=64)[0]
    rigger = Rigger(model)
    evaluate_sequence(rigger, seq, 2, 32)
    every = list(drawn)
    drawn.clear()
    evaluate_sequence(rigger, seq, 2, 32, methods=("blob_skinning",))
    assert len(every) == 2 and all(np.array_equal(a[1], b[1]) for a, b in zip(every, drawn, strict=True))
    assert not np.array_equal(every[0][1], every[1][1])  # one draw per target
    norm = Normalization.of_points(np.asarray(seq.frames[0].mesh.vertices))
    for t, (sets, points) in zip((1, 2), every, strict=True):
        lo, hi = points.min(0), points.max(0)
        target = norm.to_normalized(seq.frames[t].mesh.vertices)
        for shape in [s for s in (target, norm.to_normalized(seq.frames[0].mesh.vertices), *sets) if len(s)]:
            assert (shape.min(0) >= lo - 1e-3).all() and (shape.max(0) <= hi + 1e-3).all()
        assert np.prod(hi - lo) < 0.5 * 8.0  # far tighter than the [-1, 1]^3 cube
    # Keep my mesh, not in the box's sets, stays within the pad of the skinned mesh it starts from.
    source = seq.frames[0].mesh
    rig = rigger.rig(source)
    track = rigger.tracker(rig, source.vertices, source.faces)
    pose = rigger.pose_of(seq.frames[2].mesh, rig)
    skinned = blob_skinning(norm.to_normalized(source.vertices), rig.blobs, rigger.posed_blobs(rig, pose).to("cpu"))
    assert np.linalg.norm(norm.to_normalized(track(pose)) - skinned, axis=1).max() < BOX_PAD
    # ... and tracker options that move it farther are refused, not scored on part of the mesh.
    with pytest.raises(ValueError, match="left .* IoU box"):
        evaluate_sequence(rigger, seq, 2, 32, methods=("keep_my_mesh",),
                          tracker_options={"max_step": 0.5, "iterations": 4, "rest_tolerance": None,
                                           "motion_scale": 0.0, "strain_tolerance": None})


def test_skin_parts_name_the_dominant_bone_of_the_nearest_weighted_vertex():
    from training.evaluate import EvalFrame, SkinParts

    box = trimesh.creation.box((2.0, 1.0, 1.0))
    labels = np.where(box.vertices[:, 0] > 0, 1, 0)
    labels[0] = -1  # a vertex no bone weighs is never the answer
    frame = EvalFrame(box, lambda p: np.zeros(len(p), bool), skin=SkinParts(["left", "right"], labels))
    points = np.array([[0.9, 0.4, 0.4], [-0.9, -0.4, 0.4], box.vertices[0] * 0.99])
    assert frame.part_names == ["left", "right"]
    assert frame.part_of(points).tolist() == [1, 0, 0]
    with pytest.raises(ValueError, match="no ground-truth parts"):
        EvalFrame(box, frame.inside).part_of(points)


def test_a_runs_validation_split_is_built_like_its_test_split_from_other_identities():
    """run_test_sequences(split="val") gives the validation identities' sequences (to choose an
    inference setting by), built as the test split is; "spare" every sequence of the identities
    past the run's, which no split of the run holds; nothing else is a split."""
    from training.evaluate import run_test_sequences
    from training.procedural import SPARE_IDENTITIES, spare_identities, split_identities

    tc = {"category": "laptop", "n_identities": 5, "sequences_per_identity": 1, "max_frames": 2}
    test, val = (run_test_sequences(tc, split=s) for s in ("test", "val"))
    assert [s.name for s in test] == ["laptop/id004/seq0"] and [s.name for s in val] == ["laptop/id003/seq0"]
    assert len(val[0].frames) == 2 and val[0].frames[0].parts is not None
    spare = run_test_sequences({**tc, "sequences_per_identity": 2}, split="spare", limit=3)
    assert [s.name for s in spare] == ["laptop/id005/seq0", "laptop/id005/seq1", "laptop/id006/seq0"]
    assert len(spare[0].frames) == 2 and spare[0].frames[0].parts is not None
    everyone = {i for ids in split_identities(5).values() for i in ids}
    assert len(spare_identities(5)) == SPARE_IDENTITIES and everyone.isdisjoint(spare_identities(5))
    with pytest.raises(ValueError, match="split"):
        run_test_sequences(tc, split="train")


def test_a_runs_spare_split_is_the_held_out_identities_clips_that_nothing_scores(monkeypatch):
    """split="spare": the held-out identities' clips beyond test_clips (unseen identities that
    neither training nor the card uses, to choose an inference setting by), read from their
    files only; a procedural run's are identities past its own (above)."""
    import training.mesh_io
    from training.evaluate import run_test_sequences
    from training.mesh_io import MeshSequence

    box = trimesh.creation.box()
    frames = np.stack([box.vertices] * 2).astype(np.float32)
    clips = {"A": {"walk": 9, "run": 8}, "B": {"walk": 7, "x": 3, "y": 5}}
    read = []

    def fake_category(folder, frame_step=1, max_frames=None, log=print, identities=None):
        read.append(identities)
        for who, motions in clips.items():
            if identities is None or who in identities:
                for what, n in motions.items():
                    yield MeshSequence(f"{who}/{what}", who, np.repeat(frames[:1], n, 0), np.asarray(box.faces))

    monkeypatch.setattr(training.mesh_io, "iter_category", fake_category)
    tc = {"data_dir": "anywhere", "test_identities": ["B"], "test_clips": 1, "test_seen_clips": False}
    assert [s.name for s in run_test_sequences(tc, split="test")] == ["B/walk"]
    spare = run_test_sequences(tc, split="spare")
    assert [s.name for s in spare] == ["B/y", "B/x"] and read == [{"B"}, {"B"}]  # longest first, B's files only
    assert len(spare[0].frames) == 5
    assert run_test_sequences({**tc, "test_clips": None}, split="spare") == []  # every B clip is a test clip


def test_keep_my_mesh_is_counted_against_both_baselines_clip_by_clip():
    def row(source, skin, keep):
        return {"source_unchanged": dict(zip(("iou", "cd_l1"), source, strict=True)),
                "blob_skinning": dict(zip(("iou", "cd_l1"), skin, strict=True)),
                "keep_my_mesh": dict(zip(("iou", "cd_l1"), keep, strict=True))}
    clips = {"a": row((0.5, 0.1), (0.8, 0.02), (0.82, 0.019)),  # above both on both metrics
             "b": row((0.5, 0.1), (0.8, 0.02), (0.79, 0.019)),  # below skinning on IoU
             "c": row((0.5, 0.1), (0.8, 0.02), (0.80, 0.019)),  # a tie on IoU: not above, not below
             "d": row((0.9, 0.1), (0.8, 0.02), (0.85, 0.010)),  # above skinning, below the source on IoU
             "e": row((0.5, 0.1), (0.8, 0.02), (0.81, 0.021))}  # above skinning on CD-L1
    assert keep_beats_baselines(clips) == ["a"]
    assert [(n, round(di, 6), round(dc, 6)) for n, di, dc in keep_below_skinning(clips)] == [
        ("b", 0.01, -0.001), ("e", -0.01, 0.001)]
    line = keep_paragraph({"sequences": clips})
    assert "on 1 of 5 clips (20%)" in line
    assert ("on 2 (keep my mesh minus blob skinning): b (IoU -1.0e-02, CD-L1 -1.0e-03), "
            "e (IoU +1.0e-02, CD-L1 +1.0e-03).") in line
    tie = {"f": row((0.5, 0.1), (0.8, 0.02), (0.80, 0.021))}  # a tie on IoU, a loss on CD-L1
    assert "f (IoU +0.0e+00, CD-L1 +1.0e-03)" in keep_paragraph({"sequences": tie})
    assert keep_paragraph({"sequences": {"a": {"canor": {"iou": 0.5, "cd_l1": 0.1}}}}) == ""  # an older card
