import numpy as np
import pytest
import torch

from canor_core import Blobs, CanorModel
from training.toy import fit_toy, toy_rest


def test_shapes_at_every_stage(model, cfg):
    B, N, Q = 2, cfg.n_points, 100
    points = torch.rand(B, N, 3) - 0.5
    with torch.no_grad():
        enc = model.encode(points)
        blobs = enc["blobs"]
        K, C = cfg.n_blobs, cfg.dim
        assert enc["features"].shape == (B, N, C)
        assert enc["attention"].shape == (B, K, N)
        assert torch.allclose(enc["attention"].sum(-1), torch.ones(B, K))  # softmax over points
        assert (blobs.x.shape, blobs.r.shape, blobs.s.shape, blobs.o.shape, blobs.f.shape) == (
            (B, K, 3), (B, K, 4), (B, K, 1), (B, K), (B, K, C))
        assert torch.allclose(blobs.r.norm(dim=-1), torch.ones(B, K), atol=1e-5)
        assert (blobs.s > 0).all() and (blobs.o >= 0).all() and (blobs.o <= 1).all()
        dec = model.decode(blobs, enc["features"])
        G = cfg.grid_res ** 3
        assert dec["tokens"].shape == (B, G, C) and dec["grid_weights"].shape == (B, G)
        logits = model.occupancy(dec["tokens"], torch.rand(B, Q, 3), chunk=37)
        assert logits.shape == (B, Q) and torch.isfinite(logits).all()


def test_occupancy_chunking_is_exact(model, cfg):
    points = torch.rand(1, cfg.n_points, 3) - 0.5
    queries = torch.rand(1, 200, 3) - 0.5
    with torch.no_grad():
        enc = model.encode(points)
        tokens = model.decode(enc["blobs"], enc["features"])["tokens"]
        assert torch.allclose(model.occupancy(tokens, queries, chunk=13),
                              model.occupancy(tokens, queries, chunk=200), atol=1e-5)


def test_blob_centers_are_grounded_on_their_part(model, cfg):
    points = torch.rand(1, cfg.n_points, 3) - 0.5
    points[..., 0] *= 2  # an elongated cloud: blobs must not all sit at the middle
    with torch.no_grad():
        enc = model.encode(points)
    x, W = enc["blobs"].x[0], enc["attention"][0]
    centroid = W @ points[0]  # where each token attends
    assert ((x - centroid).norm(dim=-1) <= cfg.init_radius * 3 ** 0.5 + 1e-6).all()


def test_forward_takes_pose_from_target_and_identity_from_source(model, cfg):
    src = torch.rand(1, cfg.n_points, 3) - 0.5
    tgt = src + torch.tensor([0.1, 0.0, 0.0])
    with torch.no_grad():
        out = model(src, tgt, torch.rand(1, 10, 3))
        s_enc, t_enc = model.encode(src), model.encode(tgt)
    assert torch.allclose(out["blobs"].x, t_enc["blobs"].x, atol=1e-6)
    assert torch.allclose(out["blobs"].f, s_enc["blobs"].f, atol=1e-6)
    assert not torch.allclose(out["blobs"].x, s_enc["blobs"].x)


def test_identity_conditioning_can_be_switched_off(cfg):
    model = CanorModel(cfg.replace(identity_conditioning=False)).eval()
    points = torch.rand(1, cfg.n_points, 3) - 0.5
    with torch.no_grad():
        enc = model.encode(points)
        a = model.decode(enc["blobs"], enc["features"])["tokens"]
        b = model.decode(enc["blobs"], torch.zeros_like(enc["features"]))["tokens"]
    assert torch.equal(a, b)  # the point features are not used
    with_cond = CanorModel(cfg).eval()
    assert with_cond.num_parameters() > model.num_parameters()


