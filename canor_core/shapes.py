"""Analytic shapes with exact occupancy: signed distances of blended capsules.

Small and dependency-free, for tests, benchmarks and demos that need a shape (and its
ground truth) without any data file. Distances are negative inside, in the units of the
points given.
"""

from __future__ import annotations

import math

import torch
import trimesh

from .meshing import dense_lattice, lattice_to_mesh


def capsule_sdf(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor, radius: float) -> torch.Tensor:
    """Signed distance to the capsule of segment a-b. Shapes: p (..., 3), a (3,), b (3,) -> (...)"""
    ab = b - a
    t = ((p - a) @ ab / (ab @ ab)).clamp(0.0, 1.0)  # (...)
    return (p - a - t[..., None] * ab).norm(dim=-1) - radius


def smooth_union(d: torch.Tensor, k: float) -> torch.Tensor:
    """Soft minimum over the last axis (log-sum-exp with smoothing length k). (..., M) -> (...)"""
    return -k * torch.logsumexp(-d / k, dim=-1)


def sphere_sdf(p: torch.Tensor, radius: float, center=(0.0, 0.0, 0.0)) -> torch.Tensor:
    return (p - torch.as_tensor(center, dtype=p.dtype)).norm(dim=-1) - radius


def toy_quadruped_sdf(p: torch.Tensor, phase: float = 0.0, leg_length: float = 0.22,
                      neck_lift: float = 0.0) -> torch.Tensor:
    """A four-legged toy (body, legs, neck, head, tail) in a walking pose ``phase`` (radians).

    The legs swing by ±0.5 rad with the phase (diagonal pairs together), the head nods
    with ``neck_lift``. Fits in about [-0.5, 0.5]³. Shapes: p (..., 3) -> (...)
    """
    t = lambda *v: torch.tensor(v, dtype=p.dtype)  # noqa: E731
    parts = [capsule_sdf(p, t(-0.22, 0, 0.05), t(0.2, 0, 0.05), 0.11)]  # body along x, z up
    for i, (x, y) in enumerate([(0.17, 0.08), (0.17, -0.08), (-0.18, 0.08), (-0.18, -0.08)]):
        swing = 0.5 * math.sin(phase + (math.pi if i in (1, 2) else 0.0))
        hip = t(x, y, 0.0)
        foot = hip + t(leg_length * math.sin(swing), 0.0, -leg_length * math.cos(swing))
        parts.append(capsule_sdf(p, hip, foot, 0.045))
    neck_top = t(0.33, 0.0, 0.2 + neck_lift)
    parts.append(capsule_sdf(p, t(0.2, 0, 0.08), neck_top, 0.05))
    parts.append(capsule_sdf(p, neck_top, neck_top + t(0.1, 0.0, -0.03), 0.06))
    parts.append(capsule_sdf(p, t(-0.3, 0, 0.08), t(-0.42, 0, 0.16 + 0.05 * math.sin(phase)), 0.025))
    return smooth_union(torch.stack(parts, dim=-1), 0.02)


def sdf_to_mesh(sdf, res: int = 96, bound: float = 0.6) -> trimesh.Trimesh:
    """Marching-cubes mesh of an SDF's zero level (inside negative)."""
    lattice = dense_lattice(lambda q: -sdf(q), res, bound)
    return lattice_to_mesh(lattice)
