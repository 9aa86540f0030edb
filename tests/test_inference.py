import json

import numpy as np
import pytest
import torch

from canor_core import InputError, Pose, Rig, Rigger, save_checkpoint
from canor_core.inference import surface_samples
from canor_core.shapes import toy_quadruped_sdf
from training.toy import toy_pose_mesh, toy_rest


@pytest.fixture(scope="module")
def rigger(fitted, tmp_path_factory):
    model, _ = fitted
    path = save_checkpoint(tmp_path_factory.mktemp("ckpt") / "toy.safetensors", model, {"category": "toy"})
    return Rigger.load(path)


def iou_with_toy(rigger, rig, pose=None, toy_pose=(0.0, 0.0), n=20000, seed=0) -> float:
    """Volumetric IoU of the decoded occupancy against the toy's, in object space."""
    pts = np.random.default_rng(seed).uniform(-0.6, 0.6, (n, 3))
    truth = toy_quadruped_sdf(torch.tensor(pts), phase=toy_pose[0], neck_lift=toy_pose[1]).numpy() < 0
    pred = rigger.occupancy(rig, pts, pose) > 0.5
    return (truth & pred).sum() / (truth | pred).sum()


def test_rig_and_repose_reproduce_the_fitted_shape(rigger, toy_mesh):
    rig = rigger.rig(toy_mesh, seed=0)
    assert rig.n_blobs == rigger.cfg.n_blobs
    mesh = rigger.repose(rig, resolution=64)
    assert len(mesh.faces) > 100 and mesh.is_watertight
    assert iou_with_toy(rigger, rig) > 0.6


def test_support_removes_a_floater_far_from_the_carried_surface(rigger, toy_mesh, monkeypatch):
    """A lump the decoder puts far from every source point carried to the pose (the unseen
    Stag's surfaces reached into the decoder cube's corner) is faded out; the shape itself,
    near the carried surface, is the decoder's as it was."""
    rig = rigger.rig(toy_mesh, seed=0)
    plain = Rigger(rigger.model, model_id=rigger.model_id, support=None)
    occupancy = rigger.model.occupancy
    corner = torch.tensor([0.55, 0.55, 0.55])

    def with_floater(tokens, queries, chunk=65536, local=None):
        lump = 10.0 * (1.0 - (queries - corner).norm(dim=-1) / 0.12)  # a ball of radius 0.12
        return torch.maximum(occupancy(tokens, queries, chunk, local), lump)

    def near_corner(mesh) -> int:
        return int((np.linalg.norm(rig.normalization.to_normalized(mesh.vertices) - corner.numpy(), axis=1)
                    < 0.15).sum())

    monkeypatch.setattr(rigger.model, "occupancy", with_floater)
    assert near_corner(plain.repose(rig, resolution=48)) > 20
    gated = rigger.repose(rig, resolution=48)
    assert near_corner(gated) == 0 and len(gated.split(only_watertight=False)) == 1
    pts = rig.normalization.to_object(rig.points[:500, :3])  # on the shape: the same occupancy
    assert np.allclose(rigger.occupancy(rig, pts), plain.occupancy(rig, pts), atol=1e-6)
    # The rule itself (one draw's field), with the carried surface moved away: far from it, the
    # field is kept inside the blobs (the inside of a part thicker than the support) and faded
    # outside them.
    one = Rigger(rigger.model, model_id=rigger.model_id, field_draws=1)
    decoded = one.decode(rig)
    posed = decoded["support"][1]
    decoded["support"] = (torch.tensor([[-0.7, -0.7, -0.7]]), posed)
    centers, far = posed.x[0], torch.tensor([[0.6, 0.6, 0.6]])
    assert (rigger.model.blob_weight_sum(posed, centers[None])[0] >= 0.1).all()
    kept = one.field(decoded)(centers) - plain.field(decoded)(centers)
    faded = one.field(decoded)(far) - plain.field(decoded)(far)
    assert torch.allclose(kept, torch.zeros_like(kept)) and faded.item() < -100
    with pytest.raises(ValueError, match="support"):
        Rigger(rigger.model, support=0.0)