def test_per_axis_radii_option(cfg):
    model = CanorModel(cfg.replace(radius_mode="per_axis")).eval()
    with torch.no_grad():
        blobs: Blobs = model.encode(torch.rand(1, cfg.n_points, 3))["blobs"]
    assert blobs.s.shape == (1, cfg.n_blobs, 3)


def test_tiny_model_overfits_one_shape(cfg):
    torch.manual_seed(0)
    losses = fit_toy(CanorModel(cfg), steps=400)
    start = sum(losses[:10]) / 10
    end = sum(losses[-20:]) / 20
    assert end < start / 5, (start, end)


def test_training_step_is_deterministic(cfg):
    curves = []
    for _ in range(2):
        torch.manual_seed(0)
        curves.append(fit_toy(CanorModel(cfg), steps=3))
    assert curves[0] == curves[1]


def test_token_volume_sampling_is_trilinear_in_the_grid_order(model, cfg):
    from canor_core.geometry import grid_points
    grid = grid_points(cfg.grid_res, cfg.half_extent)  # (G, 3)
    tokens = grid[None]  # a "token" per cell whose channels are the cell's own center
    volume = model.decoder.token_volume(tokens)
    at_cells = model.decoder.sample_volume(volume, grid[None])
    assert torch.allclose(at_cells, tokens, atol=1e-6)
    between = (grid[None, :1] + grid[None, 1:2]) / 2  # halfway between two neighbouring cells
    assert torch.allclose(model.decoder.sample_volume(volume, between), between, atol=1e-6)


def test_local_path_reads_the_source_points_carried_by_the_blobs(cfg):
    """local_k > 0: a query near a source point reads it where the blobs carry it. Moving
    every blob by t moves the carried points by t, and the occupancy field with them."""
    torch.manual_seed(0)
    model = CanorModel(cfg.replace(local_k=4)).eval()
    for p in model.decoder.local.parameters():  # a fresh model's local path is near zero; make it matter
        torch.nn.init.normal_(p, std=0.5)
    src = torch.rand(1, cfg.n_points, 3) - 0.5
    queries = torch.rand(1, 300, 3) - 0.5
    shift = torch.tensor([0.1, -0.05, 0.02])
    with torch.no_grad():
        enc = model.encode(src)
        blobs = enc["blobs"]
        moved = blobs.with_pose(blobs.x + shift, blobs.r)
        rest = model.decode(blobs, enc["features"], source=(src, blobs))
        posed = model.decode(moved, enc["features"], source=(src, blobs))
        assert torch.allclose(rest["local"][0], src, atol=1e-5)  # rest pose: the points themselves
        assert torch.allclose(posed["local"][0], src + shift, atol=1e-5)
        a = model.decoder.local(torch.zeros(1, 300, cfg.dim), queries, model.decoder.local.context_kv(rest["local"]))
        b = model.decoder.local(torch.zeros(1, 300, cfg.dim), queries + shift,
                                model.decoder.local.context_kv(posed["local"]))
        assert torch.allclose(a, b, atol=1e-4) and a.abs().max() > 1e-2
        logits = model.occupancy(posed["tokens"], queries, chunk=37, local=posed["local"])
        assert torch.allclose(logits, model.occupancy(posed["tokens"], queries, local=posed["local"]), atol=1e-5)
    # The carried points depend on the target's pose, so the loss trains the pose heads through them.
    out = model(src, src + shift, queries)
    out["logits"].sum().backward()
    assert model.decoder.local.offset[0].weight.grad.abs().sum() > 0


def test_query_weights_are_the_grid_weights_anywhere(model, cfg):
    """The cover term's W at the queries is the same kernel sum as W_G: at the grid cells the
    two agree, and it moves with the radius (what gives the radius a gradient)."""
    points = torch.rand(1, cfg.n_points, 3) - 0.5
    grid = model.decoder.grid[None]  # (1, G, 3)
    with torch.no_grad():
        enc = model.encode(points)
        out = model(points, points, grid)
    assert torch.allclose(out["query_weights"], out["grid_weights"], atol=1e-6)
    blobs = enc["blobs"]
    wider = Blobs(x=blobs.x, r=blobs.r, s=blobs.s * 1.5, o=blobs.o, f=blobs.f)
    near = blobs.x + 0.1  # (1, K, 3), points a blob's radius away from each centre
    assert (model.blob_weight_sum(wider, near) > model.blob_weight_sum(blobs, near)).all()


