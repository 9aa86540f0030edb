"""Moving a given mesh with the blobs: blob skinning and surface tracking.

The decoder's marching-cubes mesh changes topology every frame. Animators want their own
mesh (UVs, materials, vertex groups) re-posed instead, vertex by vertex:

1. **Blob skinning**: each vertex follows the blobs' rigid motions (with the radius edit
   as a scale about the blob's center), blended with the rest kernel weights normalized
   over blobs. No decoder; also the evaluation's "blob skinning" baseline.
2. **Surface tracking**: the skinned vertices are pulled onto the decoded surface (logit 0)
   by clamped Newton steps along the occupancy gradient, and the pull is smoothed over the
   mesh's edges so neighbouring vertices move together.

Everything here works in the model's normalized space; ``Rigger.tracker`` wraps it for
object space.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.sparse
import scipy.spatial
import torch
import torch.nn.functional as F
import trimesh

from .blobs import Blobs
from .geometry import quaternion_to_matrix
from .voxelize import blob_local_coords

__all__ = ["SurfaceTracker", "blob_skinning", "carry_points", "skinning_weights", "weld_vertices"]


def skinning_weights(points: torch.Tensor, rest: Blobs, c: float = 1.0,
                     active: torch.Tensor | None = None) -> torch.Tensor:
    """Rest kernel weights normalized over blobs, w̄_j = w_j / Σ_k w_k.

    Computed as a softmax of log-weights, so points far from every blob (whose weights all
    underflow) still get the blob whose kernel reaches them best instead of NaN. ``active``
    (K,) bool: only these blobs take weight (the others get exactly 0).

    Shapes: points (V, 3) with rest (1, K) -> (V, K); or batched, (B, V, 3) with (B, K) -> (B, V, K)
    """
    batched = points.dim() == 3
    local = blob_local_coords(points, rest.x.to(points), rest.r.to(points), rest.s.to(points))  # (B, V, K, 3)
    log_w = torch.log(rest.o.to(points).clamp_min(1e-12))[:, None] - c * (local * local).sum(-1)  # (B, V, K)
    if active is not None:
        log_w = log_w.masked_fill(~torch.as_tensor(active, dtype=torch.bool, device=log_w.device), -torch.inf)
    w = torch.softmax(log_w, dim=-1)
    return w if batched else w[0]


def _blob_linear(rest: Blobs, posed: Blobs, power: float = 1.0) -> torch.Tensor:
    """R'_k diag(σ_k^power) R_kᵀ per blob, σ_k = s'_k / s_k the radius edit: the linear part of
    each blob's motion (power 1), or what it does to normals (power −1, its inverse transpose).
    Shapes: -> (B, K, 3, 3)"""
    R0 = quaternion_to_matrix(rest.r)  # (B, K, 3, 3)
    R1 = quaternion_to_matrix(posed.r)  # (B, K, 3, 3)
    sigma = (posed.s / rest.s).expand(-1, -1, 3) ** power  # (B, K, 3)
    return R1 @ (sigma[..., :, None] * R0.transpose(-1, -2))


def _blob_motions(rest: Blobs, posed: Blobs) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-blob affine motion p -> A_k (p − x_k) + x'_k with A_k = R'_k diag(σ_k) R_kᵀ,
    σ_k = s'_k / s_k the radius edit. Shapes: -> A (B, K, 3, 3), x (B, K, 3), x' (B, K, 3)"""
    return _blob_linear(rest, posed), rest.x, posed.x


def _placements(points: torch.Tensor, rest: Blobs, posed: Blobs) -> torch.Tensor:
    """Where each blob's motion alone puts each point. Shapes: (B, V, 3), (B, K) -> (B, V, K, 3)"""
    A, x0, x1 = _blob_motions(rest.to(points), posed.to(points))
    offset = points[:, :, None, :] - x0[:, None]  # (B, V, K, 3)
    return torch.einsum("bkij,bvkj->bvki", A, offset) + x1[:, None]


