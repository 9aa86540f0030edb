import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from training.train import TrainConfig, alpha_ns, build_config, load_data, main, parse_overrides, train

ROOT = Path(__file__).resolve().parent.parent
FOX = ROOT.parent / "shared" / "data" / "quaternius" / "animals" / "Fox.glb"


def small(tmp_path, cache, **changes) -> TrainConfig:
    over = {"out_dir": str(tmp_path / "run"), "cache_dir": str(cache), "data_workers": 1,
            "steps": 12, "ckpt_every": 6, "eval_every": 6, "log_every": 3, **changes}
    return build_config("test", overrides=over)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


def test_alpha_schedule_follows_the_paper_scaled_to_the_run():
    cfg = TrainConfig(steps=300_000)
    assert alpha_ns(0, cfg) == 0.0 and alpha_ns(199_000, cfg) == 0.0
    assert abs(alpha_ns(225_000, cfg) - 0.25) < 0.01
    assert alpha_ns(260_000, cfg) == 0.8
    short = TrainConfig(steps=300)
    assert alpha_ns(150, short) == alpha_ns(150_000, cfg)


def test_overrides_and_config_files(tmp_path):
    assert parse_overrides(["steps=5", "model.dim=16", "category=fish", "bf16=true"]) == {
        "steps": 5, "model": {"dim": 16}, "category": "fish", "bf16": True}
    toml = tmp_path / "run.toml"
    toml.write_text('steps = 77\ncategory = "laptop"\n[model]\nn_blobs = 6\n')
    cfg = build_config("test", str(toml), {"model": {"dim": 48}})
    assert (cfg.steps, cfg.category) == (77, "laptop")
    assert cfg.model_config().n_blobs == 6 and cfg.model_config().dim == 48
    assert main(["--preset", "test", "nonsense_key=1"]) == 2


def test_resume_gives_the_same_next_loss(tmp_path, cache):
    full = train(small(tmp_path / "a", cache), log=lambda *a: None)
    first = train(small(tmp_path / "b", cache), stop_after=6, log=lambda *a: None)
    assert len(full["step_losses"]) == 12 and first["step"] == 6 and first["step_losses"] == full["step_losses"][:6]
    resumed = train(small(tmp_path / "b", cache), log=lambda *a: None)
    assert resumed["step_losses"] == full["step_losses"][6:]
    assert resumed["weights_sha256"] == full["weights_sha256"]
    summary = json.loads((tmp_path / "b" / "run" / "summary.json").read_text())
    assert summary["step"] == 12 and "val_iou" in summary["history"][-1]


def test_resume_refuses_a_different_run(tmp_path, cache):
    train(small(tmp_path, cache), stop_after=6, log=lambda *a: None)
    for other in ({"steps": 20}, {"n_identities": 7}):  # another schedule, other data
        with pytest.raises(ValueError, match="another config"):
            train(small(tmp_path, cache, **other), log=lambda *a: None)


def test_a_finished_checkpoint_alone_is_returned_untrained_and_anything_else_is_kept(tmp_path, cache):
    # A bundled model put back into its run folder (no optimizer state) to measure its card again.
    done = train(small(tmp_path / "a", cache), log=lambda *a: None)
    alone = tmp_path / "b" / "run"
    alone.mkdir(parents=True)
    weights = (tmp_path / "a" / "run" / "checkpoint.safetensors").read_bytes()
    (alone / "checkpoint.safetensors").write_bytes(weights)
    lines = []
    again = train(small(tmp_path / "b", cache, cache_dir=str(tmp_path / "no-cache")), log=lines.append)
    assert again["weights_sha256"] == done["weights_sha256"] and again["step"] == 12
    assert again["history"] == done["history"] and "nothing to train" in lines[-1]
    assert not (tmp_path / "no-cache").exists()  # its data was never loaded
    with pytest.raises(ValueError, match="not overwritten"):  # another run's checkpoint in its place
        train(small(tmp_path / "b", cache, steps=20), log=lambda *a: None)
    assert (alone / "checkpoint.safetensors").read_bytes() == weights


def test_two_process_gloo_run_keeps_weights_identical(tmp_path, cache):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
           "-m", "training.train", "--preset", "test", f"out_dir={out}", f"cache_dir={cache}", "steps=6",
           "threads=1", "data_workers=1", "eval_every=6", "ckpt_every=6"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    result = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    digests = [(out / f"weights-rank{r}.sha256").read_text() for r in (0, 1)]
    assert digests[0] == digests[1]
    assert (out / "checkpoint.safetensors").exists()


