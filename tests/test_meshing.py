import numpy as np
import pytest
import torch

from canor_core import InputError
from canor_core.meshing import coarse_to_fine_lattice, dense_lattice, extract_mesh, fitted_bound, lattice_to_mesh
from canor_core.shapes import capsule_sdf, sphere_sdf, toy_quadruped_sdf


def sphere_logits(radius=0.5, center=(0.1, -0.05, 0.0)):
    return lambda p: -20.0 * sphere_sdf(p, radius, center)


@pytest.mark.parametrize("method", ["dense", "coarse_to_fine"])
def test_marching_cubes_recovers_sphere_radius(method):
    mesh, _ = extract_mesh(sphere_logits(), res=64, bound=1.0, method=method)
    center = np.array([0.1, -0.05, 0.0])
    radii = np.linalg.norm(mesh.vertices - center, axis=1)
    assert abs(radii.mean() - 0.5) < 2e-3 and radii.std() < 2e-3
    assert mesh.is_watertight and mesh.volume > 0  # closed, outward-facing
    assert abs(mesh.volume - 4 / 3 * np.pi * 0.125) / (4 / 3 * np.pi * 0.125) < 0.01


@pytest.mark.parametrize("method", ["dense", "coarse_to_fine"])
def test_a_shape_reaching_past_the_lattice_is_capped_closed(method):
    # A sphere of radius 0.6 centred 0.3 off in x pokes out of [-0.75, 0.75]³ on one side.
    mesh, _ = extract_mesh(sphere_logits(0.6, (0.3, 0.0, 0.0)), res=32, bound=0.75, method=method)
    assert mesh.is_watertight and mesh.volume > 0
    assert mesh.vertices.max() <= 0.75 and np.isclose(mesh.vertices[:, 0].max(), 0.75)
    cap = np.isclose(mesh.vertices[:, 0], 0.75)
    # The cap is the disc where the sphere crosses the face x = 0.75 (radius sqrt(0.6² − 0.45²)).
    assert np.linalg.norm(mesh.vertices[cap, 1:], axis=1).max() == pytest.approx(np.sqrt(0.36 - 0.2025), abs=0.05)


@pytest.mark.parametrize("field, res, saving", [(sphere_logits(), 64, 3), (sphere_logits(0.2), 128, 5),
                                                (lambda p: -40.0 * toy_quadruped_sdf(p), 64, 5),
                                                (lambda p: -40.0 * toy_quadruped_sdf(p), 128, 10)])
def test_coarse_to_fine_equals_dense(field, res, saving):
    coarse = coarse_to_fine_lattice(field, res, 0.75)
    dense = dense_lattice(field, res, 0.75)
    a, b = lattice_to_mesh(coarse), lattice_to_mesh(dense)
    assert a.vertices.shape == b.vertices.shape and np.array_equal(a.faces, b.faces)
    # Values agree to float32 rounding (a batch of another size may round differently).
    assert np.abs(a.vertices - b.vertices).max() < 1e-5
    assert coarse.n_queries * saving < dense.n_queries


def test_coarse_to_fine_refines_exactly_near_the_surface():
    field = sphere_logits()
    coarse = coarse_to_fine_lattice(field, 64, 1.0)
    dense = dense_lattice(field, 64, 1.0)
    crossing = np.abs(dense.values) < 20.0 * (2.0 / 64)  # within one cell of the surface
    assert np.allclose(coarse.values[crossing], dense.values[crossing], rtol=0, atol=1e-5)
    # Elsewhere interpolated values keep the right side of the surface.
    assert np.array_equal(coarse.values > 0, dense.values > 0)


def test_queries_are_evaluated_in_bounded_chunks():
    sizes = []

    def field(p):
        sizes.append(p.shape[0])
        return -20.0 * sphere_sdf(p, 0.5)

    coarse_to_fine_lattice(field, 64, 1.0, chunk=1000)
    assert max(sizes) <= 1000


def test_empty_field_gives_an_empty_mesh_and_bad_resolution_is_rejected():
    mesh, _ = extract_mesh(lambda p: -torch.ones(p.shape[0]), res=16, bound=1.0)
    assert len(mesh.vertices) == 0
    with pytest.raises(InputError, match="resolution"):
        extract_mesh(sphere_logits(), res=0)
    with pytest.raises(InputError, match="power of two"):
        coarse_to_fine_lattice(sphere_logits(), 96, 1.0, coarse_res=40)
    with pytest.raises(InputError, match="method"):
        extract_mesh(sphere_logits(), res=16, method="fast")


