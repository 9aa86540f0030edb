import numpy as np
import pytest
import torch

from training.data import SampleSpec, procedural_sequence, sdf_frame_mesh
from training.geometry import winding_inside
from training.procedural import CATEGORIES, longest_test_sequences, split_identities


@pytest.mark.parametrize("name", sorted(CATEGORIES))
def test_marching_cubes_mesh_agrees_with_the_analytic_occupancy(name):
    cat = CATEGORIES[name]
    for identity, t in ((0, 0), (3, 5)):
        sdf = cat.frame_sdf(identity, 1, t)
        mesh = sdf_frame_mesh(sdf, SampleSpec(mesh_res=96))
        assert mesh.is_watertight and mesh.volume > 0
        pts = np.random.default_rng(0).uniform(-0.8, 0.8, (20000, 3))
        d = sdf(torch.from_numpy(pts)).numpy()
        away = np.abs(d) > 0.02  # leave out the band where the mesh's facets cut corners
        assert away.sum() > 10000
        agree = (winding_inside(mesh, pts[away]) == (d[away] < 0)).mean()
        assert agree > 0.995, agree
        assert (d < 0).mean() > 0.002  # the shape is not empty


@pytest.mark.parametrize("name", sorted(CATEGORIES))
def test_identities_and_motions_are_seeded_and_varied(name):
    cat = CATEGORIES[name]
    assert cat.identity_params(4) == cat.identity_params(4)
    assert cat.identity_params(4) != cat.identity_params(5)
    pts = torch.from_numpy(np.random.default_rng(1).uniform(-0.6, 0.6, (5000, 3)))
    a = cat.frame_sdf(2, 0, 0)(pts) < 0
    b = cat.frame_sdf(2, 0, 8)(pts) < 0
    c = cat.frame_sdf(2, 0, 0)(pts) < 0
    assert torch.equal(a, c) and not torch.equal(a, b)  # deterministic, and the pose moves


def test_laptop_lid_vanishes_when_closed():
    cat = CATEGORIES["laptop"]
    ident = cat.identity_params(0)
    pts = torch.from_numpy(np.random.default_rng(2).uniform(-0.8, 0.8, (40000, 3)))
    closed = (cat.sdf(pts, ident, {"angle": 0.0}) < 0).double().mean()
    opened = (cat.sdf(pts, ident, {"angle": 1.6}) < 0).double().mean()
    base_only = (cat.sdf(pts, ident, {"angle": 0.0}) < 0) & (pts[:, 2] > ident["base_h"] + ident["lid_h"] + 0.01)
    assert opened > closed and not base_only.any()


def test_splits_hold_out_whole_identities():
    s = split_identities(20)
    assert set(s["train"]).isdisjoint(s["val"]) and set(s["train"]).isdisjoint(s["test"])
    assert sorted(s["train"] + s["val"] + s["test"]) == list(range(20))
    with pytest.raises(ValueError):
        split_identities(2)


def test_test_split_is_the_five_longest_sequences_of_the_test_identities():
    cat = CATEGORIES["quadruped"]
    test_ids = split_identities(20)["test"]
    picked = longest_test_sequences("quadruped", test_ids)
    every = [(i, s) for i in test_ids for s in range(cat.n_sequences)]
    assert len(picked) == 5 and set(picked) <= set(every)
    left_out = set(every) - set(picked)
    assert min(cat.sequence_spec(*p).n_frames for p in picked) >= max(cat.sequence_spec(*p).n_frames for p in left_out)
    assert longest_test_sequences("quadruped", [11]) == [(11, 0), (11, 1), (11, 2)]  # fewer than five: all of them


def test_preprocessed_sequence_is_normalized_by_its_first_frame():
    spec = SampleSpec(n_surface=512, n_uniform=512, n_near=512, mesh_res=64)
    seq = procedural_sequence("quadruped", 1, 0, spec, max_frames=3)
    assert seq.surface.shape == (3, 512, 3) and seq.grid_occ.shape == (3, 512)
    verts = (sdf_frame_mesh(CATEGORIES["quadruped"].frame_sdf(1, 0, 0), spec).vertices - seq.center) / seq.extent
    assert np.isclose((verts.max(0) - verts.min(0)).max(), 1.0)  # longest side 1
    assert np.allclose((verts.max(0) + verts.min(0)) / 2, 0, atol=1e-6)  # centered
    assert np.abs(seq.surface[0]).max() <= 0.5 + 1e-5
    assert 0 < seq.near_occ.mean() < 1 and seq.grid_occ.max() > 0.5


def test_pair_sampler_batches_and_rejects_oversized_requests():
    from training.data import PairSampler
    seq = procedural_sequence("fish", 0, 0, SampleSpec(n_surface=300, n_uniform=300, n_near=300, mesh_res=64),
                              max_frames=2)
    batch = PairSampler([seq], n_points=128, n_queries=200).batch(3, alpha_ns=0.5)
    assert batch["source"].shape == (3, 128, 3) and batch["queries"].shape == (3, 200, 3)
    assert batch["grid_occupancy"].shape == (3, 512)
    with pytest.raises(ValueError, match="exceed"):
        PairSampler([seq], n_points=1000, n_queries=200)


