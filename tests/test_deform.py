from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from canor_core import Blobs, InputError, Rigger, bundled_models, save_checkpoint
from canor_core.deform import SurfaceTracker, blend_spread, blob_skinning, local_thickness, skinning_weights
from canor_core.inference import resolve_model
from training.toy import toy_pose_mesh


def one_blob(x=(0.0, 0.0, 0.0), s=0.2, q=(1.0, 0.0, 0.0, 0.0)) -> Blobs:
    return Blobs(x=torch.tensor([[x]]), r=torch.tensor([[q]]), s=torch.tensor([[[s]]]),
                 o=torch.tensor([[1.0]]), f=torch.zeros(1, 1, 4))


def test_weights_are_normalized_and_finite_far_from_every_blob():
    blobs = Blobs(x=torch.tensor([[[0.0, 0, 0], [0.5, 0, 0]]]), r=torch.tensor([[[1.0, 0, 0, 0]] * 2]),
                  s=torch.full((1, 2, 1), 0.05), o=torch.tensor([[0.9, 0.4]]), f=torch.zeros(1, 2, 4))
    w = skinning_weights(torch.tensor([[0.01, 0, 0], [40.0, 0, 0], [-40.0, 0, 0]]), blobs)
    assert torch.isfinite(w).all() and torch.allclose(w.sum(-1), torch.ones(3))
    assert w[1, 1] > 0.99 and w[2, 0] > 0.99 and w[0, 0] > 0.99  # far points follow the blob that reaches them


def test_radius_edit_scales_about_the_blob_center():
    rest = one_blob(x=(0.1, 0.0, 0.0))
    grown = Blobs(x=rest.x, r=rest.r, s=rest.s * 2, o=rest.o, f=rest.f)
    out = blob_skinning(np.array([[0.2, 0.0, 0.0], [0.1, 0.05, 0.0]]), rest, grown)
    assert np.allclose(out, [[0.3, 0.0, 0.0], [0.1, 0.1, 0.0]], atol=1e-9)


def test_tracking_pulls_skinned_vertices_onto_the_level_set():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.25)
    # The pull itself, without the strain gate (a bare field that swells a still sphere).
    track = SurfaceTracker(sphere.vertices, sphere.faces, one_blob(), iterations=4, max_step=0.02,
                           strain_tolerance=None)

    def field(p):  # a sphere of radius 0.3 as logits, positive inside
        return 20.0 * (0.3 - p.norm(dim=-1))

    radii = np.linalg.norm(track(one_blob(), field), axis=1)
    assert abs(radii.mean() - 0.3) < 0.005 and radii.std() < 0.003
    # Without a field it is plain skinning; with max_step the pull per iteration is bounded.
    assert np.allclose(np.linalg.norm(track(one_blob(), None), axis=1), 0.25, atol=1e-5)
    # On a big mesh the pull is computed at a subset of vertices and spread over the edges.
    fine = trimesh.creation.icosphere(subdivisions=5, radius=0.25)
    sparse = SurfaceTracker(fine.vertices, fine.faces, one_blob(), iterations=4, max_queries=1000,
                            strain_tolerance=None)
    assert len(sparse.queried) == 1000 < len(fine.vertices)
    radii = np.linalg.norm(sparse(one_blob(), field), axis=1)
    assert abs(radii.mean() - 0.3) < 0.005 and radii.std() < 0.005
    short = SurfaceTracker(sphere.vertices, sphere.faces, one_blob(), iterations=1, max_step=0.02,
                           strain_tolerance=None)
    assert np.linalg.norm(short(one_blob(), field), axis=1).max() < 0.25 + 0.02 + 1e-5


