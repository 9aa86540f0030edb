"""The analytic toy quadruped as a tiny training problem: normalized frames in several poses,
exact occupancy, and a short fitting loop. Tests and the inference benchmark use it to get
a network that decodes a real surface in seconds, without any data set."""

from __future__ import annotations

from functools import cache

import numpy as np
import torch
import trimesh

from canor_core import CanorModel
from canor_core.geometry import grid_cell_samples
from canor_core.inference import Normalization, surface_samples
from canor_core.shapes import sdf_to_mesh, toy_quadruped_sdf

from .losses import canor_loss

# Poses of the toy: (walking phase, head lift). Legs, tail and head all move.
TOY_POSES = tuple((phase, lift) for phase in (0.0, 1.5, 3.0, 4.5) for lift in (0.0, 0.12))


def toy_rest() -> trimesh.Trimesh:
    """The toy quadruped at rest: a new mesh each call (the caller may move or edit it)."""
    return _toy_rest().copy()


@cache
def _toy_rest() -> trimesh.Trimesh:
    return sdf_to_mesh(toy_quadruped_sdf, res=64)


@cache
def toy_normalization() -> Normalization:
    """Every pose is normalized like the rest pose (DESIGN.md: a sequence's first frame)."""
    return Normalization.of_points(np.asarray(_toy_rest().vertices))


def toy_sdf_normalized(q: torch.Tensor, pose=(0.0, 0.0)) -> torch.Tensor:
    """The toy's signed distance at normalized-space points (in object units)."""
    center = torch.tensor(toy_normalization().center, dtype=q.dtype)
    return toy_quadruped_sdf(q * toy_normalization().extent + center, phase=pose[0], neck_lift=pose[1])


def toy_pose_mesh(pose=(0.0, 0.0)):
    if tuple(pose) == (0.0, 0.0):
        return toy_rest()
    return sdf_to_mesh(lambda p: toy_quadruped_sdf(p, phase=pose[0], neck_lift=pose[1]), res=64)


def toy_frames(n_points: int, poses=((0.0, 0.0),), seed: int = 0) -> list[torch.Tensor]:
    """Normalized surface samples of the toy quadruped in several poses. Each (1, N, 3)."""
    frames = []
    for i, pose in enumerate(poses):
        samples = toy_normalization().to_normalized(surface_samples(toy_pose_mesh(pose), n_points, seed + i))
        frames.append(torch.tensor(samples, dtype=torch.float32)[None])
    return frames


def toy_grid_occupancy(cfg, pose, sub: int = 4) -> torch.Tensor:
    """Fraction of each decoder grid cell inside the toy, from sub³ samples a cell. (1, G)"""
    pts = grid_cell_samples(cfg.grid_res, cfg.half_extent, sub)  # (G, sub³, 3)
    return (toy_sdf_normalized(pts, pose) < 0).float().mean(-1)[None]


def fit_toy(model: CanorModel, steps: int, poses=((0.0, 0.0),), seed: int = 0, lr: float = 3e-3,
            lambda_vox: float = 0.1) -> list[float]:
    """Fit a model to the toy quadruped: identity from one pose, pose and supervision from
    another (the paper's training pair; a single pose = plain overfitting). Returns the losses."""
    cfg = model.cfg
    frames = toy_frames(cfg.n_points, poses, seed)
    grid_occ = [toy_grid_occupancy(cfg, pose) for pose in poses]
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=lr)
    model.train()
    losses = []
    for _ in range(steps):
        i, j = torch.randint(0, len(poses), (2,), generator=gen).tolist()
        source, target = frames[i], frames[j]
        uniform = torch.rand(1, 512, 3, generator=gen) * 2 * cfg.half_extent - cfg.half_extent
        idx = torch.randint(0, cfg.n_points, (512,), generator=gen)
        near = target[:, idx] + 0.02 * torch.randn(1, 512, 3, generator=gen)
        queries = torch.cat([uniform, near], dim=1)  # (1, 1024, 3)
        labels = (toy_sdf_normalized(queries, poses[j]) < 0).float()
        terms = canor_loss(model(source, target, queries), labels, grid_occ[j], lambda_vox)
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
        losses.append(terms["recon"].item())
    model.eval()
    return losses
