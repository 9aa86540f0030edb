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


# Below this fit no bundled model reads the mesh. A flat plane's best score is 0.05 and a
# sheet-thin box's 0.02; the bundled samples score 0.33 (laptop) to 0.81 with their own model
# (benchmarks/rest_fits.py); 15 monsters, kinds none trained on, 0.35 to 0.71 with Auto's pick
# (benchmarks/unseen_categories.py; docs/experiments/2026-12-17-unseen-categories.md).
POOR_FIT = 0.15


def poor_fit_warning(fit: float) -> str | None:
    """What to tell the user about a rig's fit (``fit_score``), or None when it is fine."""
    if fit >= POOR_FIT:
        return None
    return (f"the model does not reproduce this mesh (fit {fit:.2f} of 1; solid meshes fit 0.3 or more): CANOR "
            "reads a closed surface's inside, and a flat or open mesh has none, so the blobs and the bake may "
            "not follow it")


def fit_score(rigger, rig, points, inside) -> float:
    """A rig's fit to its mesh: the rest reconstruction (the IoU of the decoded rest pose
    against the mesh's own inside/outside at ``points``) times the blob cover
    (``Rigger.blob_cover``: do the blobs tile the mesh there). 1 is a perfect fit."""
    return rigger.rest_iou(rig, points, inside) * rigger.blob_cover(rig, points, inside)


def rest_fit(vertices, faces, rigger, rig, seed: int = 0) -> float:
    """``fit_score`` of a rig made of the mesh (vertices, faces), at the points ``rank_models`` uses."""
    from canor_core.inference import rest_fit_points

    return fit_score(rigger, rig, *rest_fit_points(vertices, faces, seed=seed))


def rank_models(vertices, faces, names: list[str] | None = None, seed: int = 0) -> list[tuple[str, float]]:
    """Every bundled model's fit to a mesh (``fit_score``), best first, at 8,192 points of the
    padded bounding box. The inside test is computed once; each model costs one rig and one
    decode.

    The cover factor is what tells categories apart once a decoder reads local geometry well
    (``point_normals``): such a decoder reconstructs shapes of other categories at rest nearly
    as well as its own, while its blobs still only tile its own category (README, *Rig*)."""
    from canor_core.inference import rest_fit_points

    points, inside = rest_fit_points(vertices, faces, seed=seed)
    scores = []
    for name in names if names is not None else bundled_names():
        rigger = get_rigger(name)
        scores.append((name, fit_score(rigger, rigger.rig((vertices, faces), seed=seed), points, inside)))
    return sorted(scores, key=lambda item: -item[1])