def test_a_gate_scales_each_queried_pull_by_its_trust():
    """``gate`` (a learned trust, ``benchmarks/learned_gate.py``) scales each point's pull: zero
    trust on one side of a sphere keeps it skinned there, full trust elsewhere tracks as before."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.25)

    def field(p):  # a sphere of radius 0.3 as logits, positive inside
        return 20.0 * (0.3 - p.norm(dim=-1))

    def trust_upper(field_seen, start):
        assert field_seen is field and start.shape == (len(sphere.vertices), 3)
        return (start[:, 2] > 0).float()

    options = dict(iterations=4, max_step=0.02, smoothing=0, strain_tolerance=None)
    free = np.linalg.norm(SurfaceTracker(sphere.vertices, sphere.faces, one_blob(), **options)(one_blob(), field),
                          axis=1)
    gated = np.linalg.norm(SurfaceTracker(sphere.vertices, sphere.faces, one_blob(), gate=trust_upper,
                                          **options)(one_blob(), field), axis=1)
    upper, lower = sphere.vertices[:, 2] > 0, sphere.vertices[:, 2] <= 0
    assert np.allclose(gated[lower], 0.25, atol=1e-6) and np.allclose(gated[upper], free[upper], atol=1e-6)
    assert abs(free.mean() - 0.3) < 0.005


def test_tracking_trusts_the_decoder_only_where_it_reproduced_the_rest_surface():
    """The decoder's rest error is its confidence: on the half of a sphere where the decoded
    rest surface missed the mesh by the pull's reach, a pose's pull is not applied (the mesh
    stays skinned); where it hit the mesh the change of the surface is tracked as before."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.25)
    rest, moved = one_blob(s=0.5), one_blob(x=(0.0, 0.0, 0.2), s=0.5)  # every vertex moves 0.2
    shift = torch.tensor([0.0, 0.0, 0.2])

    def rest_field(p):  # the mesh's own sphere for x < 0; 0.1 too large for x > 0
        return 20.0 * (torch.where(p[:, 0] > 0, 0.35, 0.25) - p.norm(dim=-1))

    def posed_field(p):  # the pose swells the sphere to 0.28 (everywhere, carried by the blob)
        return 20.0 * (0.28 - (p - shift).norm(dim=-1))

    for bad in (0.0, -0.04):
        with pytest.raises(ValueError, match="rest_tolerance"):
            SurfaceTracker(sphere.vertices, sphere.faces, rest, rest_tolerance=bad)

    def radii(rest_tolerance):
        track = SurfaceTracker(sphere.vertices, sphere.faces, rest, iterations=2, smoothing=0,
                               rest_tolerance=rest_tolerance, strain_tolerance=None)
        track.set_rest_field(rest_field)
        return np.linalg.norm(track(moved, posed_field) - shift.numpy(), axis=1)

    sure, unsure = sphere.vertices[:, 0] < -0.1, sphere.vertices[:, 0] > 0.1
    gated, ungated = radii(0.04), radii(None)
    assert np.allclose(gated[sure], 0.28, atol=2e-3) and np.allclose(ungated[sure], 0.28, atol=2e-3)
    assert np.allclose(gated[unsure], 0.25, atol=1e-4)  # skinned: the decoder did not know this half
    assert (ungated[unsure] < 0.245).all()  # ungated, its rest error pulled them in, against the swelling


def two_blobs(right_shift=(0.0, 0.0, 0.0), s=0.1) -> Blobs:
    x = torch.tensor([[[-0.2, 0.0, 0.0], [0.2, 0.0, 0.0]]]) + torch.tensor([[0.0, 0.0, 0.0], list(right_shift)])
    return Blobs(x=x, r=torch.tensor([[[1.0, 0, 0, 0]] * 2]), s=torch.full((1, 2, 1), s),
                 o=torch.ones(1, 2), f=torch.zeros(1, 2, 4))