def test_lipschitz_bound_finds_parts_thinner_than_a_coarse_cell():
    def slab(p):  # a 0.05-thick plate: between the samples of the 16³ coarse lattice (step 0.125)
        return -(p[:, 2] - 0.06).abs() + 0.025

    plain = coarse_to_fine_lattice(slab, 64, 1.0)
    bounded = coarse_to_fine_lattice(slab, 64, 1.0, lipschitz=1.0)
    dense = dense_lattice(slab, 64, 1.0)
    assert (dense.values > 0).any() and not (plain.values > 0).any()  # sign-only refinement misses it
    assert np.array_equal(bounded.values > 0, dense.values > 0)
    assert bounded.n_queries < dense.n_queries


def test_default_coarse_resolution_suits_any_resolution():
    from canor_core.meshing import _default_coarse

    assert [_default_coarse(r) for r in (128, 64, 48, 24, 33, 16, 8)] == [32, 16, 12, 12, 33, 8, 8]
    a = coarse_to_fine_lattice(sphere_logits(), 48, 1.0)
    assert a.values.shape == (49, 49, 49)


@pytest.mark.parametrize("method", ["dense", "coarse_to_fine"])
def test_edge_steps_put_vertices_on_a_nonlinear_fields_surface(method):
    """A network's logits saturate across the surface; marching cubes' linear interpolation
    between corners then puts vertices off it. Root-finding along each edge puts them back,
    with marching cubes' faces, a closed surface (the cap too) and the queries counted."""
    center, radius = torch.tensor([0.1, -0.05, 0.02]), 0.55

    def steep(p):
        return 8.0 * torch.tanh(30.0 * (radius - (p - center).norm(dim=-1)))

    def error(mesh):  # distance of each vertex off the sphere, away from the cap at x = 0.6
        d = np.abs(np.linalg.norm(mesh.vertices - center.numpy(), axis=1) - radius)
        return d[mesh.vertices[:, 0] < 0.59]

    plain, q0 = extract_mesh(steep, res=32, bound=0.6, method=method)
    refined, q2 = extract_mesh(steep, res=32, bound=0.6, method=method, edge_steps=2)
    assert refined.is_watertight and refined.volume > 0
    assert error(plain).max() > 1e-3 and error(refined).max() < 1e-4 and error(refined).mean() < 1e-5
    moved = np.abs(refined.vertices - plain.vertices)
    assert ((moved > 1e-9).sum(1) <= 1).all()  # each vertex moved along one axis: its lattice edge
    assert q2 - q0 == pytest.approx(2 * len(refined.vertices), rel=0.05)  # one query a vertex a step


def test_edge_steps_leave_a_trilinear_fields_mesh_where_it_is():
    """On the trilinear interpolation of lattice values, marching cubes' vertices on edges are
    already exact, and the vertices Lewiner's marching cubes puts inside ambiguous cells are not
    on an edge at all: root-finding must move neither (random values make many such cells)."""
    values = np.random.default_rng(0).standard_normal((17, 17, 17)).astype(np.float32)
    volume = torch.from_numpy(values)[None, None]  # (1, 1, D, H, W) = (x, y, z) lattice axes

    def trilinear(p):  # grid_sample reads (x, y, z) as (W, H, D): flip to the lattice's order
        grid = p.flip(-1)[None, None, None]  # (1, 1, 1, Q, 3) in [-1, 1]
        return torch.nn.functional.grid_sample(volume, grid, align_corners=True)[0, 0, 0, 0]

    lattice = dense_lattice(trilinear, 16, 1.0)
    assert np.allclose(lattice.values, values, atol=1e-5)  # the field is the lattice's interpolant
    plain, refined = lattice_to_mesh(lattice), lattice_to_mesh(lattice, trilinear, 3)
    inside = (np.abs(plain.vertices * 8 - np.round(plain.vertices * 8)) > 1e-6).sum(1) > 1
    assert inside.sum() > 10  # the case this test is about
    assert np.abs(refined.vertices - plain.vertices).max() < 1e-5 * 0.125


