"""Every transform an animator can give an empty has a defined result: finite, bounded, or a
one-line ``CanorError`` (issue: no NaN ever reaches a cache)."""

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from canor_core import CanorError, InputError, Rigger, save_checkpoint
from canor_core.inference import MAX_REACH, MAX_SCALE, MIN_SCALE, Pose
from training.toy import toy_rest


@pytest.fixture(scope="module")
def setup(fitted, tmp_path_factory):
    model, _ = fitted
    toy_mesh = toy_rest()
    rigger = Rigger.load(save_checkpoint(tmp_path_factory.mktemp("ckpt") / "toy.safetensors", model, {}))
    rig = rigger.rig(toy_mesh, seed=0)
    track = rigger.tracker(rig, toy_mesh.vertices, toy_mesh.faces)
    return rigger, rig, track


def test_zero_scale_shrinks_one_part_and_keeps_the_rest(setup, toy_mesh):
    rigger, rig, track = setup
    pose = rig.rest_pose()
    pose.scale[0] = 0.0  # a slip of the S key
    verts = track(pose)
    assert np.isfinite(verts).all()
    assert np.allclose(verts, track(_with_scale(rig, 0, MIN_SCALE)), atol=1e-6)  # clamped to the floor
    mesh = rigger.repose(rig, pose, resolution=32)
    assert len(mesh.faces) > 100 and np.isfinite(mesh.vertices).all()
    far = np.linalg.norm(toy_mesh.vertices - rig.rest_pose().location[0], axis=1) > 4 * rig.radii()[0, 0]
    assert np.abs(verts - toy_mesh.vertices)[far].max() < 0.05 * np.ptp(toy_mesh.vertices, 0).max()


def _with_scale(rig, k, value):
    pose = rig.rest_pose()
    pose.scale[k] = value
    return pose


def test_a_mirrored_empty_acts_as_its_unmirrored_size(setup):
    rigger, rig, track = setup
    mirrored = _with_scale(rig, 1, (-1.3, 1.3, 1.3))
    plain = _with_scale(rig, 1, 1.3)
    assert np.array_equal(track(mirrored), track(plain))
    probe = np.random.default_rng(0).uniform(-0.5, 0.5, (2000, 3))
    assert np.array_equal(rigger.occupancy(rig, probe, mirrored), rigger.occupancy(rig, probe, plain))


def test_huge_scale_and_far_locations_are_clamped(setup, toy_mesh):
    rigger, rig, track = setup
    assert np.array_equal(track(_with_scale(rig, 2, 1e6)), track(_with_scale(rig, 2, MAX_SCALE)))
    pose = rig.rest_pose()
    pose.location[3] += 1e6
    verts = track(pose)
    extent = np.ptp(toy_mesh.vertices, 0).max()
    assert np.isfinite(verts).all() and np.abs(verts).max() < (MAX_REACH + 1) * extent


@pytest.mark.parametrize("field, value", [("location", np.nan), ("rotation", np.inf), ("scale", -np.inf)])
def test_a_pose_edited_after_construction_is_checked_at_every_call(setup, field, value):
    rigger, rig, track = setup
    pose = rig.rest_pose()
    getattr(pose, field)[3, 0] = value  # as a broken driver would
    for call in (lambda: track(pose), lambda: rigger.repose(rig, pose, resolution=16),
                 lambda: rigger.occupancy(rig, np.zeros((3, 3)), pose)):
        with pytest.raises(InputError, match=f"pose {field} of blob 3 is not finite"):
            call()


def test_meshes_reduced_to_nothing_are_refused(setup):
    rigger = setup[0]
    with pytest.raises(InputError, match="only 2 distinct points"):
        rigger.rig(np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]]))
    bad = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [np.nan, 0, 0]])
    with pytest.raises(InputError, match=r"NaN or infinite values \(1 of 4 rows\)"):
        rigger.rig((bad, np.array([[0, 1, 2], [1, 2, 3]])))


def test_untidy_meshes_rig(setup):
    """Loose vertices, duplicate and zero-area faces, flipped normals, several shells."""
    rigger = setup[0]
    a, b = trimesh.creation.icosphere(2), trimesh.creation.box()
    b.apply_translation([2.0, 0, 0])
    b.invert()
    v = np.concatenate([a.vertices, b.vertices, [[5.0, 5.0, 5.0]]])
    f = np.concatenate([a.faces, b.faces + len(a.vertices), a.faces[:10], [[0, 0, 1]]])
    rig = rigger.rig((v, f))
    assert np.isfinite(rig.rest_pose().location).all()
    assert np.isfinite(rigger.tracker(rig, v, f)(rig.rest_pose())).all()


def test_a_million_triangle_mesh_rigs_and_tracks(setup):
    """1,310,720 triangles (655,362 vertices): rig, a tracked frame and a remesh, all finite.
    Measured here: rig 0.9 s, tracker setup 2.9 s, 3.6 s a frame, peak RSS about 1 GB."""
    rigger = setup[0]
    m = trimesh.creation.icosphere(subdivisions=8)
    m.vertices[:, 0] *= 2.0
    assert len(m.faces) > 1_000_000
    rig = rigger.rig(m)
    pose = rig.rest_pose()
    pose.location[1] += 0.1
    out = rigger.tracker(rig, m.vertices, m.faces)(pose)
    assert out.shape == m.vertices.shape and np.isfinite(out).all()
    moved = np.linalg.norm(out - m.vertices, axis=1)
    assert 0 < moved.max() < 1.0 and np.median(moved) < moved.max()
    assert np.isfinite(rigger.repose(rig, pose, resolution=32).vertices).all()


finite = st.floats(-10, 10, allow_nan=False)
scales = st.one_of(finite, st.sampled_from([0.0, 1e-9, -1e-9, 1.0, np.nan, np.inf]))
offsets = st.one_of(st.floats(-100, 100, allow_nan=False), st.sampled_from([np.nan, -np.inf]))
edits = st.lists(st.tuples(st.integers(0, 3), st.tuples(scales, scales, scales),
                           st.tuples(finite, finite, finite, finite), st.tuples(offsets, offsets, offsets)),
                 min_size=1, max_size=4)


@settings(max_examples=30, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=edits)
def test_fuzz_pose_edits_give_finite_bounded_output_or_one_line(setup, toy_mesh, edits):
    rigger, rig, track = setup
    extent = np.ptp(toy_mesh.vertices, 0).max()
    pose = rig.rest_pose()
    for k, scale, quat, offset in edits:
        pose.scale[k] = scale
        pose.rotation[k] = quat
        pose.location[k] = pose.location[k] + np.array(offset) * extent
    try:
        verts = track(pose)
        occ = rigger.occupancy(rig, toy_mesh.vertices[:200], pose)
    except CanorError as exc:
        assert "\n" not in str(exc) and str(exc)
        return
    assert np.isfinite(verts).all() and np.isfinite(occ).all()
    # Every blob's motion is bounded (reach and scale clamped), so is every vertex's.
    assert np.abs(verts - rig.normalization.center).max() < (MAX_REACH + 2 * MAX_SCALE) * extent
    assert Pose(pose.location, pose.rotation, pose.scale).n_blobs == rig.n_blobs
