"""The models that ship in canor_core/models: they load by name and their cards hold."""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

import canor_core
from canor_core.inference import MODELS_DIR
from training.ship import reevaluate

MODELS = sorted(canor_core.bundled_models())


def test_at_least_one_model_ships():
    assert "quadruped" in MODELS


@pytest.mark.parametrize("name", MODELS)
def test_bundled_model_loads_by_name_and_rigs_its_sample(name):
    rigger = canor_core.load(name)
    assert (MODELS_DIR / f"{name}.md").exists() and (MODELS_DIR / f"{name}.json").exists()
    assert (MODELS_DIR / f"{name}.safetensors").stat().st_size < 8e6  # a few MB at most
    sample = trimesh.load(MODELS_DIR / f"{name}.sample.ply", process=False)
    rig = rigger.rig(sample)
    assert rig.n_blobs == rigger.cfg.n_blobs and np.isfinite(rig.rest_pose().location).all()


@pytest.mark.parametrize("name", MODELS)
def test_bundled_model_card_matches_its_weights(name):
    data_dir = canor_core.load(name).metadata["train_config"].get("data_dir")
    if data_dir and not Path(data_dir).exists():
        pytest.skip(f"{name} was trained on {data_dir}, which this machine lacks")
    on_card, fresh = reevaluate(MODELS_DIR, name, n_sequences=2)  # the procedural splits hold one
    for seq, methods in fresh.items():
        for method, metrics in methods.items():
            if method not in on_card[seq]:  # a column added since the card was written
                continue
            for key in ("iou", "cd_l1", "cd_l2"):
                assert np.isclose(metrics[key], on_card[seq][method][key], rtol=0.02, atol=2e-3), (seq, method, key)


@pytest.mark.parametrize("name", ["fish", "quadruped"])
def test_model_reposes_a_test_shape_closer_than_leaving_it_unchanged(name):
    """A shipped model re-poses the source of the held-out test sequence that moves most (the
    lowest source-unchanged IoU on its card: the fish swimming, the quadruped walking) toward
    its last frame: closer (volumetric IoU) to that frame than the source left as it is, by a
    margin. (Not
    yet on idle clips, where the motion is smaller than the decoder's reconstruction error.)"""
    import json

    from canor_core.inference import Normalization
    from training.evaluate import run_test_sequences
    from training.metrics import iou_points

    card = json.loads((MODELS_DIR / f"{name}.json").read_text())["evaluation"]["sequences"]
    names = list(card)
    most = int(np.argmin([card[n]["source_unchanged"]["iou"] for n in names]))
    rigger = canor_core.load(name)
    seq = run_test_sequences(rigger.metadata["train_config"], limit=most + 1)[most]
    assert seq.name == names[most]
    source, target = seq.frames[0], seq.frames[-1]
    norm = Normalization.of_points(np.asarray(source.mesh.vertices))
    probe = norm.to_object(iou_points(50_000, 0))
    rig = rigger.rig(source.mesh)
    reposed = rigger.occupancy(rig, probe, rigger.pose_of(target.mesh, rig)) > 0.5
    truth, unchanged = target.inside(probe), source.inside(probe)

    def iou(a, b):
        return (a & b).sum() / (a | b).sum()

    # At least 0.05 closer, or a quarter of the way to the truth when the clip moves less than
    # that (a bar of 0.05 is out of reach by construction when unchanged is within 0.05 of 1).
    gap = 1.0 - iou(unchanged, truth)
    assert iou(reposed, truth) > iou(unchanged, truth) + min(0.05, 0.25 * gap), (iou(reposed, truth),
                                                                                  iou(unchanged, truth))


