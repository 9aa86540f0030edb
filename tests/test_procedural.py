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


def test_pair_sampler_gives_mixed_in_sequences_their_share_of_the_pairs():
    from training.data import PairSampler
    spec = SampleSpec(n_surface=300, n_uniform=300, n_near=300, mesh_res=64)
    own = [procedural_sequence("fish", i, 0, spec, max_frames=f) for i, f in ((0, 2), (1, 4))]
    other = procedural_sequence("laptop", 0, 0, spec, max_frames=3)
    plain = PairSampler(own + [other], n_points=128, n_queries=200)
    assert np.allclose(plain.weights, np.array([2, 4, 3]) / 9)  # by frames, all alike
    mixed = PairSampler(own + [other], n_points=128, n_queries=200, mixed=1, mix_share=0.2)
    assert np.allclose(mixed.weights, [0.8 / 3, 1.6 / 3, 0.2])  # the mixed-in share, the rest by frames
    seen = np.random.default_rng(0).choice(3, 20000, p=mixed.weights)
    assert abs((seen == 2).mean() - 0.2) < 0.02
    for bad in ({"mixed": 3}, {"mixed": -1}, {"mixed": 1, "mix_share": 1.0}, {"mixed": 1, "mix_share": 0.0}):
        with pytest.raises(ValueError, match="mix"):
            PairSampler(own + [other], n_points=128, n_queries=200, **bad)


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


def _sphere_samples(r: float = 0.3, n: int = 2000, res: int = 8, h: float = 0.75, axes=None):
    """One frame of a sphere of radius r (or an ellipsoid of semi-axes ``axes``), its pools exact
    (normals, occupancies, grid fractions)."""
    from canor_core.geometry import grid_cell_samples
    from training.data import SequenceSamples

    ax = np.full(3, r) if axes is None else np.asarray(axes, dtype=np.float64)
    rng = np.random.default_rng(0)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    normals = u / ax
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    uniform = rng.uniform(-h, h, (n, 3))
    near = ax * u + rng.normal(size=(n, 3)) * 0.02
    cells = grid_cell_samples(res, h, 6, dtype=torch.float64).numpy()
    inside = lambda x: np.linalg.norm(x / ax, axis=-1) < 1  # noqa: E731
    seq = SequenceSamples(name="sphere", surface=np.concatenate([ax * u, normals], 1)[None].astype(np.float32),
                          uniform=uniform[None], uniform_occ=inside(uniform)[None] * 1.0,
                          near=near[None], near_occ=inside(near)[None] * 1.0,
                          grid_occ=inside(cells).mean(1)[None], center=np.zeros(3), extent=1.0)
    return seq, cells


def test_stretch_makes_a_new_identity_whose_samples_agree_with_each_other():
    """A stretched pair is the ellipsoid a ⊙ sphere: its surface points lie on it with its normals,
    its queries keep their inside/outside, its grid fractions are the ellipsoid's, and its
    longest side is the source's (inference normalizes it)."""
    from training.data import PairSampler, map_grid, stretch_factors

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
    assert np.allclose(a, 1)
    assert np.allclose(map_grid(seq.grid_occ[0], np.diag(a), np.zeros(3), 8, 0.75), seq.grid_occ[0])


def _quadric(points: np.ndarray) -> np.ndarray:
    """The quadric x^T A x + b·x + c = 0 through the points, as (10,) coefficients with
    negative values inside (a least-squares fit: the smallest right singular vector)."""
    x, y, z = points.T
    feats = np.stack([x * x, y * y, z * z, x * y, x * z, y * z, x, y, z, np.ones_like(x)], 1)
    v = np.linalg.svd(feats)[2][-1]
    centre = points.mean(0)
    return v if _quadric_at(v, centre[None])[0] < 0 else -v


def _quadric_at(v: np.ndarray, p: np.ndarray) -> np.ndarray:
    x, y, z = p.T
    return np.stack([x * x, y * y, z * z, x * y, x * z, y * z, x, y, z, np.ones_like(x)], 1) @ v


