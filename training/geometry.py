"""Mesh geometry the training side needs: robust inside tests and blob skinning."""

from __future__ import annotations

import igl
import numpy as np
import torch
import trimesh

from canor_core.blobs import Blobs
from canor_core.geometry import quaternion_to_matrix
from canor_core.voxelize import blob_local_coords, blob_weights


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


def blob_skinning(vertices: np.ndarray, rest: Blobs, posed: Blobs, c: float = 1.0) -> np.ndarray:
    """Move points with the blobs' rigid motions, blended by normalized kernel weights.

    Each blob j moves from (x_j, R_j) at rest to (x'_j, R'_j); a point p follows
    Σ_j w̄_j (R'_j R_jᵀ (p − x_j) + x'_j), w̄ the rest kernel weights normalized over blobs.
    The baseline "no decoder" re-pose, and the first step of surface tracking.

    Shapes: vertices (V, 3), rest / posed (1, K) -> (V, 3); normalized space.
    """
    p = torch.as_tensor(np.asarray(vertices), dtype=torch.float64)
    rx, rr, rs, ro = (t.double() for t in (rest.x, rest.r, rest.s, rest.o))
    px, pr = posed.x.double(), posed.r.double()
    w = blob_weights(blob_local_coords(p, rx, rr, rs), ro, c)[0]  # (V, K)
    w = w / w.sum(-1, keepdim=True).clamp_min(1e-12)
    # Far from every blob the weights underflow: fall back to the nearest blob.
    nearest = (p[:, None, :] - rx[0][None]).norm(dim=-1).argmin(-1)  # (V,)
    lost = w.sum(-1) < 0.5
    w[lost] = torch.nn.functional.one_hot(nearest[lost], w.shape[1]).double()
    R = quaternion_to_matrix(pr[0]) @ quaternion_to_matrix(rr[0]).transpose(-1, -2)  # (K, 3, 3)
    moved = torch.einsum("kij,vkj->vki", R, p[:, None, :] - rx[0][None]) + px[0][None]  # (V, K, 3)
    return (w[..., None] * moved).sum(1).numpy()