def test_blob_centers_sit_on_the_shape(rigger, toy_mesh):
    rig = rigger.rig(toy_mesh)
    centers = rig.rest_pose().location
    dist = np.linalg.norm(centers[:, None] - surface_samples(toy_mesh, 4000, 1)[None], axis=-1).min(1)
    assert dist.max() < 2 * rigger.cfg.init_radius


def test_same_input_and_seed_give_the_same_rig_and_mesh(rigger, toy_mesh):
    a, b = rigger.rig(toy_mesh, seed=3), rigger.rig(toy_mesh, seed=3)
    assert np.array_equal(a.points, b.points)
    assert torch.equal(a.blobs.x, b.blobs.x) and torch.equal(a.blobs.f, b.blobs.f)
    ma, mb = rigger.repose(a, resolution=32), rigger.repose(b, resolution=32)
    assert np.array_equal(ma.vertices, mb.vertices)
    assert not np.array_equal(rigger.rig(toy_mesh, seed=4).points, a.points)


def test_a_stray_vertex_no_face_uses_changes_neither_the_rig_nor_its_fit_score(rigger, toy_mesh):
    """Modelling leaves vertices that no face uses; one far away must not shrink the shape in
    the normalized cube (before, one stray 10 units off took a character's fit from 0.70 to 0.15)."""
    import trimesh

    from canor_core.inference import rest_fit_points

    far = np.array([[0.0, 0.0, 10.0]])
    strayed = trimesh.Trimesh(np.vstack([toy_mesh.vertices, far]), toy_mesh.faces, process=False)
    a, b = rigger.rig(toy_mesh, seed=0), rigger.rig(strayed, seed=0)
    assert a.normalization == b.normalization and torch.equal(a.blobs.x, b.blobs.x)
    got, want = rest_fit_points(strayed.vertices, strayed.faces), rest_fit_points(toy_mesh.vertices, toy_mesh.faces)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    # The stray vertex is still re-posed: every blob moved by d carries it (and the mesh) by d.
    d = np.array([0.05, -0.02, 0.1])
    rest = b.rest_pose()
    shifted = Pose(rest.location + d, rest.rotation, rest.scale)
    for options in ({"iterations": 0}, {}):
        moved = rigger.tracker(b, strayed.vertices, strayed.faces, **options)(shifted)
        assert np.isfinite(moved).all() and np.allclose(moved[-1], far[0] + d, atol=1e-4)


def test_averaged_draws_steady_the_blobs_across_seeds(rigger, toy_mesh):
    """A rig's blobs are the mean of ``draws`` draws of surface samples: with one draw they are
    the encoding of the rig's own samples, and the mean of four moves less from seed to seed."""
    one = Rigger(rigger.model, model_id=rigger.model_id, draws=1)
    rig = one.rig(toy_mesh, seed=0)
    points = torch.from_numpy(rig.points)[None]
    assert torch.allclose(rig.blobs.x, rigger.model.encode(points)["blobs"].x, atol=1e-6)
    four = rigger.rig(toy_mesh, seed=0)
    assert rigger.draws == 4 and np.array_equal(four.points, rig.points)
    assert not torch.allclose(four.blobs.x, rig.blobs.x)

    def spread(r):
        x = torch.stack([r.rig(toy_mesh, seed=s).blobs.x[0] for s in range(0, 40, 4)])  # (10, K, 3)
        return float((x - x.mean(0)).norm(dim=-1).mean())
    assert spread(rigger) < 0.75 * spread(one)
    pose = rigger.pose_of(toy_mesh, four, seed=0)  # the same draws: the rest pose exactly
    assert np.allclose(pose.location, four.rest_pose().location, atol=1e-5)
    with pytest.raises(ValueError, match="draws"):
        Rigger(rigger.model, draws=0)


