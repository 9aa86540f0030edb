"""The paper's training objective (section 3.4): pure functions of model outputs and targets."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from canor_core.blobs import Blobs
from canor_core.geometry import quaternion_to_matrix


def reconstruction_loss(logits: torch.Tensor, occupancy: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of occupancy logits. Shapes: (B, Q), (B, Q) in [0, 1] -> ()"""
    return F.binary_cross_entropy_with_logits(logits, occupancy)


def voxel_weight_loss(grid_weights: torch.Tensor, grid_occupancy: torch.Tensor) -> torch.Tensor:
    """L_vox: one minus the cosine similarity between the summed blob weights W_G and the
    ground-truth occupancy of the grid cells O_G, averaged over the batch.

    It pulls the blobs onto the shape from the first step, before the decoder has learned
    to use them. Shapes: (B, G), (B, G) -> ()
    """
    return (1.0 - F.cosine_similarity(grid_weights, grid_occupancy, dim=-1, eps=1e-8)).mean()


def local_radius(surface: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """Each surface sample's local radius of the shape: half the distance to the nearest sample
    whose outward normal faces the other way (n · n' < -0.5), the far side of the part it is on
    (about r on a limb of radius r, 0.87 R on a ball of radius R). A sample with no such sample
    gets the largest distance of its shape. Shapes: surface, normals (B, N, 3) -> (B, N)"""
    gaps = torch.cdist(surface, surface)  # (B, N, N)
    facing = torch.einsum("bnc,bmc->bnm", normals, normals) < -0.5
    far = gaps.amax((1, 2), keepdim=True).expand_as(gaps)
    return 0.5 * torch.where(facing, gaps, far).amin(-1)


def surface_reach_loss(surface: torch.Tensor, centres: torch.Tensor, power: float = 1.0,
                       normals: torch.Tensor | None = None) -> torch.Tensor:
    """L_reach: the mean distance from each surface sample to its nearest blob centre.

    A k-medians objective over the surface: it is lowest when the centres spread over the
    surface by area, so a thin part (a leg, an arm) draws a blob of its own, where the
    volume-weighted terms (L_recon, L_vox, L_cover) let a few large blobs cover it from the
    body. With ``power`` p > 1 it is the power mean (mean d^p)^(1/p) of each shape's distances
    instead: the farthest samples weigh most (p -> inf is the k-center objective, the worst-held
    sample), so a part with little area (a forearm beside a large head) is not left to a centre
    on its neighbour. Same units as p = 1, and p = 1 is the plain mean.

    With ``normals`` (the samples' outward unit normals) a sample's distance counts only beyond
    its ``local_radius``: a centre inside a part as far as the part is thick holds it. Without
    that, the samples held worst are on the largest part (a big head's surface is far from any
    centre inside it), and the term asks for more blobs there, not on the thin limbs.
    Shapes: surface (B, N, 3), centres (B, K, 3), normals (B, N, 3) -> ()
    """
    return reach_distances(surface, centres, normals, power)[1]


def reach_distances(surface: torch.Tensor, centres: torch.Tensor, normals: torch.Tensor | None = None,
                    power: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Each sample's distance to its nearest centre beyond its local radius (or all of it, with
    no normals), and their power mean (``surface_reach_loss``). -> (B, N), ()"""
    if power < 1:
        raise ValueError(f"reach power must be at least 1, got {power}")
    d = torch.cdist(surface, centres).min(-1).values  # (B, N)
    if normals is not None:
        d = torch.relu(d - local_radius(surface, normals))
    if power == 1:
        return d, d.mean()
    return d, d.pow(power).mean(-1).clamp_min(1e-20).pow(1.0 / power).mean()


def turn_consistency_loss(turned: Blobs, upright: Blobs, turn: torch.Tensor, centre: torch.Tensor,
                          scale: float) -> torch.Tensor:
    """L_turn: the blobs read from a frame turned as a whole by ``turn`` about ``centre`` must be
    the blobs read from the frame itself, turned: each centre x -> turn (x - c) + c, each
    rotation R -> turn R. The squared distance of the centres (in units of ``scale``, the
    initial radius) plus the squared Frobenius distance of the rotation matrices over 8 (both
    0 when they agree; the rotations' at most 1). ``upright``, the teacher, is read from the
    unturned frame, which the clips hold; the caller detaches it.
    Shapes: turned, upright (B, K), turn (B, 3, 3), centre (B, 3) -> ()"""
    want_x = torch.einsum("bij,bkj->bki", turn, upright.x - centre[:, None]) + centre[:, None]
    want_r = turn[:, None] @ quaternion_to_matrix(upright.r)  # (B, K, 3, 3)
    rot = ((quaternion_to_matrix(turned.r) - want_r) ** 2).sum((-1, -2)) / 8.0  # (B, K)
    pos = ((turned.x - want_x) ** 2).sum(-1) / scale ** 2  # (B, K)
    return (rot + pos).mean()


def canor_loss(outputs: dict, occupancy: torch.Tensor, grid_occupancy: torch.Tensor,
               lambda_vox: float, lambda_cover: float = 0.0, lambda_reach: float = 0.0,
               surface: torch.Tensor | None = None, reach_power: float = 1.0,
               normals: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """L = L_recon + λ_vox · L_vox (+ λ_cover · L_cover), with the terms for logging.

    L_cover (a deviation, off at 0) is L_vox's cosine taken at the training queries instead of
    the 8³ grid cells: a grid cell is wider than a leg, so at the cells the blob kernels are
    free to be any size; at near-surface queries a kernel wider than its part puts weight
    outside the shape, so the term needs the right radius and centre for each part.

    L_reach (a deviation, off at 0; ``surface_reach_loss``) needs ``surface``, the target
    frame's surface samples (B, N, 3), whose pose the blobs of ``outputs`` carry; ``reach_power``
    is its power mean's p, ``normals`` the samples' normals when distances count beyond each
    sample's local radius.
    """
    recon = reconstruction_loss(outputs["logits"], occupancy)
    vox = voxel_weight_loss(outputs["grid_weights"], grid_occupancy)
    terms = {"recon": recon, "vox": vox}
    loss = recon + lambda_vox * vox
    if lambda_cover:
        cover = voxel_weight_loss(outputs["query_weights"], occupancy)
        loss = loss + lambda_cover * cover
        terms["cover"] = cover
    if lambda_reach:
        if surface is None:
            raise ValueError("lambda_reach needs the target's surface samples")
        reach = surface_reach_loss(surface, outputs["blobs"].x, reach_power, normals)
        loss = loss + lambda_reach * reach
        terms["reach"] = reach
    return {"loss": loss, **terms}
