import numpy as np

from canor_core.shapes import sphere_sdf
from training.metrics import iou_points, union_box_points, volumetric_iou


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


def test_gauge_reports_radii_and_the_parts_that_hold_a_blob(model):
    from canor_core import Rigger
    from training.evaluate import EvalSequence, procedural_frame
    from training.gauges import gauge_sequence, gauges

    frames = [procedural_frame("quadruped", 45, 0, t, mesh_res=40) for t in (0, 4)]
    seq = EvalSequence("quadruped/id045", frames)
    rigger = Rigger(model)
    row = gauge_sequence(rigger, seq, n_targets=1, n_points=4000)
    names = frames[0].parts.names
    assert row["parts_held"] and set(row["parts_held"]) <= set(names)
    assert 0 < row["radius_min"] <= row["radius_median"] <= row["radius_max"]
    rig = rigger.rig(frames[0].mesh)
    assert np.isclose(row["radius_median"], float(np.median(rig.blobs.s.numpy())), rtol=1e-6)
    out = gauges(rigger, [seq, seq], n_targets=1, log=lambda msg: None)
    assert set(out["parts_held"]) == set(names)
    assert all(out["parts_held"][n] == (1.0 if n in row["parts_held"] else 0.0) for n in names)
