import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from canor_core import Rigger
from training.evaluate import markdown_table
from training.ship import main, reevaluate

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def shipped(tmp_path_factory):
    import training.ship as ship_module

    tmp = tmp_path_factory.mktemp("ship")
    models = tmp / "models"
    args = ["toy", "--preset", "test", "--models-dir", str(models), "--max-targets", "2", "--resolution", "32",
            f"out_dir={tmp / 'run'}", f"cache_dir={tmp / 'cache'}", "data_workers=1"]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ship_module, "NOTES_DIR", tmp / "cards")  # the toy's cards have no notes
        assert main(args) == 0
        yield models


def test_ship_publishes_a_checkpoint_with_a_card_that_matches_its_weights(shipped):
    card = (shipped / "toy.md").read_text()
    numbers = json.loads((shipped / "toy.json").read_text())
    assert "python -m training.ship toy --preset test --max-targets 2" in card
    assert "--models-dir" not in card  # where the card was written is not how the model was made
    assert markdown_table(numbers["evaluation"]) in card  # the table is the evaluation's, not typed
    assert "| run | step (all runs) | wall (min, all runs) | val IoU | source unchanged |" in card
    op = numbers["blob_sanity"]["opacity"]
    assert 0 <= op["min"] <= op["mean"] <= op["max"] <= 1 and op["blobs"] > 0
    drift, agree = numbers["blob_sanity"]["anchor_drift"], numbers["blob_sanity"]["part_agreement"]
    assert drift["anchor"] == "part" and drift["frames"] == 2 and drift["mean"] >= 0  # procedural: true parts
    assert agree["identities"] == 5 and len(agree["parts"]) == op["blobs"] and 0 < agree["mean"] <= 1
    assert "Part agreement across identities" in card and "ground-truth part" in card
    rigger = Rigger.load(shipped / "toy.safetensors")
    assert rigger.metadata["train_config"]["preset"] == "test"
    # The card cannot drift from the weights: evaluating again gives its numbers.
    on_card, fresh = reevaluate(shipped, "toy", n_sequences=1)
    for seq, methods in fresh.items():
        for method, metrics in methods.items():
            for key in ("iou", "cd_l1", "cd_l2"):
                assert np.isclose(metrics[key], on_card[seq][method][key], atol=1e-4), (seq, method, key)


def test_reshipping_can_keep_the_evaluation_of_the_same_weights(shipped, capsys):
    before = json.loads((shipped / "toy.json").read_text())
    run = Path(Rigger.load(shipped / "toy.safetensors").metadata["train_config"]["out_dir"])
    args = ["toy", "--preset", "test", "--models-dir", str(shipped), "--max-targets", "2", "--resolution", "32",
            f"out_dir={run}", f"cache_dir={run.parent / 'cache'}", "data_workers=1", "--reuse-evaluation"]
    # Mark the card: a decoded-re-pose number that must be kept, deformation numbers that must
    # be measured again (the add-on's skinning and tracker can change while the weights do not).
    edited = json.loads((shipped / "toy.json").read_text())
    seq = next(iter(edited["evaluation"]["sequences"]))
    edited["evaluation"]["sequences"][seq]["canor"]["iou"] = 0.123
    edited["evaluation"]["sequences"][seq]["keep_my_mesh"]["iou"] = 0.0
    edited["evaluation"]["sequences"][seq]["blob_skinning"]["cd_l1"] = 9.0
    (shipped / "toy.json").write_text(json.dumps(edited))
    capsys.readouterr()
    assert main(args) == 0
    assert "published evaluation measured these weights on this split; kept" in capsys.readouterr().out
    after = json.loads((shipped / "toy.json").read_text())["evaluation"]
    row, was = after["sequences"][seq], before["evaluation"]["sequences"][seq]
    assert row["canor"]["iou"] == 0.123  # kept as published
    assert row["keep_my_mesh"] == was["keep_my_mesh"] and row["blob_skinning"] == was["blob_skinning"]  # measured
    assert after["mean"]["canor"]["iou"] == np.mean([r["canor"]["iou"] for r in after["sequences"].values()])
    assert "--reuse-evaluation" not in (shipped / "toy.md").read_text()  # the card names the command that made it
    # A card measured under another protocol (older cards: a field of one draw, IoU points in
    # the [-1, 1]^3 cube) is measured again whole: the inference settings place the IoU points too.
    assert before["evaluation"]["protocol"]["field_draws"] == 4
    for change in ({"field_draws": None}, {"iou_box": None, "iou_cube": "[-1, 1]^3 normalized"}):
        edited = json.loads((shipped / "toy.json").read_text())
        protocol = edited["evaluation"]["protocol"]
        for key, value in change.items():
            protocol.pop(key) if value is None else protocol.update({key: value})
        edited["evaluation"]["sequences"][seq]["canor"]["iou"] = 0.123
        edited["evaluation"]["sequences"][seq]["source_unchanged"]["iou"] = 0.456
        (shipped / "toy.json").write_text(json.dumps(edited))
        assert main(args) == 0
        assert "kept" not in capsys.readouterr().out
        after = json.loads((shipped / "toy.json").read_text())["evaluation"]
        assert after["sequences"][seq] == was and after["protocol"] == before["evaluation"]["protocol"]
    # Other settings are another measurement: evaluated afresh.
    assert main([a if a != "32" else "24" for a in args]) == 0
    assert "kept" not in capsys.readouterr().out
    assert main(args) == 0  # back to the card's settings (evaluated afresh) for later tests


