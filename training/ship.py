"""Train, evaluate and publish a category model with its model card, in one command.

    python -m training.ship quadruped --preset tiny out_dir=runs/ship-quadruped steps=3000
    python -m training.ship animals --preset tiny data_dir=../shared/data/quaternius/animals \\
        'test_identities=["Stag"]' frame_step=2 out_dir=runs/animals-tiny

Runs (or resumes, or finds finished) ``training.train`` with the given config, evaluates the
checkpoint on the held-out test split with the paper's protocol (``training.evaluate``),
measures blob sanity, and writes into ``--models-dir`` (default: ``canor_core/models``, where
``canor_core.load(name)`` finds it):

* ``<name>.safetensors``: the checkpoint (safetensors + JSON);
* ``<name>.json``: the evaluation and sanity numbers the card shows (tests re-measure them);
* ``<name>.sample.ply``: a test source mesh (of a wholly held-out identity when there is one),
  for demos (``demo.py``);
* ``<name>.md``: the model card: command, config, data, training time and hardware, the
  learning curve, the evaluation table next to the baselines, blob sanity.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from canor_core import Rigger
from canor_core.inference import MODELS_DIR, Normalization

from .evaluate import EvalSequence, evaluate, markdown_table, run_test_sequences
from .train import TRAIN_PRESETS, TrainConfig, build_config, parse_overrides, train


def blob_sanity(rigger: Rigger, sequences: list[EvalSequence], max_targets: int | None = None) -> dict:
    """Are the blobs used, and does each follow one part across poses and identities?

    * opacity: over the test sources' rigs, the share of blobs that are neither off
      (o < 0.05) nor saturated (o > 0.95), and the spread of o;
    * anchor drift (sequences whose frames share the source's vertices, e.g. skinned clips):
      each blob is anchored to the source vertex nearest its center; over the targets, how
      far the blob's regressed center moves away from that vertex's offset at the source,
      in units of the source's bounding-box side (0 = glued to its part).
    """
    opacity, drift = [], []
    for seq in sequences:
        source = seq.frames[0].mesh
        norm = Normalization.of_points(np.asarray(source.vertices))
        rig = rigger.rig(source)
        opacity.append(rig.opacity())
        targets = [t for t in range(1, len(seq.frames))  # frames of one skinned mesh (not marching cubes)
                   if np.array_equal(seq.frames[t].mesh.faces, source.faces)]
        if max_targets and len(targets) > max_targets:
            targets = [targets[i] for i in np.linspace(0, len(targets) - 1, max_targets).round().astype(int)]
        if not targets:
            continue
        v0 = norm.to_normalized(source.vertices)
        x0 = norm.to_normalized(rig.rest_pose().location)  # (K, 3)
        anchor = np.linalg.norm(v0[None] - x0[:, None], axis=-1).argmin(1)  # (K,) nearest vertex per blob
        offset = x0 - v0[anchor]
        for t in targets:
            vt = norm.to_normalized(seq.frames[t].mesh.vertices)
            xt = norm.to_normalized(rigger.pose_of(seq.frames[t].mesh, rig).location)
            drift.append(np.linalg.norm(xt - vt[anchor] - offset, axis=1))  # (K,)
    o = np.concatenate(opacity)
    out = {"opacity": {"mean": float(o.mean()), "min": float(o.min()), "max": float(o.max()),
                       "share_used": float(((o > 0.05) & (o < 0.95)).mean()), "blobs": int(o.size)}}
    if drift:
        d = np.stack(drift)  # (frames, K)
        per_blob = d.mean(0)
        out["anchor_drift"] = {"mean": float(d.mean()), "median_blob": float(np.median(per_blob)),
                               "worst_blob": float(per_blob.max()), "frames": int(d.shape[0])}
    return out


def _learning_curve(history: list[dict]) -> str:
    rows, wall = [], 0.0
    for h in history:
        wall += h.get("wall_s", 0.0)
        if "val_iou" in h:
            rows.append(f"| {h['step']} | {wall / 60:.1f} | {h['val_iou']:.4f} | {h['val_iou_unchanged']:.4f} |")
    return "| step | wall (min) | val IoU | source unchanged |\n|---|---|---|---|\n" + "\n".join(rows)


def hardware() -> str:
    device = (torch.cuda.get_device_name(0) if torch.cuda.is_available() else
              f"CPU ({os.cpu_count()} cores, {platform.machine()})")
    return f"{device}, torch {torch.__version__}, Python {platform.python_version()}"


def write_card(path: Path, name: str, command: str, meta: dict, history: list[dict], result: dict, sanity: dict,
               train_minutes: float, hardware: str) -> None:
    cfg = meta["train_config"]
    data = meta["data"]
    model_cfg = json.dumps(meta["model_config"])
    split_lines = "\n".join(f"* {split}: {d['sequences']} sequences, {d['frames']} frames: "
                            f"{', '.join(d['names'][:12])}{' ...' if len(d['names']) > 12 else ''}"
                            for split, d in data.items())
    source = (f"`{cfg['data_dir']}`, test identities {cfg['test_identities']}, frame step {cfg['frame_step']}"
              if cfg.get("data_dir") else
              f"procedural `{cfg['category']}` (training/procedural.py): {cfg['n_identities']} identities from "
              f"seeded generators (identity i is seeded by crc32 of the category and i; split by identity)")
    op = sanity["opacity"]
    drift = sanity.get("anchor_drift")
    drift_line = (f"* Anchor drift over {drift['frames']} test frames: mean {drift['mean']:.4f}, median blob "
                  f"{drift['median_blob']:.4f}, worst blob {drift['worst_blob']:.4f} (bounding-box sides)."
                  if drift else "* Anchor drift: not measured (the test frames do not share the source's vertices).")
    text = f"""# CANOR model card: `{name}`

Load it with `canor_core.load("{name}")` (or pick it in the add-on's model list).

## How it was made

```bash
{command}
```

* Training config (`training.train.TrainConfig`): `{json.dumps(cfg)}`
* Model (`canor_core.CanorConfig`): `{model_cfg}`, {meta['parameters']} parameters, {cfg['steps']} steps.
* Data: {source}.
{split_lines}
* Training time: {train_minutes:.1f} min on {hardware}.

## Learning curve (validation gauge, `training.train.validate`)

{_learning_curve(history)}

## Evaluation on the held-out test split (`training.evaluate`, the paper's protocol)

{markdown_table(result)}

Protocol: {json.dumps(result['protocol'])}.

## Blob sanity

* Opacity over {op['blobs']} blobs of the test sources: mean {op['mean']:.3f}, min {op['min']:.3f},
  max {op['max']:.3f}; {100 * op['share_used']:.0f}% neither off (< 0.05) nor saturated (> 0.95).
{drift_line}
"""
    path.write_text(text)


def ship(name: str, cfg: TrainConfig, command: str, models_dir: Path, max_targets: int | None = 6,
         resolution: int = 128, log=print) -> dict:
    """Train (or resume), evaluate, and publish ``name`` into ``models_dir``. -> the card's numbers"""
    t0 = time.perf_counter()
    summary = train(cfg, log=log)
    if summary["step"] != cfg.steps:
        raise RuntimeError(f"training stopped at step {summary['step']} of {cfg.steps}")
    ckpt = Path(cfg.out_dir) / "checkpoint.safetensors"
    rigger = Rigger.load(ckpt)
    sequences = run_test_sequences(cfg.to_dict(), log=log)
    result = evaluate(rigger, sequences, max_targets=max_targets, resolution=resolution, log=log)
    sanity = blob_sanity(rigger, sequences, max_targets)
    history = summary["history"]
    train_minutes = sum(h.get("wall_s", 0.0) for h in history) / 60
    models_dir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(ckpt, models_dir / f"{name}.safetensors")
    # A sample the model never saw for demos and the add-on's users: the first test source,
    # of an identity held out whole when the run has one.
    unseen = [s for s in sequences if s.name.split("/")[0] in set(cfg.test_identities)]
    (unseen or sequences)[0].frames[0].mesh.export(models_dir / f"{name}.sample.ply")
    meta = dict(rigger.metadata)
    meta["parameters"] = f"{rigger.model.num_parameters():,}"
    meta["model_config"] = rigger.cfg.to_dict()
    numbers = {"name": name, "command": command, "evaluation": result, "blob_sanity": sanity,
               "max_targets": max_targets, "resolution": resolution, "train_minutes": train_minutes,
               "weights_sha256": summary["weights_sha256"]}
    (models_dir / f"{name}.json").write_text(json.dumps(numbers, indent=1))
    trained_on = meta.get("hardware") or f"{hardware()} (read when shipping; the run did not record it)"
    write_card(models_dir / f"{name}.md", name, command, meta, history, result, sanity, train_minutes, trained_on)
    size = (models_dir / f"{name}.safetensors").stat().st_size / 1e6
    log(f"[ship] {name}: {models_dir / name}.safetensors ({size:.1f} MB), .json, .md "
        f"in {(time.perf_counter() - t0) / 60:.1f} min")
    return numbers


def reevaluate(models_dir: Path, name: str, n_sequences: int = 2, log=print) -> tuple[dict, dict]:
    """Evaluate a published model again on the first test sequences of its card, with the
    card's settings. -> (card's per-sequence numbers, fresh ones), for drift checks."""
    card = json.loads((models_dir / f"{name}.json").read_text())
    rigger = Rigger.load(models_dir / f"{name}.safetensors")
    sequences = run_test_sequences(rigger.metadata["train_config"], log=log)[:n_sequences]
    fresh = evaluate(rigger, sequences, card["max_targets"], card["resolution"], log=log)["sequences"]
    return {k: card["evaluation"]["sequences"][k] for k in fresh}, fresh


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("name", help="the model's name: canor_core.load(name) finds it")
    parser.add_argument("--preset", choices=sorted(TRAIN_PRESETS), default="tiny")
    parser.add_argument("--config", help="a TOML file of TrainConfig fields")
    parser.add_argument("--models-dir", default=str(MODELS_DIR))
    parser.add_argument("--max-targets", type=int, default=6, help="target frames per test sequence")
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("overrides", nargs="*", help="key=value TrainConfig overrides")
    args = parser.parse_intermixed_args(argv)
    try:
        cfg = build_config(args.preset, args.config, parse_overrides(args.overrides))
    except (ValueError, TypeError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    command = "python -m training.ship " + shlex.join(argv)
    ship(args.name, cfg, command, Path(args.models_dir), args.max_targets, args.resolution)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