def test_warm_start_continues_a_finished_run_and_records_it(tmp_path, cache):
    from canor_core import load_checkpoint
    from training.ship import train_command, training_chain

    first = train(small(tmp_path / "a", cache), log=lambda *a: None)
    ckpt_a = tmp_path / "a" / "run" / "checkpoint.safetensors"
    cfg_b = small(tmp_path / "b", cache, init_from=str(ckpt_a), lr=1e-3)
    second = train(cfg_b, log=lambda *a: None)
    fresh = train(small(tmp_path / "c", cache, lr=1e-3), log=lambda *a: None)
    # It starts from the first run's weights: its first losses are those of a trained model.
    assert np.mean(second["step_losses"][:3]) < np.mean(fresh["step_losses"][:3])
    _, meta = load_checkpoint(tmp_path / "b" / "run" / "checkpoint.safetensors")
    parent = meta["init_from"]
    assert parent["weights_sha256"] == first["weights_sha256"] and parent["step"] == 12
    assert parent["history"] == first["history"]  # the whole learning curve, for the card
    chain = training_chain(meta, second["history"])
    assert [r["train_config"]["out_dir"] for r in chain] == [str(tmp_path / "a" / "run"), cfg_b.out_dir]
    command = train_command(chain[0]["train_config"])
    assert command.startswith("python -m training.train --preset test") and "steps=12" in command
    assert build_config("test", overrides=parse_overrides(shlex.split(command)[5:])) == small(tmp_path / "a", cache)
    # Resuming the warm-started run resumes it (even with the parent gone); it does not start over.
    ckpt_a.unlink()
    lines = []
    again = train(cfg_b, log=lines.append)
    assert again["weights_sha256"] == second["weights_sha256"] and again["step_losses"] == []
    # A finished run is returned without loading its data, with its whole learning curve.
    assert not any(ln.startswith("[data]") for ln in lines) and any("nothing to train" in ln for ln in lines)
    assert again["history"] == second["history"]
    assert load_checkpoint(tmp_path / "b" / "run" / "checkpoint.safetensors")[1]["init_from"] == parent


def test_warm_start_refuses_another_model_config(tmp_path, cache, capsys):
    train(small(tmp_path / "a", cache), log=lambda *a: None)
    ckpt = tmp_path / "a" / "run" / "checkpoint.safetensors"
    with pytest.raises(ValueError, match="model config"):
        train(small(tmp_path / "b", cache, init_from=str(ckpt), model={"dim": 48}), log=lambda *a: None)
    # More surface samples for the encoder change no weight: that warm start is taken.
    more = train(small(tmp_path / "d", cache, init_from=str(ckpt), model={"n_points": 384}), log=lambda *a: None)
    assert more["step"] == 12
    assert main(["--preset", "test", f"out_dir={tmp_path / 'c'}", f"cache_dir={cache}",
                 f"init_from={tmp_path / 'missing.safetensors'}"]) == 2
    assert "missing.safetensors" in capsys.readouterr().err


def test_turn_term_trains_with_turned_pairs_and_needs_them(tmp_path, cache):
    """lambda_turn adds L_turn over the turned pairs (logged as `turn`); without turned pairs
    (turn = 0) it is refused rather than silently zero."""
    lines = []
    result = train(small(tmp_path, cache, turn=90.0, turn_share=1.0, lambda_turn=1.0), log=lines.append)
    assert result["step"] == 12
    logged = [ln for ln in lines if ln.startswith("[train] step")]
    assert logged and all(", turn " in ln for ln in logged)
    turn = [float(ln.split(", turn ")[1].split(")")[0]) for ln in logged]
    assert all(np.isfinite(turn)) and max(turn) > 0
    with pytest.raises(ValueError, match="lambda_turn needs turned pairs"):
        train(small(tmp_path / "b", cache, lambda_turn=1.0), log=lambda *a: None)


def test_skin_term_trains_and_is_logged(tmp_path, cache):
    """lambda_skin adds L_skin (logged as `skin`), and the term falls as the blobs learn the
    pairs' motions."""
    lines = []
    result = train(small(tmp_path, cache, lambda_skin=1.0, steps=24, log_every=3), log=lines.append)
    assert result["step"] == 24
    skin = [float(ln.split(", skin ")[1].split(")")[0]) for ln in lines if ln.startswith("[train] step")]
    assert len(skin) == 8 and all(np.isfinite(skin)) and min(skin) > 0
    assert np.mean(skin[-3:]) < np.mean(skin[:3]), skin
    # Tracks are points of one animated mesh: procedural sequences (meshed per frame) have none.
    with pytest.raises(ValueError, match="skin_tracks"):
        train(small(tmp_path / "b", cache, lambda_skin=1.0, skin_tracks=64), log=lambda *a: None)


def test_a_bad_val_clips_is_refused_before_any_data_is_read(tmp_path, cache):
    from canor_core.errors import ConfigError

    with pytest.raises(ConfigError, match="val_clips must be one of longest, spread"):
        load_data(small(tmp_path, cache, data_dir=str(tmp_path / "not_read"), val_clips="random"))
    with pytest.raises(ConfigError, match="set data_dir"):
        load_data(small(tmp_path, cache, val_clips="spread"))  # a procedural category


