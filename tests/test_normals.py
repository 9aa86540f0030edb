"""Surface samples with unit normals (``CanorConfig.point_normals``, a deviation): sampling,
the model's input contract, normals carried by the blobs, rigs, and the training pools."""

import json

import numpy as np
import pytest
import torch
import trimesh

from canor_core import Blobs, CanorModel, Rigger
from canor_core.config import PRESETS
from canor_core.deform import carry_normals, skinning_weights
from canor_core.errors import InputError
from canor_core.geometry import quaternion_to_matrix
from canor_core.inference import Rig, surface_samples
from training.data import SampleSpec, procedural_sequence

CFG = PRESETS["test"].replace(point_normals=True, local_k=4)


def test_samples_carry_outward_unit_normals_at_the_same_points():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    plain = surface_samples(sphere, 500, seed=3)
    oriented = surface_samples(sphere, 500, seed=3, normals=True)
    assert oriented.shape == (500, 6)
    np.testing.assert_array_equal(oriented[:, :3], plain)
    normal = oriented[:, 3:]
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0, atol=1e-9)
    radial = plain / np.linalg.norm(plain, axis=1, keepdims=True)
    assert (np.sum(normal * radial, axis=1) > 0.98).all()  # the faces' winding points outward
    inside_out = surface_samples((sphere.vertices, sphere.faces[:, ::-1]), 500, seed=3, normals=True)
    np.testing.assert_allclose(inside_out[:, 3:], normal)  # a mirrored object's winding is turned outward
    with pytest.raises(InputError, match="surface normals"):
        surface_samples(sphere.vertices, 100, seed=0, normals=True)  # a point cloud has no faces


def test_the_model_reads_six_channels_and_says_so():
    model = CanorModel(CFG).eval()
    with pytest.raises(ValueError, match=r"\(B, N, 6\) \(xyz and unit normal\)"):
        model.encode(torch.rand(1, CFG.n_points, 3))
    points = torch.rand(1, CFG.n_points, 6)
    with torch.no_grad():
        out = model(points, points, torch.rand(1, 10, 3))
    assert out["logits"].shape == (1, 10) and torch.isfinite(out["logits"]).all()


def test_flipping_the_normals_changes_the_decoded_occupancy():
    """The normals reach both the encoder and the local path (not silently dropped)."""
    torch.manual_seed(0)
    model = CanorModel(CFG).eval()
    points = torch.rand(1, CFG.n_points, 6) - 0.5
    points[..., 3:] = torch.nn.functional.normalize(points[..., 3:], dim=-1)
    flipped = torch.cat([points[..., :3], -points[..., 3:]], dim=-1)
    queries = torch.rand(1, 50, 3) - 0.5
    with torch.no_grad():
        a, b = model(points, points, queries)["logits"], model(flipped, flipped, queries)["logits"]
        enc = model.encode(points)
        flipped_encoding = model.encode(flipped)
        # Same features and blobs, only the local path's normals flipped:
        local = [model.decode(enc["blobs"], enc["features"], source=(p, enc["blobs"])) for p in (points, flipped)]
        c, d = (model.occupancy(dec["tokens"], queries, local=dec["local"]) for dec in local)
    assert not torch.allclose(enc["features"], flipped_encoding["features"])
    assert not torch.allclose(a, b)
    assert not torch.allclose(c, d)


def test_blobs_turn_normals_with_their_rotation():
    torch.manual_seed(0)
    K = 3
    rest = Blobs(x=torch.rand(1, K, 3), r=torch.tensor([[[1.0, 0, 0, 0]] * K]), s=torch.full((1, K, 1), 0.3),
                 o=torch.ones(1, K), f=torch.zeros(1, K, 4))
    angle = torch.tensor(0.7)
    q = torch.stack([torch.cos(angle / 2), torch.tensor(0.0), torch.tensor(0.0), torch.sin(angle / 2)])
    posed = Blobs(x=rest.x + 0.2, r=q.expand(1, K, 4).contiguous(), s=rest.s * 1.5, o=rest.o, f=rest.f)
    normals = torch.nn.functional.normalize(torch.randn(1, 20, 3), dim=-1)
    points = torch.rand(1, 20, 3)
    turned = carry_normals(normals, skinning_weights(points, rest), rest, posed)
    expected = normals @ quaternion_to_matrix(q).T  # every blob turns the same way: a rigid turn
    torch.testing.assert_close(turned, expected, atol=1e-5, rtol=0)


