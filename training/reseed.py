"""Codebook re-seeding: move a redundant blob to the part of the surface held worst.

A blob sits where its codebook token attends (``Encoder``: its centre is the attention
centroid plus a bounded offset). The surface-reach term (``losses.surface_reach_loss``) is a
k-medians objective, and like k-means it has local minima that gradients cannot leave: a
forearm's samples pull only the centre nearest them (on the upper arm or the fist), never one of
the eleven to thirteen blobs that ``characters`` keeps on the head, so the head keeps them
(docs/experiments/2026-12-14-characters.md). k-means leaves such minima by moving a centre:
here the token whose blob lies nearest another blob (the most redundant) is given the point
features of the surface samples farthest from every centre, so that it attends there.
This is the codebook reset of vector-quantized autoencoders, done where a part lacks a blob.
Geometric only: no part labels.
"""

from __future__ import annotations

import torch

from .losses import reach_distances


@torch.no_grad()
def reseed_token(codebook: torch.nn.Parameter, centres: torch.Tensor, surface: torch.Tensor,
                 features: torch.Tensor, optimizer: torch.optim.Optimizer | None = None,
                 normals: torch.Tensor | None = None, scale: float = 4.0) -> dict:
    """Re-seed one codebook row in place, and clear its optimizer moments.

    ``centres`` (B, K, 3): the blob centres read from the frames whose surface samples are
    ``surface`` (B, N, 3) and whose point features are ``features`` (B, N, C). The redundant
    token is the one whose centre lies nearest another's (mean over the batch); its new row
    is the mean direction of the features of each frame's sample farthest from every centre,
    at the mean norm of the other rows (the attention's sharpness is kept).
    -> {"token", "crowding" (its mean distance to the nearest other centre), "worst" (the
    mean distance of the worst-held samples to their nearest centre, before the move)}"""
    K = centres.shape[1]
    if K < 2:
        raise ValueError("re-seeding needs at least two blobs")
    gaps = torch.cdist(centres, centres) + torch.eye(K, dtype=centres.dtype, device=centres.device) * 1e9
    crowding = gaps.min(-1).values.mean(0)  # (K,)
    token = int(crowding.argmin())
    held = reach_distances(surface, centres, normals)[0]  # (B, N)
    worst = held.argmax(-1)  # (B,)
    frame = int(held.gather(1, worst[:, None]).argmax())  # the frame whose worst sample is held worst
    picked = features[torch.arange(features.shape[0], device=features.device), worst]  # (B, C)
    # The query must single these samples out: the attention favours points by q · F, so the
    # direction is what sets them apart from the frame's mean feature, not their feature itself
    # (which a larger-normed feature elsewhere would out-score).
    # One frame's: the frames of a batch are held worst on different parts, and a mean of their
    # directions singles out none of them.
    direction = torch.nn.functional.normalize(picked[frame] - features[frame].mean(0), dim=0)
    others = torch.cat([codebook[:token], codebook[token + 1:]])
    codebook[token] = direction * others.norm(dim=-1).mean() * scale
    if optimizer is not None:
        for moment in optimizer.state.get(codebook, {}).values():
            if isinstance(moment, torch.Tensor) and moment.shape == codebook.shape:
                moment[token] = 0.0
    return {"token": token, "crowding": float(crowding[token]),
            "worst": float(held.gather(1, worst[:, None]).mean())}