def test_field_is_the_mean_probability_of_the_rigs_draws(rigger, toy_mesh):
    """A rig keeps the samples of the draws its field reads; the decoded occupancy is the mean of
    what the decoder gives with each draw's samples alone, in the rest pose and in a pose. A rig
    stored without them (an older rig) decodes its one draw; bad draws are refused."""
    rig = rigger.rig(toy_mesh, seed=0)
    assert rigger.field_draws == 4 and len(rig.draw_points) == 3
    assert all(p.shape == rig.points.shape and not np.array_equal(p, rig.points) for p in rig.draw_points)
    one = Rigger(rigger.model, model_id=rigger.model_id, field_draws=1)
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, (3000, 3))
    pose = rig.rest_pose()
    pose.location[0] += (0.0, 0.05, 0.0)
    draws = [Rig(rig.blobs, p, rig.normalization, rig.model_id) for p in (rig.points, *rig.draw_points)]
    for p in (None, pose):
        mean = np.mean([one.occupancy(d, pts, p) for d in draws], axis=0)
        assert np.allclose(rigger.occupancy(rig, pts, p), mean, atol=1e-5)
        assert np.allclose(one.occupancy(rig, pts, p), one.occupancy(draws[0], pts, p))
    assert np.abs(rigger.occupancy(rig, pts) - one.occupancy(rig, pts)).max() > 1e-3  # the draws differ
    stored = json.loads(json.dumps(rig.to_dict()))
    again = Rig.from_dict(stored)
    assert np.allclose(rigger.occupancy(again, pts), rigger.occupancy(rig, pts), atol=1e-6)
    older = Rig.from_dict({k: v for k, v in stored.items() if k != "draw_points"})
    assert np.allclose(rigger.occupancy(older, pts), one.occupancy(rig, pts), atol=1e-6)
    assert len(Rigger(rigger.model, model_id=rigger.model_id, draws=1).rig(toy_mesh).draw_points) == 0
    for bad, match in ((stored["draw_points"][0][:10], "shape"), ("x", "not a list"), ([[["a"]]], "numeric")):
        with pytest.raises(InputError, match=match):
            Rig.from_dict(stored | {"draw_points": bad if bad == "x" else [bad]})
    with pytest.raises(ValueError, match="field_draws"):
        Rigger(rigger.model, field_draws=0)


def test_pose_read_with_centre_turns_turns_each_blob_by_its_centres_motion(rigger, toy_mesh):
    """With ``turns`` a read pose's rotations are each blob's rest rotation turned by its
    centres' motion (``centre_turns``): the rig's own shape reads its rest rotations back, the
    shape turned as a whole reads the rest rotations turned by as much where the network's
    rotation head does not."""
    import trimesh
    from scipy.spatial.transform import Rotation

    from canor_core.geometry import quaternion_to_matrix

    turned = Rigger(rigger.model, model_id=rigger.model_id, turns=0.3)
    rig = turned.rig(toy_mesh, seed=0)
    rest_r = quaternion_to_matrix(rig.blobs.r[0].double()).numpy()
    same = turned.pose_of(toy_mesh, rig, seed=0)
    assert np.allclose(quaternion_to_matrix(torch.as_tensor(same.rotation)).numpy(), rest_r, atol=1e-4)
    whole = Rotation.from_rotvec([np.pi / 2, 0.0, 0.0]).as_matrix()  # onto its side
    centre = toy_mesh.bounding_box.centroid
    lying = trimesh.Trimesh((toy_mesh.vertices - centre) @ whole.T + centre, toy_mesh.faces, process=False)
    pose = turned.pose_of(lying, rig, seed=0)
    read = quaternion_to_matrix(torch.as_tensor(pose.rotation)).numpy() @ rest_r.transpose(0, 2, 1)  # (K, 3, 3)
    network = rigger.pose_of(lying, rig, seed=0)
    by_network = quaternion_to_matrix(torch.as_tensor(network.rotation)).numpy() @ rest_r.transpose(0, 2, 1)
    angle = lambda r: np.degrees(np.arccos(np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))  # noqa: E731
    # Measured 4.5° where this was written and 17.3° on another CPU (the fitted model's centres
    # differ with the CPU's kernels); the network's own rotations: about 90°.
    err = np.median(angle(read @ whole.T))
    assert err < 30.0 and err < 0.5 * np.median(angle(by_network @ whole.T))
    assert np.allclose(pose.location, network.location)  # the centres are the network's either way
    with pytest.raises(ValueError, match="turns"):
        Rigger(rigger.model, turns=0.0)


