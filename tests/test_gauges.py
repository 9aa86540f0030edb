import numpy as np

from canor_core.shapes import sphere_sdf
from training.gauges import union_box_points
from training.metrics import iou_points, volumetric_iou


def test_union_box_iou_has_the_cubes_expectation_and_far_less_noise():
    """Two concentric spheres (radii 0.1 and 0.125): IoU = 0.8³ = 0.512 exactly."""
    import torch

    def inside(p, r):
        return (sphere_sdf(torch.from_numpy(p), r, (0.3, 0.0, 0.0)) < 0).numpy()

    a_box = np.array([[0.2, -0.1, -0.1], [0.4, 0.1, 0.1]])
    b_box = np.array([[0.175, -0.125, -0.125], [0.425, 0.125, 0.125]])
    box, cube = [], []
    for seed in range(8):
        p = union_box_points(a_box, b_box, n=20_000, seed=seed)
        assert (p >= b_box[0] - 0.05 - 1e-12).all() and (p <= b_box[1] + 0.05 + 1e-12).all()
        box.append(volumetric_iou(inside(p, 0.1), inside(p, 0.125)))
        q = iou_points(20_000, seed)
        cube.append(volumetric_iou(inside(q, 0.1), inside(q, 0.125)))
    assert abs(np.mean(box) - 0.512) < 0.01
    assert np.std(box) < 0.3 * np.std(cube)