def test_strain_gate_keeps_a_pull_that_restores_the_rest_edges_and_drops_one_that_stretches_them():
    """``strain_tolerance`` (off by default) applies the pull where it brings the mesh's edges back
    toward their rest lengths and fades it where it changes them more than skinning did. A sphere
    skinned by a blob grown by 1.2 (every edge 20 % long): a field that keeps the sphere's rest
    size on its upper half pulls it back (its edges regain their rest lengths: tracked); one 10 %
    larger still on its lower half pulls it out (the edges 32 % long, 12 % more than skinning's
    20 %, past a tolerance of half of it: the mesh stays skinned there)."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.25)
    rest = one_blob(s=0.2)
    grown = Blobs(x=rest.x, r=rest.r, s=rest.s * 1.2, o=rest.o, f=rest.f)  # skinning: radius 0.3

    def field(p):  # radius 0.25 above the equator, 0.33 below, as logits (positive inside)
        return 20.0 * (torch.where(p[:, 2] > 0, 0.25, 0.33) - p.norm(dim=-1))

    for bad in (0.0, -0.01):
        with pytest.raises(ValueError, match="strain_tolerance"):
            SurfaceTracker(sphere.vertices, sphere.faces, rest, strain_tolerance=bad)
    options = dict(iterations=4, max_step=0.02, smoothing=0)
    radii = {tol: np.linalg.norm(SurfaceTracker(sphere.vertices, sphere.faces, rest, strain_tolerance=tol,
                                                **options)(grown, field), axis=1) for tol in (None, 0.5)}
    upper, lower = sphere.vertices[:, 2] > 0.05, sphere.vertices[:, 2] < -0.05
    assert np.allclose(radii[None][upper], 0.25, atol=2e-3) and np.allclose(radii[None][lower], 0.33, atol=2e-3)
    assert np.allclose(radii[0.5][upper], 0.25, atol=2e-3)  # back to its rest edges: tracked
    assert np.allclose(radii[0.5][lower], 0.3, atol=1e-6)  # stretched further: left skinned
    without_faces = SurfaceTracker(sphere.vertices, None, rest, strain_tolerance=0.5, **options)(grown, field)
    assert np.allclose(np.linalg.norm(without_faces, axis=1)[lower], 0.33, atol=2e-3)  # no edges: no gate


def test_blend_spread_is_zero_where_the_blobs_agree_and_grows_at_a_joint():
    points = torch.tensor([[-0.4, 0.0, 0.0], [0.0, 0.0, 0.0], [0.4, 0.0, 0.0]])
    rest = two_blobs()
    w = skinning_weights(points, rest)
    together = Blobs(x=rest.x + torch.tensor([0.1, 0.2, -0.3]), r=rest.r, s=rest.s, o=rest.o, f=rest.f)
    for posed in (rest, together):  # at rest, and moved as one: every blob puts a point in one place
        blended = blob_skinning(points.numpy(), rest, posed)
        assert torch.allclose(blend_spread(points, w, rest, posed, torch.as_tensor(blended, dtype=torch.float32)),
                              torch.zeros(3), atol=1e-5)
    bent = two_blobs(right_shift=(0.0, 0.0, 0.1))  # the right blob lifted 0.1: the middle is a joint
    blended = torch.as_tensor(blob_skinning(points.numpy(), rest, bent), dtype=torch.float32)
    spread = blend_spread(points, w, rest, bent, blended)
    assert spread[1] == pytest.approx(0.05, abs=1e-4)  # two blobs, half and half, 0.1 apart: 0.1 sqrt(1/4)
    assert spread[0] < 1e-4 and spread[2] < 1e-4  # each end follows one blob


def bent_rod_moves(option: str, value: float) -> tuple[dict, np.ndarray, np.ndarray]:
    """A rod along x skinned by two blobs, the right one lifted 0.1 (the middle is a joint), and a
    field of the bent rod 0.02 thicker: how far the tracker moves each vertex from skinning, with
    ``option`` off (None) and at ``value``; and the side vertices at its two ends and at the joint."""
    rod = trimesh.creation.cylinder(radius=0.1, height=0.8, sections=24,
                                    transform=trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    rod = rod.subdivide().subdivide()
    rest, bent = two_blobs(), two_blobs(right_shift=(0.0, 0.0, 0.1))

    def field(p):  # the bent rod 0.02 thicker: it pulls every vertex out by 0.02
        lift = 0.1 * skinning_weights(torch.nn.functional.pad(p[:, :1], (0, 2)), rest)[:, 1]
        return 20.0 * (0.12 - torch.stack([p[:, 1], p[:, 2] - lift], -1).norm(dim=-1))

    for bad in (0.0, -0.01):
        with pytest.raises(ValueError, match=option):
            SurfaceTracker(rod.vertices, rod.faces, rest, **{option: bad})
    skinned = blob_skinning(rod.vertices, rest, bent)
    moved = {}
    for v in (None, value):
        track = SurfaceTracker(rod.vertices, rod.faces, rest, iterations=2, smoothing=0, strain_tolerance=None,
                               **{option: v})
        moved[v] = np.linalg.norm(track(bent, field) - skinned, axis=1)
    side = np.linalg.norm(rod.vertices[:, 1:], axis=1) > 0.099  # not the end caps
    ends, joint = side & (np.abs(rod.vertices[:, 0]) > 0.35), side & (np.abs(rod.vertices[:, 0]) < 0.03)
    assert ends.sum() > 20 and joint.sum() > 20
    assert (moved[None][ends | joint] > 0.008).all()  # ungated, the whole rod thickens
    return moved, ends, joint


def test_blend_gate_keeps_skinning_where_one_blob_carries_the_mesh():
    """With ``blend_tolerance`` the decoder's pull is applied where skinning blends blobs
    that disagree (the joint of a bent rod) and not where one blob carries the mesh rigidly
    (its two ends): there skinning is exact up to the blob's motion."""
    moved, ends, joint = bent_rod_moves("blend_tolerance", 0.02)
    assert moved[0.02][ends].max() < 1e-3  # gated, they stay skinned
    assert np.allclose(moved[0.02][joint], moved[None][joint], atol=1e-4)  # the joint is tracked as before


