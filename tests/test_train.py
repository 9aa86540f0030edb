import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from training.train import TrainConfig, alpha_ns, build_config, main, parse_overrides, train

ROOT = Path(__file__).resolve().parent.parent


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
    assert first["step"] == 6 and first["step_losses"] == full["step_losses"][:6]
    resumed = train(small(tmp_path / "b", cache), log=lambda *a: None)
    assert resumed["step_losses"] == full["step_losses"][6:]
    assert resumed["weights_sha256"] == full["weights_sha256"]
    summary = json.loads((tmp_path / "b" / "run" / "summary.json").read_text())
    assert summary["step"] == 12 and "val_iou" in summary["history"][-1]


def test_resume_refuses_a_different_run(tmp_path, cache):
    train(small(tmp_path, cache), stop_after=6, log=lambda *a: None)
    with pytest.raises(ValueError, match="another config"):
        train(small(tmp_path, cache, steps=20), log=lambda *a: None)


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
