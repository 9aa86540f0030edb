"""The trainer learns: the tiny preset, a few hundred steps on the CPU, beats leaving the
source unchanged on its own validation split (the fish, which bends along its whole body,
so that re-posing has something to recover)."""

from training.train import build_config, train

# The one measured setting this test stands on (docs/experiments/2026-12-13-tiny-cpu-runs.md):
# early near-surface sampling, fish identities split 80/10/10 by identity.
FISH_RUN = {"category": "fish", "n_identities": 10, "sequences_per_identity": 1, "max_frames": 8,
            "steps": 250, "eval_every": 250, "ckpt_every": 250, "log_every": 50, "val_frames": 6,
            "ns_breaks": (0.1, 0.3), "ns_values": (0.2, 0.5, 0.8)}


def test_tiny_preset_beats_source_unchanged_on_validation(tmp_path):
    cfg = build_config("tiny", overrides={**FISH_RUN, "out_dir": str(tmp_path / "run"),
                                          "cache_dir": str(tmp_path / "cache")})
    history = train(cfg)["history"]
    final = [h for h in history if "val_iou" in h][-1]
    assert final["step"] == 250
    assert final["val_iou"] > final["val_iou_unchanged"], final