def test_cover_term_is_off_by_default_and_needs_the_radius():
    from training.losses import canor_loss
    occupancy = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
    outputs = {"logits": torch.zeros(1, 4), "grid_weights": torch.ones(1, 8),
               "query_weights": torch.tensor([[1.0, 1.0, 0.0, 0.0]])}
    grid_occupancy = torch.ones(1, 8)
    paper = canor_loss(outputs, occupancy, grid_occupancy, 0.1)
    assert "cover" not in paper
    matched = canor_loss(outputs, occupancy, grid_occupancy, 0.1, lambda_cover=0.5)
    assert torch.isclose(matched["cover"], torch.tensor(0.0), atol=1e-6)
    assert torch.isclose(matched["loss"], paper["loss"])
    spread = dict(outputs, query_weights=torch.tensor([[1.0, 1.0, 0.8, 0.8]]))  # a kernel too wide
    assert canor_loss(spread, occupancy, grid_occupancy, 0.1, lambda_cover=0.5)["loss"] > paper["loss"] + 0.05


def test_reach_term_is_off_by_default_and_draws_a_blob_to_an_unheld_part():
    """L_reach is the mean surface-to-nearest-centre distance: zero when every sample is a
    centre; with two parts and both centres on the big one, its gradient moves only the centre
    nearest the thin part, towards it."""
    from training.losses import canor_loss, surface_reach_loss
    body = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]])
    leg = torch.tensor([[1.0, 0, 0]])
    surface = torch.cat([body, leg])[None]  # (1, 5, 3)
    assert torch.isclose(surface_reach_loss(surface, surface), torch.tensor(0.0))
    centres = torch.tensor([[[0.05, 0, 0], [0.25, 0, 0]]], requires_grad=True)
    reach = surface_reach_loss(surface, centres)
    assert torch.isclose(reach, torch.tensor((0.05 * 4 + 0.75) / 5))
    reach.backward()
    assert centres.grad[0, 1, 0] < 0 and centres.grad[0, 0].abs().sum() < centres.grad[0, 1].abs().sum()

    occupancy, grid_occupancy = torch.ones(1, 4), torch.ones(1, 8)
    outputs = {"logits": torch.zeros(1, 4), "grid_weights": torch.ones(1, 8),
               "blobs": Blobs(x=centres.detach(), r=torch.tensor([[[1.0, 0, 0, 0]] * 2]), s=torch.ones(1, 2, 1),
                              o=torch.ones(1, 2), f=torch.zeros(1, 2, 4))}
    paper = canor_loss(outputs, occupancy, grid_occupancy, 0.1)
    assert "reach" not in paper
    with_reach = canor_loss(outputs, occupancy, grid_occupancy, 0.1, lambda_reach=2.0, surface=surface)
    assert torch.isclose(with_reach["loss"], paper["loss"] + 2.0 * reach.detach())
    with pytest.raises(ValueError, match="surface"):
        canor_loss(outputs, occupancy, grid_occupancy, 0.1, lambda_reach=2.0)


