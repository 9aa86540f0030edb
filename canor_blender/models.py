"""Model lookup for the add-on; canor_core (and torch) are imported on first use only."""

from __future__ import annotations

import os
from pathlib import Path

_LOADED: dict[tuple[str, float], object] = {}


def bundled_names() -> list[str]:
    try:
        from canor_core.inference import bundled_models
    except ImportError:  # torch missing: the add-on still registers and says so on use
        return []
    return list(bundled_models())


def get_rigger(ref: str):
    """A loaded ``canor_core.Rigger`` for a bundled name or a checkpoint path (cached per
    file and modification time, so a retrained checkpoint is picked up)."""
    from canor_core.inference import Rigger, resolve_model

    path = resolve_model(ref)
    key = (str(Path(path).resolve()), os.path.getmtime(path) if os.path.exists(path) else 0.0)
    if key not in _LOADED:
        _LOADED.clear()  # one model in memory at a time
        _LOADED[key] = Rigger.load(path)
    return _LOADED[key]


AUTO = "AUTO"  # the model setting that picks the bundled model reproducing the mesh best


def rank_models(vertices, faces, names: list[str] | None = None, seed: int = 0) -> list[tuple[str, float]]:
    """Every bundled model's fit to a mesh, best first: its rest reconstruction (the IoU of the
    decoded rest pose against the mesh's own inside/outside at 8,192 points of the padded
    bounding box) times its blob cover (``Rigger.blob_cover``: do the blobs, the rig the
    animator gets, tile the mesh at those points). The inside test is computed once; each
    model costs one rig and one decode.

    The cover factor is what tells categories apart once a decoder reads local geometry well
    (``point_normals``): such a decoder reconstructs shapes of other categories at rest nearly
    as well as its own, while its blobs still only tile its own category (README, *Rig*)."""
    from canor_core.inference import rest_fit_points

    points, inside = rest_fit_points(vertices, faces, seed=seed)
    scores = []
    for name in names if names is not None else bundled_names():
        rigger = get_rigger(name)
        rig = rigger.rig((vertices, faces), seed=seed)
        scores.append((name, rigger.rest_iou(rig, points, inside) * rigger.blob_cover(rig, points, inside)))
    return sorted(scores, key=lambda item: -item[1])
