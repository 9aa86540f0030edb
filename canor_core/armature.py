"""A CANOR rig as a standard skeleton: one bone per blob, linear-blend-skinning weights
fitted to the rig's own re-posing ("keep my mesh"), for game engines and real-time playback.

A blob's motion from rest to a pose is already a bone's: p -> R' diag(σ) R_0ᵀ (p − x_0) + x',
the rest frame (x_0, R_0) and the posed frame (x', R', scale σ) of the blob (see
``canor_core.deform``). Blob skinning blends those motions with the normalized rest kernels
over every blob; an armature is limited to a few influences per vertex and has none of the
decoder's correction. ``fit_skin`` chooses the weights that reproduce the neural result best
over sampled poses: a smooth-skinning decomposition with the bones fixed to the blobs.

Pure numpy/torch: the add-on builds the Blender armature from what this returns.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from .deform import _blob_motions, _edge_averaging, skinning_weights, weld_vertices
from .errors import InputError
from .geometry import quaternion_multiply, quaternion_to_matrix
from .inference import Pose, Rig, Rigger

# A blob whose opacity is below this never gets a bone: its kernel is scaled by o, so at its
# own centre it weighs less than a tenth of a full blob's and never leads a vertex (the
# bundled models' opacities are 0.2-0.7 on shapes of their category).
MIN_OPACITY = 0.1
# Pose sampling for the fit: every blob turned about a random axis by up to MAX_ANGLE and
# moved by up to MAX_OFFSET of its radius. This covers a limb bent at a joint (an animator's
# 30-60° per frame range) while every blob still moves on its own, so the influence of each
# bone on each vertex can be told apart.
MAX_ANGLE = np.radians(45.0)
MAX_OFFSET = 0.5
CHUNK = 4096  # points per block of the fit's normal equations


@dataclass
class SkinFit:
    """Per-vertex bone weights and how well they reproduce the neural result.

    weights (V, K): at most ``influences`` non-zero per row, rows sum to 1, zero columns for
    blobs without a bone. bones (K,) bool. errors: object-space vertex distances on the
    held-out poses, {"fitted (prior p)" | "kernel": {"mean", "rms", "p95", "max"}}, "kernel" being
    the blob kernels themselves cut to the same number of influences; ``chosen`` the one kept.
    """

    weights: np.ndarray
    bones: np.ndarray
    errors: dict = field(default_factory=dict)
    n_poses: int = 0
    n_held_out: int = 0
    chosen: str = ""


def bone_frames(rig: Rig, rigger: Rigger, pose: Pose | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Object-space frames of the blobs' bones: rest (K, 4, 4) = T(x_0) R_0 and, in ``pose``,
    posed (K, 4, 4) = T(x') R' diag(σ), so that posed · rest⁻¹ is the blob's motion exactly as
    blob skinning applies it (σ as the model reads the scale: clamped, and their geometric mean
    for a single-radius model)."""
    norm = rig.normalization
    rest = rig.blobs.to("cpu")
    posed = rigger.posed_blobs(rig, pose).to("cpu")

    def frames(b, sigma) -> np.ndarray:
        R = quaternion_to_matrix(b.r)[0].double().numpy()  # (K, 3, 3)
        m = np.tile(np.eye(4), (rig.n_blobs, 1, 1))
        m[:, :3, :3] = R * sigma[:, None, :]
        m[:, :3, 3] = norm.to_object(b.x[0].double().numpy())
        return m

    sigma = (posed.s / rest.s).expand(-1, -1, 3)[0].double().numpy()  # (K, 3)
    return frames(rest, np.ones_like(sigma)), frames(posed, sigma)


