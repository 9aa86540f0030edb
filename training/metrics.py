"""The paper's metrics, exactly as ../shared/DESIGN.md defines them.

* IoU: inside/outside of prediction against ground truth, |A∩B| / |A∪B|, at points uniform in
  a box that holds both shapes: the union of their bounding boxes padded by ``BOX_PAD``
  (``union_box_points``). The estimate's expectation is the same in any box that holds both
  (e.g. the [-1, 1]³ cube of ``iou_points``); its noise is far lower, since a quadruped fills
  about 1 % of the cube and most of a tight box.
* CD-L1 / CD-L2: points sampled on both surfaces, nearest neighbours in Euclidean distance;
  the L1 (resp. Euclidean) norm of each nearest-neighbour offset, averaged per direction,
  then ½·(mean a→b + mean b→a).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from scipy.spatial import cKDTree

IOU_POINTS = 100_000
CHAMFER_POINTS = 100_000
IOU_BOUND = 1.0
BOX_PAD = 0.05  # normalized units: the IoU box's margin around the shapes it holds

Inside = Callable[[np.ndarray], np.ndarray]  # points (Q, 3) -> bool (Q,)


def iou_points(n: int = IOU_POINTS, seed: int = 0, bound: float = IOU_BOUND) -> np.ndarray:
    """The fixed, seeded IoU probe points. Shapes: -> (n, 3)"""
    return np.random.default_rng(seed).uniform(-bound, bound, (n, 3))


def union_box(*sets: np.ndarray, pad: float = BOX_PAD) -> tuple[np.ndarray, np.ndarray]:
    """The union of point sets' bounding boxes, padded by ``pad``. Shapes: sets (Ni, 3) ... -> (3,), (3,)"""
    both = np.concatenate([s for s in sets if len(s)])
    return both.min(0) - pad, both.max(0) + pad


def union_box_points(*sets: np.ndarray, n: int, seed: int | Sequence[int], pad: float = BOX_PAD) -> np.ndarray:
    """Points uniform in the union of point sets' bounding boxes, padded by ``pad`` (the IoU
    points of two shapes: pass at least their vertices). Shapes: sets (Ni, 3) ... -> (n, 3)"""
    lo, hi = union_box(*sets, pad=pad)
    return np.random.default_rng(seed).uniform(lo, hi, (n, 3))


def volumetric_iou(pred_inside: np.ndarray, true_inside: np.ndarray) -> float:
    """|A∩B| / |A∪B| of two boolean occupancy vectors (1.0 when both are empty)."""
    pred_inside, true_inside = np.asarray(pred_inside, bool), np.asarray(true_inside, bool)
    union = np.logical_or(pred_inside, true_inside).sum()
    return 1.0 if union == 0 else float(np.logical_and(pred_inside, true_inside).sum() / union)


def chamfer(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """CD-L1 and CD-L2 between two point sets sampled on surfaces. Shapes: (Na, 3), (Nb, 3)"""
    if len(a) == 0 or len(b) == 0:
        return {"cd_l1": float("inf"), "cd_l2": float("inf")}
    out = {}
    ab = a - b[cKDTree(b).query(a, workers=-1)[1]]  # (Na, 3) offsets to the nearest b
    ba = b - a[cKDTree(a).query(b, workers=-1)[1]]  # (Nb, 3)
    out["cd_l1"] = 0.5 * (np.abs(ab).sum(1).mean() + np.abs(ba).sum(1).mean())
    out["cd_l2"] = 0.5 * (np.linalg.norm(ab, axis=1).mean() + np.linalg.norm(ba, axis=1).mean())
    return {k: float(v) for k, v in out.items()}