def test_rig_survives_a_json_round_trip(rigger, toy_mesh):
    rig = rigger.rig(toy_mesh)
    text = json.dumps(rig.to_dict())
    again = Rig.from_dict(json.loads(text))
    assert again._features is None  # recomputed from the stored points
    # every stored sample reads back bit for bit, at float32's shortest text (not float64's)
    assert all(np.array_equal(a, b) for a, b in zip((again.points, *again.draw_points),
                                                    (rig.points, *rig.draw_points), strict=True))
    assert len(text) < 0.7 * len(json.dumps([rig.points.tolist(), *(p.tolist() for p in rig.draw_points)]))
    ma, mb = rigger.repose(rig, resolution=32), rigger.repose(again, resolution=32)
    assert ma.vertices.shape == mb.vertices.shape
    assert np.abs(ma.vertices - mb.vertices).max() < 1e-5


def test_object_space_in_and_out(rigger, toy_mesh):
    moved = toy_mesh.copy()
    moved.apply_scale(10.0)
    moved.apply_translation([5.0, -2.0, 1.0])
    base, big = rigger.rig(toy_mesh), rigger.rig(moved)
    assert np.allclose(big.rest_pose().location, base.rest_pose().location * 10 + [5, -2, 1], atol=1e-3)
    assert np.allclose(big.radii(), base.radii() * 10, rtol=1e-4)
    a, b = rigger.repose(base, resolution=32), rigger.repose(big, resolution=32)
    assert np.allclose(b.bounds, a.bounds * 10 + [5, -2, 1], atol=1e-2)


def test_moving_a_blob_changes_the_shape_near_it(rigger, toy_mesh):
    rig = rigger.rig(toy_mesh)
    rest = rig.rest_pose()
    probe = np.random.default_rng(0).uniform(-0.6, 0.6, (20000, 3))
    before = rigger.occupancy(rig, probe)
    for k in range(rig.n_blobs):
        pose = rig.rest_pose()
        pose.location[k] += [0.0, 0.0, 0.15]
        change = np.abs(rigger.occupancy(rig, probe, pose) - before)
        dist = np.minimum(np.linalg.norm(probe - rest.location[k], axis=1),
                          np.linalg.norm(probe - pose.location[k], axis=1))
        near, far = change[dist < 0.25].mean(), change[dist > 0.5].mean()
        assert near > 1e-3 and near > 5 * far, (k, near, far)  # local influence


def test_scaling_a_blob_changes_its_radius(rigger, toy_mesh):
    rig = rigger.rig(toy_mesh)
    pose = rig.rest_pose()
    pose.scale[0] = 2.0
    blobs = rigger.posed_blobs(rig, pose)
    assert torch.allclose(blobs.s[0, 0], rig.blobs.s[0, 0] * 2.0)
    assert torch.equal(blobs.s[0, 1:], rig.blobs.s[0, 1:])


def test_pose_of_the_same_shape_is_the_rest_pose(rigger, toy_mesh):
    rig = rigger.rig(toy_mesh, seed=0)
    pose = rigger.pose_of(toy_mesh, rig, seed=0)
    assert np.allclose(pose.location, rig.rest_pose().location, atol=1e-5)
    assert Pose.from_dict(json.loads(json.dumps(pose.to_dict()))).n_blobs == rig.n_blobs


@pytest.mark.parametrize("shape, message", [
    (np.zeros((0, 3)), "empty"),
    (np.full((10, 3), np.nan), "NaN"),
    (np.ones((10, 3)), "degenerate"),
    (np.random.default_rng(0).random((10, 3)) * 1e12, "coordinates"),
    ((np.eye(3), np.array([[0, 1, 5]])), "faces"),
    ((np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]), np.array([[0, 1, 2]])), "zero total area"),
    (np.zeros((5, 2)), "shape"),
    ("mesh.obj", "cannot rig"),
])
def test_bad_input_gives_a_clear_error(rigger, shape, message):
    with pytest.raises(InputError, match=message):
        rigger.rig(shape)