def test_strain_floor_keeps_skinning_where_it_kept_the_edges():
    """With ``strain_floor`` the decoder's pull is applied only where skinning strained the mesh:
    at the joint of a bent rod (its edges 2 % off their rest lengths), not at its ends, which one
    blob carries rigidly (every edge its rest length). A mesh without faces has no edges: no floor."""
    moved, ends, joint = bent_rod_moves("strain_floor", 0.01)
    assert moved[0.01][ends].max() < 1e-4  # rigid: skinning kept
    assert np.allclose(moved[0.01][joint], moved[None][joint], atol=1e-5)  # strained past the floor: tracked
    rest, bent = two_blobs(), two_blobs(right_shift=(0.0, 0.0, 0.1))
    points = np.array([[-0.4, 0.1, 0.0], [0.4, 0.1, 0.0]])

    def field(p):  # a rod of radius 0.12 along x
        return 20.0 * (0.12 - p[:, 1:].norm(dim=-1))

    off, on = (SurfaceTracker(points, None, rest, iterations=2, smoothing=0, strain_tolerance=None,
                              strain_floor=f)(bent, field) for f in (None, 0.01))
    assert np.allclose(on, off) and not np.allclose(on, blob_skinning(points, rest, bent), atol=1e-3)


def test_thin_floor_keeps_skinning_on_parts_thinner_than_the_floor():
    """``local_thickness`` reads a thin disk as thin and a ball as thick (past its reach); with
    ``thin_floor`` the pull is faded on the disk by its thickness over the floor (the decoded
    surface misses parts that thin) and kept whole on the ball."""
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.2)
    ball.apply_translation((-0.3, 0.0, 0.0))
    disk = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    disk.apply_scale((0.25, 0.25, 0.005))
    disk.apply_translation((0.3, 0.0, 0.0))
    mesh = trimesh.util.concatenate([ball, disk])
    on_ball = np.arange(len(mesh.vertices)) < len(ball.vertices)
    flat = ~on_ball & (np.linalg.norm(mesh.vertices[:, :2] - (0.3, 0.0), axis=1) < 0.2)  # not the disk's rim
    thick = local_thickness(mesh.vertices, mesh.faces, reach=0.08)  # the tracker's reach at a floor of 0.04
    assert np.all(thick[on_ball] == 0.08) and np.all(thick[flat] < 0.02)
    rest = one_blob(s=0.5)

    def field(p):  # both parts 0.01 thicker on every side
        ball_in = 0.21 - (p - torch.tensor([-0.3, 0.0, 0.0])).norm(dim=-1)
        return 20.0 * torch.where(p[:, 0] < 0, ball_in, 0.015 - p[:, 2].abs())

    for bad in (0.0, -0.01):
        with pytest.raises(ValueError, match="thin_floor"):
            SurfaceTracker(mesh.vertices, mesh.faces, rest, thin_floor=bad)
    moved = {}
    for floor in (None, 0.04):
        track = SurfaceTracker(mesh.vertices, mesh.faces, rest, iterations=2, smoothing=0, thin_floor=floor,
                               strain_tolerance=None)
        moved[floor] = np.linalg.norm(track(rest, field) - mesh.vertices, axis=1)
    assert (moved[None][on_ball | flat] > 0.008).all()  # no floor: both parts follow the field
    assert np.allclose(moved[0.04][on_ball], moved[None][on_ball], atol=1e-6)  # thick: tracked
    assert (moved[0.04][flat] <= moved[None][flat] * thick[flat] / 0.04 + 1e-6).all()  # thin: faded
    assert (moved[0.04][flat] < 0.5 * moved[None][flat]).all()


