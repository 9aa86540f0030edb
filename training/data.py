"""Training data: animated sequences preprocessed once into sample pools, cached on disk.

A frame becomes, in its sequence's normalized space (frame 0's bounding box: centered, longest
side 1; DESIGN.md): surface samples, uniform occupancy samples in the decoder's cube,
near-surface occupancy samples, and the occupancy fraction of each 8³ grid cell (the voxel
regularizer's target). Training then draws pairs of frames and subsets of the pools, so a
second epoch costs no preprocessing.
"""

from __future__ import annotations

import hashlib
import json
import os
import zlib
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.ndimage import map_coordinates

from canor_core.geometry import grid_cell_samples, grid_points
from canor_core.inference import Normalization, surface_samples
from canor_core.meshing import coarse_to_fine_lattice, lattice_to_mesh

from .procedural import CATEGORIES, longest_test_sequences, split_identities

PREPROCESS_VERSION = 3  # bump when preprocessing changes, so old caches are not reused
Inside = Callable[[np.ndarray], np.ndarray]  # object-space points (Q, 3) -> bool (Q,)


@dataclass(frozen=True)
class SampleSpec:
    """How many samples of each kind a frame keeps (the pools training draws from)."""

    n_surface: int = 4096
    n_uniform: int = 8192
    n_near: int = 8192
    near_sigmas: tuple[float, ...] = (0.005, 0.02)  # normalized units; half the near samples each
    half_extent: float = 0.75  # the decoder's cube, as in CanorConfig
    grid_res: int = 8
    grid_sub: int = 4  # sub³ points per grid cell for its occupancy fraction
    mesh_res: int = 128  # marching cubes of analytic fields, to sample their surface
    normals: bool = False  # surface samples carry their unit normals (CanorConfig.point_normals)

    def key(self) -> str:
        """Names the cache: changes with any field, and with PREPROCESS_VERSION."""
        doc = {**asdict(self), "version": PREPROCESS_VERSION}
        if not self.normals:
            del doc["normals"]  # the caches written before the field existed stay valid
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:12]


@dataclass
class SequenceSamples:
    """The pools of one sequence, all in its normalized space. T frames.

    Shapes: surface (T, S, 3) or, with normals, (T, S, 6), uniform (T, U, 3), uniform_occ (T, U), near (T, M, 3),
    near_occ (T, M), grid_occ (T, G); float32 (occupancies as 0/1 or fractions).
    """

    name: str
    surface: np.ndarray
    uniform: np.ndarray
    uniform_occ: np.ndarray
    near: np.ndarray
    near_occ: np.ndarray
    grid_occ: np.ndarray
    center: np.ndarray  # (3,) the normalization, to go back to object space
    extent: float
    # (T, S, 3) or None: surface points that keep their place on the mesh across the frames (one
    # face and barycentric point each, drawn once), for sequences of one animated mesh. Made from
    # the mesh at load time (``surface_tracks``), never cached. See TrainConfig.lambda_skin.
    tracks: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return self.surface.shape[0]

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, **{k: v for k, v in self.__dict__.items() if k not in ("name", "tracks")},
                 name=np.array(self.name))
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path) -> SequenceSamples:
        with np.load(path) as data:
            fields = {k: data[k] for k in data.files}
        fields["name"] = str(fields["name"])
        fields["extent"] = float(fields["extent"])
        return cls(**fields)


def uniform_pool(spec: SampleSpec, rng: np.random.Generator) -> np.ndarray:
    """Uniform points in the decoder's cube, drawn once per sequence and shared by its frames,
    so that any two frames (source unchanged vs target) compare at the same points."""
    return rng.uniform(-spec.half_extent, spec.half_extent, (spec.n_uniform, 3))