@pytest.mark.parametrize("method", ["dense", "coarse_to_fine"])
def test_a_fitted_lattice_spends_its_cells_on_the_shape(method):
    # A sphere of radius 0.3 reaching x = -0.6 in the [-1, 1]³ cube. The surface's cells of the
    # 32³ lattice reach out to x = -0.625, so the fitted cube's half-side is 0.625 plus two cells of
    # 64 across it: its cells are 1.5 times finer, the vertices lie closer to the true surface, and
    # the mesh stays closed.
    center = np.array([-0.3, 0.1, 0.05])
    field = sphere_logits(0.3, center)
    half_side, q_fit = fitted_bound(field, 64, 1.0, dense=method == "dense")
    assert half_side == pytest.approx(0.625 * 64 / 60)
    whole, _ = extract_mesh(field, res=64, bound=1.0, method=method)
    fitted, q_fitted = extract_mesh(field, res=64, bound=1.0, method=method, fit=True)
    lattice = (dense_lattice(field, 64, half_side) if method == "dense"
               else coarse_to_fine_lattice(field, 64, half_side))
    assert q_fitted == q_fit + lattice.n_queries and q_fit == (33 ** 3 if method == "dense" else q_fit) > 0
    assert np.abs(fitted.vertices).max() < half_side - 1.5 * (2 * half_side / 64)
    assert fitted.is_watertight and fitted.volume > 0
    error = [np.abs(np.linalg.norm(m.vertices - center, axis=1) - 0.3).max() for m in (whole, fitted)]
    assert error[1] < 0.75 * error[0]


def test_a_fitted_lattice_keeps_a_part_thinner_than_its_first_cells():
    # A needle of radius 0.02 reaching x = 0.7 from a sphere, its axis 0.025 off the lattice's lines:
    # thinner than a cell of the lattice the fit is found on (0.0625 at 32³ over [-1, 1]³), so only
    # the slope bound sees it there; sign changes alone fit a cube that cuts it off.
    a, b = torch.tensor([0.0, 0.013, -0.021]), torch.tensor([0.7, 0.013, -0.021])

    def field(p):
        return -20.0 * torch.minimum(sphere_sdf(p, 0.25), capsule_sdf(p, a, b, 0.02))

    half_side, _ = fitted_bound(field, 64, 1.0, lipschitz=20.0)
    assert 0.7 + 2 * (2 * 0.7 / 64) < half_side < 1.0
    mesh, _ = extract_mesh(field, res=64, bound=1.0, lipschitz=20.0, fit=True)
    assert mesh.vertices[:, 0].max() > 0.69
    assert fitted_bound(field, 64, 1.0)[0] < 0.5


def test_a_fitted_lattice_falls_back_to_the_whole_cube():
    inside_everywhere = lambda p: torch.ones(p.shape[0])  # noqa: E731
    assert fitted_bound(inside_everywhere, 32, 0.75)[0] == 0.75  # no cell holds a surface, the cube cuts it
    assert fitted_bound(sphere_logits(0.9, (0.0, 0.0, 0.0)), 32, 0.75)[0] == 0.75  # the shape fills it
    # Inside everywhere but a ball: the shape reaches the cube's faces, where only the whole cube caps it.
    assert fitted_bound(lambda p: -sphere_logits(0.2, (0.0, 0.0, 0.0))(p), 32, 0.75)[0] == 0.75
    assert fitted_bound(sphere_logits(), 8, 0.75) == (0.75, 0)  # too coarse to fit
    # Outside everywhere: no shape to hold (a frame that decoded nothing widens no shared lattice).
    assert fitted_bound(lambda p: -torch.ones(p.shape[0]), 32, 0.75)[0] == 0.0
    empty, _ = extract_mesh(lambda p: -torch.ones(p.shape[0]), res=16, bound=1.0, fit=True)
    assert len(empty.vertices) == 0


def test_a_fitted_mesh_finding_nothing_at_half_resolution_meshes_the_whole_cube(monkeypatch):
    import canor_core.meshing as meshing

    whole, _ = extract_mesh(sphere_logits(0.3, (0.0, 0.0, 0.0)), res=32, bound=0.75)
    monkeypatch.setattr(meshing, "fitted_bound", lambda *a, **k: (0.0, 0))  # as if it saw no surface
    mesh, _ = extract_mesh(sphere_logits(0.3, (0.0, 0.0, 0.0)), res=32, bound=0.75, fit=True)
    assert np.array_equal(mesh.vertices, whole.vertices)