def test_fold_guard_falls_back_to_skinning_only_where_the_correction_folds():
    """A disk of a plane slid sideways (its rim folds) inside a correction off the plane
    (which folds nothing): the guard backs the correction off on the disk and its rim until no
    face folds, and leaves the rest of the mesh's correction as it was (it used to drop the
    whole frame's correction when its few passes did not settle)."""
    n = 41
    g = np.linspace(-0.4, 0.4, n)
    X, Y = np.meshgrid(g, g, indexing="ij")
    verts = np.stack([X.ravel(), Y.ravel(), np.zeros(n * n)], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    track = SurfaceTracker(verts, faces, one_blob(s=1.0), iterations=0)
    p = torch.as_tensor(verts, dtype=torch.float32)
    correction = torch.zeros_like(p)
    correction[:, 2] = 0.01
    correction[(p[:, :2] - torch.tensor([-0.1, 0.0])).norm(dim=-1) < 0.25, 0] += 0.06  # 3 edges

    def normals(q):
        t = q[torch.from_numpy(faces)]
        return torch.linalg.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])

    out = track._unfold(p, correction)
    assert not ((normals(p + out) * normals(p)).sum(-1) < 0).any()
    far = p[:, 0] > 0.2
    assert torch.equal(out[far], correction[far])
    backed_off = (out - correction).norm(dim=-1) > 1e-9
    assert 0 < backed_off.sum() < 0.5 * len(p)  # the disk is 29 % of the plane; the rest stands


@pytest.fixture(scope="module")
def rigger(fitted, tmp_path_factory):
    model, _ = fitted
    return Rigger.load(save_checkpoint(tmp_path_factory.mktemp("ckpt") / "toy.safetensors", model, {}))