def preprocess_frame(mesh: trimesh.Trimesh, inside: Inside, norm: Normalization, spec: SampleSpec,
                     rng: np.random.Generator, uniform: np.ndarray) -> dict[str, np.ndarray]:
    """Sample pools of one frame. ``mesh`` gives the surface, ``inside`` the ground truth,
    ``uniform`` the sequence's uniform points (normalized space)."""
    surf = norm.samples_to_normalized(surface_samples(mesh, spec.n_surface + spec.n_near, int(rng.integers(2**31)),
                                                      normals=spec.normals))
    surface, seeds = surf[:spec.n_surface], surf[spec.n_surface:, :3]
    sigma = np.repeat(spec.near_sigmas, -(-spec.n_near // len(spec.near_sigmas)))[:spec.n_near, None]
    near = seeds + rng.normal(size=seeds.shape) * sigma
    cells = grid_cell_samples(spec.grid_res, spec.half_extent, spec.grid_sub, dtype=torch.float64)  # (G, sub³, 3)
    grid_pts = cells.reshape(-1, 3).numpy()  # (G·sub³, 3)
    queries = np.concatenate([uniform, near, grid_pts])
    occ = inside(norm.to_object(queries)).astype(np.float32)
    n_u, n_n = spec.n_uniform, spec.n_near
    return {"surface": surface, "uniform": uniform, "uniform_occ": occ[:n_u], "near": near,
            "near_occ": occ[n_u:n_u + n_n], "grid_occ": occ[n_u + n_n:].reshape(len(cells), -1).mean(1)}


def stack_frames(name: str, frames: list[dict[str, np.ndarray]], norm: Normalization) -> SequenceSamples:
    arrays = {k: np.stack([f[k] for f in frames]).astype(np.float32) for k in frames[0]}
    return SequenceSamples(name=name, center=np.asarray(norm.center), extent=norm.extent, **arrays)


def sdf_frame_mesh(sdf, spec: SampleSpec, bound: float = 1.0) -> trimesh.Trimesh:
    """Marching cubes of an analytic shape. Its SDFs change by at most about 2 per unit of
    distance (the fish's flattened body stretches space by up to 1.8), which lets
    coarse-to-fine find parts thinner than a coarse cell (a closed laptop's base)."""
    lattice = coarse_to_fine_lattice(lambda q: -sdf(q), spec.mesh_res, bound, lipschitz=2.0)
    return lattice_to_mesh(lattice)


def procedural_sequence(category: str, identity: int, sequence: int, spec: SampleSpec,
                        max_frames: int | None = None) -> SequenceSamples:
    """Preprocess one procedural sequence (exact occupancy from the analytic SDF)."""
    cat = CATEGORIES[category]
    n = cat.sequence_spec(identity, sequence).n_frames
    n = min(n, max_frames) if max_frames else n
    rng = np.random.default_rng([identity, sequence, 99])
    uniform = uniform_pool(spec, rng)
    frames, norm = [], None
    with torch.no_grad():
        for t in range(n):
            sdf = cat.frame_sdf(identity, sequence, t)
            mesh = sdf_frame_mesh(sdf, spec)
            if norm is None:
                norm = Normalization.of_shape(mesh.vertices, mesh.faces)  # as the rig reads it
            inside = lambda p, sdf=sdf: (sdf(torch.from_numpy(p)) < 0).numpy()  # noqa: E731
            frames.append(preprocess_frame(mesh, inside, norm, spec, rng, uniform))
    return stack_frames(f"{category}/id{identity:03d}/seq{sequence}", frames, norm)


def cached(path: Path | None, build: Callable[[], SequenceSamples]) -> SequenceSamples:
    """The samples stored at ``path``, or ``build()`` them and store them there (no cache
    when path is None). A damaged cache entry is rebuilt, never trusted."""
    if path is not None and path.exists():
        try:
            return SequenceSamples.load(path)
        except (OSError, ValueError, KeyError):
            path.unlink(missing_ok=True)
    samples = build()
    if path is not None:
        samples.save(path)
    return samples


def _cached_mesh(args) -> SequenceSamples:
    path, seq, spec = args
    return cached(path, lambda: mesh_sequence_samples(seq, spec))


def _cached_procedural(args) -> SequenceSamples:
    category, identity, sequence, spec, max_frames, cache_dir = args
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"{category}-{spec.key()}-f{max_frames or 0}" / f"id{identity:03d}-seq{sequence}.npz"
    return cached(path, lambda: procedural_sequence(category, identity, sequence, spec, max_frames))


@dataclass
class CategoryData:
    """Sequences of one category, split by identity into train / val / test."""

    category: str
    splits: dict[str, list[SequenceSamples]]
    mixed: int = 0  # the last `mixed` training sequences are another category's (TrainConfig.mix_category)

    def summary(self) -> dict:
        return {split: {"sequences": len(seqs), "frames": int(sum(s.n_frames for s in seqs)),
                        "names": [s.name for s in seqs]} for split, seqs in self.splits.items()}


def load_procedural(category: str, n_identities: int, sequences_per_identity: int | None = None,
                    max_frames: int | None = None, spec: SampleSpec | None = None,
                    cache_dir: str | os.PathLike | None = "runs/cache", workers: int = 1,
                    log: Callable[[str], None] = print) -> CategoryData:
    """A procedural category, preprocessed (or read from the cache) and split by identity.

    Train and validation identities use all their sequences; test identities the five
    longest of theirs (``procedural.longest_test_sequences``), as in the paper's protocol.
    """
    if category not in CATEGORIES:
        raise ValueError(f"unknown procedural category {category!r}; choose from {sorted(CATEGORIES)}")
    spec = spec or SampleSpec()
    cat = CATEGORIES[category]
    n_seq = sequences_per_identity or cat.n_sequences
    ids = split_identities(n_identities)
    jobs, owners = [], []
    for split, identities in ids.items():
        pairs = (longest_test_sequences(category, identities, n_seq) if split == "test" else
                 [(i, s) for i in identities for s in range(n_seq)])
        for i, s in pairs:
            jobs.append((category, i, s, spec, max_frames, cache_dir))
            owners.append(split)
    log(f"[data] {category}: {len(jobs)} sequences from {n_identities} identities "
        f"({', '.join(f'{k} {len(v)}' for k, v in ids.items())}), cache {cache_dir}")
    results: list[SequenceSamples] = []
    if workers > 1:
        with ProcessPoolExecutor(workers, initializer=torch.set_num_threads, initargs=(1,)) as pool:
            for k, r in enumerate(pool.map(_cached_procedural, jobs), 1):
                results.append(r)
                if k % 10 == 0 or k == len(jobs):
                    log(f"[data] {k}/{len(jobs)} sequences ready")
    else:
        for k, job in enumerate(jobs, 1):
            results.append(_cached_procedural(job))
            if k % 10 == 0 or k == len(jobs):
                log(f"[data] {k}/{len(jobs)} sequences ready")
    splits: dict[str, list[SequenceSamples]] = {k: [] for k in ids}
    for owner, r in zip(owners, results, strict=True):
        splits[owner].append(r)
    return CategoryData(category, splits)


class PairSampler:
    """Training batches: identity frame M, pose frame M' of one sequence, and queries of M'.

    A fraction α_ns of the queries comes from the near-surface pool, the rest from the
    uniform pool (the paper's near-surface sampling ratio, scheduled by the trainer).
    """

    def __init__(self, sequences: Sequence[SequenceSamples], n_points: int, n_queries: int, seed: int = 0,
                 mixed: int = 0, mix_share: float = 0.25, stretch: float = 0.0, turn: float = 0.0,
                 turn_share: float = 0.5,
                 grid: tuple[int, float] = (SampleSpec.grid_res, SampleSpec.half_extent), tracks: int = 0):
        """Pairs are drawn from the sequences in proportion to their frames; with ``mixed`` > 0
        the last ``mixed`` sequences (another category's, mixed in) make up a share
        ``mix_share`` of the pairs, the others the rest, each group in proportion to its frames.
        ``stretch`` > 0: each pair is stretched along x, y and z by factors drawn from
        [1 - stretch, 1 + stretch] (source and target alike: one new identity in two poses), then
        scaled so that the source's longest side is kept, as inference normalizes it
        (see ``stretch_factors``). ``turn`` > 0 (degrees): a share ``turn_share`` of the pairs
        has its target frame turned as a whole about its bounding-box centre, by an angle
        uniform in [0, turn] about a uniform random axis (a new pose in which every blob must
        turn: a body lying on its side is rare in the clips); the batch then also holds each
        pair's ``turn`` (B, 3, 3) and ``turn_centre`` (B, 3) (the identity and zero for a pair
        left upright), for ``training.losses.turn_consistency_loss``. ``grid``: the voxel grid's
        resolution and half-extent, whose occupancy fractions are resampled under either map.
        ``tracks`` > 0: the batch also holds that many of the sequence's ``surface_tracks`` in the
        source frame and the same points in the target frame, ``track_source`` / ``track_target``
        (B, tracks, 3), under the pair's maps (every sequence must have tracks)."""
        if not 0.0 <= stretch < 1.0:
            raise ValueError(f"stretch must be in [0, 1); got {stretch!r}")
        if not 0.0 <= turn <= 180.0:
            raise ValueError(f"turn must be an angle in [0, 180] degrees; got {turn!r}")
        if not 0.0 <= turn_share <= 1.0:
            raise ValueError(f"turn_share must be in [0, 1]; got {turn_share!r}")
        if not sequences:
            raise ValueError("no sequences to sample from")
        pools = min(min(s.surface.shape[1], s.uniform.shape[1], s.near.shape[1]) for s in sequences)
        if max(n_points, n_queries) > pools:
            raise ValueError(f"{n_points} points and {n_queries} queries per pair exceed the {pools} samples "
                             "a frame keeps; lower them or preprocess with a larger SampleSpec")
        self.sequences = list(sequences)
        self.n_points, self.n_queries = n_points, n_queries
        if not 0 <= mixed < len(self.sequences):
            raise ValueError(f"{mixed} mixed-in sequences of {len(self.sequences)}: some must be the category's own")
        if mixed and not 0.0 < mix_share < 1.0:
            raise ValueError(f"mix_share must be in (0, 1); got {mix_share!r}")
        weights = np.array([s.n_frames for s in self.sequences], dtype=np.float64)
        own = len(weights) - mixed
        weights[:own] /= weights[:own].sum()
        if mixed:
            weights[:own] *= 1.0 - mix_share
            weights[own:] *= mix_share / weights[own:].sum()
        self.weights = weights / weights.sum()
        self.rng = np.random.default_rng(seed)
        self.stretch, self.turn, self.turn_share, self.grid = stretch, turn, turn_share, grid
        if tracks:
            missing = [s.name for s in self.sequences if s.tracks is None]
            if missing:
                raise ValueError(f"surface tracks asked for, but {len(missing)} sequences have none "
                                 f"(e.g. {missing[0]}): only sequences of one animated mesh have them")
            kept = min(s.tracks.shape[1] for s in self.sequences)
            if tracks > kept:
                raise ValueError(f"{tracks} tracks per pair exceed the {kept} a sequence keeps")
        self.tracks = tracks

    def state(self) -> dict:
        return self.rng.bit_generator.state

    def set_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state

    def batch(self, batch_size: int, alpha_ns: float) -> dict[str, torch.Tensor]:
        rng = self.rng
        out = {k: [] for k in ("source", "target", "queries", "occupancy", "grid_occupancy")}
        n_near = int(round(alpha_ns * self.n_queries))
        for _ in range(batch_size):
            seq = self.sequences[rng.choice(len(self.sequences), p=self.weights)]
            m, m2 = rng.integers(seq.n_frames, size=2)
            out["source"].append(seq.surface[m, rng.choice(seq.surface.shape[1], self.n_points, replace=False)])
            out["target"].append(seq.surface[m2, rng.choice(seq.surface.shape[1], self.n_points, replace=False)])
            iu = rng.choice(seq.uniform.shape[1], self.n_queries - n_near, replace=False)
            inn = rng.choice(seq.near.shape[1], n_near, replace=False)
            out["queries"].append(np.concatenate([seq.uniform[m2, iu], seq.near[m2, inn]]))
            out["occupancy"].append(np.concatenate([seq.uniform_occ[m2, iu], seq.near_occ[m2, inn]]))
            out["grid_occupancy"].append(seq.grid_occ[m2])
            if self.tracks:  # drawn after the pair's other samples: a run without tracks draws as before
                it = rng.choice(seq.tracks.shape[1], self.tracks, replace=False)
                out.setdefault("track_source", []).append(seq.tracks[m, it])
                out.setdefault("track_target", []).append(seq.tracks[m2, it])
            if self.stretch:
                a = np.diag(stretch_factors(out["source"][-1][:, :3], self.stretch, rng))
                for key in ("source", "target", "track_source", "track_target"):
                    if key in out:
                        out[key][-1] = map_samples(out[key][-1], a)
                out["queries"][-1] = map_samples(out["queries"][-1], a)
                out["grid_occupancy"][-1] = map_grid(out["grid_occupancy"][-1], a, np.zeros(3), *self.grid)
            if self.turn:
                r, c = np.eye(3), np.zeros(3)
                if rng.random() < self.turn_share:
                    r = random_rotation(self.turn, rng)
                    pts = out["target"][-1][:, :3]
                    c = 0.5 * (pts.min(0) + pts.max(0))
                    out["target"][-1] = map_samples(out["target"][-1], r, c)
                    if "track_target" in out:
                        out["track_target"][-1] = map_samples(out["track_target"][-1], r, c)
                    out["queries"][-1] = map_samples(out["queries"][-1], r, c)
                    out["grid_occupancy"][-1] = map_grid(out["grid_occupancy"][-1], r, c, *self.grid)
                out.setdefault("turn", []).append(r)  # the identity for a pair left upright
                out.setdefault("turn_centre", []).append(c)
        return {k: torch.from_numpy(np.stack(v).astype(np.float32)) for k, v in out.items()}


def stretch_factors(source: np.ndarray, stretch: float, rng: np.random.Generator) -> np.ndarray:
    """Per-axis factors in [1 - stretch, 1 + stretch], rescaled so that the stretched source
    keeps its longest side (inference normalizes every shape to it). Shapes: source (N, 3) -> (3,)"""
    a = rng.uniform(1.0 - stretch, 1.0 + stretch, 3)
    extent = np.ptp(source, axis=0)
    return a * (extent.max() / max((a * extent).max(), 1e-12))


def random_rotation(max_degrees: float, rng: np.random.Generator) -> np.ndarray:
    """A rotation matrix about a uniform random axis by an angle uniform in [0, max_degrees]."""
    axis = rng.normal(size=3)
    axis /= max(np.linalg.norm(axis), 1e-12)
    angle = np.radians(rng.uniform(0.0, max_degrees))
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)  # Rodrigues


def map_samples(samples: np.ndarray, a: np.ndarray, centre: np.ndarray | None = None) -> np.ndarray:
    """Surface samples (or bare points) under the linear map ``a`` about ``centre`` (default the
    origin): points (p - c) a^T + c, unit normals (if any) by the inverse transpose, renormalized.
    Shapes: (N, 3 or 6), (3, 3), (3,)"""
    c = np.zeros(3) if centre is None else centre
    out = samples.copy()
    out[:, :3] = (samples[:, :3] - c) @ a.T + c
    if samples.shape[1] == 6:
        n = samples[:, 3:] @ np.linalg.inv(a)  # n a^{-1}: the rows of (a^{-T} n^T)^T
        out[:, 3:] = n / np.linalg.norm(n, axis=1, keepdims=True).clip(1e-12)
    return out


def map_grid(grid_occ: np.ndarray, a: np.ndarray, centre: np.ndarray, res: int, half_extent: float) -> np.ndarray:
    """The voxel grid's occupancy fractions of the shape under the linear map ``a`` about
    ``centre``: the fractions read (trilinear; empty outside the cube) at each cell centre mapped
    back, a^{-1} (x - c) + c. A blurred estimate (under a stretch by 0.7 to 1.3 its cosine to a
    stretched sphere's exact fractions is about 0.98), good enough for L_vox, a cosine that only
    pulls the blobs onto the shape. Shapes: (res³,), (3, 3), (3,) -> (res³,)"""
    centres = grid_points(res, half_extent, dtype=torch.float64).numpy()  # (res³, 3)
    step = 2.0 * half_extent / res
    back = (centres - centre) @ np.linalg.inv(a).T + centre
    index = ((back + half_extent) / step - 0.5).T  # (3, res³) in the 'ij' cell order
    return map_coordinates(grid_occ.reshape(res, res, res), index, order=1, mode="constant", cval=0.0)


def surface_tracks(seq, norm: Normalization, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points on an animated mesh (``training.mesh_io.MeshSequence``) followed through its
    frames: faces drawn by their area in the first frame, a uniform barycentric point in each,
    the same face and point in every frame. Normalized space (``norm``). The animation's own
    correspondence (the skin is not read). Shapes: -> (T, n, 3) float32"""
    rng = np.random.default_rng([seed, zlib.crc32(seq.name.encode()), 7])
    v0 = seq.vertices[0].astype(np.float64)[seq.faces]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(v0[:, 1] - v0[:, 0], v0[:, 2] - v0[:, 0]), axis=1)
    face = rng.choice(len(area), n, p=area / area.sum())
    u, w = rng.random((2, n))
    flip = u + w > 1.0
    u, w = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - w, w)
    bary = np.stack([1.0 - u - w, u, w], -1)  # (n, 3)
    corners = seq.vertices[:, seq.faces[face]].astype(np.float64)  # (T, n, 3, 3)
    return norm.to_normalized(np.einsum("tnij,ni->tnj", corners, bary)).astype(np.float32)


def mesh_sequence_samples(seq, spec: SampleSpec, seed: int = 0) -> SequenceSamples:
    """Preprocess a real mesh sequence (``training.mesh_io.MeshSequence``); the ground truth
    is the generalized winding number, robust to meshes that are not watertight."""
    from .geometry import winding_inside

    norm = Normalization.of_shape(seq.vertices[0], seq.faces)  # as the rig reads it
    rng = np.random.default_rng([seed, zlib.crc32(seq.name.encode())])
    uniform = uniform_pool(spec, rng)
    frames = []
    for t in range(seq.n_frames):
        mesh = seq.frame(t)
        frames.append(preprocess_frame(mesh, lambda p, mesh=mesh: winding_inside(mesh, p), norm, spec, rng, uniform))
    return stack_frames(seq.name, frames, norm)


VAL_CLIPS = ("longest", "spread")


def _motion(seq) -> str:
    """A clip's motion: its name after the identity ("Stag/Walk" -> "Walk")."""
    return seq.name.split("/", 1)[-1]


def split_mesh_sequences(sequences: list, test_identities: Sequence[str], test_clips: int | None = None,
                         seen_test: bool = True, need_train: bool = True,
                         val_clips: str = "longest") -> dict[str, list]:
    """Hold out whole identities for test (their ``test_clips`` longest clips, or all; the
    rest of a held-out identity, "spare", is trained and tested on nowhere: clips of unseen
    identities to choose an inference setting by), and the longest clip of every other
    identity (unless ``seen_test`` is off, the paper's protocol of unseen identities only);
    one clip of each remaining identity validates; the rest trains. ``val_clips`` picks that
    clip: "longest", the identity's longest left; "spread", the identities take turns over the
    motions (clip names after the "identity/"), each validating the motion validated least so
    far, so that no motion is kept out of training whole while an identity that has it trains.
    With "longest", a motion that is every identity's longest clip left (a clip set on one rig:
    Death, with ``seen_test`` off) validates everywhere and is never trained on."""
    if val_clips not in VAL_CLIPS:
        raise ValueError(f"val_clips must be one of {', '.join(VAL_CLIPS)}; got {val_clips!r}")
    by_identity: dict[str, list] = {}
    for s in sequences:
        by_identity.setdefault(s.identity, []).append(s)
    missing = sorted(set(test_identities) - set(by_identity))
    if missing:
        raise ValueError(f"test identities {missing} are not in the data ({sorted(by_identity)})")
    if test_clips is not None and (not isinstance(test_clips, int) or isinstance(test_clips, bool) or test_clips < 1):
        raise ValueError(f"test_clips must be a whole number of clips, at least 1, or None (all); got {test_clips!r}")
    if not isinstance(seen_test, bool):
        raise ValueError(f"test_seen_clips must be true or false; got {seen_test!r}")
    if not seen_test and not test_identities:
        raise ValueError("seen_test off needs test identities, or the test split is empty")
    splits: dict[str, list] = {"train": [], "val": [], "test": [], "spare": []}
    left: list[list] = []  # each training identity's clips, longest first, its test clip taken
    for identity, seqs in sorted(by_identity.items()):
        seqs = sorted(seqs, key=lambda s: (-s.n_frames, s.name))
        if identity in test_identities:
            splits["test"] += seqs[:test_clips]
            splits["spare"] += seqs[len(seqs) if test_clips is None else test_clips:]
            continue
        if seen_test:
            splits["test"].append(seqs[0])
            seqs = seqs[1:]
        left.append(seqs)
    motions = sorted({_motion(s) for seqs in left for s in seqs}) if val_clips == "spread" else []
    validated = dict.fromkeys(motions, 0)  # "spread": how many identities each motion validates on
    turn = 0
    for seqs in left:
        if len(seqs) > 1:
            pick = 0
            if val_clips == "spread":  # the motion validated least so far, the next in turn first
                have = [_motion(s) for s in seqs]
                pick = min(range(len(seqs)), key=lambda i: (validated[have[i]],
                                                            (motions.index(have[i]) - turn) % len(motions)))
                validated[have[pick]] += 1
                turn += 1
            splits["val"].append(seqs[pick])
            splits["train"] += seqs[:pick] + seqs[pick + 1:]
        else:
            splits["train"] += seqs
    if need_train and not splits["train"]:
        raise ValueError("no sequences left to train on after holding out the test split")
    return splits


def load_mesh_category(folder: str | os.PathLike, test_identities: Sequence[str] = (), frame_step: int = 1,
                       max_frames: int | None = None, spec: SampleSpec | None = None,
                       test_clips: int | None = None, seen_test: bool = True, val_clips: str = "longest",
                       cache_dir: str | os.PathLike | None = "runs/cache", log: Callable[[str], None] = print,
                       tracks: int = 0, workers: int = 1) -> tuple[CategoryData, dict[str, list]]:
    """A category folder of real sequences, preprocessed (cached per sequence and settings)
    and split (``split_mesh_sequences``). Returns the sample pools and the mesh sequences of
    each split. ``tracks`` > 0: each sequence also gets that many ``surface_tracks``.
    ``workers`` > 1 preprocesses the sequences not yet cached in that many processes (one
    thread each); the pools are the same as with one, since each sequence's seed is its own."""
    from .mesh_io import iter_category

    spec = spec or SampleSpec()
    folder = Path(folder)
    meshes = list(iter_category(folder, frame_step, max_frames, log=log))
    if not meshes:
        raise ValueError(f"{folder}: no readable sequences")
    mesh_splits = split_mesh_sequences(meshes, test_identities, test_clips, seen_test, val_clips=val_clips)
    spare = len(mesh_splits.pop("spare"))  # no pools: evaluation reads them (run_test_sequences)
    log(f"[data] {folder.name}: {len(meshes)} sequences of {len({m.identity for m in meshes})} identities ("
        + ", ".join(f"{k} {len(v)}" for k, v in mesh_splits.items()) + (f", spare {spare}" if spare else "") + ")")
    def cache_path(seq) -> Path | None:
        digest = hashlib.sha256(seq.vertices.tobytes() + seq.faces.tobytes()).hexdigest()[:16]
        return (Path(cache_dir) / f"mesh-{spec.key()}" / f"{seq.name.replace('/', '--')}-{digest}.npz"
                if cache_dir is not None else None)

    splits: dict[str, list[SequenceSamples]] = {}
    done = 0
    n_used = sum(len(v) for v in mesh_splits.values())
    built: dict[str, SequenceSamples] = {}
    missing = [seq for seqs in mesh_splits.values() for seq in seqs
               if cache_dir is None or not cache_path(seq).exists()]
    if workers > 1 and len(missing) > 1:
        log(f"[data] preprocessing {len(missing)} sequences in {workers} processes")
        with ProcessPoolExecutor(workers, initializer=torch.set_num_threads, initargs=(1,)) as pool:
            jobs = [(cache_path(seq), seq, spec) for seq in missing]
            for k, (seq, samples) in enumerate(zip(missing, pool.map(_cached_mesh, jobs), strict=True), 1):
                built[seq.name] = samples
                if k % 10 == 0 or k == len(missing):
                    log(f"[data] {k}/{len(missing)} sequences preprocessed")
    for split, seqs in mesh_splits.items():
        splits[split] = []
        for seq in seqs:
            samples = built.pop(seq.name, None)
            if samples is None:
                samples = cached(cache_path(seq), lambda seq=seq: mesh_sequence_samples(seq, spec))
            if tracks:
                norm = Normalization(tuple(float(c) for c in samples.center), float(samples.extent))
                samples.tracks = surface_tracks(seq, norm, tracks)
            splits[split].append(samples)
            done += 1
            if done % 10 == 0 or done == n_used:
                log(f"[data] {done}/{n_used} sequences ready")
    return CategoryData(folder.name, splits), mesh_splits