def test_a_squashed_blob_turns_normals_as_it_turns_the_surface():
    """Under a per-axis radius edit a normal turns by the inverse transpose, not by the motion."""
    from canor_core.deform import carry_points

    rest = Blobs(x=torch.zeros(1, 1, 3), r=torch.tensor([[[1.0, 0, 0, 0]]]), s=torch.full((1, 1, 3), 0.3),
                 o=torch.ones(1, 1), f=torch.zeros(1, 1, 4))
    posed = Blobs(x=rest.x, r=rest.r, s=torch.tensor([[[0.3, 0.3, 0.15]]]), o=rest.o, f=rest.f)
    corner = torch.tensor([[[0.0, 0.0, 0.0], [0.1, 0.0, -0.1], [0.0, 0.1, 0.0]]])  # on the plane x + z = 0
    weights = torch.ones(1, 3, 1)
    a, b, c = carry_points(corner, weights, rest, posed)[0]
    truth = torch.nn.functional.normalize(torch.linalg.cross(b - a, c - a), dim=0)
    truth = truth * torch.sign(truth[0])  # the side the rest normal (1, 0, 1)/√2 points to
    turned = carry_normals(torch.tensor([[[1.0, 0.0, 1.0]]]) / 2 ** 0.5, weights[:, :1], rest, posed)[0, 0]
    torch.testing.assert_close(turned, truth, atol=1e-6, rtol=0)


def test_a_rig_keeps_its_normals_and_a_model_refuses_a_rig_without_them(tmp_path):
    from canor_core.checkpoint import save_checkpoint

    save_checkpoint(tmp_path / "n.safetensors", CanorModel(CFG), {})
    save_checkpoint(tmp_path / "p.safetensors", CanorModel(PRESETS["test"].replace(local_k=4)), {})
    with_normals, plain = Rigger.load(tmp_path / "n.safetensors"), Rigger.load(tmp_path / "p.safetensors")
    mesh = trimesh.creation.capsule(height=1.0, radius=0.2)
    rig = with_normals.rig(mesh)
    assert rig.points.shape == (CFG.n_points, 6)
    again = Rig.from_dict(json.loads(json.dumps(rig.to_dict())))
    np.testing.assert_array_equal(again.points, rig.points)
    np.testing.assert_array_equal(with_normals.occupancy(again, mesh.vertices),
                                  with_normals.occupancy(rig, mesh.vertices))
    for width in (4, 7):
        with pytest.raises(InputError, match=r"expected \(N, 3\) or \(N, 6\)"):
            Rig.from_dict({**rig.to_dict(), "points": np.zeros((10, width)).tolist()})
    with pytest.raises(ValueError, match="6 channels"):  # the model itself, called without a Rigger
        with_normals.model.decode(rig.blobs, with_normals.features(rig),
                                  source=(torch.zeros(1, CFG.n_points, 3), rig.blobs))
    foreign = plain.rig(mesh)
    foreign.model_id = with_normals.model_id  # even under the right fingerprint, three channels are refused
    with pytest.raises(InputError, match="channels"):
        with_normals.occupancy(foreign, mesh.vertices)


def test_training_pools_carry_normals_under_their_own_cache_key():
    spec = SampleSpec(n_surface=300, n_uniform=300, n_near=300, mesh_res=48, normals=True)
    assert spec.key() != SampleSpec(n_surface=300, n_uniform=300, n_near=300, mesh_res=48).key()
    # The caches written before the field existed keep their name.
    assert SampleSpec().key() == "6215dd1750c5"
    seq = procedural_sequence("quadruped", 0, 0, spec, max_frames=2)
    assert seq.surface.shape == (2, 300, 6) and seq.near.shape[-1] == 3
    np.testing.assert_allclose(np.linalg.norm(seq.surface[..., 3:], axis=-1), 1.0, atol=1e-5)