def test_tracker_lands_the_users_mesh_closer_to_the_decoded_surface(rigger, toy_mesh):
    rig = rigger.rig(toy_mesh)
    pose = rigger.pose_of(toy_pose_mesh((1.5, 0.12)), rig)
    absolute = rigger.tracker(rig, toy_mesh.vertices, toy_mesh.faces, relative_to_rest=False,
                              strain_tolerance=None)(pose)  # the pull alone (the gate: its own test)
    skinned = rigger.tracker(rig, toy_mesh.vertices, toy_mesh.faces, iterations=0)(pose)
    assert absolute.shape == toy_mesh.vertices.shape and np.isfinite(absolute).all()

    def distance_in_logits(v):  # |logit| of the decoded occupancy: 0 on the surface
        p = np.clip(rigger.occupancy(rig, v, pose), 1e-6, 1 - 1e-6)
        return np.abs(np.log(p) - np.log1p(-p))

    assert np.median(distance_in_logits(absolute)) < 0.5 * np.median(distance_in_logits(skinned))


def test_tracking_relative_to_rest_keeps_the_rest_mesh_and_tracks_the_change(rigger, toy_mesh):
    rig = rigger.rig(toy_mesh)
    move = rigger.tracker(rig, toy_mesh.vertices, toy_mesh.faces)  # relative to rest: the default
    assert np.abs(move(None) - toy_mesh.vertices).max() < 1e-5  # the decoder's rest error is not applied
    assert np.abs(move(rig.rest_pose()) - toy_mesh.vertices).max() < 1e-4
    pose = rigger.pose_of(toy_pose_mesh((1.5, 0.12)), rig)
    skinned = rigger.tracker(rig, toy_mesh.vertices, toy_mesh.faces, iterations=0)(pose)
    tracked = move(pose)
    assert np.abs(tracked - skinned).max() > 1e-3  # the surface's change in this pose moved it
    # At the rest pose with no pull, the mesh is given back unchanged.
    rest = rigger.tracker(rig, toy_mesh.vertices, iterations=0)(None)
    assert np.abs(rest - toy_mesh.vertices).max() < 1e-5


def test_tracker_rejects_faces_that_index_missing_vertices(rigger, toy_mesh):
    rig = rigger.rig(toy_mesh)
    with pytest.raises(InputError, match="do not exist"):
        rigger.tracker(rig, toy_mesh.vertices[:10], toy_mesh.faces)


def test_models_resolve_by_name_or_path(tmp_path):
    for name, path in bundled_models().items():
        assert resolve_model(name) == path
    assert resolve_model(tmp_path / "mine.safetensors") == tmp_path / "mine.safetensors"
    with pytest.raises(InputError, match="no bundled model named 'unicorn'"):
        resolve_model("unicorn")


CHARACTERS = Path(__file__).resolve().parents[2] / "shared" / "data" / "quaternius" / "characters"


@pytest.mark.skipif(not (CHARACTERS / "Witch.glb").exists(), reason="shared data not present")
def test_tracking_keeps_a_gltf_characters_split_vertices_together_and_folds_nothing():
    """A glTF import: 9,798 vertices at 3,800 positions (split normals, UV seams, loose
    pieces that touch). Every copy of a position must move as one, in every frame, and no
    face may turn over where blob skinning did not turn it."""
    from training.mesh_io import read_animated_file

    seq = read_animated_file(CHARACTERS / "Witch.glb", max_frames=1)[0]
    verts, faces = seq.vertices[0].astype(np.float64), seq.faces
    _, group = np.unique(verts, axis=0, return_inverse=True)
    group = group.ravel()
    assert len(verts) > 2 * (group.max() + 1)  # mostly split vertices
    rigger = Rigger.load("characters")
    rig = rigger.rig((verts, faces), seed=0)
    # Ungated: the correction is as large as the decoder makes it, a test of the welding (the
    # Witch is one of the characters model's held-out test characters). The add-on's default
    # (gated) tracker must keep the copies together and fold nothing too.
    track = rigger.tracker(rig, verts, faces, rest_tolerance=None)
    default = rigger.tracker(rig, verts, faces)
    skin = rigger.tracker(rig, verts, faces, iterations=0)
    height = np.ptp(verts, 0).max()
    top = np.argsort(rig.rest_pose().location[:, 2])[-3:]

    def normals(p):
        t = p[faces]
        return np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])

    rest_normals = normals(verts)
    real = np.linalg.norm(rest_normals, axis=1) > 1e-12
    for amount in (0.05, 0.1, 0.15):
        pose = rig.rest_pose()
        pose.location[top[0]] += np.array([1.0, 0.0, 0.5]) * amount * height
        pose.location[top[1]] += np.array([-0.8, 0.5, 0.0]) * amount * height
        pose.location[top[2]] -= np.array([0.0, 0.0, 0.6]) * amount * height
        out, skinned = track(pose), skin(pose)
        assert np.abs(out - skinned).max() > 1e-3 * height  # the tracker did correct the mesh
        flipped_by_skin = (normals(skinned) * rest_normals).sum(1) < 0
        for moved in (out, default(pose)):
            center = np.zeros((group.max() + 1, 3))
            np.add.at(center, group, moved)
            center /= np.bincount(group)[:, None]
            assert np.linalg.norm(moved - center[group], axis=1).max() < 1e-5  # copies stay together
            folded = ((normals(moved) * normals(skinned)).sum(1) < 0) & real & ~flipped_by_skin
            assert folded.sum() == 0


