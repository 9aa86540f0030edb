"""Mesh geometry the training side needs: robust inside tests."""

from __future__ import annotations

import igl
import numpy as np
import trimesh


def winding_inside(mesh: trimesh.Trimesh, points: np.ndarray, chunk: int = 200_000) -> np.ndarray:
    """Inside/outside by the generalized winding number (> 0.5 inside).

    Robust to meshes that are not watertight (holes, several pieces, self-intersections),
    unlike ray parity. Shapes: points (Q, 3) -> bool (Q,)
    """
    V = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    F = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    points = np.ascontiguousarray(points, dtype=np.float64)
    if len(F) == 0:
        return np.zeros(len(points), dtype=bool)
    out = [igl.fast_winding_number(V, F, points[i:i + chunk]) > 0.5 for i in range(0, len(points), chunk)]
    return np.concatenate(out) if out else np.zeros(0, dtype=bool)


def nearest_parts(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Index of the part segment nearest each point. Shapes: points (K, 3), segments (P, 2, 3) -> (K,)"""
    a, ab = segments[:, 0], segments[:, 1] - segments[:, 0]  # (P, 3)
    t = np.clip(np.einsum("kpi,pi->kp", points[:, None] - a[None], ab) / (ab * ab).sum(-1), 0.0, 1.0)  # (K, P)
    closest = a[None] + t[..., None] * ab[None]  # (K, P, 3)
    return np.linalg.norm(points[:, None] - closest, axis=-1).argmin(1)