def test_turn_turns_the_target_frame_as_a_whole_and_its_samples_agree():
    """A turned target is the same ellipsoid turned about its centre: its surface points lie on
    one quadric whose axes have the ellipsoid's lengths but not its directions, its normals are
    that quadric's, its queries keep their inside/outside under it and its grid fractions are
    the turned ellipsoid's; the source is not turned (the identity stays)."""
    from training.data import PairSampler, map_grid, random_rotation

    axes = np.array([0.35, 0.25, 0.15])
    seq, cells = _sphere_samples(axes=axes)
    batch = PairSampler([seq], n_points=400, n_queries=400, seed=5, turn=120.0, turn_share=1.0).batch(4, 0.5)
    for i in range(4):
        src = batch["source"][i].double().numpy()
        assert np.allclose(((src[:, :3] / axes) ** 2).sum(1), 1, atol=1e-5)  # the source as it was
        tgt = batch["target"][i].double().numpy()
        v = _quadric(tgt[:, :3])
        assert np.abs(_quadric_at(v, tgt[:, :3])).max() < 1e-4 * np.abs(v).max()  # on one quadric
        a = np.array([[v[0], v[3] / 2, v[4] / 2], [v[3] / 2, v[1], v[5] / 2], [v[4] / 2, v[5] / 2, v[2]]])
        centre = np.linalg.solve(a, -v[6:9] / 2)
        k = centre @ a @ centre - v[9]  # (x - centre)^T a (x - centre) = k on the surface
        lengths, dirs = np.linalg.eigh(a / k)
        assert np.allclose(np.sort(1 / np.sqrt(lengths)), np.sort(axes), atol=1e-4)  # the same ellipsoid
        assert np.abs(dirs).max(0).min() < 0.99  # turned: not along the coordinate axes
        grad = tgt[:, :3] @ (2 * a) + v[6:9]
        grad /= np.linalg.norm(grad, axis=1, keepdims=True)
        assert np.all(np.einsum("ij,ij->i", grad, tgt[:, 3:]) > 0.9999)  # the turned normals
        q = batch["queries"][i].double().numpy()
        assert np.array_equal(batch["occupancy"][i].numpy() > 0.5, _quadric_at(v, q) < 0)
        exact = (_quadric_at(v, cells.reshape(-1, 3)).reshape(cells.shape[:2]) < 0).mean(1)
        got = batch["grid_occupancy"][i].numpy()
        cos = [x @ exact / np.linalg.norm(x) / np.linalg.norm(exact) for x in (got, seq.grid_occ[0])]
        assert cos[0] > 0.9, cos  # the turned shape's fractions (blurred: an 8³ grid of a thin shape)
    # A quarter turn: the resampled grid is far closer to the turned fractions than the grid was.
    k = np.array([[0, 0, 1], [0, 0, -1], [-1, 1, 0]]) / np.sqrt(2)  # the axis (1, 1, 0) / √2
    quarter = np.eye(3) + k + k @ k
    exact = (np.linalg.norm((cells @ quarter) / axes, axis=-1) < 1).mean(1)
    cos = [x @ exact / np.linalg.norm(x) / np.linalg.norm(exact)
           for x in (map_grid(seq.grid_occ[0], quarter, np.zeros(3), 8, 0.75), seq.grid_occ[0])]
    assert cos[0] > 0.9 and cos[0] > cos[1] + 0.05, cos
    # The angles are uniform in [0, turn] about uniform axes, and a share of the pairs only.
    rng = np.random.default_rng(0)
    angles = [np.degrees(np.arccos((np.trace(random_rotation(60.0, rng)) - 1) / 2)) for _ in range(2000)]
    assert max(angles) <= 60.0 + 1e-6 and abs(np.mean(angles) - 30.0) < 1.5
    some = PairSampler([seq], n_points=400, n_queries=400, seed=1, turn=120.0, turn_share=0.5).batch(40, 0.5)
    turned = [not np.allclose(((t[:, :3].double().numpy() / axes) ** 2).sum(1), 1, atol=1e-4) for t in some["target"]]
    assert 8 < sum(turned) < 32
    for bad in ({"turn": -1.0}, {"turn": 200.0}, {"turn_share": 1.5}):
        with pytest.raises(ValueError, match="turn"):
            PairSampler([seq], n_points=256, n_queries=400, **bad)