def test_skinning_weights_can_leave_blobs_out():
    """``active``: only those blobs take weight, each row still sums to one, even for points
    that no active kernel reaches (their nearest active blob takes it all)."""
    import torch

    from canor_core import Blobs
    from canor_core.deform import skinning_weights

    K = 4
    blobs = Blobs(x=torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]]),
                  r=torch.tensor([[1.0, 0, 0, 0]]).expand(1, K, 4), s=torch.full((1, K, 1), 0.1),
                  o=torch.full((1, K), 0.5), f=torch.zeros(1, K, 8))
    points = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [50.0, 0, 0]])
    active = torch.tensor([True, False, True, True])
    w = skinning_weights(points, blobs, active=active)
    assert torch.allclose(w.sum(-1), torch.ones(3)) and (w[:, 1] == 0).all()
    assert w[1].argmax() in (0, 2) and w[2].argmax() == 3
    assert torch.allclose(skinning_weights(points, blobs, active=torch.ones(K, dtype=torch.bool)),
                          skinning_weights(points, blobs))


def test_centre_turns_read_a_whole_turn_and_a_limbs_own_turn():
    """Blob turns from the centres' motion (weighted Kabsch): a rigid turn of every centre is
    every blob's turn, at any reach; a limb far from the body, turned about its own root, turns
    its own blobs with it and leaves the body's unturned (a reach shorter than the gap)."""
    from scipy.spatial.transform import Rotation

    from canor_core.deform import centre_turns

    rng = np.random.default_rng(0)
    body = rng.uniform(-0.2, 0.2, (8, 3))
    limb = np.array([0.6, 0.0, 0.0]) + rng.uniform(-0.1, 0.1, (5, 3))
    rest = np.concatenate([body, limb])
    whole = Rotation.from_rotvec([0.3, 1.2, -0.5]).as_matrix()
    for reach in (0.05, 0.2, 5.0):
        turns = centre_turns(rest, rest @ whole.T + [0.1, -0.2, 0.3], reach)
        assert np.allclose(turns, whole, atol=1e-9)
    bend = Rotation.from_rotvec([0.0, 0.0, 1.0]).as_matrix()  # 57° about Z
    root = np.array([0.5, 0.0, 0.0])
    posed = np.concatenate([body, root + (limb - root) @ bend.T])
    turns = centre_turns(rest, posed, 0.06)
    angle = lambda r: np.degrees(np.arccos(np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))  # noqa: E731
    assert np.all(angle(turns[8:] @ bend.T) < 1.0) and np.all(angle(turns[:8]) < 1.0)
    assert np.allclose(np.linalg.det(turns), 1.0)  # rotations, never reflections
