"""Train a CANOR category model (paper section 3.4 / 4.1).

    python -m training.train --preset tiny out_dir=runs/quadruped-tiny
    python -m training.train --config my.toml steps=20000 model.dim=128
    torchrun --nproc_per_node 2 -m training.train --preset tiny   # data-parallel (gloo / NCCL)

Pairs of frames of one sequence: identity (s, o, f) and point features from frame M, pose
(x, r) from frame M', supervised with M' occupancy. Loss: BCE + λ_vox · L_vox. Near-surface
ratio α_ns on the paper's schedule, scaled to the run's length. AdamW + one-cycle (linear).
The run checkpoints to ``out_dir`` and resumes from it exactly when started again.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from canor_core import PRESETS, CanorConfig, CanorModel, load_checkpoint, save_checkpoint
from canor_core.blobs import Blobs
from canor_core.errors import CanorError, ConfigError

from .data import VAL_CLIPS, CategoryData, PairSampler, SampleSpec, load_mesh_category, load_procedural
from .losses import canor_loss, turn_consistency_loss
from .state import load_train_state, read_train_state, save_train_state


@dataclass
class TrainConfig:
    """One training run. Every field can be set from a TOML file or a key=value override."""

    preset: str = "tiny"  # model preset (canor_core.PRESETS), refined by `model`
    model: dict = field(default_factory=dict)  # CanorConfig field overrides, e.g. {"dim": 128}
    category: str = "quadruped"  # a procedural category (training.procedural.CATEGORIES)
    data_dir: str | None = None  # or a folder of real sequences (training.mesh_io); then category = its name
    test_identities: list = field(default_factory=list)  # real data: identities held out whole for test
    frame_step: int = 1  # real data: keep every n-th frame of each clip
    test_clips: int | None = None  # real data: a held-out identity's longest clips tested (None: all)
    test_seen_clips: bool = True  # real data: every other identity's longest clip is also tested
    # real data: the clip of each training identity that validates: "longest" (its longest
    # left after any test clip), or "spread" (the identities take turns over the motions, so
    # no motion is kept out of training whole; training.data.split_mesh_sequences)
    val_clips: str = "longest"
    n_identities: int = 20  # identities generated; split 80/10/10 by identity
    # Procedural identities mixed into real data's training pairs (a deviation; None = off): the
    # train identities of this procedural category (of mix_identities generated) join data_dir's
    # training sequences and make up a share mix_share of the pairs; validation and test stay real.
    mix_category: str | None = None
    mix_identities: int = 20
    mix_share: float = 0.25
    sequences_per_identity: int | None = None  # default: the category's own count
    max_frames: int | None = 24  # frames kept per sequence (None: all)
    cache_dir: str = "runs/cache"  # preprocessed sample pools; a second run costs no preprocessing
    data_workers: int = 2  # processes preprocessing sequences
    steps: int = 2000  # optimizer steps; every schedule is scaled to this
    batch_size: int = 8  # pairs per step (per process under torchrun)
    n_queries: int = 1024  # occupancy queries per pair
    lr: float = 5e-4  # peak learning rate of the one-cycle schedule (paper: 5e-4)
    weight_decay: float = 0.01
    pct_start: float = 0.05  # fraction of the run spent warming up to the peak rate
    grad_clip: float = 1.0  # max gradient norm
    lambda_vox: float = 0.1  # λ_vox of the voxel-weight regularizer
    # λ of L_vox taken at the training queries (a deviation; 0 = the paper's loss): see
    # training.losses.canor_loss.
    lambda_cover: float = 0.0
    # λ of L_reach, the mean distance from the target's surface samples to the nearest blob
    # centre (a deviation; 0 = off): see training.losses.surface_reach_loss.
    lambda_reach: float = 0.0
    # λ of L_skin, how far blob skinning carries the source's surface points from where the
    # target has them (a deviation; 0 = off): at skin_tracks, or a Chamfer distance between two
    # draws; see training.losses.skinning_loss.
    lambda_skin: float = 0.0
    # L_skin at this many surface tracks per pair (points followed through the frames of one
    # animated mesh, training.data.surface_tracks: the mean distance of each from its true place)
    # instead of the Chamfer distance of two draws (0). Real mesh sequences only.
    skin_tracks: int = 0
    # Stretch augmentation (a deviation; 0 = off): each training pair is stretched along x, y, z
    # by factors in [1 - stretch, 1 + stretch], a new identity for real data with few of them; see
    # training.data.PairSampler.
    stretch: float = 0.0
    # Turn augmentation (a deviation; 0 = off): a share turn_share of the training pairs has its
    # target frame turned as a whole by up to `turn` degrees about a random axis, so that every
    # blob must turn with it (a body on its side is rare in the clips); see training.data.PairSampler.
    turn: float = 0.0
    turn_share: float = 0.5
    # λ of L_turn (a deviation; 0 = off; needs turn > 0): the blobs read from a turned target must
    # be those read from the upright one, turned; see training.losses.turn_consistency_loss.
    lambda_turn: float = 0.0
    # α_ns schedule: ns_values[0] until ns_breaks[0]·steps, linear to ns_values[1] at
    # ns_breaks[1]·steps, then ns_values[2] (paper: 0 until 200k, 0.5 at 250k, 0.8, of 300k).
    ns_breaks: tuple[float, float] = (0.667, 0.833)
    ns_values: tuple[float, float, float] = (0.0, 0.5, 0.8)
    eval_every: int = 250  # validation every N steps (and at the end)
    ckpt_every: int = 250  # checkpoint every N steps (and at the end)
    log_every: int = 25
    val_frames: int = 6  # target frames per validation sequence
    seed: int = 0
    out_dir: str = "runs/tiny"
    device: str = "cpu"  # "cuda" under torchrun uses cuda:LOCAL_RANK
    bf16: bool = False  # bf16 autocast (GPU)
    threads: int | None = None  # torch CPU threads (default: torch's choice)
    # Warm start: a checkpoint (path or bundled model name) of the same model config whose
    # weights a fresh run starts from, with a new optimizer and schedule (fine-tuning, or
    # training on past a finished run). Ignored when out_dir already holds this run.
    init_from: str | None = None

    def model_config(self) -> CanorConfig:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown model preset {self.preset!r}; choose from {sorted(PRESETS)}")
        return PRESETS[self.preset].replace(**self.model)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown training config keys {unknown}")
        data = dict(data)
        for key in ("ns_breaks", "ns_values"):
            if key in data:
                data[key] = tuple(data[key])
        return cls(**data)


TRAIN_PRESETS: dict[str, dict[str, Any]] = {
    # Tests: seconds on one core.
    "test": {"preset": "test", "n_identities": 5, "sequences_per_identity": 1, "max_frames": 4,
             "steps": 40, "batch_size": 2, "n_queries": 256, "eval_every": 20, "ckpt_every": 20,
             "log_every": 10, "val_frames": 2, "lr": 3e-3, "ns_breaks": (0.3, 0.6)},
    # CPU: minutes to an hour on 2 cores.
    "tiny": {"preset": "tiny", "n_identities": 20, "max_frames": 24, "steps": 3000, "batch_size": 8,
             "n_queries": 1024, "lr": 1e-3, "ns_breaks": (0.3, 0.5)},
    # GPU: the standard model.
    "base": {"preset": "base", "n_identities": 60, "max_frames": None, "steps": 60000, "batch_size": 32,
             "n_queries": 2048, "eval_every": 2000, "ckpt_every": 2000, "log_every": 100},
}


def alpha_ns(step: int, cfg: TrainConfig) -> float:
    """The near-surface sampling ratio at a step (piecewise linear in the run's fraction)."""
    f = step / max(cfg.steps, 1)
    (b0, b1), (v0, v1, v2) = cfg.ns_breaks, cfg.ns_values
    if f < b0:
        return v0
    if f < b1:
        return v0 + (v1 - v0) * (f - b0) / (b1 - b0)
    return v2


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """key=value pairs (values parsed as JSON when they can be); 'model.dim=128' nests."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not key=value")
        key, raw = item.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        target = out
        *parents, last = key.split(".")
        for p in parents:
            target = target.setdefault(p, {})
        target[last] = value
    return out


def build_config(preset: str | None = None, config_file: str | None = None,
                 overrides: dict[str, Any] | None = None) -> TrainConfig:
    data: dict[str, Any] = {}
    for layer in (TRAIN_PRESETS[preset] if preset else {},
                  tomllib.loads(Path(config_file).read_text()) if config_file else {},
                  overrides or {}):
        for key, value in layer.items():
            if key == "model":
                data["model"] = {**data.get("model", {}), **value}
            else:
                data[key] = value
    return TrainConfig.from_dict(data)


class Distributed:
    """torchrun's environment, or a single process."""

    def __init__(self, device: str):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.enabled = self.world > 1
        local = int(os.environ.get("LOCAL_RANK", "0"))
        self.device = torch.device(f"cuda:{local}" if device == "cuda" and self.enabled else device)
        if self.enabled and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def close(self) -> None:
        if self.enabled and dist.is_initialized():
            dist.destroy_process_group()


def weights_digest(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def run_history(ckpt_path: Path, meta: dict) -> list[dict]:
    """A checkpoint's learning curve: from its run folder's training state when it is there
    (checkpoints of older runs kept only the last entry), else from its metadata."""
    state_path = Path(ckpt_path).with_name("train_state.safetensors")
    if state_path.exists():
        return read_train_state(state_path)[1]["extra"]["history"]
    return meta.get("history", [])


# Model config fields a warm start may change: none of the weights depends on them.
WARM_START_FREE = ("n_points",)
# ... and one it may raise: the decoder grows by layers that start as the identity (``load_grown``).
WARM_START_GROWS = ("decoder_layers",)


def load_grown(model: CanorModel, state_dict: dict[str, torch.Tensor]) -> int:
    """Load a warm start's weights into a model with as many decoder layers or more. The new
    layers, after the old ones, start as the identity: their attention and MLP output
    projections are zero, so each pre-norm residual block adds nothing, and the grown model
    computes what the warm start did (then training gives the layers their own work: net2net's
    function-preserving growth). -> how many layers were added."""
    prefix = "decoder.layers."
    old = len({k[len(prefix):].split(".")[0] for k in state_dict if k.startswith(prefix)})
    missing, unexpected = model.load_state_dict(state_dict, strict=False)
    new = {f"{prefix}{i}." for i in range(old, len(model.decoder.layers))}
    if unexpected or any(not any(k.startswith(p) for p in new) for k in missing):
        raise ConfigError(f"the warm start's weights do not fit this model (missing {missing[:4]}, "
                          f"unexpected {unexpected[:4]})")
    with torch.no_grad():
        for layer in model.decoder.layers[old:]:
            for linear in layer.residual_outputs():
                linear.weight.zero_()
                linear.bias.zero_()
    return len(model.decoder.layers) - old


@torch.no_grad()
def warm_start_record(init_from: str, model_cfg: CanorConfig) -> dict[str, Any]:
    """Load a warm-start checkpoint and describe it for the new run's metadata: what it was
    (weights digest, steps, training config, learning curve, hardware, its own warm start),
    so a model card can show the whole chain. -> that record plus its "state_dict"."""
    from canor_core.inference import resolve_model

    path = resolve_model(init_from)
    saved, meta = load_checkpoint(path)
    # How many surface samples the encoder reads changes no weight (a warm start may read more).
    # A warm start may also add decoder layers (``load_grown``), never take them away.
    same = saved.cfg.replace(**{k: getattr(model_cfg, k) for k in WARM_START_FREE + WARM_START_GROWS}) == model_cfg
    if model_cfg.decoder_layers < saved.cfg.decoder_layers:
        raise ConfigError(f"init_from={init_from}: model.decoder_layers={model_cfg.decoder_layers} is fewer decoder "
                          f"layers than the warm start's ({saved.cfg.decoder_layers}); a warm start may only add them")
    if not same:
        raise ConfigError(f"init_from={init_from}: its model config {saved.cfg.to_dict()} differs from this run's "
                         f"{model_cfg.to_dict()}; set the same preset and model overrides (a warm start may "
                         "read more surface samples, model.n_points, and add decoder layers, model.decoder_layers)")
    history = run_history(path, meta)
    record = {"checkpoint": str(init_from), "weights_sha256": weights_digest(saved), "step": meta.get("step"),
              "category": meta.get("category"), "train_config": meta.get("train_config"),
              "hardware": meta.get("hardware"), "history": history, "state_dict": saved.state_dict()}
    if "init_from" in meta:
        record["init_from"] = meta["init_from"]
    return record


def validate(model: CanorModel, data: CategoryData, cfg: TrainConfig, device) -> dict[str, float]:
    """The evaluation protocol on the validation sequences' pools: frame 0 is the source,
    later frames the targets; volumetric IoU at the sequence's uniform points in the
    decoder's cube (a cheap gauge; ``training.evaluate`` computes the paper's metrics),
    next to the source left unchanged, measured at the same points."""
    model.eval()
    n_p = model.cfg.n_points
    rng = np.random.default_rng(0)
    ious, unchanged = [], []

    def iou(a: np.ndarray, b: np.ndarray) -> float:
        return float((a & b).sum() / max((a | b).sum(), 1))

    for seq in data.splits["val"]:
        if seq.n_frames < 2:
            continue
        src = torch.from_numpy(seq.surface[0, rng.choice(seq.surface.shape[1], n_p, replace=False)])[None].to(device)
        enc = model.encode(src)
        targets = np.linspace(1, seq.n_frames - 1, min(cfg.val_frames, seq.n_frames - 1)).round().astype(int)
        for t in sorted(set(targets.tolist())):
            tgt = torch.from_numpy(seq.surface[t, rng.choice(seq.surface.shape[1], n_p, replace=False)])[None]
            blobs = enc["blobs"].with_pose(**model.encode(tgt.to(device))["blobs"].pose())
            dec = model.decode(blobs, enc["features"], source=(src, enc["blobs"]))
            queries = torch.from_numpy(seq.uniform[t])[None].to(device)
            pred = (model.occupancy(dec["tokens"], queries, local=dec["local"])[0] > 0).cpu().numpy()
            truth = seq.uniform_occ[t] > 0.5
            ious.append(iou(pred, truth))
            unchanged.append(iou(seq.uniform_occ[0] > 0.5, truth))
    model.train()
    if not ious:  # no validation sequence with two frames or more
        return {"val_iou": float("nan"), "val_iou_unchanged": float("nan")}
    return {"val_iou": float(np.mean(ious)), "val_iou_unchanged": float(np.mean(unchanged))}


TRACK_POOL = 2048  # surface tracks kept per sequence (skin_tracks draws from them)


def load_data(cfg: TrainConfig, log=print) -> CategoryData:
    spec = SampleSpec(normals=cfg.model_config().point_normals)
    if cfg.mix_category is not None:
        if not cfg.data_dir:
            raise ConfigError("mix_category mixes procedural identities into real data: set data_dir too")
        if not 0.0 < cfg.mix_share < 1.0:
            raise ConfigError(f"mix_share must be in (0, 1); got {cfg.mix_share!r}")
    if cfg.val_clips not in VAL_CLIPS:
        raise ConfigError(f"val_clips must be one of {', '.join(VAL_CLIPS)}; got {cfg.val_clips!r}")
    if cfg.val_clips != "longest" and not cfg.data_dir:
        raise ConfigError("val_clips picks the validation clips of real data: set data_dir (procedural "
                          "categories validate on identities of their own)")
    if cfg.skin_tracks and (not cfg.lambda_skin or not cfg.data_dir or cfg.mix_category is not None):
        raise ConfigError("skin_tracks takes L_skin at points followed through one animated mesh: it needs "
                          "lambda_skin > 0 and real mesh sequences (data_dir, no mix_category)")
    if cfg.data_dir:
        data, _ = load_mesh_category(cfg.data_dir, cfg.test_identities, cfg.frame_step, cfg.max_frames,
                                     spec=spec, test_clips=cfg.test_clips, seen_test=cfg.test_seen_clips,
                                     val_clips=cfg.val_clips,
                                     cache_dir=cfg.cache_dir, log=log, workers=cfg.data_workers,
                                     tracks=max(TRACK_POOL, cfg.skin_tracks) if cfg.skin_tracks else 0)
        if cfg.mix_category is not None:
            mixed = load_procedural(cfg.mix_category, cfg.mix_identities, cfg.sequences_per_identity,
                                    cfg.max_frames, spec=spec, cache_dir=cfg.cache_dir,
                                    workers=cfg.data_workers, log=log)
            data.mixed = len(mixed.splits["train"])
            data.splits["train"] = data.splits["train"] + mixed.splits["train"]
            log(f"[data] mixed in {data.mixed} {cfg.mix_category} training sequences "
                f"({cfg.mix_share:.0%} of the pairs)")
        return data
    return load_procedural(cfg.category, cfg.n_identities, cfg.sequences_per_identity, cfg.max_frames,
                           spec=spec, cache_dir=cfg.cache_dir, workers=cfg.data_workers, log=log)


def turn_term(model: CanorModel, turned: Blobs, batch: dict[str, torch.Tensor], cfg: TrainConfig) -> torch.Tensor:
    """L_turn over the batch's turned pairs (zero when none is turned): their targets turned
    back upright are read again, without gradients (the teacher), and ``turned``, the blobs
    read from the turned targets (B, K), is held to them turned (``turn_consistency_loss``)."""
    turn, centre = batch["turn"], batch["turn_centre"]  # (B, 3, 3), (B, 3)
    chosen = (turn - torch.eye(3, device=turn.device)).abs().amax((-1, -2)) > 1e-6  # (B,)
    if not chosen.any():
        return turned.x.sum() * 0.0
    turn, centre, target = turn[chosen], centre[chosen], batch["target"][chosen]
    upright = (target[..., :3] - centre[:, None]) @ turn + centre[:, None]  # rows: turnᵀ (p - c) + c
    if target.shape[-1] > 3:
        upright = torch.cat([upright, target[..., 3:] @ turn], -1)  # the unit normals turned back
    with torch.no_grad():
        teacher = model.encode(upright)["blobs"]
    return turn_consistency_loss(turned[chosen], teacher, turn, centre, model.cfg.init_radius)


# The fields that choose a run's data and its split: a run is not resumed on other data.
SPLIT_FIELDS = ("data_dir", "category", "n_identities", "test_identities", "test_clips", "test_seen_clips",
                "val_clips", "frame_step", "max_frames")


def _same_run(saved: CanorModel, meta: dict, cfg: TrainConfig, model_cfg: CanorConfig) -> bool:
    """Whether a checkpoint (its model and metadata) is of the run ``cfg`` describes: the same
    number of steps (the schedule), model config and data split (``SPLIT_FIELDS``; a field a
    checkpoint predates reads as its default)."""
    saved_cfg = meta.get("train_config", {})
    defaults = TrainConfig()
    same_data = all(saved_cfg.get(k, getattr(defaults, k)) == getattr(cfg, k) for k in SPLIT_FIELDS)
    return saved_cfg.get("steps") == cfg.steps and saved.cfg == model_cfg and same_data


def train(cfg: TrainConfig, stop_after: int | None = None, log=print) -> dict[str, Any]:
    """Run (or resume) training; returns a summary. ``stop_after`` ends the process early
    after that many steps, as an interruption would (for tests of resuming)."""
    env = Distributed(cfg.device)
    say = log if env.main else (lambda *a, **k: None)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path, state_path = out / "checkpoint.safetensors", out / "train_state.safetensors"
    model_cfg = cfg.model_config()
    if cfg.lambda_turn and not cfg.turn:
        raise ConfigError("lambda_turn needs turned pairs: set turn (degrees) above 0")
    torch.manual_seed(cfg.seed)

    if ckpt_path.exists():
        # A finished run of this config (or its checkpoint alone, e.g. a bundled model put back
        # into its run's folder to measure its card again) is returned as it is, without loading
        # its data; a checkpoint alone that is anything else is never overwritten.
        saved, meta = load_checkpoint(ckpt_path)
        if meta.get("step") == cfg.steps and _same_run(saved, meta, cfg, model_cfg):
            env.close()
            say(f"[train] {ckpt_path} is a finished run of this config ({cfg.steps} steps); nothing to train")
            return {"step": cfg.steps, "checkpoint": str(ckpt_path), "history": run_history(ckpt_path, meta),
                    "weights_sha256": weights_digest(saved), "step_losses": []}
    if ckpt_path.exists() and not state_path.exists():
        raise ConfigError(f"{ckpt_path} holds a checkpoint without its training state "
                          f"({state_path.name}) that is not a finished run of this config; it is not "
                          f"overwritten: use a new out_dir (init_from={ckpt_path} starts from its weights)")
    resuming = ckpt_path.exists() and state_path.exists()
    parent = warm_start_record(cfg.init_from, model_cfg) if cfg.init_from and not resuming else None
    parent_weights = parent.pop("state_dict") if parent else None

    data = None
    for turn in ((0,), tuple(range(1, env.world))):  # rank 0 fills the cache, then the others read it
        if env.rank in turn:
            data = load_data(cfg, log=say)
        env.barrier()

    model = CanorModel(model_cfg).to(env.device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    # At least two warm-up steps: OneCycleLR divides by the warm-up length.
    pct_start = min(0.5, max(cfg.pct_start, 2.0 / cfg.steps))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps, pct_start=pct_start,
                                                anneal_strategy="linear")
    sampler = PairSampler(data.splits["train"], model_cfg.n_points, cfg.n_queries, seed=cfg.seed + 1000 * env.rank,
                          mixed=data.mixed, mix_share=cfg.mix_share, stretch=cfg.stretch, turn=cfg.turn,
                          turn_share=cfg.turn_share,
                          grid=(model_cfg.grid_res, model_cfg.half_extent), tracks=cfg.skin_tracks)
    history: list[dict] = []
    step = 0
    if resuming:
        saved, meta = load_checkpoint(ckpt_path, env.device)
        parent = meta.get("init_from")  # the warm start it made, even if that file is gone since
        if not _same_run(saved, meta, cfg, model_cfg):
            raise ConfigError(f"{out} holds a run with another config; use a new out_dir to start afresh")
        model.load_state_dict(saved.state_dict())
        extra = load_train_state(state_path, opt)
        sched.load_state_dict(extra["scheduler"])
        samplers = extra["samplers"]
        sampler.set_state(samplers[env.rank] if env.rank < len(samplers) else samplers[0])
        step, history = extra["step"], extra["history"]
        say(f"[train] resumed from {ckpt_path} at step {step}")
    elif parent is not None:
        grown = load_grown(model, parent_weights)
        say(f"[train] warm start from {cfg.init_from} ({parent['step']} steps, "
            f"weights {parent['weights_sha256'][:12]})" + (f"; {grown} decoder layers added" if grown else ""))
    net = torch.nn.parallel.DistributedDataParallel(model) if env.enabled else model
    say(f"[train] {data.category}: {model.num_parameters():,} parameters, {cfg.steps} steps, batch {cfg.batch_size}"
        f" x {env.world} process(es), device {env.device}")

    def save(step_done: int) -> None:
        states = [sampler.state()]
        if env.enabled:
            gathered = [None] * env.world
            dist.all_gather_object(gathered, sampler.state())
            states = gathered
        if not env.main:
            return
        meta = {"category": data.category, "train_config": cfg.to_dict(), "step": step_done, "hardware": hardware,
                "data": data.summary(), "history": history}
        if parent is not None:
            meta["init_from"] = parent
        save_checkpoint(ckpt_path, model, meta)
        save_train_state(state_path, opt, {"step": step_done, "scheduler": sched.state_dict(),
                                           "samplers": states, "history": history})

    hardware = (f"{env.world} x {torch.cuda.get_device_name(env.device)}" if env.device.type == "cuda" else
                f"{env.world} process(es) on CPU ({os.cpu_count()} cores, {torch.get_num_threads()} threads each)")
    t0, last_log, losses, step_losses = time.perf_counter(), step, [], []
    net.train()
    while step < cfg.steps:
        batch = {k: v.to(env.device) for k, v in sampler.batch(cfg.batch_size, alpha_ns(step, cfg)).items()}
        with torch.autocast(env.device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
            outputs = net(batch["source"], batch["target"], batch["queries"])
        outputs = {k: (v.float() if isinstance(v, torch.Tensor) else v) for k, v in outputs.items()}
        terms = canor_loss(outputs, batch["occupancy"], batch["grid_occupancy"], cfg.lambda_vox,
                           cfg.lambda_cover, cfg.lambda_reach, batch["target"][..., :3],
                           cfg.lambda_skin, batch["source"][..., :3], model_cfg.kernel_c,
                           (batch["track_source"], batch["track_target"]) if cfg.skin_tracks else None)
        if cfg.lambda_turn:
            terms["turn"] = turn_term(model, outputs["target"]["blobs"], batch, cfg)
            terms["loss"] = terms["loss"] + cfg.lambda_turn * terms["turn"]
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        lr = sched.get_last_lr()[0]  # the rate this step used
        opt.step()
        step += 1
        if step < cfg.steps:  # one-cycle is defined for total_steps updates, not one more
            sched.step()
        losses.append({k: v.item() for k, v in terms.items()} | {"grad_norm": float(grad_norm)})
        step_losses.append(losses[-1]["loss"])
        if step % cfg.log_every == 0 or step == cfg.steps:
            dt = time.perf_counter() - t0
            rate = (step - last_log) / max(dt, 1e-9)
            mean = {k: float(np.mean([x[k] for x in losses])) for k in losses[0]}
            eta = (cfg.steps - step) / max(rate, 1e-9)
            say(f"[train] step {step}/{cfg.steps} loss {mean['loss']:.4f} (recon {mean['recon']:.4f}, "
                f"vox {mean['vox']:.4f}"
                + "".join(f", {k} {mean[k]:.4f}" for k in ("cover", "reach", "skin", "turn") if k in mean)
                + f") α_ns {alpha_ns(step - 1, cfg):.2f} lr {lr:.2e} "
                f"{rate:.2f} it/s ETA {eta / 60:.1f} min")
            history.append({"step": step, "wall_s": round(dt, 3), **{k: round(v, 6) for k, v in mean.items()}})
            t0, last_log, losses = time.perf_counter(), step, []
        if env.main and (step % cfg.eval_every == 0 or step == cfg.steps):
            metrics = validate(model, data, cfg, env.device)
            say(f"[val] step {step} IoU {metrics['val_iou']:.4f} (source unchanged "
                f"{metrics['val_iou_unchanged']:.4f})")
            if history:
                history[-1].update(metrics)
            else:
                history.append({"step": step, **metrics})
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            save(step)
        if stop_after is not None and step >= stop_after:
            break

    digest = weights_digest(model)
    if env.enabled:
        (out / f"weights-rank{env.rank}.sha256").write_text(digest)
    env.barrier()
    env.close()
    summary = {"step": step, "checkpoint": str(ckpt_path), "history": history, "weights_sha256": digest,
               "step_losses": step_losses}
    if env.main and step == cfg.steps:
        (out / "summary.json").write_text(json.dumps({k: v for k, v in summary.items() if k != "step_losses"},
                                                     indent=1))
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(TRAIN_PRESETS), help="a training preset")
    parser.add_argument("--config", help="a TOML file of TrainConfig fields")
    parser.add_argument("overrides", nargs="*", help="key=value, e.g. steps=500 model.dim=64")
    args = parser.parse_args(argv)
    try:
        cfg = build_config(args.preset or ("tiny" if not args.config else None), args.config,
                           parse_overrides(args.overrides))
        cfg.model_config()
    except (ValueError, TypeError, OSError, tomllib.TOMLDecodeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        train(cfg)
    except CanorError as exc:  # a bad init_from, out_dir or data folder: one line, no traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

