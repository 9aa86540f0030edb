import json
import sys
from pathlib import Path

import numpy as np
import pytest

from canor_core import Rigger
from training.evaluate import markdown_table
from training.ship import main, reevaluate

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def shipped(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ship")
    models = tmp / "models"
    args = ["toy", "--preset", "test", "--models-dir", str(models), "--max-targets", "2", "--resolution", "32",
            f"out_dir={tmp / 'run'}", f"cache_dir={tmp / 'cache'}", "data_workers=1"]
    assert main(args) == 0
    return models


def test_ship_publishes_a_checkpoint_with_a_card_that_matches_its_weights(shipped):
    card = (shipped / "toy.md").read_text()
    numbers = json.loads((shipped / "toy.json").read_text())
    assert "python -m training.ship toy --preset test" in card
    assert markdown_table(numbers["evaluation"]) in card  # the table is the evaluation's, not typed
    assert "| step | wall (min) | val IoU | source unchanged |" in card
    op = numbers["blob_sanity"]["opacity"]
    assert 0 <= op["min"] <= op["mean"] <= op["max"] <= 1 and op["blobs"] > 0
    rigger = Rigger.load(shipped / "toy.safetensors")
    assert rigger.metadata["train_config"]["preset"] == "test"
    # The card cannot drift from the weights: evaluating again gives its numbers.
    on_card, fresh = reevaluate(shipped, "toy", n_sequences=1)
    for seq, methods in fresh.items():
        for method, metrics in methods.items():
            for key in ("iou", "cd_l1", "cd_l2"):
                assert np.isclose(metrics[key], on_card[seq][method][key], atol=1e-4), (seq, method, key)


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
