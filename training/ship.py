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
  learning curve, the evaluation table next to the baselines, blob sanity, and the card's notes
  (written by hand: ``docs/cards/<name>.md``, pinned to the weights they were written for by a
  first line ``<!-- weights: <sha256 prefix> -->``; notes pinned to other weights are left out).

``--card-only`` writes the card again from the published files (the checkpoint's metadata and
``<name>.json``) and the notes, measuring nothing: for a change of the notes or of the card's
layout. (A JSON shipped before it kept the test split's names and frame count gets them, read once.)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import re
import shlex
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from canor_core import CanorConfig, Rigger
from canor_core.checkpoint import read_checkpoint, write_checkpoint
from canor_core.errors import CanorError
from canor_core.inference import MODELS_DIR, Normalization, tracker_options

from .evaluate import (
    METHOD_NAMES,
    EvalFrame,
    EvalSequence,
    evaluate,
    keep_paragraph,
    markdown_table,
    mean_rows,
    part_shares,
    procedural_identity_frames,
    protocol,
    run_test_sequences,
)
from .geometry import nearest_parts
from .train import TRAIN_PRESETS, TrainConfig, build_config, parse_overrides, run_history, train, weights_digest

# The cards' notes, written by hand: docs/cards/<name>.md, put at the end of the card under
# NOTES_HEADING when their first line pins the card's weights (NOTES_PIN).
NOTES_DIR = Path(__file__).resolve().parent.parent / "docs" / "cards"
NOTES_HEADING = "## Notes (written by hand: the bars, what was tried, the next lever)"
NOTES_PIN = re.compile(r"<!-- weights: ([0-9a-f]{12,64}) -->")


def _apply(frames: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Rigid frames (K, 4, 4) applied to points (K, 3)."""
    return np.einsum("kij,kj->ki", frames[:, :3, :3], points) + frames[:, :3, 3]


def blob_sanity(rigger: Rigger, sequences: list[EvalSequence], max_targets: int | None = None,
                identities: list[EvalFrame] | None = None) -> dict:
    """Are the blobs used, and does each follow one part across poses and identities?

    * opacity: over the test sources' rigs, the share of blobs that are neither off
      (o < 0.05) nor saturated (o > 0.95), and the spread of o;
    * anchor drift, across poses: each blob is anchored at the source to what it sits on and
      carried with it to each target; how far the blob's regressed center lands from there,
      in units of the source's bounding-box side (0 = glued to its part). The anchor is the
      nearest ground-truth part's rigid frame for procedural frames (``EvalFrame.parts``),
      else the nearest source vertex, for sequences whose frames share the source's vertices
      (skinned clips);
    * parts held: on each test identity with ground-truth parts (procedural parts, or the
      dominant bones of a skinned file), the parts nearest a blob centre at rest;
    * part agreement, across identities (``identities``: one frame per identity with parts;
      default the test identities' first sources): for each blob the share of identities
      where it sits on its most common part.
    """
    opacity, drift = [], []
    rest_locations: dict[int, np.ndarray] = {}  # by id of the frame's mesh: each source rigged once

    def rest_of(frame: EvalFrame) -> np.ndarray:
        if id(frame.mesh) not in rest_locations:
            rest_locations[id(frame.mesh)] = rigger.rig(frame.mesh).rest_pose().location
        return rest_locations[id(frame.mesh)]

    for seq in sequences:
        source = seq.frames[0]
        rig = rigger.rig(source.mesh)
        norm = Normalization.of_shape(source.mesh.vertices, source.mesh.faces)  # as the rig reads it
        opacity.append(rig.opacity())
        by_parts = source.parts is not None
        targets = [t for t in range(1, len(seq.frames))  # frames of one skinned mesh (not marching cubes)
                   if by_parts or np.array_equal(seq.frames[t].mesh.faces, source.mesh.faces)]
        if max_targets and len(targets) > max_targets:
            targets = [targets[i] for i in np.linspace(0, len(targets) - 1, max_targets).round().astype(int)]
        x0 = rest_locations[id(source.mesh)] = rig.rest_pose().location  # (K, 3) object space
        if by_parts:
            anchor = nearest_parts(x0, source.parts.segments)
            local = _apply(np.linalg.inv(source.parts.frames[anchor]), x0)  # blob centers in their parts' frames
        else:
            anchor = np.linalg.norm(source.mesh.vertices[None] - x0[:, None], axis=-1).argmin(1)
            offset = x0 - source.mesh.vertices[anchor]
        for t in targets:
            frame = seq.frames[t]
            carried = (_apply(frame.parts.frames[anchor], local) if by_parts
                       else frame.mesh.vertices[anchor] + offset)
            xt = rigger.pose_of(frame.mesh, rig).location
            drift.append(np.linalg.norm(norm.to_normalized(xt) - norm.to_normalized(carried), axis=1))  # (K,)
    o = np.concatenate(opacity)
    out = {"opacity": {"mean": float(o.mean()), "min": float(o.min()), "max": float(o.max()),
                       "share_used": float(((o > 0.05) & (o < 0.95)).mean()), "blobs": int(o.size)}}
    if drift:
        d = np.stack(drift)  # (frames, K)
        per_blob = d.mean(0)
        out["anchor_drift"] = {"mean": float(d.mean()), "median_blob": float(np.median(per_blob)),
                               "worst_blob": float(per_blob.max()), "frames": int(d.shape[0]),
                               "anchor": "part" if sequences[0].frames[0].parts is not None else "vertex"}
    # Ground-truth parts (procedural parts, or the skin's dominant bones): which parts hold a
    # blob at rest on each identity with a test clip (its first test source), and does a blob
    # keep its part across identities.
    first_of: dict[str, EvalFrame] = {}
    for seq in sequences:
        first_of.setdefault(seq.name.rsplit("/", 1)[0], seq.frames[0])
    sources = {k: f for k, f in first_of.items() if f.part_names is not None}
    if sources:
        held = {k: f.parts_held(rest_of(f)) for k, f in sources.items()}
        out["parts_held"] = {"identities": len(held), "per_identity": held,
                             "share": part_shares(list(held.values()), [f.part_names for f in sources.values()])}
    frames, of = ((identities, "all identities") if identities else
                  (list(sources.values()), "test sources") if len(sources) > 1 else (None, None))
    if frames:
        names = list(dict.fromkeys(n for f in frames for n in f.part_names))  # by name: skins may differ by a bone
        anchors = np.stack([[names.index(f.part_names[i]) for i in f.part_of(rest_of(f))]
                            for f in frames])  # (identities, K)
        modes = [np.bincount(col, minlength=len(names)).argmax() for col in anchors.T]
        share = (anchors == np.array(modes)[None]).mean(0)  # (K,)
        out["part_agreement"] = {"identities": len(frames), "of": of, "mean": float(share.mean()),
                                 "min_blob": float(share.min()), "parts": [names[m] for m in modes],
                                 "per_blob": [round(float(x), 3) for x in share]}
    return out


def training_chain(meta: dict, history: list[dict]) -> list[dict]:
    """The runs that made a checkpoint, oldest first: its warm starts (``init_from``, nested)
    then the run itself. Each: {"train_config", "history", "step", "hardware"}, the warm
    starts also "weights_sha256" (see ``training.train.warm_start_record``)."""
    runs, parent = [], meta.get("init_from")
    while parent:
        runs.insert(0, parent)
        parent = parent.get("init_from")
    return runs + [{"train_config": meta["train_config"], "history": history, "step": meta.get("step"),
                    "hardware": meta.get("hardware")}]


def train_command(train_config: dict, note: str = "") -> str:
    """The ``python -m training.train`` command that runs a config: its preset plus every
    field that differs from the preset's value, then ``note`` as a comment. A field this
    version's ``TrainConfig`` (or, in ``model``, ``CanorConfig``) no longer has (a run recorded
    by an older commit) cannot be passed, so it goes in the comment too, and the command still
    runs."""
    preset = train_config.get("preset", "tiny")
    defaults = json.loads(json.dumps(build_config(preset).to_dict()))  # as a checkpoint records it (lists)

    def arg(k: str, v) -> str:
        return f"{k}={v if isinstance(v, str) else json.dumps(v, separators=(',', ':'))}"

    config = dict(train_config)
    gone = [arg(k, config.pop(k)) for k in list(config) if k != "preset" and k not in defaults]
    if isinstance(config.get("model"), dict):
        known = {f.name for f in dataclasses.fields(CanorConfig)}
        gone += [arg(f"model.{k}", v) for k, v in config["model"].items() if k not in known]
        config["model"] = {k: v for k, v in config["model"].items() if k in known}
    args = [arg(k, v) for k, v in config.items() if k != "preset" and defaults[k] != v]
    comment = "; ".join(filter(None, [note, f"recorded, no longer a field: {' '.join(gone)}" if gone else ""]))
    return "python -m training.train " + shlex.join(["--preset", preset, *args]) + (f"  # {comment}" if comment else "")


def _learning_curve(chain: list[dict]) -> str:
    rows, wall, offset = [], 0.0, 0
    for run, record in enumerate(chain, 1):
        for h in record["history"]:
            wall += h.get("wall_s", 0.0)
            if "val_iou" in h:
                rows.append(f"| {run} | {offset + h['step']} | {wall / 60:.1f} | {h['val_iou']:.4f} "
                            f"| {h['val_iou_unchanged']:.4f} |")
        offset += record["train_config"]["steps"]
    return ("| run | step (all runs) | wall (min, all runs) | val IoU | source unchanged |\n|---|---|---|---|---|\n"
            + "\n".join(rows))


def hardware() -> str:
    device = (torch.cuda.get_device_name(0) if torch.cuda.is_available() else
              f"CPU ({os.cpu_count()} cores, {platform.machine()})")
    return f"{device}, torch {torch.__version__}, Python {platform.python_version()}"


def deviations(model_config: dict, train_config: dict | None = None) -> str:
    """The card's line naming where the model and its training depart from the paper."""
    out = []
    if model_config.get("local_k"):
        out.append(f"a local-detail path (`local_k` = {model_config['local_k']}: each occupancy query also attends "
                   "to its nearest source points, carried to the pose by the blobs, with their point features; "
                   "ablation in docs/experiments/2026-12-14-local-path.md)")
    if model_config.get("augment_freqs") is not None:
        out.append(f"{model_config['augment_freqs']} octaves of γ(local) in the augmented blob features "
                   f"(the paper's encoding has {model_config.get('pe_freqs')})")
    if model_config.get("point_normals"):
        out.append("surface samples with their unit normals (`point_normals`: the encoder embeds them, and the "
                   "local path reads each neighbour's normal and the query's signed distance to its tangent plane; "
                   "the mesh's faces must be wound consistently; ablation in "
                   "docs/experiments/2026-12-14-normals.md)")
    if model_config.get("relative_rotation"):
        out.append("a rotation head that reads the attended points about their centroid (`relative_rotation`: "
                   "W · γ(P − centroid), so a part read at a new place reads as it did; "
                   "docs/experiments/2026-12-15-turned-bodies.md)")
    if (train_config or {}).get("lambda_cover"):
        out.append(f"the voxel-weight regularizer also at the training queries (`lambda_cover` = "
                   f"{train_config['lambda_cover']}: the blob kernels must match the occupancy near the surface, "
                   "which makes the radii train and puts a blob on every part; "
                   "ablation in docs/experiments/2026-12-14-cover-term.md)")
    if (train_config or {}).get("lambda_reach"):
        out.append(f"a surface-reach term (`lambda_reach` = {train_config['lambda_reach']}: the mean distance from "
                   "the surface samples to the nearest blob centre, so that thin parts draw blobs of their own; "
                   "ablation in docs/experiments/2026-12-14-reach-term.md)")
    if (train_config or {}).get("lambda_skin"):
        tracked = train_config.get("skin_tracks")
        out.append(f"a skinning term (`lambda_skin` = {train_config['lambda_skin']}: the source frame's surface "
                   "points carried to the target's pose by blob skinning, against where the target has them: "
                   + (f"{tracked} points a pair followed through the clip's frames (`skin_tracks`), their mean "
                      "distance from their true places" if tracked else
                      "the Chamfer distance to the target's own samples")
                   + "; ablation in docs/experiments/2026-12-14-characters.md)")
    if (train_config or {}).get("stretch"):
        out.append(f"stretch augmentation (`stretch` = {train_config['stretch']}: each training pair is stretched "
                   "along x, y and z by its own factors, a new identity; "
                   "ablation in docs/experiments/2026-12-15-stag-legs.md)")
    if (train_config or {}).get("turn"):
        out.append(f"turn augmentation (`turn` = {train_config['turn']}°, `turn_share` = "
                   f"{train_config.get('turn_share', 0.5)}: that share of the training pairs has its target frame "
                   "turned as a whole about a random axis, so that every blob must turn with it"
                   + (f", held to it by a turn-consistency term (`lambda_turn` = {train_config['lambda_turn']}: the "
                      "blobs read from a turned frame must be those of the upright frame, turned)"
                      if train_config.get("lambda_turn") else "")
                   + "; ablation in docs/experiments/2026-12-15-turned-bodies.md)")
    return f"* Deviations from the paper: {'; '.join(out)}.\n" if out else ""


def support_line(protocol: dict) -> str:
    """The card's sentence on the decoded field's support (an inference deviation), if any."""
    if protocol.get("support") is None:
        return ""
    return (f" The decoded shape is faded out farther than {protocol['support']} (normalized units) from the "
            "source surface carried to the pose by the blobs and outside the posed blobs (`Rigger.support`, a "
            "deviation: it removes floaters; docs/experiments/2026-12-14-support.md).")


def draws_line(protocol: dict) -> str:
    """The card's sentence on averaged blobs and fields (inference deviations), if the protocol used them."""
    draws, fields = protocol.get("blob_draws", 1), protocol.get("field_draws", 1)
    line = "" if draws == 1 else (
        f" Rig and target blobs are the mean of {draws} draws of surface samples (`Rigger.draws`, a "
        "deviation: one draw's sampling noise moves every blob; docs/experiments/2026-12-14-blob-draws.md).")
    if fields > 1:
        line += (f" The decoded occupancy is the mean of the decoder's with the point features of each of the rig's "
                 f"first {fields} draws (`Rigger.field_draws`, a deviation: one draw's sampling noise puts fragments "
                 "into the surface; docs/experiments/2026-12-17-field-draws.md).")
    return line


def write_card(path: Path, name: str, command: str, meta: dict, chain: list[dict], result: dict, sanity: dict,
               train_minutes: float, hardware: str, notes: str | None = None) -> None:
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
    if cfg.get("mix_category"):
        source += (f"; mixed into the training pairs (a deviation, {cfg['mix_share']:.0%} of them): the train "
                   f"identities of {cfg['mix_identities']} procedural `{cfg['mix_category']}` identities "
                   f"(validation and test are the real data only)")
    op = sanity["opacity"]
    drift = sanity.get("anchor_drift")
    anchored_to = ("its nearest ground-truth part, carried rigidly with the part's frame"
                   if drift and drift.get("anchor") == "part" else "its nearest source vertex")
    drift_line = (f"* Anchor drift across poses over {drift['frames']} test frames (each blob anchored at the source "
                  f"to {anchored_to}; distance from the regressed center, bounding-box sides): mean "
                  f"{drift['mean']:.4f}, median blob {drift['median_blob']:.4f}, worst blob {drift['worst_blob']:.4f}."
                  if drift else "* Anchor drift: not measured (the test frames do not share the source's vertices).")
    agree = sanity.get("part_agreement")
    if agree:
        frames_of = (f"first frame of each of {agree['identities']} identities, all splits"
                     if agree.get("of", "all identities") == "all identities" else
                     f"first test source of each of {agree['identities']} identities with a test clip")
        drift_line += (f"\n* Part agreement across identities ({frames_of}; parts by name): a blob sits on its "
                       f"most common part in {100 * agree['mean']:.0f}% "
                       f"of identities on average (least consistent blob {100 * agree['min_blob']:.0f}%). "
                       "Parts by blob: "
                       + ", ".join(f"{k} {part}" for k, part in enumerate(agree["parts"])) + ".")
    held = sanity.get("parts_held")
    if held:
        truth = ("the skin: each vertex's dominant bone, read to measure only" if cfg.get("data_dir")
                 else "the generator's parts")
        drift_line += (f"\n* Parts holding a blob at rest (a blob centre nearest to the part; ground truth from "
                       f"{truth}), share of the {held['identities']} identities with a test clip (the first test "
                       "source of each; a part counted over the identities that have it): "
                       + ", ".join(f"{n} {100 * v:.0f}%" for n, v in held["share"].items()) + ".")
    total_steps = sum(r["train_config"]["steps"] for r in chain)
    warm = ""
    if len(chain) > 1:
        steps = " + ".join(str(r["train_config"]["steps"]) for r in chain)
        labels = [f"run {i}: {r['train_config']['steps']} steps"
                  + (f", weights {r['weights_sha256'][:12]}" if r.get("weights_sha256") else "")
                  for i, r in enumerate(chain[:-1], 1)]
        earlier = "\n".join(train_command(r["train_config"], label)
                            for r, label in zip(chain[:-1], labels, strict=True))
        warm = f"""
It continues earlier runs (warm start, `init_from`; {steps} steps in all). They were made by:

```bash
{earlier}
```
"""
    protocol_lines = (f"Protocol: {json.dumps(result['protocol'])}.{support_line(result['protocol'])}"
                      f"{draws_line(result['protocol'])}")
    keep = keep_paragraph(result)
    if keep:
        protocol_lines += f"\n\n{keep}"
    if meta.get("tracker"):
        options = ", ".join(f"`{k}={json.dumps(v)}`" for k, v in meta["tracker"].items())
        protocol_lines += (f"\n\nKeep my mesh, here and in the add-on, is the tracker with this model's own options: "
                           f"{options} (the checkpoint's metadata \"tracker\", set by `--tracker`).")
    text = f"""# CANOR model card: `{name}`

Load it with `canor_core.load("{name}")` (or pick it in the add-on's model list).

## How it was made

```bash
{command}
```
{warm}
* Training config (`training.train.TrainConfig`): `{json.dumps(cfg)}`
* Model (`canor_core.CanorConfig`): `{model_cfg}`, {meta['parameters']} parameters, {total_steps} steps.
{deviations(meta['model_config'], cfg)}* Data: {source}.
{split_lines}
* Training time: {train_minutes:.1f} min on {hardware}.

## Learning curve (validation gauge, `training.train.validate`)

{_learning_curve(chain)}

## Evaluation on the held-out test split (`training.evaluate`, the paper's protocol)

{markdown_table(result)}

{protocol_lines}

## Blob sanity

* Opacity over {op['blobs']} blobs of the test sources: mean {op['mean']:.3f}, min {op['min']:.3f},
  max {op['max']:.3f}; {100 * op['share_used']:.0f}% neither off (< 0.05) nor saturated (> 0.95).
{drift_line}
"""
    if notes and notes.strip():
        text += f"\n{NOTES_HEADING}\n\n{notes.strip()}\n"
    path.write_text(text)


def split_notes(text: str) -> tuple[str | None, str]:
    """A card's notes -> (the weights digest prefix their first line pins, or None; the notes
    after that line)."""
    first, _, body = text.partition("\n")
    match = NOTES_PIN.fullmatch(first.strip())
    return (match.group(1), body) if match else (None, body)


def notes_pin(path: Path) -> str | None:
    """The weights digest (a prefix) a card's notes file pins on its first line, or None."""
    return split_notes(path.read_text())[0]


def read_notes(name: str, weights_sha256: str, notes_dir: Path | None = None, log=print) -> str | None:
    """The notes of ``name``'s card (``<notes_dir>/<name>.md``, ``NOTES_DIR`` by default) without
    their pin line, or None where there are none or they are pinned to other weights (said in
    the log: a candidate shipped under the bundled model's name does not get its notes)."""
    path = (NOTES_DIR if notes_dir is None else notes_dir) / f"{name}.md"
    if not path.is_file():
        return None
    pin, body = split_notes(path.read_text())
    if pin is None or not weights_sha256.startswith(pin):
        log(f"[ship] {name}: the notes {path} are left out of this card: they are pinned to "
            f"{'no weights' if pin is None else f'weights {pin}'}, the card is of weights {weights_sha256[:12]} "
            f"(pin them with a first line <!-- weights: {weights_sha256[:12]} --> once they are true of these)")
        return None
    return body


def publish_card(models_dir: Path, name: str, rigger: Rigger, numbers: dict, history: list[dict],
                 notes_dir: Path | None = None, log=print) -> Path:
    """Write ``<name>.md`` into ``models_dir``: the card of ``numbers`` (the content of
    ``<name>.json``) for ``rigger``'s weights, with the training chain its metadata records and
    ``history`` as its last run's learning curve. -> the card's path."""
    meta = dict(rigger.metadata)
    meta["data"] = {**meta["data"], "test": numbers["test_split"]}
    meta["parameters"] = f"{rigger.model.num_parameters():,}"
    meta["model_config"] = rigger.cfg.to_dict()
    meta["tracker"] = rigger.tracker_options
    chain = training_chain(rigger.metadata, history)
    trained_on = meta.get("hardware") or numbers.get("trained_on") or "hardware not recorded"
    path = models_dir / f"{name}.md"
    write_card(path, name, numbers["command"], meta, chain, numbers["evaluation"], numbers["blob_sanity"],
               numbers["train_minutes"], trained_on,
               read_notes(name, numbers["weights_sha256"], notes_dir, log))
    return path


def published_evaluation(models_dir: Path, name: str, weights_sha256: str, sequences: list[EvalSequence],
                         max_targets: int | None, resolution: int, measured_by: dict | None = None) -> dict | None:
    """The evaluation on the published card of ``name`` if it measured these very weights on
    this test split with these settings (and, given ``measured_by``, under that protocol), else None."""
    path = models_dir / f"{name}.json"
    if not path.exists():
        return None
    card = json.loads(path.read_text())
    same = (card.get("weights_sha256") == weights_sha256 and card.get("max_targets") == max_targets
            and card.get("resolution") == resolution
            and list(card["evaluation"]["sequences"]) == [s.name for s in sequences])
    if same and measured_by is not None:
        same = card["evaluation"].get("protocol") == measured_by
    return card["evaluation"] if same else None


def ship(name: str, cfg: TrainConfig, command: str, models_dir: Path, max_targets: int | None = 6,
         resolution: int = 128, log=print, reuse_evaluation: bool = False, notes_dir: Path | None = None,
         tracker: dict | None = None) -> dict:
    """Train (or resume), evaluate, and publish ``name`` into ``models_dir``. -> the card's numbers
    ``reuse_evaluation``: keep the published card's evaluation when it measured the same
    weights on the same split (blob skinning, keep my mesh and blob sanity are measured again
    and the card rewritten). ``tracker``: the model's own keep-my-mesh options (``SurfaceTracker``'s,
    chosen on its validation split), written into the published checkpoint's metadata, where the
    add-on reads them; the card measures keep my mesh with them."""
    t0 = time.perf_counter()
    summary = train(cfg, log=log)
    if summary["step"] != cfg.steps:
        raise RuntimeError(f"training stopped at step {summary['step']} of {cfg.steps}")
    ckpt = Path(cfg.out_dir) / "checkpoint.safetensors"
    rigger = Rigger.load(ckpt)
    rigger.tracker_options = tracker_options(tracker, "the tracker options")
    sequences = run_test_sequences(cfg.to_dict(), log=log)
    result = (published_evaluation(models_dir, name, summary["weights_sha256"], sequences, max_targets, resolution,
                                   protocol(rigger, max_targets, resolution))
              if reuse_evaluation else None)
    if result is not None:
        # The bake and blob skinning are the add-on's deformation code, which can change while
        # the weights do not: those columns are always measured again, side by side. The decoded
        # re-pose and the unchanged source are the weights' and the data's alone under the same
        # protocol (its inference settings also place the IoU points: a card measured under
        # another is measured again whole).
        again = ("blob_skinning", "keep_my_mesh")
        log(f"[ship] {name}: the published evaluation measured these weights on this split; kept, "
            f"with {', '.join(METHOD_NAMES[m] for m in again)} measured again")
        fresh = evaluate(rigger, sequences, max_targets, resolution, log=log, methods=again)
        rows = {seq: row | fresh["sequences"][seq] for seq, row in result["sequences"].items()}
        result = {**result, "sequences": rows, "mean": mean_rows(rows), "protocol": fresh["protocol"]}
    else:
        result = evaluate(rigger, sequences, max_targets=max_targets, resolution=resolution, log=log)
    identities = None if cfg.data_dir else procedural_identity_frames(cfg.category, cfg.n_identities)
    sanity = blob_sanity(rigger, sequences, max_targets, identities)
    chain = training_chain(rigger.metadata, summary["history"])
    train_minutes = sum(h.get("wall_s", 0.0) for run in chain for h in run["history"]) / 60
    models_dir.mkdir(parents=True, exist_ok=True)
    if rigger.tracker_options:  # the weights as trained, with the model's tracker options beside them
        document, tensors = read_checkpoint(ckpt)
        write_checkpoint(models_dir / f"{name}.safetensors", document | {
            "metadata": document["metadata"] | {"tracker": rigger.tracker_options}}, tensors)
    else:
        shutil.copyfile(ckpt, models_dir / f"{name}.safetensors")
    # A sample the model never saw for demos and the add-on's users: the first test source,
    # of an identity held out whole when the run has one.
    unseen = [s for s in sequences if s.name.split("/")[0] in set(cfg.test_identities)]
    (unseen or sequences)[0].frames[0].mesh.export(models_dir / f"{name}.sample.ply")
    # The test split as evaluated now (a run trained before the split's definition changed
    # recorded another; test identities are held out whole, so its training is unaffected).
    numbers = {"name": name, "command": command, "evaluation": result, "blob_sanity": sanity,
               "max_targets": max_targets, "resolution": resolution, "train_minutes": train_minutes,
               "weights_sha256": summary["weights_sha256"], "test_split": split_record(sequences)}
    if not rigger.metadata.get("hardware"):
        numbers["trained_on"] = f"{hardware()} (read when shipping; the run did not record it)"
    publish_card(models_dir, name, rigger, numbers, summary["history"], notes_dir, log)
    (models_dir / f"{name}.json").write_text(json.dumps(numbers, indent=1))
    size = (models_dir / f"{name}.safetensors").stat().st_size / 1e6
    log(f"[ship] {name}: {models_dir / name}.safetensors ({size:.1f} MB), .json, .md "
        f"in {(time.perf_counter() - t0) / 60:.1f} min")
    return numbers


def split_record(sequences: list[EvalSequence]) -> dict:
    """What a card records of its test split: its sequences' names and counts."""
    return {"sequences": len(sequences), "frames": sum(len(s.frames) for s in sequences),
            "names": [s.name for s in sequences]}


CARD_KEYS = ("command", "evaluation", "blob_sanity", "train_minutes", "weights_sha256")


def rewrite_card(models_dir: Path, name: str, notes_dir: Path | None = None, log=print) -> Path:
    """Write ``name``'s card again from its published files and its notes, measuring nothing.
    -> the card's path. The card's JSON must be of the checkpoint beside it. A JSON shipped
    before it kept the test split's record gets it, read once from the data."""
    ckpt, card_json = models_dir / f"{name}.safetensors", models_dir / f"{name}.json"
    for path in (ckpt, card_json):
        if not path.is_file():
            raise CanorError(f"{path} does not exist: ship {name} first (python -m training.ship {name} ...)")
    try:
        numbers = json.loads(card_json.read_text())
    except ValueError as exc:
        raise CanorError(f"{card_json} is not a card's JSON: {exc}") from None
    missing = [k for k in CARD_KEYS if not isinstance(numbers, dict) or k not in numbers]
    if missing:
        raise CanorError(f"{card_json} lacks {', '.join(missing)}: ship {name} again to write its card")
    rigger = Rigger.load(ckpt)
    if numbers["weights_sha256"] != weights_digest(rigger.model):
        raise CanorError(f"{card_json} was measured on other weights than {ckpt}: ship {name} again")
    keep_split = "test_split" not in numbers
    if keep_split:
        sequences = run_test_sequences(rigger.metadata["train_config"], log=log)
        if [s.name for s in sequences] != list(numbers["evaluation"]["sequences"]):
            raise CanorError(f"{card_json} was measured on another test split than its config reads now: "
                             f"ship {name} again")
        numbers["test_split"] = split_record(sequences)
    path = publish_card(models_dir, name, rigger, numbers, run_history(ckpt, rigger.metadata), notes_dir, log)
    if keep_split:
        card_json.write_text(json.dumps(numbers, indent=1))
    log(f"[ship] {name}: {path} written again from {ckpt.name} and {card_json.name} (nothing measured)")
    return path


def reevaluate(models_dir: Path, name: str, n_sequences: int = 2, log=print) -> tuple[dict, dict]:
    """Evaluate a published model again on the first test sequences of its card, with the
    card's settings. -> (card's per-sequence numbers, fresh ones), for drift checks."""
    card = json.loads((models_dir / f"{name}.json").read_text())
    measured = card["evaluation"]["protocol"]  # the inference settings the card was measured with
    rigger = Rigger.load(models_dir / f"{name}.safetensors", support=measured.get("support"),
                         draws=measured.get("blob_draws", 1), turns=measured.get("centre_turns"),
                         field_draws=measured.get("field_draws", 1))
    sequences = run_test_sequences(rigger.metadata["train_config"], log=log, limit=n_sequences)
    meshing = {"slope": measured.get("mesh_slope"), "edge_steps": measured.get("mesh_edge_steps", 0),
               "fit": measured.get("mesh_fit", False)}
    fresh = evaluate(rigger, sequences, card["max_targets"], card["resolution"], log=log,
                     meshing=meshing)["sequences"]
    return {k: card["evaluation"]["sequences"][k] for k in fresh}, fresh


def recorded_args(argv: list[str]) -> list[str]:
    """The arguments a card records as how its model was made: all but where the card was written
    (``--models-dir``) and ``--reuse-evaluation``. A candidate shipped into another models folder
    is published by copying its four files into ``canor_core/models``; its card then reads the same
    as one shipped there directly."""
    kept, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--models-dir":
            skip = True
        elif a != "--reuse-evaluation" and not a.startswith("--models-dir="):
            kept.append(a)
    return kept


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("name", help="the model's name: canor_core.load(name) finds it")
    parser.add_argument("--preset", choices=sorted(TRAIN_PRESETS), help="a training preset (default: tiny)")
    parser.add_argument("--config", help="a TOML file of TrainConfig fields")
    parser.add_argument("--models-dir", default=str(MODELS_DIR))
    parser.add_argument("--max-targets", type=int, help="target frames per test sequence (default: 6)")
    parser.add_argument("--resolution", type=int, help="marching-cubes resolution of the decoded shapes (default: 128)")
    parser.add_argument("--reuse-evaluation", action="store_true",
                        help="keep the published evaluation if it measured these weights (blob skinning and keep "
                             "my mesh are measured again; rewrites the card)")
    parser.add_argument("--card-only", action="store_true",
                        help="write the published model's card again from its files and its notes "
                             "(docs/cards/<name>.md), measuring nothing; takes no training or evaluation options")
    parser.add_argument("--tracker", action="append", default=[], metavar="KEY=VALUE",
                        help="one of the model's own keep-my-mesh options (SurfaceTracker's, e.g. strain_floor=0.05), "
                             "stored in the published checkpoint; repeat for more")
    parser.add_argument("overrides", nargs="*", help="key=value TrainConfig overrides")
    args = parser.parse_intermixed_args(argv)
    if args.card_only:
        given = [flag for flag, value in (("--preset", args.preset), ("--config", args.config),
                                          ("--max-targets", args.max_targets), ("--resolution", args.resolution),
                                          ("--reuse-evaluation", args.reuse_evaluation or None),
                                          ("--tracker", args.tracker or None))
                 if value is not None] + args.overrides
        if given:
            print(f"error: --card-only writes the published card again, measuring nothing: it takes no "
                  f"training or evaluation options ({' '.join(given)})", file=sys.stderr)
            return 2
        try:
            rewrite_card(Path(args.models_dir), args.name)
        except (CanorError, OSError, ValueError) as exc:  # a data folder gone, unreadable files
            print(f"error: {exc}", file=sys.stderr)
            return 2
        return 0
    args.preset = args.preset or "tiny"
    args.max_targets = 6 if args.max_targets is None else args.max_targets
    args.resolution = 128 if args.resolution is None else args.resolution
    try:
        cfg = build_config(args.preset, args.config, parse_overrides(args.overrides))
        tracker = tracker_options(parse_overrides(args.tracker), "--tracker options")
    except (ValueError, TypeError, OSError, CanorError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    command = "python -m training.ship " + shlex.join(recorded_args(argv))  # as made
    try:
        ship(args.name, cfg, command, Path(args.models_dir), args.max_targets, args.resolution,
             reuse_evaluation=args.reuse_evaluation, tracker=tracker)
    except CanorError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