def test_skin_term_asks_for_a_blob_on_a_part_that_moves_on_its_own():
    """L_skin: the source's samples carried by blob skinning against the target's. An arm turns
    90° about its joint while the body stays: with a blob on the arm that turns with it, the
    carried samples land on the target (up to the blend's leak at the joint); with both blobs on
    the body, the arm stays where it was and the term is large. Off by default in canor_loss."""
    from training.losses import canor_loss, skinning_loss

    body = torch.stack([torch.linspace(0.0, 0.3, 8), torch.zeros(8), torch.zeros(8)], -1)
    arm = torch.stack([torch.linspace(0.6, 1.0, 8), torch.zeros(8), torch.zeros(8)], -1)
    turned = torch.stack([torch.full((8,), 0.5), torch.linspace(0.1, 0.5, 8), torch.zeros(8)], -1)  # about (0.5, 0, 0)
    source, target = torch.cat([body, arm])[None], torch.cat([body, turned])[None]  # (1, 16, 3)

    def blobs(x, r):
        return Blobs(x=torch.tensor([x]), r=torch.tensor([r]), s=torch.full((1, 2, 1), 0.15),
                     o=torch.ones(1, 2), f=torch.zeros(1, 2, 4))

    still, quarter = [1.0, 0.0, 0.0, 0.0], [0.5 ** 0.5, 0.0, 0.0, 0.5 ** 0.5]  # identity, 90° about z
    held_rest, held_posed = blobs([[0.15, 0, 0], [0.8, 0, 0]], [still] * 2), blobs([[0.15, 0, 0], [0.5, 0.3, 0]],
                                                                                  [still, quarter])
    unheld = blobs([[0.1, 0, 0], [0.2, 0, 0]], [still] * 2)
    assert torch.isclose(skinning_loss(source, held_rest, held_rest, source), torch.tensor(0.0), atol=1e-6)
    held = skinning_loss(source, held_rest, held_posed, target)
    missed = skinning_loss(source, unheld, unheld, target)
    assert held < 0.01 and missed > 0.1, (held, missed)
    # The same points in both frames (surface tracks): the mean distance from their true places.
    tracked = skinning_loss(source, unheld, unheld, target, corresponded=True)
    assert torch.isclose(tracked, (source - target).norm(dim=-1).mean(), atol=1e-6)
    assert skinning_loss(source, held_rest, held_posed, target, corresponded=True) < 0.01

    outputs = {"logits": torch.zeros(1, 4), "grid_weights": torch.ones(1, 8), "blobs": held_posed,
               "source": {"blobs": held_rest}}
    occupancy, grid_occupancy = torch.ones(1, 4), torch.ones(1, 8)
    paper = canor_loss(outputs, occupancy, grid_occupancy, 0.1, surface=target)
    assert "skin" not in paper
    with_skin = canor_loss(outputs, occupancy, grid_occupancy, 0.1, surface=target, lambda_skin=2.0, source=source)
    assert torch.isclose(with_skin["loss"], paper["loss"] + 2.0 * held)
    with pytest.raises(ValueError, match="source"):
        canor_loss(outputs, occupancy, grid_occupancy, 0.1, surface=target, lambda_skin=2.0)
    at_tracks = canor_loss(outputs, occupancy, grid_occupancy, 0.1, lambda_skin=2.0, tracks=(source, target))
    assert torch.isclose(at_tracks["skin"], skinning_loss(source, held_rest, held_posed, target, corresponded=True))