def sample_poses(rig: Rig, n: int, seed: int = 0, max_angle: float = MAX_ANGLE,
                 max_offset: float = MAX_OFFSET) -> list[Pose]:
    """``n`` random poses of the rig: each blob turned about a random axis by an angle
    uniform in [0, max_angle] (radians) and moved by up to ``max_offset`` × its radius."""
    rng = np.random.default_rng(seed)
    rest = rig.rest_pose()
    radius = np.exp(np.log(rig.radii()).mean(1))  # (K,)
    K = rig.n_blobs
    out = []
    for _ in range(n):
        axis = rng.normal(size=(K, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        angle = rng.uniform(0.0, max_angle, K)
        turn = np.concatenate([np.cos(angle / 2)[:, None], np.sin(angle / 2)[:, None] * axis], 1)
        direction = rng.normal(size=(K, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        offset = direction * (rng.uniform(0.0, max_offset, K) * radius)[:, None]
        rotation = quaternion_multiply(torch.from_numpy(turn), torch.from_numpy(rest.rotation)).numpy()
        out.append(Pose(rest.location + offset, rotation))
    return out


def skin(vertices: np.ndarray, weights: np.ndarray, rest: np.ndarray, posed: np.ndarray) -> np.ndarray:
    """Linear blend skinning, as Blender's Armature modifier and glTF skins apply it:
    v' = Σ_k w_k posed_k rest_k⁻¹ v. Shapes: (V, 3), (V, K), (K, 4, 4), (K, 4, 4) -> (V, 3)"""
    M = posed @ np.linalg.inv(rest)  # (K, 4, 4)
    moved = np.einsum("kij,vj->vki", M[:, :3, :3], vertices) + M[None, :, :3, 3]  # (V, K, 3)
    return np.einsum("vk,vki->vi", weights, moved)


def _project_simplex(w: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Euclidean projection of each row onto {w ≥ 0, Σ w = 1, w = 0 off mask}. Shapes: (V, C)"""
    w = np.where(mask, w, -np.inf)
    u = -np.sort(-w, axis=1)  # descending; masked entries last (-inf)
    finite = np.isfinite(u)
    css = np.cumsum(np.where(finite, u, 0.0), axis=1)
    j = np.arange(1, w.shape[1] + 1)
    cond = finite & (u - (css - 1.0) / j > 0)
    rho = np.maximum(np.where(cond, j, 0).max(1), 1)  # the last index where the condition holds
    theta = (css[np.arange(len(w)), rho - 1] - 1.0) / rho
    return np.where(mask, np.maximum(w - theta[:, None], 0.0), 0.0)


def _solve_simplex(G: np.ndarray, c: np.ndarray, w: np.ndarray, mask: np.ndarray, lam: float = 0.0,
                   top: np.ndarray | None = None, iterations: int = 300, tol: float = 1e-6) -> np.ndarray:
    """min ½ wᵀ(G + λI)w − cᵀw on the simplex (per row, entries off ``mask`` fixed at 0):
    accelerated projected gradient, all rows at once, until no weight moves by more than
    ``tol``. ``top``: G's largest eigenvalue per row, if known (the step is 1 / (top + λ)).
    Shapes: G (V, C, C), c (V, C), w (V, C), mask (V, C), top (V,)"""
    top = np.linalg.eigvalsh(G)[:, -1] if top is None else top
    L = (top + lam).clip(1e-12)[:, None]  # (V, 1)
    w = _project_simplex(w, mask)
    y, t = w.copy(), 1.0
    for i in range(iterations):
        grad = (G @ y[..., None])[..., 0] + lam * y - c
        w_next = _project_simplex(y - grad / L, mask)
        t_next = (1 + np.sqrt(1 + 4 * t * t)) / 2
        y = w_next + ((t - 1) / t_next) * (w_next - w)
        done = i % 10 == 9 and np.abs(w_next - w).max() < tol
        w, t = w_next, t_next
        if done:
            break
    return w


def fit_skin(rig: Rig, rigger: Rigger, vertices: np.ndarray, faces: np.ndarray | None,
             poses: Sequence[Pose], targets: Sequence[np.ndarray], held_out: Sequence[Pose] = (),
             held_out_targets: Sequence[np.ndarray] = (), influences: int = 4, candidates: int = 8,
             priors: Sequence[float] = (0.01, 0.1, 1.0), smoothing: int = 2,
             progress: Callable[[str], None] | None = None) -> SkinFit:
    """Weights w (V, K) minimizing Σ_poses |Σ_k w_k M_k v − target|² per vertex, with
    w ≥ 0, Σ w = 1, at most ``influences`` bones, pulled toward the blob kernels by a prior
    (in squared normalized units per pose: where the poses cannot tell two bones apart, the
    kernels decide) and smoothed over the mesh's edges. Each of ``priors`` is solved and the
    one with the lowest RMS error on the held-out poses is kept, or the kernels themselves
    (cut to ``influences``) when they do better: the neural correction is partly not what a
    linear blend can reproduce, and a fit must never be worse than the weights it starts from.

    1. per vertex, the ``candidates`` bones of largest kernel weight, solved on the simplex;
    2. ``smoothing`` passes of edge averaging; the ``influences`` largest kept;
    3. solved again on those, pulled toward the smoothed weights.

    vertices (V, 3) object space (the rig's own mesh), faces (F, 3) or None, targets: the
    neural result (V, 3) of each pose. Copies of a vertex at one position get one weight row.
    """
    say = progress or (lambda msg: None)
    vertices = np.asarray(vertices, np.float64)
    if len(poses) != len(targets) or len(held_out) != len(held_out_targets):
        raise InputError("fit_skin needs one target mesh per pose")
    if not len(poses):
        raise InputError("fit_skin needs at least one pose")
    norm = rig.normalization
    K = rig.n_blobs
    bones = rig.opacity() >= MIN_OPACITY
    if not bones.any():
        raise InputError(f"no blob of this rig has opacity ≥ {MIN_OPACITY}: nothing to make bones of")
    copies, points = weld_vertices(norm.to_normalized(vertices), 1e-6)  # (V,), (W, 3) normalized
    W = len(points)
    counts = np.bincount(copies, minlength=W)[:, None]

    def welded(v: np.ndarray) -> np.ndarray:  # object-space vertices -> normalized welded points (mean)
        total = np.zeros((W, 3))
        np.add.at(total, copies, norm.to_normalized(v))
        return total / counts

    # The rest kernels normalized over the blobs that get a bone (a point far from every kernel
    # still gets its nearest bone rather than an empty row).
    kernel = skinning_weights(torch.as_tensor(points, dtype=torch.float64), rig.blobs, rigger.cfg.kernel_c,
                              active=torch.from_numpy(bones)).numpy()  # (W, K)
    C = min(candidates, int(bones.sum()))
    cand = np.argsort(-kernel, axis=1)[:, :C]  # (W, C)

    # Each bone's motion in normalized space, per pose: (P, K, 3, 3), (P, K, 3)
    def motions(ps: Sequence[Pose]) -> tuple[np.ndarray, np.ndarray]:
        A, t = [], []
        rest = rig.blobs.to("cpu", torch.float64)
        for pose in ps:
            a, x0, x1 = _blob_motions(rest, rigger.posed_blobs(rig, pose).to("cpu", torch.float64))
            A.append(a[0].numpy())
            t.append((x1[0] - torch.einsum("kij,kj->ki", a[0], x0[0])).numpy())
        return np.stack(A), np.stack(t)

    A, t = motions(poses)
    Y = np.stack([welded(v) for v in targets])  # (P, W, 3)
    # Normal equations per point, over where each candidate bone alone would put it; in chunks
    # of points (a million-vertex mesh would not hold (P, W, C, 3) at once).
    G, c = np.empty((W, C, C)), np.empty((W, C))
    for lo in range(0, W, CHUNK):
        sl = slice(lo, lo + CHUNK)
        Ac, tc = A[:, cand[sl]], t[:, cand[sl]]  # (P, w, C, 3, 3), (P, w, C, 3)
        moved = np.einsum("pwcij,wj->pwci", Ac, points[sl]) + tc  # (P, w, C, 3)
        G[sl] = np.einsum("pwci,pwdi->wcd", moved, moved)
        c[sl] = np.einsum("pwci,pwi->wc", moved, Y[:, sl])
    faces_w = None if faces is None or not len(faces) else copies[np.asarray(faces, np.int64)]
    averaging = _edge_averaging(W, faces_w)
    w0 = np.take_along_axis(kernel, cand, 1)
    largest = np.linalg.eigvalsh(G)[:, -1]  # (W,) once for every prior

    def solve(prior: float) -> np.ndarray:
        lam = prior * len(poses)
        w = _solve_simplex(G, c + lam * w0, w0, np.ones_like(w0, bool), lam, largest)
        full = np.zeros((W, K))
        np.put_along_axis(full, cand, w, 1)
        if averaging is not None:
            for _ in range(smoothing):
                full = 0.5 * full + 0.5 * (averaging @ full)
        smooth = np.take_along_axis(full, cand, 1)
        keep = np.zeros_like(smooth, bool)
        np.put_along_axis(keep, np.argsort(-smooth, axis=1)[:, :influences], True, 1)
        smooth = _project_simplex(np.where(keep, smooth, 0.0), keep)
        w = _solve_simplex(G, c + lam * smooth, smooth, keep, lam, largest)
        fitted = np.zeros((W, K))
        np.put_along_axis(fitted, cand, w, 1)
        fitted[fitted < 1e-4] = 0.0
        return fitted / fitted.sum(1, keepdims=True)

    cut = np.zeros_like(kernel)  # the kernels themselves, cut to the same influences
    top = np.argsort(-kernel, axis=1)[:, :influences]
    np.put_along_axis(cut, top, np.take_along_axis(kernel, top, 1), 1)
    cut /= cut.sum(1, keepdims=True)

    say(f"fitting {W} points x {C} candidate bones over {len(poses)} poses")
    weightings = {**{f"fitted (prior {p:g})": solve(p) for p in priors}, "kernel": cut}
    errors, chosen = {}, next(iter(weightings))
    if len(held_out):
        # The prior is chosen on the held-out poses (the kernels themselves compete too).
        Ah, th = motions(held_out)
        Yh = np.stack([welded(v) for v in held_out_targets])  # (H, W, 3)
        dist = {name: np.empty((len(held_out), W)) for name in weightings}
        for lo in range(0, W, CHUNK):  # each chunk's bone motions once, for every candidate
            sl = slice(lo, lo + CHUNK)
            moved = np.einsum("hkij,wj->hwki", Ah, points[sl]) + th[:, None]  # (H, w, K, 3)
            for name, weights in weightings.items():
                dist[name][:, sl] = np.linalg.norm(np.einsum("wk,hwki->hwi", weights[sl], moved) - Yh[:, sl], axis=-1)
        for name, d in dist.items():
            d = d[:, copies] * norm.extent  # every vertex, object units
            errors[name] = {"mean": float(d.mean()), "rms": float(np.sqrt((d * d).mean())),
                            "p95": float(np.percentile(d, 95)), "max": float(d.max())}
        chosen = min(errors, key=lambda name: errors[name]["rms"])  # what the fit minimizes
    fitted = weightings[chosen]
    # Bones that move no vertex are dropped (nothing for an animator to key).
    bones = bones & (fitted.max(0) > 1e-3)
    fitted = np.where(bones, fitted, 0.0)
    fitted /= fitted.sum(1, keepdims=True)
    return SkinFit(fitted[copies], bones, errors, len(poses), len(held_out), chosen)


def fit_rig_skin(rigger: Rigger, rig: Rig, vertices: np.ndarray, faces: np.ndarray | None,
                 n_poses: int = 32, n_held_out: int = 8, extra_poses: Sequence[Pose] = (), seed: int = 0,
                 progress: Callable[[str], None] | None = None,
                 on_pose: Callable[[int, int], None] | None = None, **options) -> SkinFit:
    """Sample poses (plus ``extra_poses``, e.g. the ones keyframed in a scene), re-pose the mesh
    with the rig's tracker ("keep my mesh") in each, and fit the weights (``fit_skin``);
    ``n_held_out`` more sampled poses measure the fit. ``on_pose(done, total)`` is called after
    each re-pose (most of the time on a large mesh), for a progress bar."""
    say = progress or (lambda msg: None)
    move = rigger.tracker(rig, vertices, faces)
    sampled = sample_poses(rig, n_poses + n_held_out, seed)
    train = list(extra_poses) + sampled[:n_poses]
    held = sampled[n_poses:]
    targets = []
    for i, pose in enumerate(train + held):
        targets.append(move(pose))
        if on_pose is not None:
            on_pose(i + 1, len(train) + len(held))
        if (i + 1) % 8 == 0 or i + 1 == len(train) + len(held):
            say(f"re-posed {i + 1}/{len(train) + len(held)} sample poses")
    return fit_skin(rig, rigger, vertices, faces, train, targets[:len(train)], held, targets[len(train):],
                    progress=progress, **options)