def carry_points(points: torch.Tensor, weights: torch.Tensor, rest: Blobs, posed: Blobs) -> torch.Tensor:
    """Points moved by the blobs' motions from ``rest`` to ``posed``, blended by ``weights``;
    differentiable in both blob sets (the decoder's local path carries source points with it).

    Shapes: points (B, V, 3), weights (B, V, K), rest / posed (B, K) -> (B, V, 3)
    """
    return (weights[..., None] * _placements(points, rest, posed)).sum(2)


def carry_normals(normals: torch.Tensor, weights: torch.Tensor, rest: Blobs, posed: Blobs) -> torch.Tensor:
    """Unit normals turned with the blobs' motions: the blend of each blob's normal map (the
    inverse transpose of its linear part, R'_k diag(1/σ_k) R_kᵀ), renormalized. Exact where one
    blob moves the surface; where blobs blend, the change of the weights is left out, as the
    points' blend leaves it out of their tangents.

    Shapes: normals (B, V, 3), weights (B, V, K), rest / posed (B, K) -> (B, V, 3)
    """
    N = _blob_linear(rest.to(normals), posed.to(normals), power=-1.0)  # (B, K, 3, 3)
    turned = torch.einsum("bvk,bkij,bvj->bvi", weights, N, normals)
    return F.normalize(turned, dim=-1)


def _blend(points: torch.Tensor, weights: torch.Tensor, rest: Blobs, posed: Blobs) -> torch.Tensor:
    """Shapes: points (V, 3), weights (V, K), rest / posed (1, K) -> (V, 3)"""
    return carry_points(points[None], weights[None], rest, posed)[0]


def blend_spread(points: torch.Tensor, weights: torch.Tensor, rest: Blobs, posed: Blobs,
                 blended: torch.Tensor) -> torch.Tensor:
    """How far the blobs that carry each point disagree on where it goes: the weighted
    root-mean-square distance of each blob's placement of the point from the blend. Zero where
    one blob carries a point or its blobs move rigidly together (skinning is exact there).

    Shapes: points (V, 3), weights (V, K), rest / posed (1, K), blended (V, 3) -> (V,)
    """
    moved = _placements(points[None], rest, posed)[0]  # (V, K, 3)
    return (weights * ((moved - blended[:, None]) ** 2).sum(-1)).sum(-1).sqrt()


def blob_skinning(vertices: np.ndarray, rest: Blobs, posed: Blobs, c: float = 1.0) -> np.ndarray:
    """Move points with the blobs' motions blended by normalized rest kernel weights:
    p' = Σ_j w̄_j (R'_j diag(σ_j) R_jᵀ (p − x_j) + x'_j).

    Shapes: vertices (V, 3), rest / posed (1, K) -> (V, 3); normalized space.
    """
    p = torch.as_tensor(np.asarray(vertices), dtype=torch.float64)
    rest, posed = rest.to("cpu", torch.float64), posed.to("cpu", torch.float64)
    return _blend(p, skinning_weights(p, rest, c), rest, posed).numpy()


