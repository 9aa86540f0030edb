"""The paper's training objective (section 3.4): pure functions of model outputs and targets."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from canor_core.blobs import Blobs
from canor_core.deform import carry_points, skinning_weights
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


def surface_reach_loss(surface: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """L_reach: the mean distance from each surface sample to its nearest blob centre.

    A k-medians objective over the surface: it is lowest when the centres spread over the
    surface by area, so a thin part (a leg, an arm) draws a blob of its own, where the
    volume-weighted terms (L_recon, L_vox, L_cover) let a few large blobs cover it from the
    body. Shapes: surface (B, N, 3), centres (B, K, 3) -> ()
    """
    return torch.cdist(surface, centres).min(-1).values.mean()


def skinning_loss(source: torch.Tensor, rest: Blobs, posed: Blobs, target: torch.Tensor,
                  c: float = 1.0, corresponded: bool = False) -> torch.Tensor:
    """L_skin: how far blob skinning carries the source frame's surface points from where the
    target frame has them: the source points moved by their rest kernel weights over the
    source's blobs and each blob's motion to ``posed``, against ``target``. With
    ``corresponded`` the two are the same points of one animated mesh (``surface_tracks``) and
    the term is their mean distance; else two draws of the surface, and it is the symmetric
    Chamfer distance (mean nearest distances, both ways), whose floor is the draws' spacing.
    A part that moves on its own (a forearm) is carried right only by a blob of its own, so the
    term asks for one there, where the area-weighted terms give its share of the surface (1.5 %
    of a character's) to the head. It is also what blob skinning, and so the add-on's bake, gets
    right. Shapes: source, target (B, N, 3), rest / posed (B, K) -> ()"""
    carried = carry_points(source, skinning_weights(source, rest, c), rest, posed)  # (B, N, 3)
    if corresponded:
        return (carried - target).norm(dim=-1).mean()
    d = torch.cdist(carried, target)  # (B, N, N)
    return 0.5 * (d.min(-1).values.mean() + d.min(-2).values.mean())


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
               surface: torch.Tensor | None = None, lambda_skin: float = 0.0,
               source: torch.Tensor | None = None, kernel_c: float = 1.0,
               tracks: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """L = L_recon + λ_vox · L_vox (+ λ_cover · L_cover), with the terms for logging.

    L_cover (a deviation, off at 0) is L_vox's cosine taken at the training queries instead of
    the 8³ grid cells: a grid cell is wider than a leg, so at the cells the blob kernels are
    free to be any size; at near-surface queries a kernel wider than its part puts weight
    outside the shape, so the term needs the right radius and centre for each part.

    L_reach (a deviation, off at 0; ``surface_reach_loss``) needs ``surface``, the target
    frame's surface samples (B, N, 3), whose pose the blobs of ``outputs`` carry.

    L_skin (a deviation, off at 0; ``skinning_loss``) is taken at ``tracks``, the same surface
    points in the source and the target frame ((B, S, 3) each), when given; else at ``source``,
    the source frame's surface samples (B, N, 3), against ``surface``. Skinned with the source's
    blobs (``kernel_c``).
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
        reach = surface_reach_loss(surface, outputs["blobs"].x)
        loss = loss + lambda_reach * reach
        terms["reach"] = reach
    if lambda_skin:
        if tracks is None and (surface is None or source is None):
            raise ValueError("lambda_skin needs the source's and the target's surface samples (or tracks)")
        a, b = tracks if tracks is not None else (source, surface)
        skin = skinning_loss(a, outputs["source"]["blobs"], outputs["blobs"], b, kernel_c,
                             corresponded=tracks is not None)
        loss = loss + lambda_skin * skin
        terms["skin"] = skin
    return {"loss": loss, **terms}
