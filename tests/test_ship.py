import json

import numpy as np

from canor_core import Rigger
from training.evaluate import markdown_table
from training.ship import main, reevaluate


def test_ship_publishes_a_checkpoint_with_a_card_that_matches_its_weights(tmp_path):
    models = tmp_path / "models"
    args = ["toy", "--preset", "test", "--models-dir", str(models), "--max-targets", "2", "--resolution", "32",
            f"out_dir={tmp_path / 'run'}", f"cache_dir={tmp_path / 'cache'}", "data_workers=1"]
    assert main(args) == 0
    card = (models / "toy.md").read_text()
    numbers = json.loads((models / "toy.json").read_text())
    assert "python -m training.ship toy --preset test" in card
    assert markdown_table(numbers["evaluation"]) in card  # the table is the evaluation's, not typed
    assert "| step | wall (min) | val IoU | source unchanged |" in card
    op = numbers["blob_sanity"]["opacity"]
    assert 0 <= op["min"] <= op["mean"] <= op["max"] <= 1 and op["blobs"] > 0
    rigger = Rigger.load(models / "toy.safetensors")
    assert rigger.metadata["train_config"]["preset"] == "test"
    # The card cannot drift from the weights: evaluating again gives its numbers.
    on_card, fresh = reevaluate(models, "toy", n_sequences=1)
    for seq, methods in fresh.items():
        for method, metrics in methods.items():
            for key in ("iou", "cd_l1", "cd_l2"):
                assert np.isclose(metrics[key], on_card[seq][method][key], atol=1e-4), (seq, method, key)