@pytest.mark.parametrize("name,t", [("quadruped", 8), ("fish", 6), ("laptop", 10)])
def test_parts_carry_the_shape_with_them(name, t):
    """Points inside a part at frame 0, carried by their nearest part's rigid frame, are
    inside at frame t; left where they were, many fall out (the parts really move)."""
    from training.ship import _apply, nearest_parts

    cat = CATEGORIES[name]
    names, seg0, f0 = cat.frame_parts(1, 0, 0)
    _, _, ft = cat.frame_parts(1, 0, t)
    assert np.allclose(np.einsum("pji,pjk->pik", f0[:, :3, :3], f0[:, :3, :3]), np.eye(3))  # rotations
    assert np.allclose(np.linalg.det(f0[:, :3, :3]), 1.0) and np.allclose(f0[:, :3, 3], seg0[:, 0])
    pts = np.random.default_rng(0).uniform(-0.8, 0.8, (200000, 3))
    p = pts[cat.frame_sdf(1, 0, 0)(torch.from_numpy(pts)).numpy() < -0.004]  # well inside at frame 0
    k = nearest_parts(p, seg0)
    if name == "quadruped":  # the body barely moves; judge the limbs, head and tail
        p, k = p[k != names.index("body")], k[k != names.index("body")]
    carried = _apply(ft[k] @ np.linalg.inv(f0[k]), p)
    sdf_t = cat.frame_sdf(1, 0, t)
    inside_carried = (sdf_t(torch.from_numpy(carried)).numpy() < 0).mean()
    inside_unmoved = (sdf_t(torch.from_numpy(p)).numpy() < 0).mean()
    assert len(p) > 500 and inside_carried > 0.96 and inside_carried - inside_unmoved > 0.1, (
        inside_carried, inside_unmoved)


def _sphere_samples(r: float = 0.3, n: int = 2000, res: int = 8, h: float = 0.75):
    """One frame of a sphere of radius r, its pools exact (normals, occupancies, grid fractions)."""
    from canor_core.geometry import grid_cell_samples
    from training.data import SequenceSamples

    rng = np.random.default_rng(0)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    uniform = rng.uniform(-h, h, (n, 3))
    near = r * u + rng.normal(size=(n, 3)) * 0.02
    cells = grid_cell_samples(res, h, 6, dtype=torch.float64).numpy()
    grid = (np.linalg.norm(cells, axis=-1) < r).mean(1)
    seq = SequenceSamples(name="sphere", surface=np.concatenate([r * u, u], 1)[None].astype(np.float32),
                          uniform=uniform[None], uniform_occ=(np.linalg.norm(uniform, axis=1) < r)[None] * 1.0,
                          near=near[None], near_occ=(np.linalg.norm(near, axis=1) < r)[None] * 1.0,
                          grid_occ=grid[None], center=np.zeros(3), extent=1.0)
    return seq, cells


def test_stretch_makes_a_new_identity_whose_samples_agree_with_each_other():
    """A stretched pair is the ellipsoid a ⊙ sphere: its surface points lie on it with its normals,
    its queries keep their inside/outside, its grid fractions are the ellipsoid's, and its
    longest side is the source's (inference normalizes it)."""
    from training.data import PairSampler, stretch_factors, stretch_grid

    r = 0.3
    seq, cells = _sphere_samples(r)
    batch = PairSampler([seq], n_points=256, n_queries=400, seed=3, stretch=0.3).batch(4, alpha_ns=0.5)
    for i in range(4):
        src = batch["source"][i].double().numpy()
        b = np.linalg.lstsq(src[:, :3] ** 2, np.full(len(src), r * r), rcond=None)[0]  # 1 / a² per axis
        a = 1 / np.sqrt(b)
        assert np.allclose((src[:, :3] ** 2) @ b, r * r, atol=1e-5)  # on one ellipsoid
        assert not np.allclose(a, a[0], atol=0.02)  # stretched, not just scaled
        assert np.isclose(np.ptp(src[:, :3], 0).max(), 2 * r, atol=0.01)  # the longest side kept
        normal = src[:, :3] * b
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        assert np.all(np.einsum("ij,ij->i", normal, src[:, 3:]) > 0.9999)  # the ellipsoid's normals
        tgt = batch["target"][i].double().numpy()
        assert np.allclose((tgt[:, :3] ** 2) @ b, r * r, atol=1e-5)  # the target is the same identity
        q = batch["queries"][i].double().numpy()
        assert np.array_equal(batch["occupancy"][i].numpy() > 0.5, (q ** 2) @ b < r * r)
        exact = (((cells ** 2) @ b) < r * r).mean(1)
        got = batch["grid_occupancy"][i].numpy()
        cos = [x @ exact / np.linalg.norm(x) / np.linalg.norm(exact) for x in (got, seq.grid_occ[0])]
        assert cos[0] > 0.97 and cos[0] > cos[1]  # in L_vox's own measure, closer than the sphere's grid
    with pytest.raises(ValueError, match="stretch"):
        PairSampler([seq], n_points=256, n_queries=400, stretch=1.5)
    # No stretch: the factors are one, the grid as it was.
    a = stretch_factors(seq.surface[0, :, :3], 0.0, np.random.default_rng(0))
    assert np.allclose(a, 1) and np.allclose(stretch_grid(seq.grid_occ[0], a, 8, 0.75), seq.grid_occ[0])