def test_a_model_ships_with_its_own_tracker_options(shipped, tmp_path, capsys):
    """``--tracker`` stores keep my mesh's options in the published checkpoint (its weights as
    trained), where the add-on's ``Rigger.tracker`` reads them, and the card measures keep my
    mesh with them: ``iterations=0`` is blob skinning, to the number. The card names them in the
    order the checkpoint stores them, so writing it again from the files gives the same card."""
    import shutil

    from canor_core.checkpoint import read_checkpoint
    from training.ship import rewrite_card
    from training.train import weights_digest

    run = Path(Rigger.load(shipped / "toy.safetensors").metadata["train_config"]["out_dir"])
    args = ["toy", "--preset", "test", "--models-dir", str(tmp_path), "--max-targets", "2", "--resolution", "32",
            f"out_dir={run}", f"cache_dir={run.parent / 'cache'}", "data_workers=1"]
    for bad in ("gate=1", "strain_floor=-1", "iterations=true"):  # refused before anything runs
        assert main([*args, "--tracker", bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: --tracker options") and err.count("\n") == 1, err
    assert not any(tmp_path.iterdir())
    assert main([*args, "--tracker", "rest_tolerance=0.04", "--tracker", "iterations=0"]) == 0
    published = Rigger.load(tmp_path / "toy.safetensors")
    assert published.tracker_options == {"iterations": 0, "rest_tolerance": 0.04}
    assert weights_digest(published.model) == weights_digest(Rigger.load(run / "checkpoint.safetensors").model)
    ours, trained = read_checkpoint(tmp_path / "toy.safetensors")[1], read_checkpoint(run / "checkpoint.safetensors")[1]
    assert ours.keys() == trained.keys() and all(ours[k].dtype == trained[k].dtype for k in ours)  # stored as trained
    card = json.loads((tmp_path / "toy.json").read_text())
    for row in card["evaluation"]["sequences"].values():
        for key in ("iou", "cd_l1", "cd_l2"):
            assert np.isclose(row["keep_my_mesh"][key], row["blob_skinning"][key], rtol=1e-5, atol=0), key
    assert "--tracker rest_tolerance=0.04 --tracker iterations=0" in card["command"]
    assert "this model's own options: `iterations=0`, `rest_tolerance=0.04`" in (tmp_path / "toy.md").read_text()
    again = tmp_path / "again"
    again.mkdir()
    for suffix in (".safetensors", ".json"):
        shutil.copyfile(tmp_path / f"toy{suffix}", again / f"toy{suffix}")
    assert rewrite_card(again, "toy", log=lambda *a: None).read_text() == (tmp_path / "toy.md").read_text()
    assert Rigger.load(shipped / "toy.safetensors").tracker_options == {}  # shipped without: the defaults


def test_card_only_writes_the_card_again_from_its_files_with_its_notes(shipped, tmp_path, monkeypatch, capsys):
    import shutil

    import training.ship as ship_module
    from training.evaluate import keep_paragraph

    models = tmp_path / "models"
    shutil.copytree(shipped, models)
    monkeypatch.setattr(ship_module, "NOTES_DIR", tmp_path / "cards")  # no notes for toy yet
    card, numbers = (models / "toy.md").read_text(), json.loads((models / "toy.json").read_text())
    assert keep_paragraph(numbers["evaluation"]) in card and "Keep my mesh, clip by clip" in card
    (models / "toy.md").unlink()
    assert main(["toy", "--card-only", "--models-dir", str(models)]) == 0
    assert (models / "toy.md").read_text() == card  # measuring nothing, it writes what shipping wrote
    # A JSON of a card shipped before it kept its split: the split is read again, the same card.
    (models / "toy.json").write_text(json.dumps({k: v for k, v in numbers.items() if k != "test_split"}))
    assert main(["toy", "--card-only", "--models-dir", str(models)]) == 0
    assert (models / "toy.md").read_text() == card
    assert json.loads((models / "toy.json").read_text()) == numbers  # and kept, so it is read once
    # Notes pinned to these weights go under their heading at the end, without the pin.
    notes = tmp_path / "cards" / "toy.md"
    notes.parent.mkdir()
    notes.write_text(f"<!-- weights: {numbers['weights_sha256'][:12]} -->\nTried: nothing yet.\n\nNext: more steps.\n")
    assert main(["toy", "--card-only", "--models-dir", str(models)]) == 0
    with_notes = card + f"\n{ship_module.NOTES_HEADING}\n\nTried: nothing yet.\n\nNext: more steps.\n"
    assert (models / "toy.md").read_text() == with_notes
    # Notes pinned to other weights (or to none) are left out, and the log says so.
    for first in ("<!-- weights: 0123456789ab -->", "Tried: nothing yet."):
        notes.write_text(f"{first}\nTried: nothing yet.\n")
        capsys.readouterr()
        assert main(["toy", "--card-only", "--models-dir", str(models)]) == 0
        assert (models / "toy.md").read_text() == card and "notes" in capsys.readouterr().out
    # Bad uses are one line each and write nothing.
    written = (models / "toy.md").read_text()
    other_split = dict(numbers, evaluation={**numbers["evaluation"], "sequences": {"a/b": {}}})
    other_split.pop("test_split")
    bad_jsons = [dict(numbers, weights_sha256="0" * 64),  # measured on other weights
                 {k: v for k, v in numbers.items() if k != "blob_sanity"},  # an older card's JSON
                 other_split, "{not json"]
    for bad in bad_jsons:
        (models / "toy.json").write_text(bad if isinstance(bad, str) else json.dumps(bad))
        assert main(["toy", "--card-only", "--models-dir", str(models)]) == 2, bad
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    (models / "toy.json").write_text(json.dumps(numbers))
    for extra in (["steps=3"], ["--preset", "test"], ["--max-targets", "2"], ["--resolution", "32"],
                  ["--reuse-evaluation"]):
        assert main(["toy", "--card-only", "--models-dir", str(models), *extra]) == 2, extra
        err = capsys.readouterr().err
        assert err.startswith("error: --card-only") and extra[0] in err and err.count("\n") == 1, err
    assert main(["nope", "--card-only", "--models-dir", str(models)]) == 2  # no such model
    assert "does not exist" in capsys.readouterr().err
    assert (models / "toy.md").read_text() == written
    assert json.loads((models / "toy.json").read_text()) == numbers


def test_demo_reposes_the_sample_into_an_animation(shipped, tmp_path):
    pytest.importorskip("bpy")
    sys.path.insert(0, str(ROOT))
    import demo

    out = tmp_path / "demo"
    assert demo.main(["--model", str(shipped / "toy.safetensors"), "--out", str(out)]) == 0
    assert (out / "toy_canor.blend").exists() and len(list(out.glob("*.pc2"))) == 1
    assert sorted(p.name for p in (out / "frames").iterdir()) == [f"toy_{f:04d}.obj" for f in demo.KEYFRAMES]
    assert json.loads((out / "poses.json").read_text())["format"] == "canor-poses"
    import trimesh

    frames = [trimesh.load(out / "frames" / f"toy_{f:04d}.obj", process=False).vertices for f in demo.KEYFRAMES]
    assert all(not np.allclose(frames[0], f) for f in frames[1:])  # every edit moved the mesh
    import bpy

    img = bpy.data.images.load(str(out / "strip.png"))
    assert tuple(img.size) == (240 * len(demo.KEYFRAMES), 240)
    pixels = np.array(img.pixels[:]).reshape(240, -1, 4)
    assert pixels[..., :3].std() > 0.05  # something was rendered, not a blank strip


def test_demo_converts_to_an_armature_and_exports_it(shipped, tmp_path):
    pytest.importorskip("bpy")
    sys.path.insert(0, str(ROOT))
    import demo

    out = tmp_path / "demo"
    assert demo.main(["--model", str(shipped / "toy.safetensors"), "--out", str(out), "--no-render",
                      "--armature"]) == 0
    import bpy

    bpy.ops.wm.open_mainfile(filepath=str(out / "toy_canor.blend"))  # saved with its armature
    assert [o.canor.role for o in bpy.data.objects if o.type == "ARMATURE"] == ["ARMATURE"]
    assert (out / "toy_armature.glb").stat().st_size > 0


def quadruped_demo(model: str, tmp_path, capsys, y_up_obj: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``demo.py --model <model>`` with --edits auto: the quadruped edits must all find their
    blobs. ``y_up_obj``: the bundled sample is given as ``--mesh``, a Y-up OBJ file (as every
    OBJ is), which Blender's importer stands up by its object transform. Returns the re-posed
    mesh's vertices at rest and with the front leg raised, Z-up in the world."""
    pytest.importorskip("bpy")
    sys.path.insert(0, str(ROOT))
    import trimesh

    import demo

    out, args = tmp_path / "demo", ["--model", model, "--out", str(tmp_path / "demo"), "--no-render"]
    if y_up_obj:
        sample, name = demo.sample_mesh(model)
        obj = tmp_path / f"{name}.obj"
        trimesh.Trimesh(np.asarray(sample.vertices)[:, [0, 2, 1]] * (1.0, 1.0, -1.0), sample.faces,
                        process=False).export(obj)  # (x, y, z) -> (x, z, -y): Y-up
        args += ["--mesh", str(obj)]
    assert demo.main(args) == 0
    said = capsys.readouterr().out
    assert all(edit in said for edit in ("left front leg raised 60°", "head turned 45°", "right hind leg swung back"))
    # OBJ frames are written Y-up, as OBJ files are (x, z, -y): read back in Blender's Z-up axes.
    rest, raised = (np.asarray(trimesh.load(out / "frames" / f"{model}_{f:04d}.obj", process=False).vertices)
                    [:, [0, 2, 1]] * (1.0, -1.0, 1.0) for f in demo.KEYFRAMES[:2])
    return rest, raised


def test_demo_refuses_bad_mesh_options_in_one_line(tmp_path):
    """--up and --object need a --mesh file (--up one of .obj, .ply, .stl); a file that is not a
    mesh is one line too."""
    pytest.importorskip("bpy")
    sys.path.insert(0, str(ROOT))
    import demo

    (tmp_path / "words.obj").write_text("this is not a mesh\n")
    for argv, said in ((["--up", "z"], "are for a --mesh file"), (["--object", "Body"], "are for a --mesh file"),
                       (["--mesh", str(tmp_path / "x.glb"), "--up", "y"], "--up is for .obj, .ply and .stl"),
                       (["--mesh", str(tmp_path / "words.obj")], "holds no triangle mesh"),
                       (["--mesh", str(tmp_path / "missing.ply")], "mesh file not found")):
        with pytest.raises(SystemExit, match=said):
            demo.main(argv + ["--model", "quadruped", "--out", str(tmp_path / "demo"), "--no-render"])
    assert not (tmp_path / "demo").exists()


def test_demo_makes_the_quadruped_edits_on_the_bundled_quadruped(tmp_path, capsys):
    """--edits auto picks the quadruped edits for the bundled quadruped; each finds its blobs on
    the bundled sample and moves the part it names (the left front foot forward and up)."""
    rest, raised = quadruped_demo("quadruped", tmp_path, capsys)
    # The sample faces +X (its head's end), so its left is +Y: the lowest left front vertices.
    foot = (rest[:, 0] > 0.1) & (rest[:, 1] > 0.03) & (rest[:, 2] < 0.05)
    assert foot.sum() > 10
    step = (raised - rest)[foot].mean(0)
    assert step[0] > 0.05 and step[2] > 0.05, step
    others = (rest[:, 0] < -0.1) & (rest[:, 2] < 0.05)  # the hind feet stay
    assert np.abs(raised - rest)[others].max() < 0.02


def test_demo_makes_the_quadruped_edits_on_the_bundled_animals_stag(tmp_path, capsys):
    """--edits auto picks the quadruped edits for the bundled animals model too: on its sample
    (the Stag, held out of training) each edit finds blobs of its own, and raising the front leg
    moves a leg, not the body. The Stag is given as a Y-up OBJ file (``--mesh``): the demo reads
    it as Blender's importer does, and rigs and edits it upright."""
    rest, raised = quadruped_demo("animals", tmp_path, capsys, y_up_obj=True)
    moved = np.linalg.norm(raised - rest, axis=1) > 0.02 * np.ptp(rest, axis=0).max()
    assert 0.01 < moved.mean() < 0.25, moved.mean()
    assert rest[moved, 2].mean() < rest[:, 2].mean()  # below the body's middle: a leg


def test_humanoid_edits_raise_the_arm_bend_the_knee_and_turn_the_head():
    import demo

    rng = np.random.default_rng(0)

    def box(lo, hi, n=400):
        return rng.uniform(lo, hi, (n, 3))
    body = np.concatenate([box((-0.3, -0.1, 0.25), (0.3, 0.1, 0.6)), box((0.5, -0.1, 0.15), (0.7, 0.1, 0.6)),
                           box((-0.7, -0.1, 0.15), (-0.5, 0.1, 0.6)), box((0.1, -0.1, 0.0), (0.3, 0.1, 0.25)),
                           box((-0.3, -0.1, 0.0), (-0.1, 0.1, 0.25)), box((-0.5, -0.3, 0.62), (0.5, 0.3, 1.0))])
    loc = np.array([[0, 0, 0.45], [0.6, 0, 0.5], [0.6, 0, 0.25], [-0.6, 0, 0.4], [-0.2, 0, 0.07], [0.2, 0, 0.07],
                    [0, 0, 0.8]])
    arm, knee, head = demo.humanoid_edits(loc, body)
    assert arm.blobs == [1, 2] and knee.blobs == [4] and head.blobs == [6]
    raised = arm.moved(loc[arm.blobs])
    assert raised[1, 2] > loc[1, 2] + 0.1  # the hand above where the upper arm was
    assert raised[1, 0] > loc[1, 0] + 0.1  # and out to the side, not across the body
    assert knee.moved(loc[4])[1] > 0.03  # the foot goes back (the character faces -Y)
    turned = head.rotation() @ np.array([0, -1.0, 0])
    assert np.allclose(head.moved(loc[6])[:2], loc[6, :2], atol=0.02)
    assert abs(turned[0]) > 0.6  # the face turns sideways
    with pytest.raises(ValueError, match="along Y"):
        demo.humanoid_edits(loc[:, [0, 2, 1]], body[:, [0, 2, 1]])  # a glTF's Y-up, unconverted
    no_arms = demo.humanoid_edits(loc[[0, 4, 5, 6]], body)
    assert [e.what.split()[1] for e in no_arms] == ["knee", "turned"]


def test_quadruped_edits_raise_a_front_leg_turn_the_head_and_swing_a_hind_leg():
    import demo

    rng = np.random.default_rng(0)

    def box(lo, hi, n):
        lo, hi = np.array(lo, float), np.array(hi, float)
        return rng.uniform(lo, hi, (int(n * np.prod(hi - lo) ** (2 / 3) * 40), 3))
    # Facing -Y (glTF in Blender): legs to 0.4, body 0.4-0.7, a neck and head up to 1.0 at the front.
    legs = [box((x - 0.06, y - 0.06, 0.0), (x + 0.06, y + 0.06, 0.42), 400) for x in (-0.2, 0.2) for y in (-0.6, 0.6)]
    samples = np.concatenate(legs + [box((-0.25, -0.7, 0.4), (0.25, 0.7, 0.7), 400),
                                     box((-0.1, -1.0, 0.6), (0.1, -0.7, 1.0), 400)])
    loc = np.array([[0.2, -0.6, 0.05], [0.2, -0.6, 0.3], [-0.2, -0.6, 0.05], [0.2, 0.6, 0.05], [-0.2, 0.6, 0.05],
                    [-0.2, 0.6, 0.3], [0, 0, 0.55], [0, -0.85, 0.9]])
    raised, head, swung = demo.quadruped_edits(loc, samples)
    assert (raised.blobs, head.blobs, swung.blobs) == ([0, 1], [7], [4, 5])  # left is +X facing -Y
    foot = raised.moved(loc[0])
    assert foot[1] < loc[0, 1] - 0.1 and foot[2] > loc[0, 2] + 0.05  # forward and up
    assert swung.moved(loc[4])[1] > loc[4, 1] + 0.1  # back
    assert np.allclose(head.moved(loc[7]), loc[7], atol=1e-4) and abs((head.rotation() @ [0, -1.0, 0])[0]) > 0.6
    # The same animal along X, facing +X: its left is +Y, the same blobs.
    turn = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])  # -Y -> +X
    again = demo.quadruped_edits(loc @ turn.T, samples @ turn.T)
    assert [e.blobs for e in again] == [[0, 1], [7], [4, 5]]
    assert again[0].moved(loc[0] @ turn.T)[0] > loc[0] @ turn.T[:, 0] + 0.1  # the foot forward, along +X
    # No blob on a leg's side or above the back: those edits are left out.
    centred = demo.quadruped_edits(loc[[6]], samples)
    assert centred == []


class _GluedRigger:
    """A stand-in rigger whose blobs sit on fixed points of the parts (``glued``) or stay at
    their rest places (not glued), so blob sanity's answers are known."""

    def __init__(self, frames, anchors, local, glued: bool):
        self.frames, self.anchors, self.local, self.glued = frames, anchors, local, glued

    def _blobs_at(self, mesh):
        frame = next(f for f in self.frames if f.mesh is mesh)
        from training.ship import _apply
        return _apply(frame.parts.frames[self.anchors], self.local)

    def rig(self, mesh):
        rest = self._blobs_at(mesh)
        return SimpleNamespace(opacity=lambda: np.full(len(rest), 0.5),
                               rest_pose=lambda: SimpleNamespace(location=rest))

    def pose_of(self, mesh, rig):
        return SimpleNamespace(location=self._blobs_at(mesh) if self.glued else rig.rest_pose().location)


def test_blob_sanity_measures_drift_from_the_parts_and_agreement_across_identities():
    from training.evaluate import EvalSequence, procedural_frame
    from training.ship import blob_sanity

    frames = [procedural_frame("quadruped", 1, 0, t, mesh_res=48) for t in (0, 4, 8)]
    names = frames[0].parts.names
    anchors = np.array([names.index(n) for n in ("head", "tail", "front_left_shin", "hind_right_shin")])
    local = np.array([[0.05, 0.0, 0.0], [0.03, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.0, 0.0]])
    seq = [EvalSequence("q", frames)]
    glued = blob_sanity(_GluedRigger(frames, anchors, local, True), seq, identities=frames)
    assert glued["anchor_drift"]["anchor"] == "part" and glued["anchor_drift"]["frames"] == 2
    assert glued["anchor_drift"]["worst_blob"] < 1e-9  # carried with its part: no drift
    assert glued["part_agreement"]["parts"] == ["head", "tail", "front_left_shin", "hind_right_shin"]
    assert glued["part_agreement"]["mean"] == 1.0
    held = glued["parts_held"]
    assert held["identities"] == 1 and held["per_identity"]["q"] == [names[i] for i in sorted(anchors)]
    assert held["share"]["head"] == 1.0 and held["share"]["body"] == 0.0
    still = blob_sanity(_GluedRigger(frames, anchors, local, False), seq)
    assert still["anchor_drift"]["worst_blob"] > 0.02  # left behind while the legs swing
    assert "part_agreement" not in still


def test_blob_sanity_on_skinned_identities_counts_each_bone_where_the_skin_has_it():
    import trimesh

    from training.evaluate import EvalFrame, EvalSequence, SkinParts
    from training.ship import blob_sanity

    def frame(names, label_of):
        box = trimesh.creation.box((2.0, 1.0, 1.0))
        return EvalFrame(box, lambda p: np.zeros(len(p), bool),
                         skin=SkinParts(names, np.array([label_of(v) for v in box.vertices])))
    a = frame(["arm", "leg"], lambda v: 0 if v[0] < 0 else 1)
    b = frame(["arm", "leg", "tail"], lambda v: 0 if v[0] < 0 else (2 if v[2] > 0 else 1))
    centres = {id(a.mesh): np.array([[-0.9, 0, 0], [0.9, 0, -0.4]]), id(b.mesh): np.array([[-0.9, 0, 0], [-0.8, 0, 0]])}

    class Fixed:
        def rig(self, mesh):
            return SimpleNamespace(opacity=lambda: np.full(2, 0.5),
                                   rest_pose=lambda: SimpleNamespace(location=centres[id(mesh)]))

    out = blob_sanity(Fixed(), [EvalSequence("A/walk", [a]), EvalSequence("B/walk", [b])])
    held = out["parts_held"]
    assert held["per_identity"] == {"A": ["arm", "leg"], "B": ["arm"]}
    assert held["share"] == {"arm": 1.0, "leg": 0.5, "tail": 0.0}  # tail: over B only, the one skin that has it
    agree = out["part_agreement"]
    assert agree["of"] == "test sources" and agree["identities"] == 2
    assert agree["parts"][0] == "arm" and agree["per_blob"] == [1.0, 0.5]


def test_the_card_names_each_loss_deviation_only_when_it_is_on():
    from training.ship import deviations
    assert deviations({}, {}) == ""
    line = deviations({}, {"lambda_cover": 0.5, "lambda_reach": 1.0})
    assert "`lambda_cover` = 0.5" in line and "`lambda_reach` = 1.0" in line
    assert "lambda_reach" not in deviations({}, {"lambda_cover": 0.5, "lambda_reach": 0.0})
    assert "`lambda_skin` = 3.0" in deviations({}, {"lambda_skin": 3.0}) and "lambda_skin" not in line
    assert "Chamfer" in deviations({}, {"lambda_skin": 3.0})
    assert "1024 points a pair" in deviations({}, {"lambda_skin": 3.0, "skin_tracks": 1024})