def test_scaling_a_blob_grows_its_part_and_keeps_the_rest_of_the_shape():
    """An animator scaling one empty by 1.3 (the add-on's way to thicken a part): the decoded
    volume near that blob grows, and the shape away from it stays (issue 10: a radius that
    resizes a part rather than breaking the shape). Every blob of the quadruped's sample."""
    from canor_core.inference import Normalization

    rigger = canor_core.load("quadruped")
    sample = trimesh.load(MODELS_DIR / "quadruped.sample.ply", process=False)
    rig = rigger.rig(sample)
    norm = Normalization.of_points(np.asarray(sample.vertices))
    lo, hi = sample.bounds
    pad = 0.1 * norm.extent
    probe = np.random.default_rng(0).uniform(lo - pad, hi + pad, (30_000, 3))
    rest = rigger.occupancy(rig, probe) > 0.5
    centres, radii = rig.rest_pose().location, rig.radii()[:, 0]
    growth, far_iou = [], []
    for k in range(rig.n_blobs):
        pose = rig.rest_pose()
        pose.scale[k] = 1.3
        scaled = rigger.occupancy(rig, probe, pose) > 0.5
        dist = np.linalg.norm(probe - centres[k], axis=1)
        near, far = dist < 2.5 * radii[k], dist > 4 * radii[k]
        growth.append(scaled[near].sum() / max(rest[near].sum(), 1) - 1)
        far_iou.append((scaled & rest)[far].sum() / max((scaled | rest)[far].sum(), 1))
    assert np.median(growth) > 0.05, growth  # the part grows
    assert min(far_iou) > 0.95, far_iou  # and nothing else breaks


def test_decoded_mesh_keeps_the_parts_thinner_than_a_coarse_cell():
    """Coarse-to-fine meshing of a decoded shape (``Rigger.repose``) gives the mesh of the dense
    lattice on the unseen Stag, whose legs and antlers are thinner than a coarse cell (64³ from
    16³, cells of 0.094); refining only where coarse samples disagree loses parts of them.
    On the lattice fitted to the shape (``MESH_FIT``, cells of 0.081 here) the slope bound is not
    strict: one of the 3,428 vertices came from a corner coarse-to-fine interpolated."""
    rigger = canor_core.load("animals", field_draws=1)
    rig = rigger.rig(trimesh.load(MODELS_DIR / "animals.sample.ply", process=False))
    dense = rigger.repose(rig, resolution=64, method="dense", fit=False)
    fine = rigger.repose(rig, resolution=64, fit=False)
    assert np.array_equal(fine.faces, dense.faces) and np.array_equal(fine.vertices, dense.vertices)
    assert len(rigger.repose(rig, resolution=64, slope=None, fit=False).faces) < 0.99 * len(dense.faces)  # sign changes
    dense, fine = rigger.repose(rig, resolution=64, method="dense"), rigger.repose(rig, resolution=64)
    assert np.array_equal(fine.faces, dense.faces)
    off = np.linalg.norm(fine.vertices - dense.vertices, axis=1)
    cell = 2 * rig.normalization.extent * rigger.cfg.half_extent / 64
    assert (off > 0).mean() < 1e-3 and off.max() < cell, (int((off > 0).sum()), off.max() / cell)


@pytest.mark.parametrize("name", MODELS)
def test_bundled_model_card_is_what_its_files_write(name, tmp_path):
    """The card is written by the command, from the weights, the JSON and its written part
    (docs/cards/<name>.md): not edited by hand, not stale."""
    import shutil

    from training.ship import NOTES_DIR, notes_pin, rewrite_card

    for suffix in (".safetensors", ".json"):
        shutil.copyfile(MODELS_DIR / f"{name}{suffix}", tmp_path / f"{name}{suffix}")
    assert "test_split" in json.loads((tmp_path / f"{name}.json").read_text())  # no data to read
    written = rewrite_card(tmp_path, name, log=lambda *a: None)
    assert written.read_text() == (MODELS_DIR / f"{name}.md").read_text()
    notes = NOTES_DIR / f"{name}.md"
    if notes.exists():  # notes written for these weights: a model shipped again must have them read again
        weights = json.loads((MODELS_DIR / f"{name}.json").read_text())["weights_sha256"]
        pin = notes_pin(notes)
        assert pin is not None and weights.startswith(pin), f"{notes} is pinned to {pin}, the model is {weights[:12]}"