def test_bad_poses_and_foreign_rigs_are_rejected(rigger, toy_mesh, cfg):
    rig = rigger.rig(toy_mesh)
    with pytest.raises(InputError, match="blobs"):
        rigger.repose(rig, Pose(np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1))))
    with pytest.raises(InputError, match="zero quaternion"):
        Pose(np.zeros((2, 3)), np.zeros((2, 4)))
    # A zero or mirrored scale is a pose an animator makes: accepted, used clamped and unmirrored.
    assert np.allclose(Pose(np.zeros((1, 3)), [[1.0, 0, 0, 0]], [[-1.0, 0.0, 20.0]]).effective_scale(),
                       [[1.0, 0.05, 10.0]])
    with pytest.raises(InputError, match="pose scale contains NaN"):
        Pose(np.zeros((1, 3)), [[1.0, 0, 0, 0]], [[1.0, np.nan, 1.0]])
    other = Rigger(rigger.model, model_id="another")
    with pytest.raises(InputError, match="rig the mesh again"):
        other.repose(rig)


def test_unavailable_device_is_a_clear_error(rigger):
    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    with pytest.raises(InputError, match="cuda"):
        Rigger(rigger.model, device="cuda")


def test_reposing_with_another_frames_blobs_moves_toward_that_frame(rigger):
    """The paper's protocol in miniature: rig the rest frame, take the pose blobs of frames
    with the head lifted, and decode; the result must be closer to those frames than the
    unchanged rest shape is."""
    rig = rigger.rig(toy_rest())
    gains = []
    for target in [(0.0, 0.12), (1.5, 0.12), (3.0, 0.12)]:
        pose = rigger.pose_of(toy_pose_mesh(target), rig)
        gains.append(iou_with_toy(rigger, rig, pose, target) - iou_with_toy(rigger, rig, None, target))
    assert np.mean(gains) > 0.02, gains


def test_mesh_inside_from_surface_samples_matches_the_shape():
    """Point winding numbers: right inside a sphere, outside it, with normals flipped, and on
    an open mesh (a sphere with a cap missing) away from the hole."""
    import trimesh

    from canor_core.inference import mesh_inside, rest_fit_points

    sphere = trimesh.creation.icosphere(4, radius=0.5)
    pts = np.random.default_rng(1).uniform(-0.7, 0.7, (4000, 3))
    r = np.linalg.norm(pts, axis=1)
    clear = np.abs(r - 0.5) > 0.03  # away from the surface, where samples blur it
    truth = r < 0.5
    assert (mesh_inside(sphere.vertices, sphere.faces, pts)[clear] == truth[clear]).mean() > 0.995
    flipped = sphere.faces[:, ::-1]
    assert (mesh_inside(sphere.vertices, flipped, pts)[clear] == truth[clear]).mean() > 0.995
    open_faces = sphere.faces[sphere.triangles_center[:, 2] < 0.45]  # a cap cut off
    low = clear & (pts[:, 2] < 0.2)
    assert (mesh_inside(sphere.vertices, open_faces, pts)[low] == truth[low]).mean() > 0.99
    points, inside = rest_fit_points(sphere.vertices, sphere.faces, n=2000)
    assert points.min() >= -0.6 - 1e-9 and points.max() <= 0.6 + 1e-9
    assert abs(inside.mean() - (4 / 3 * np.pi * 0.125) / 1.2 ** 3) < 0.04  # the sphere's share of the box


def test_blob_cover_is_high_where_the_blobs_sit_on_the_shape(rigger, toy_mesh):
    """The blobs of a fitted rig tile its own shape better than the same shape moved aside,
    or than its complement; the score is a cosine in [0, 1]."""
    from canor_core.inference import mesh_inside, rest_fit_points

    rig = rigger.rig(toy_mesh)
    points, inside = rest_fit_points(toy_mesh.vertices, toy_mesh.faces, n=4000)
    own = rigger.blob_cover(rig, points, inside)
    shift = np.array([0.5 * np.ptp(toy_mesh.vertices[:, 0]), 0.0, 0.0])
    moved = mesh_inside(toy_mesh.vertices + shift, toy_mesh.faces, points)
    assert 0 <= rigger.blob_cover(rig, points, moved) < own - 0.1
    assert 0 <= rigger.blob_cover(rig, points, ~inside) < own - 0.1
    assert own <= 1 and rigger.blob_cover(rig, points, np.zeros(len(points), bool)) == 0.0
