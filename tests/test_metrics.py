import math

import numpy as np

from training.metrics import chamfer, iou_points, volumetric_iou


def test_iou_of_two_overlapping_spheres_matches_the_closed_form():
    r, d = 0.4, 0.3
    pts = iou_points()
    a = np.linalg.norm(pts - [0, 0, 0], axis=1) < r
    b = np.linalg.norm(pts - [d, 0, 0], axis=1) < r
    lens = math.pi * (4 * r + d) * (2 * r - d) ** 2 / 12  # volume of the intersection
    ball = 4 / 3 * math.pi * r ** 3
    assert abs(volumetric_iou(a, b) - lens / (2 * ball - lens)) < 0.01
    assert volumetric_iou(a, a) == 1.0
    assert volumetric_iou(np.zeros(5, bool), np.zeros(5, bool)) == 1.0


def test_iou_points_cover_the_wide_cube_and_are_seeded():
    pts = iou_points()
    assert pts.shape == (100_000, 3) and pts.min() >= -1 and pts.max() <= 1 and pts.max() > 0.99
    assert np.array_equal(pts, iou_points())


def test_chamfer_of_a_shifted_point_set_is_the_shift():
    g = np.arange(6.0)
    a = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    t = np.array([0.1, 0.2, 0.0])
    cd = chamfer(a, a + t)
    assert math.isclose(cd["cd_l1"], 0.3, rel_tol=1e-9)
    assert math.isclose(cd["cd_l2"], math.hypot(0.1, 0.2), rel_tol=1e-9)
    assert chamfer(a, a) == {"cd_l1": 0.0, "cd_l2": 0.0}


def test_chamfer_is_symmetric_and_halved():
    a = np.zeros((1, 3))
    b = np.array([[1.0, 0, 0], [3.0, 0, 0]])
    # a->b: 1; b->a: mean(1, 3) = 2; halved sum = 1.5
    assert chamfer(a, b)["cd_l2"] == 1.5 == chamfer(b, a)["cd_l2"]
