import json

import pytest
import torch
from safetensors.torch import save_file

from canor_core import CheckpointError, load_checkpoint, save_checkpoint


def test_round_trip_is_exact(model, tmp_path):
    path = save_checkpoint(tmp_path / "m.safetensors", model, {"category": "toy", "iters": 3})
    loaded, meta = load_checkpoint(path)
    assert meta == {"category": "toy", "iters": 3}
    assert loaded.cfg == model.cfg
    for (na, a), (nb, b) in zip(model.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert na == nb and torch.equal(a, b)
    points = torch.rand(1, model.cfg.n_points, 3) - 0.5
    with torch.no_grad():
        assert torch.equal(model.encode(points)["blobs"].x, loaded.encode(points)["blobs"].x)


def test_half_precision_file_is_smaller_and_loads_as_float32(model, tmp_path):
    full = save_checkpoint(tmp_path / "a.safetensors", model)
    half = save_checkpoint(tmp_path / "b.safetensors", model, dtype=torch.float16)
    assert half.stat().st_size < 0.6 * full.stat().st_size
    loaded, _ = load_checkpoint(half)
    assert all(p.dtype == torch.float32 for p in loaded.parameters())


def test_save_does_not_leave_temporary_files(model, tmp_path):
    save_checkpoint(tmp_path / "m.safetensors", model)
    save_checkpoint(tmp_path / "m.safetensors", model)  # overwrite in place
    assert [p.name for p in tmp_path.iterdir()] == ["m.safetensors"]


@pytest.mark.parametrize("damage, message", [
    (lambda b: b[: len(b) // 2], "truncated"),
    (lambda b: b[:5], "truncated"),
    (lambda b: b"", "empty"),
    (lambda b: b"PK\x03\x04 this is a zip file, not a checkpoint" * 10, "not a safetensors"),
    (lambda b: b[:8] + b"{not json" + b[17:], "not JSON"),
])
def test_corrupt_files_fail_with_one_clear_error(model, tmp_path, damage, message):
    good = save_checkpoint(tmp_path / "good.safetensors", model).read_bytes()
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(damage(good))
    with pytest.raises(CheckpointError, match=message) as info:
        load_checkpoint(bad)
    assert str(bad) in str(info.value)


def test_foreign_safetensors_file_is_named_as_such(tmp_path):
    path = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(3)}, str(path), metadata={"producer": "someone else"})
    with pytest.raises(CheckpointError, match="not a CANOR checkpoint"):
        load_checkpoint(path)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(CheckpointError, match="no such"):
        load_checkpoint(tmp_path / "nope.safetensors")
    with pytest.raises(CheckpointError, match="not a file"):
        load_checkpoint(tmp_path)


def _rewrite_document(path, out, change):
    """Re-save a checkpoint's tensors with its JSON document changed."""
    from safetensors import safe_open
    with safe_open(str(path), "pt") as fh:
        meta = fh.metadata()
        tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    doc = json.loads(meta["canor"])
    tensors = change(doc, tensors) or tensors
    save_file(tensors, str(out), metadata={"canor": json.dumps(doc)})
    return out


def test_newer_format_and_bad_config_and_mismatched_weights(model, tmp_path):
    good = save_checkpoint(tmp_path / "good.safetensors", model)

    def newer(doc, t):
        doc["format_version"] = 99
    with pytest.raises(CheckpointError, match="version 99"):
        load_checkpoint(_rewrite_document(good, tmp_path / "v.safetensors", newer))

    def bad_config(doc, t):
        doc["config"]["dim"] = -4
    with pytest.raises(CheckpointError, match="invalid model config"):
        load_checkpoint(_rewrite_document(good, tmp_path / "c.safetensors", bad_config))

    def other_width(doc, t):
        doc["config"]["n_blobs"] = 7
    with pytest.raises(CheckpointError, match="wrong shape"):
        load_checkpoint(_rewrite_document(good, tmp_path / "w.safetensors", other_width))

    def dropped(doc, t):
        t.pop(next(iter(t)))
    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(_rewrite_document(good, tmp_path / "d.safetensors", dropped))

    def nan(doc, t):
        name = "encoder.codebook"
        t[name] = torch.full_like(t[name], float("nan"))
    with pytest.raises(CheckpointError, match="NaN"):
        load_checkpoint(_rewrite_document(good, tmp_path / "n.safetensors", nan))


def test_metadata_must_be_json(model, tmp_path):
    with pytest.raises(CheckpointError, match="JSON"):
        save_checkpoint(tmp_path / "m.safetensors", model, {"bad": object()})
    assert not (tmp_path / "m.safetensors").exists()


def test_a_checkpoints_tracker_options_are_the_riggers_and_bad_ones_are_refused(model, tmp_path):
    """A model shipped with its own keep-my-mesh options (metadata "tracker") tracks with them;
    an option given in the call wins; options this canor_core cannot apply are a clear error."""
    import numpy as np

    from canor_core import Rigger
    from canor_core.inference import TRACKER_OPTIONS

    assert "strain_floor" in TRACKER_OPTIONS
    mesh = __import__("trimesh").creation.icosphere(subdivisions=2, radius=0.4)
    path = save_checkpoint(tmp_path / "m.safetensors", model, {"tracker": {"iterations": 0}})
    rigger = Rigger.load(path)
    assert rigger.tracker_options == {"iterations": 0}
    rig = rigger.rig(mesh)
    pose = rig.rest_pose()
    pose.location[0] += (0.05, 0.0, 0.0)
    skinned = rigger.tracker(rig, mesh.vertices, mesh.faces)(pose)  # the model's options: skinning only
    assert np.allclose(skinned, rigger.tracker(rig, mesh.vertices, mesh.faces, iterations=0)(pose))
    tracked = rigger.tracker(rig, mesh.vertices, mesh.faces, iterations=2)(pose)  # the call's option wins
    assert np.abs(tracked - skinned).max() > 1e-6
    for bad, message in (([1], "not a JSON object"), ({"gate": 1}, "unknown options"),
                         ({"strain_floor": "a"}, "not a number"), ({"strain_floor": -1.0}, "strain_floor must be")):
        path = save_checkpoint(tmp_path / "bad.safetensors", model, {"tracker": bad})
        with pytest.raises(CheckpointError, match=message) as info:
            Rigger.load(path)
        assert str(path) in str(info.value)