def test_turn_term_is_zero_for_blobs_that_turn_with_the_body_and_grows_with_the_error():
    """L_turn holds the blobs read from a turned frame to the upright frame's blobs turned:
    zero when centres and rotations turned with it (q and -q alike), about 1 for rotations
    left unturned by a half turn, and its gradient turns the student toward the teacher."""
    from canor_core.geometry import quaternion_multiply, quaternion_to_matrix
    from training.losses import turn_consistency_loss

    gen = torch.Generator().manual_seed(0)
    B, K = 2, 6
    x = torch.randn(B, K, 3, generator=gen) * 0.3
    r = torch.nn.functional.normalize(torch.randn(B, K, 4, generator=gen), dim=-1)
    upright = Blobs(x=x, r=r, s=torch.full((B, K, 1), 0.1), o=torch.ones(B, K), f=torch.zeros(B, K, 4))
    axis = torch.nn.functional.normalize(torch.randn(B, 3, generator=gen), dim=-1)
    half = torch.full((B, 1), torch.pi / 4)  # quarter turns: q = (cos, sin · axis) of half the angle
    q = torch.cat([torch.cos(half), torch.sin(half) * axis], -1)  # (B, 4)
    turn = quaternion_to_matrix(q)  # (B, 3, 3)
    centre = torch.randn(B, 3, generator=gen) * 0.1
    x_turned = torch.einsum("bij,bkj->bki", turn, x - centre[:, None]) + centre[:, None]
    r_turned = quaternion_multiply(q[:, None].expand(B, K, 4), r)
    sign = torch.tensor([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])[None, :, None]  # q and -q are one rotation
    turned = upright.with_pose(x_turned, r_turned * sign)
    assert turn_consistency_loss(turned, upright, turn, centre, 0.12) < 1e-10
    stiff = upright.with_pose(x_turned, r)  # centres turned, rotations read as if upright
    wrong = turn_consistency_loss(stiff, upright, turn, centre, 0.12)
    frob = ((quaternion_to_matrix(r) - turn[:, None] @ quaternion_to_matrix(r)) ** 2).sum((-1, -2)) / 8
    assert torch.isclose(wrong, frob.mean()) and 0.2 < wrong < 1.0
    moved = upright.with_pose(x_turned + torch.tensor([0.012, 0, 0]), r_turned)
    assert torch.isclose(turn_consistency_loss(moved, upright, turn, centre, 0.12), torch.tensor(0.01), atol=1e-6)
    student = r.clone().requires_grad_(True)
    turn_consistency_loss(upright.with_pose(x_turned, student), upright, turn, centre, 0.12).backward()
    stepped = torch.nn.functional.normalize(student.detach() - 0.1 * student.grad, dim=-1)
    assert turn_consistency_loss(upright.with_pose(x_turned, stepped), upright, turn, centre, 0.12) < wrong


def test_relative_rotation_reads_the_attended_points_about_their_centroid():
    """With relative_rotation the rotation head reads W · γ(P − centroid) (checked against the
    head applied by hand to it); off, the same weights read the paper's W · γ(P) and turn the
    blobs otherwise; checkpoints written before the field read as off."""
    from canor_core import PRESETS
    from canor_core.config import CanorConfig
    from canor_core.geometry import positional_encoding

    cfg = PRESETS["test"].replace(relative_rotation=True)
    torch.manual_seed(0)
    model = CanorModel(cfg).eval()
    torch.nn.init.normal_(model.encoder.head_r[-1].weight, std=0.5)  # a head that turns (zero at init)
    points = torch.rand(1, cfg.n_points, 3) - 0.5
    with torch.no_grad():
        out = model.encoder(points)
        W, centroid = out["attention"], out["attention"] @ points
        by_hand = torch.einsum("bkn,bkne->bke", W, positional_encoding(points[:, None] - centroid[:, :, None],
                                                                      cfg.pe_freqs))
        r = torch.nn.functional.normalize(model.encoder.head_r(by_hand) + model.encoder.identity_q, dim=-1)
        assert torch.allclose(out["blobs"].r, r, atol=1e-5)
        paper = CanorModel(PRESETS["test"]).eval()
        paper.load_state_dict(model.state_dict())
        assert not torch.allclose(paper.encoder(points)["blobs"].r, r, atol=1e-3)
    old = {k: v for k, v in PRESETS["test"].to_dict().items() if k != "relative_rotation"}
    assert CanorConfig.from_dict(old).relative_rotation is False
    with pytest.raises(ValueError, match="relative_rotation"):
        PRESETS["test"].replace(relative_rotation=1)


def test_toy_rest_is_a_new_mesh_each_call():
    """A test that moves its toy must not move every later test's (a cached, shared mesh once
    made a later rig of the toy read a shape moved by 0.3)."""
    mesh = toy_rest()
    before = mesh.vertices.copy()
    mesh.vertices += (0.3, 0.0, 0.0)
    assert np.array_equal(toy_rest().vertices, before)
