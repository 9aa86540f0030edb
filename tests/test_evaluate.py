import json

import numpy as np
import pytest
import torch
import trimesh

from canor_core import Blobs, Rigger
from canor_core.deform import blob_skinning
from training.evaluate import evaluate, evaluate_sequence, markdown_table, procedural_test_sequences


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
    inference setting by), built as the test split is; nothing else is a split."""
    from training.evaluate import run_test_sequences

    tc = {"category": "laptop", "n_identities": 5, "sequences_per_identity": 1, "max_frames": 2}
    test, val = (run_test_sequences(tc, split=s) for s in ("test", "val"))
    assert [s.name for s in test] == ["laptop/id004/seq0"] and [s.name for s in val] == ["laptop/id003/seq0"]
    assert len(val[0].frames) == 2 and val[0].frames[0].parts is not None
    with pytest.raises(ValueError, match="split"):
        run_test_sequences(tc, split="train")