def kabsch(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Batched weighted Kabsch: per set, the rotation R (no reflection) minimizing
    Σ w |R (a - ā) - (b - b̄)|², the means weighted by w. Shapes: (S, N, 3), (S, N, 3), (S, N) -> (S, 3, 3)"""
    w = w / w.sum(1, keepdims=True)
    a = a - np.einsum("sn,sni->si", w, a)[:, None]
    b = b - np.einsum("sn,sni->si", w, b)[:, None]
    u, _, vt = np.linalg.svd(np.einsum("sn,sni,snl->sil", w, a, b))  # (S, 3, 3) each
    flip = np.sign(np.linalg.det(np.einsum("sji,slj->sil", vt, u)))  # det(V Uᵀ)
    d = np.ones((len(a), 3))
    d[:, 2] = np.where(flip == 0, 1.0, flip)
    return np.einsum("sji,sj,slj->sil", vt, d, u)  # V diag(1, 1, d) Uᵀ


def centre_turns(rest_x: np.ndarray, posed_x: np.ndarray, reach: float) -> np.ndarray:
    """Each blob's turn read from the motion of the centres around it: the rotation that best
    carries the rest centres onto their posed places, each weighted by a Gaussian of its rest
    distance to the blob (standard deviation ``reach``, normalized units; weighted Kabsch, no
    reflection). A body that turns as a whole turns every blob with it, whatever the network
    read for each blob's own rotation; a limb's blobs turn with the limb's centres.
    Shapes: rest_x (K, 3), posed_x (K, 3) -> (K, 3, 3)"""
    rest_x, posed_x = np.asarray(rest_x, np.float64), np.asarray(posed_x, np.float64)
    w = np.exp(-0.5 * (np.linalg.norm(rest_x[:, None] - rest_x[None], axis=-1) / reach) ** 2)  # (K, K)
    K = len(rest_x)
    return kabsch(np.broadcast_to(rest_x, (K, K, 3)), np.broadcast_to(posed_x, (K, K, 3)), w)


def _edge_averaging(n_vertices: int, faces: np.ndarray | None) -> scipy.sparse.csr_matrix | None:
    """Row-normalized adjacency of a triangle mesh (the mean over edge neighbours), (V, V)."""
    if faces is None or len(faces) == 0:
        return None
    f = np.asarray(faces, np.int64)
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    adjacency = scipy.sparse.csr_matrix((np.ones(len(i)), (i, j)), shape=(n_vertices, n_vertices))
    adjacency.data[:] = 1.0  # an edge shared by two faces counts once
    degree = np.maximum(np.asarray(adjacency.sum(1)).ravel(), 1.0)
    return (scipy.sparse.diags(1.0 / degree) @ adjacency).tocsr().astype(np.float32)


def weld_vertices(vertices: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Group vertices closer than about ``tolerance`` (on a grid of that step; copies at one
    position always fall together): each group becomes one point, at the position of its
    first vertex, in first-occurrence order. ``tolerance`` 0 welds nothing.

    Shapes: vertices (V, 3) -> copies (V,) int64 (vertex -> point), points (W, 3)
    """
    vertices = np.asarray(vertices, np.float64)
    if len(vertices) == 0 or not tolerance > 0:  # nothing to weld, or welding off
        return np.arange(len(vertices), dtype=np.int64), vertices.reshape(-1, 3)
    key = np.floor(vertices / tolerance + 0.5).astype(np.int64)  # (V, 3)
    _, first, copies = np.unique(key, axis=0, return_index=True, return_inverse=True)
    # Points in first-occurrence order, so a mesh without copies keeps its own vertex order.
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return rank[copies.reshape(-1)].astype(np.int64), vertices[first[order]]


def local_thickness(vertices: np.ndarray, faces: np.ndarray, reach: float = 0.05, k: int = 256) -> np.ndarray:
    """Per vertex, a mesh's local thickness up to ``reach``: the distance to the nearest surface
    sample whose face turns away from the vertex's normal by more than 120° (the other side of a
    thin part) among its ``k`` nearest, ``reach`` where none does (a part thicker than that). The
    samples are as dense as that needs: ``k`` of them within ``reach`` of a point.
    Shapes: vertices (V, 3), faces (F, 3) -> (V,)"""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    n = int(np.clip(k * mesh.area / (np.pi * reach**2), 4 * k, 1_000_000))
    points, on = trimesh.sample.sample_surface(mesh, n, seed=0)
    d, i = scipy.spatial.cKDTree(points).query(mesh.vertices, k=k, distance_upper_bound=reach)
    facing = (mesh.face_normals[on[np.minimum(i, n - 1)]] * mesh.vertex_normals[:, None]).sum(-1) < -0.5
    return np.where(facing & np.isfinite(d), d, reach).min(1)


class SurfaceTracker:
    """Re-poses one mesh, frame after frame, onto a decoded surface.

    The rest weights and the edge structure are computed once. Each call costs one blob
    blend, ``iterations`` occupancy evaluations with gradients, and a few sparse averaging
    passes. On a mesh of more than ``max_queries`` vertices the pull is computed at a fixed,
    seeded subset of them and spread to the rest over the mesh's edges (it is smoothed
    anyway): a 10k-vertex mesh costs the decoder about a fifth of the queries.

    With a rest field (``set_rest_field``) only the decoded surface's change from the rest
    pose is tracked, and trusted as far as the decoder reproduced the rest surface at each
    vertex: the pull fades with the rest pull's length, to nothing at ``rest_tolerance``
    (normalized units; the default is the reach of two steps of 0.02; None: no fading).

    ``strain_tolerance`` (relative; off by default, a model's own options may set it: 1.0 is the
    value measured, which every bundled model but ``quadruped`` ships): the pull is trusted
    where it brings the mesh's edges back toward their rest lengths and faded where it changes
    them more than skinning did, to nothing where it adds that many times skinning's own strain
    at a vertex (the mean of |length / rest length - 1| over its edges). It keeps what the
    decoder restores at a joint and drops its error where skinning already kept the mesh's shape
    (``docs/experiments/2026-12-14-keep-my-mesh.md``).

    ``strain_floor`` (off by default; 0.05 is the value measured): the pull is trusted only where
    skinning bent the mesh. It is faded by skinning's own strain at a vertex (smoothed over its
    edges), to nothing where skinning kept every edge's rest length: a part the blobs carry
    rigidly, or an idle pose, is where skinning is exact up to the blobs' motion, and what the
    decoder changes there is its own error. Full from ``strain_floor``.

    ``thin_floor`` (off by default, a model's own options may set it: 0.03, with the strain gate,
    in ``characters``, ``animals`` and ``laptop``): the pull is faded on parts of the mesh thinner
    than this (``local_thickness`` at rest, normalized units), by their thickness over it: an
    ear, an antler, a tail tip is thinner than the decoder's field resolves, and on each of six
    animals clips gauged its thinnest vertices were where the pull moved the mesh away from the
    true surface.

    ``gate``: a trust of its own, ``gate(field, skinned points (S, 3)) -> (S,)`` in [0, 1], scales
    each queried point's pull (e.g. a learned one, ``benchmarks/learned_gate.py``).

    With ``blend_tolerance`` the pull is also trusted only where skinning is a guess: where
    the blobs that carry a vertex move it to different places (a joint, a part its blobs share
    with a neighbour). Where they agree, skinning is exact up to the blobs' own motion, and
    the pull fades with their spread (the weighted root-mean-square distance of the blobs'
    placements from the blend), to nothing at zero spread, fully trusted from ``blend_tolerance``.

    Shapes: rest_vertices (V, 3) normalized space, faces (F, 3) or None.
    """

    def __init__(self, rest_vertices: np.ndarray, faces: np.ndarray | None, rest: Blobs, c: float = 1.0,
                 iterations: int = 2, max_step: float = 0.02, smoothing: int = 2, max_queries: int = 2048,
                 spread: int = 3, motion_scale: float = 0.05, chunk: int = 32768, weld: float = 1e-6,
                 rest_tolerance: float | None = 0.04, blend_tolerance: float | None = None,
                 strain_tolerance: float | None = None, strain_floor: float | None = None,
                 thin_floor: float | None = None,
                 gate: Callable[[Callable[[torch.Tensor], torch.Tensor], torch.Tensor], torch.Tensor] | None = None):
        self.rest = rest.detach().to("cpu")
        vertices = np.asarray(rest_vertices, np.float64)
        # Vertices at one position (split normals, UV seams, loose pieces that touch: what glTF
        # and FBX imports look like) are tracked as one point and written back to every copy,
        # so they can never come apart. ``weld`` is the distance (normalized units) below which
        # two vertices count as one; each copy keeps its own tiny rest offset.
        self.copies, welded = weld_vertices(vertices, weld)  # (V,) vertex -> welded point, (W, 3)
        self.copy_offset = torch.as_tensor(vertices - welded[self.copies], dtype=torch.float32)  # (V, 3)
        self.points = torch.as_tensor(welded, dtype=torch.float32)  # (W, 3)
        self.faces = None  # (F, 3) over welded points, for the fold-over guard
        if faces is not None and len(faces):
            faces = self.copies[np.asarray(faces, np.int64)]
            self.faces = torch.from_numpy(faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2])
                                                & (faces[:, 0] != faces[:, 2])])
        self.weights = skinning_weights(self.points, self.rest, c)  # (W, K)
        self.averaging = _edge_averaging(len(self.points), None if self.faces is None else self.faces.numpy())
        self.iterations, self.max_step, self.chunk = iterations, max_step, chunk
        self.smoothing, self.spread, self.motion_scale = smoothing, spread, motion_scale
        for name, value in (("rest_tolerance", rest_tolerance), ("blend_tolerance", blend_tolerance),
                            ("strain_tolerance", strain_tolerance), ("strain_floor", strain_floor),
                            ("thin_floor", thin_floor)):
            if value is not None and not value > 0:
                raise ValueError(f"{name} must be positive or None (off); got {value!r}")
        self.rest_tolerance, self.blend_tolerance, self.gate = rest_tolerance, blend_tolerance, gate
        self.strain_tolerance, self.strain_floor, self.thin_floor = strain_tolerance, strain_floor, thin_floor
        self.thin_trust = None  # (W, 1) the pull's scale on thin parts (``thin_floor``), from the rest mesh
        if thin_floor is not None and self.faces is not None and len(self.faces):
            thickness = local_thickness(welded, self.faces.numpy(), max(0.05, 2 * thin_floor))
            self.thin_trust = torch.as_tensor(np.minimum(thickness / thin_floor, 1.0), dtype=torch.float32)[:, None]
        self.edges = self.rest_lengths = None  # (E, 2) welded edges and their rest lengths (E,), for the gate
        if (strain_tolerance is not None or strain_floor is not None) and self.faces is not None and len(self.faces):
            f = self.faces
            edges = torch.unique(torch.sort(torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), dim=1)[0], dim=0)
            lengths = (self.points[edges[:, 0]] - self.points[edges[:, 1]]).norm(dim=-1)
            self.edges, self.rest_lengths = edges[lengths > 0], lengths[lengths > 0]
        W = len(self.points)
        self.rest_pull = None  # (S, 3) the rest mesh's pull toward the decoded rest surface (set_rest_field)
        self.queried = None  # (S,) welded points the decoder is asked at; None: all
        if self.averaging is not None and W > max_queries:
            self.queried = torch.from_numpy(np.sort(np.random.default_rng(0).permutation(W)[:max_queries]))
        self._sub = slice(None) if self.queried is None else self.queried  # indexes the queried points

    def _unweld(self, p: torch.Tensor) -> np.ndarray:
        """Welded points -> every vertex. Shapes: (W, 3) -> (V, 3) float64"""
        return (p[torch.from_numpy(self.copies)] + self.copy_offset).double().numpy()

    def skin(self, posed: Blobs) -> torch.Tensor:
        """Blob skinning of the (welded) rest points. Shapes: -> (W, 3)"""
        return _blend(self.points, self.weights, self.rest, posed.detach().to("cpu"))

    def _smooth(self, d: np.ndarray, passes: int) -> np.ndarray:
        """Average a per-vertex field with its edge neighbours (half and half), a few passes."""
        for _ in range(passes):
            d = 0.5 * d + 0.5 * (self.averaging @ d)
        return d

    def _spread(self, d: torch.Tensor) -> np.ndarray:
        """Displacements known at the queried vertices -> every vertex (normalized averaging
        over at least ``spread`` rings, more until every vertex is reached), then smoothed."""
        if self.averaging is None:
            return d.numpy()
        if self.queried is None:
            return self._smooth(d.numpy(), self.smoothing)
        V = len(self.points)
        known = np.zeros((V, 4), np.float32)  # displacement sum and weight, spread together
        known[self.queried.numpy(), :3] = d.numpy()
        known[self.queried.numpy(), 3] = 1.0
        for done in range(64):  # at least `spread` rings, and on until every vertex is reached
            if done >= self.spread and (known[:, 3] > 1e-6).all():
                break
            known = self._smooth(known, 1)
        full = np.where(known[:, 3:] > 1e-6, known[:, :3] / np.maximum(known[:, 3:], 1e-6), 0.0)
        return self._smooth(full, self.smoothing)

    def _newton_step(self, field: Callable[[torch.Tensor], torch.Tensor], p: torch.Tensor) -> torch.Tensor:
        """One clamped Newton step of every point toward the logit-0 level set. Shapes: (V, 3) -> (V, 3)"""
        steps = []
        for part in p.split(self.chunk):
            q = part.detach().clone().requires_grad_(True)
            with torch.enable_grad():
                f = field(q)  # (Q,) logits
                (g,) = torch.autograd.grad(f.sum(), q)
            step = -(f.detach() / (g * g).sum(-1).clamp_min(1e-8))[:, None] * g  # (Q, 3)
            norm = step.norm(dim=-1, keepdim=True)
            steps.append(step * (self.max_step / norm.clamp_min(self.max_step)))
        return torch.cat(steps)

    def _pull(self, field: Callable[[torch.Tensor], torch.Tensor], start: torch.Tensor) -> torch.Tensor:
        """Newton iterations from ``start`` toward the level set. Shapes: (S, 3) -> (S, 3) displacement"""
        q = start
        for _ in range(self.iterations):
            q = q + self._newton_step(field, q).to(q)
        return q - start

    def _unfold(self, skinned: torch.Tensor, correction: torch.Tensor, passes: int = 6,
                most: int = 256) -> torch.Tensor:
        """The correction, halved at the corners of every face it turns more than 90° from the
        skinned face (a fold-over), until none is left; after ``passes`` halvings it is dropped
        at the corners of each face that still folds, pass after pass (dropping it can fold a
        neighbour), so only the folding region falls back to skinning, never the whole frame
        (unless ``most`` passes did not settle it). Shapes: (W, 3), (W, 3) -> (W, 3)"""
        if self.faces is None or not len(self.faces):
            return correction
        def normals(p: torch.Tensor) -> torch.Tensor:
            t = p[self.faces]  # (F, 3, 3)
            return torch.linalg.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        n_skin = normals(skinned)
        for i in range(passes + most):
            folded = (normals(skinned + correction) * n_skin).sum(-1) < 0  # (F,)
            if not folded.any():
                return correction
            corners = torch.unique(self.faces[folded])
            correction = correction.clone()
            correction[corners] *= 0.5 if i < passes else 0.0
        folded = (normals(skinned + correction) * n_skin).sum(-1) < 0
        return correction if not folded.any() else torch.zeros_like(correction)  # skinning folds nothing new

    def _strain(self, p: torch.Tensor) -> torch.Tensor:
        """Per point, the mean over its edges of |length / rest length - 1|. Shapes: (W, 3) -> (W,)"""
        e = self.edges
        s = ((p[e[:, 0]] - p[e[:, 1]]).norm(dim=-1) / self.rest_lengths - 1.0).abs()  # (E,)
        total = torch.zeros(len(p)).index_add_(0, e.reshape(-1), s.repeat_interleave(2))
        count = torch.zeros(len(p)).index_add_(0, e.reshape(-1), torch.ones(2 * len(s)))
        return total / count.clamp_min(1.0)

    def set_rest_field(self, field: Callable[[torch.Tensor], torch.Tensor]) -> None:
        """The decoded surface of the rest pose. The rest mesh's own pull toward it (the
        decoder's reconstruction error, not motion) is then subtracted from every frame's
        pull, carried along by the blobs' blended linear motion: at the rest pose the mesh is
        returned as it is, and a decoder that is off by a little everywhere moves nothing.
        The correction is also faded out where the blobs moved a vertex by less than
        ``motion_scale`` (normalized units), so parts the pose leaves alone stay exact."""
        self.rest_pull = self._pull(field, self.points[self._sub])  # (S, 3)

    def __call__(self, posed: Blobs, field: Callable[[torch.Tensor], torch.Tensor] | None) -> np.ndarray:
        """The rest mesh in a pose: skinned, then (with a field) tracked onto its surface.

        ``field`` maps normalized points (Q, 3) to occupancy logits (Q,), e.g. ``Rigger.field``.
        Shapes: -> (V, 3) float64, normalized space (every vertex, welded copies together).
        """
        posed = posed.detach().to("cpu")
        p = self.skin(posed)
        if field is not None and self.iterations > 0:
            start, w = p[self._sub], self.weights[self._sub]  # (S, 3), (S, K)
            pull = self._pull(field, start)
            if self.rest_pull is not None:
                A = _blob_motions(self.rest, posed)[0][0]
                A_blend = torch.einsum("sk,kij->sij", w, A.to(w))  # (S, 3, 3)
                pull = pull - torch.einsum("sij,sj->si", A_blend, self.rest_pull)
                if self.rest_tolerance is not None:
                    # The decoder's confidence: where it missed the rest surface, it does not
                    # know this part, and its pull there in a pose is trusted less, down to
                    # nothing where it missed by ``rest_tolerance`` (the pull's reach, 2 steps).
                    err = self.rest_pull.norm(dim=-1, keepdim=True)  # (S, 1)
                    pull = pull * (1.0 - err / self.rest_tolerance).clamp(min=0.0)
            if self.gate is not None:
                trust = self.gate(field, start).detach().to(pull).reshape(-1)
                if len(trust) != len(start):
                    raise ValueError(f"the gate gave {len(trust)} trusts for {len(start)} points")
                pull = pull * trust.clamp(0.0, 1.0)[:, None]
            if self.blend_tolerance is not None:
                spread = blend_spread(self.points[self._sub], w, self.rest, posed, start)  # (S,)
                pull = pull * (spread / self.blend_tolerance).clamp(max=1.0)[:, None]
            correction = torch.from_numpy(np.ascontiguousarray(self._spread(pull), np.float32))
            if self.rest_pull is not None and self.motion_scale:
                # Only where the blobs moved the mesh: elsewhere the pose did not change the
                # shape, and what the decoder changes there is its own noise.
                moved = (p - self.points).norm(dim=-1, keepdim=True)  # (V, 1)
                correction = correction * (moved / self.motion_scale).clamp(max=1.0)
            skinned = None if self.edges is None else self._strain(p)  # (W,) skinning's own strain
            if self.strain_tolerance is not None and skinned is not None:
                # Trusted where it brings the mesh's edges back toward their rest lengths (what
                # skinning loses at a joint); faded where it stretches or shrinks them more than
                # skinning did, to nothing where it adds ``strain_tolerance`` times skinning's own
                # strain: where skinning kept the edges, the decoder's change is its own error.
                worse = (self._strain(p + correction) - skinned).clamp(min=0.0)
                allowed = (self.strain_tolerance * skinned).clamp_min(1e-6)
                correction = correction * (1.0 - worse / allowed).clamp(min=0.0)[:, None]
            if self.thin_trust is not None:  # not on parts thinner than the decoded surface resolves
                correction = correction * self.thin_trust
            if self.strain_floor is not None and skinned is not None:
                # Only where skinning bent the mesh (a joint): where it kept the edges, it is exact.
                bent = torch.from_numpy(np.ascontiguousarray(self._smooth(skinned.numpy(), self.smoothing)))
                correction = correction * (bent / self.strain_floor).clamp(max=1.0)[:, None]
            p = p + self._unfold(p, correction)
        return self._unweld(p)