@pytest.mark.skipif(not FOX.exists(), reason="shared data not present")
def test_mixed_procedural_identities_join_only_the_real_training_pairs(tmp_path, cache):
    """mix_category: the train identities of a procedural category join a real folder's
    training sequences (validation and test stay real) and the run trains on both."""
    from canor_core.errors import ConfigError

    folder = tmp_path / "animals"
    folder.mkdir()
    (folder / "Fox.glb").symlink_to(FOX)
    cfg = small(tmp_path, cache, data_dir=str(folder), frame_step=8, max_frames=3, mix_category="fish",
                mix_identities=5, mix_share=0.5, steps=4, ckpt_every=4, eval_every=4)
    data = load_data(cfg, log=lambda *a: None)
    fish = [s.name for s in data.splits["train"] if s.name.startswith("fish/")]
    assert data.mixed == len(fish) > 0 and [s.name for s in data.splits["train"][-data.mixed:]] == fish
    assert all(s.name.startswith("Fox/") for split in ("val", "test") for s in data.splits[split])
    assert any(s.name.startswith("Fox/") for s in data.splits["train"])
    assert train(cfg, log=lambda *a: None)["step"] == 4
    for bad in ({"data_dir": None}, {"mix_share": 1.0}):
        with pytest.raises(ConfigError, match="mix"):
            load_data(small(tmp_path, cache, **{"data_dir": str(folder), "mix_category": "fish", **bad}))
    # The real clips alone carry surface tracks, and L_skin trains at them (logged as `skin`).
    tracked = small(tmp_path / "t", cache, data_dir=str(folder), frame_step=8, max_frames=3, lambda_skin=1.0,
                    skin_tracks=128, steps=3, ckpt_every=3, eval_every=3, log_every=1)
    assert all(s.tracks is not None and s.tracks.shape[1:] == (2048, 3)
               for split in load_data(tracked, log=lambda *a: None).splits.values() for s in split)
    lines = []
    assert train(tracked, log=lines.append)["step"] == 3
    assert sum(", skin " in ln for ln in lines if ln.startswith("[train] step")) == 3


def test_train_command_runs_a_config_recorded_with_a_field_since_removed(tmp_path):
    from training.ship import train_command

    kept = {"steps": 7, "model": {"n_blobs": 5}}
    recorded = build_config("test", overrides=kept).to_dict()
    recorded = {**recorded, "gone_knob": 0.0, "model": {**recorded["model"], "gone_dial": 2}}
    recorded = json.loads(json.dumps(recorded))  # as a checkpoint records it
    command = train_command(recorded, "run 2: 7 steps")
    line, comment = command.split("  # ")
    assert comment == "run 2: 7 steps; recorded, no longer a field: gone_knob=0.0 model.gone_dial=2"
    # The line itself parses with this version and builds the config that was recorded.
    assert build_config("test", overrides=parse_overrides(shlex.split(line)[5:])) == build_config(
        "test", overrides=kept)
    plain = json.loads(json.dumps(build_config("test").to_dict()))
    assert train_command(plain) == "python -m training.train --preset test"


def test_a_warm_start_may_add_decoder_layers_that_start_as_the_identity(tmp_path):
    import torch

    from canor_core import PRESETS, CanorModel, save_checkpoint
    from canor_core.errors import ConfigError
    from training.train import load_grown, warm_start_record

    cfg = PRESETS["test"].replace(decoder_layers=2)
    torch.manual_seed(0)
    old = CanorModel(cfg).eval()
    path = save_checkpoint(tmp_path / "old.safetensors", old, {"step": 5})
    record = warm_start_record(str(path), cfg.replace(decoder_layers=4))
    grown = CanorModel(cfg.replace(decoder_layers=4)).eval()
    assert load_grown(grown, record["state_dict"]) == 2
    source = torch.rand(2, cfg.n_points, cfg.point_channels) - 0.5
    target, queries = source.flip(1), torch.rand(2, 64, 3) - 0.5
    with torch.no_grad():
        before, after = old(source, target, queries), grown(source, target, queries)
    assert torch.equal(before["logits"], after["logits"])  # the grown model computes what the old one did
    for new in grown.decoder.layers[2:]:  # only the new layers' output projections are zero: they can learn
        assert all(not o.weight.any() and not o.bias.any() for o in new.residual_outputs())
        assert new.mlp[0].weight.abs().sum() > 0 and new.self_attn.to_q.weight.abs().sum() > 0
    old_layers = {k: v for k, v in old.state_dict().items() if k.startswith("decoder.layers.")}
    assert all(torch.equal(grown.state_dict()[k], v) for k, v in old_layers.items())
    with pytest.raises(ConfigError, match="fewer decoder layers"):  # never fewer layers
        warm_start_record(str(path), cfg.replace(decoder_layers=1))
