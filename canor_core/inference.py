"""The public inference API: load a model, rig a shape, re-pose the rig into a mesh.

Two spaces meet here. The network works in a normalized space (the source shape's
bounding box centered at the origin, its longest side 1). Users work in the object's own
space: a ``Pose`` (what the Blender add-on's empties show) is in object space, and every
mesh going in or out is too. ``Normalization`` converts between them and is stored with
each rig.
"""

from __future__ import annotations

import hashlib
import inspect
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import trimesh
from scipy.spatial.transform import Rotation

from .blobs import Blobs
from .checkpoint import load_checkpoint
from .deform import SurfaceTracker, carry_points, centre_turns, skinning_weights
from .errors import CheckpointError, InputError
from .geometry import nearest_distance, point_winding_number, quaternion_to_matrix
from .meshing import extract_mesh, fitted_bound
from .model import CanorModel

MAX_INPUT_POINTS = 50_000_000  # vertices or points; more is not a mesh an artist rigs
MAX_ABS_COORD = 1e8  # beyond this, float32 coordinates have lost the shape's detail
RIG_FORMAT_VERSION = 1
# What a blob's transform may do (README: "What each transform of an empty does").
# Scale multiplies the rest radius. Below MIN_SCALE the kernel is thinner than a 128³ meshing
# cell for a typical blob (0.05 × 0.12 < 2/128 × 0.75) and the part is as good as gone, while
# exp(−|local / s|²) and γ(local / s) stay finite; above MAX_SCALE a blob already covers a
# whole shape of longest side 1 (10 × 0.12 radius): more only spreads one part over the others.
MIN_SCALE, MAX_SCALE = 0.05, 10.0
# A blob's centre farther than MAX_REACH (normalized units: shape lengths) from the rest
# shape's centre is pulled back to that distance (per axis); the decoder sees ±0.75 only, so
# farther is only a skinning target thrown away, never a shape.
MAX_REACH = 3.0
# The decoded shape's support (a deviation, normalized units): occupancy is faded out where a
# point lies farther than SUPPORT from the source surface carried to the pose by the blobs and
# outside the posed blobs (summed kernels below SUPPORT_KERNEL), at SUPPORT_SLOPE logits per unit
# beyond it (−10 at 0.025 past it). A pose moves the surface with its blobs; what the decoder
# puts farther than a tenth of the shape from every carried source point, where no blob is, is
# a floater (measured: the unseen Stag's decoded surfaces reached into the decoder cube's
# corner). The blob test keeps the inside of thick parts, far from every surface sample.
SUPPORT, SUPPORT_KERNEL, SUPPORT_SLOPE = 0.1, 0.1, 400.0
# A rig's blobs, and a pose read from a shape, are the mean (``Blobs.mean``) of the blobs encoded
# from this many independent draws of the model's surface samples (seeds seed, seed + 1, ...):
# one draw's blobs carry its sampling noise into every pose, which blurs both the decoded mesh and
# blob skinning (docs/experiments/2026-12-14-blob-draws.md).
BLOB_DRAWS = 4
# The decoded field (a deviation at inference, like the draws above) is the mean occupancy
# probability of the decoder read with the point features of each of the rig's first FIELD_DRAWS
# draws (each at the density it was trained on, with the same posed blobs): what one draw's
# sampling noise puts into the surface (fragments, a dented part) the others do not, so it drops
# out (docs/experiments/2026-12-17-field-draws.md). 1: the first draw's field, the paper's.
FIELD_DRAWS = 4
# Keep my mesh (``Rigger.tracker``) reads the field of the first TRACK_DRAWS draws: tracking asks
# the field at every frame, so each draw costs the bake a decode and its Newton steps (4 draws:
# 3.8 x the time of one a frame), for 0.0003 (quadruped) to 0.0007 (animals) IoU.
TRACK_DRAWS = 1
# Coarse-to-fine meshing of a decoded shape assumes its logits change by at most MESH_SLOPE per
# normalized unit near the level, so that it also refines the cells whose corners are close
# enough to the level for a thin part to pass between them (``meshing.coarse_to_fine_lattice``).
# Refining on sign changes alone, the 128³ default (from a 32³ lattice, cells of 0.047) dropped
# 2.8 % of the unseen Stag's surface cells, legs and antlers, and its decoded CD-L1 on Stag/Idle
# went from 0.0077 (dense) to 0.0122. At 128³, 16 missed no cell of one decoded target of each
# bundled model, but at 64³ (from 16³) it still dropped some of the Stag's; 32 missed none at
# either, at 1.4 x the queries of sign changes alone, 7 % of the dense lattice's, at 128³
# (benchmarks/meshing.py; tests/test_bundled_models.py holds the 64³ Stag to the dense mesh).
MESH_SLOPE = 32.0
# Marching cubes puts a vertex where the straight line between its edge's two corner logits
# crosses 0; the logits are far from linear across a cell (they saturate), so each vertex is
# then moved along its edge to the field's own crossing by MESH_EDGE_STEPS regula falsi steps
# (``meshing.refine_on_edges``), one query a vertex a step.
MESH_EDGE_STEPS = 2
# The lattice is fitted to the decoded shape: ``resolution`` cells across the smallest cube about
# the origin that holds its surface (``meshing.fitted_bound``, found on a lattice half as fine),
# not across the decoder's whole cube, most of which is room for poses. A decoded Stag fills a
# cube of half-side about 0.56 of the 0.75, so its cells are 1.35 times finer, for 1.5 x the time
# of a 128³ remesh (docs/experiments/2026-12-18-fitted-lattice.md).
MESH_FIT = True
# With a reach (normalized units), a pose read from a shape (``Rigger.pose_of``) turns each blob
# by the rotation that carries the centres around it (a Gaussian of that reach) onto where they
# were read (``deform.centre_turns``), not by the network's rotation head: on a body lying on its
# side the centres are read far better than the rotations. Off (None, the network's rotations):
# reach 0.2 lifts `animals`' test skinning from 0.848 to 0.862 but lowers it on the validation
# split, and on the procedural models (docs/experiments/2026-12-15-turned-bodies.md).
CENTRE_TURNS: float | None = None

ShapeInput = trimesh.Trimesh | np.ndarray | tuple


def face_vertices(vertices: np.ndarray, faces: np.ndarray | None) -> np.ndarray:
    """The vertices a mesh's faces use (all of them for a point cloud: no faces). (V, 3) -> (U, 3)"""
    vertices = np.asarray(vertices, np.float64)
    if faces is None or not np.size(faces):
        return vertices
    return vertices[np.unique(np.asarray(faces, np.int64))]


@dataclass(frozen=True)
class Normalization:
    """Object space <-> normalized space: p_norm = (p_obj − center) / extent."""

    center: tuple[float, float, float]
    extent: float

    @classmethod
    def of_points(cls, points: np.ndarray) -> Normalization:
        lo, hi = points.min(0), points.max(0)
        extent = float((hi - lo).max())
        if not extent > 1e-12 * max(1.0, float(np.abs(points).max())):
            raise InputError("the shape is degenerate: all its points coincide (zero-size bounding box)")
        return cls(tuple(float(c) for c in (lo + hi) / 2), extent)

    @classmethod
    def of_shape(cls, vertices: np.ndarray, faces: np.ndarray | None = None) -> Normalization:
        """Of a mesh: the box of the vertices its faces use, so that a stray vertex (one no face
        uses, as modelling leaves them) does not shrink the shape in the normalized cube; of a
        point cloud (no faces), of all its points. Faces must index the vertices."""
        return cls.of_points(face_vertices(vertices, faces))

    def to_normalized(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, np.float64) - np.asarray(self.center)) / self.extent

    def to_object(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, np.float64) * self.extent + np.asarray(self.center)

    def samples_to_normalized(self, samples: np.ndarray) -> np.ndarray:
        """Surface samples (``surface_samples``): xyz normalized, further channels (unit
        normals) kept, since the scale is uniform. Shapes: (N, P) -> (N, P) float64"""
        out = np.array(samples, np.float64)
        out[:, :3] = self.to_normalized(out[:, :3])
        return out


@dataclass
class Pose:
    """Object-space blob transforms, as an animator edits them.

    Shapes (K blobs): location (K, 3), rotation (K, 4) unit quaternions (w, x, y, z),
    scale (K, 3) multipliers of the rest radii (ones = unchanged; a single-radius model
    uses their geometric mean).
    """

    location: np.ndarray
    rotation: np.ndarray
    scale: np.ndarray = None

    def __post_init__(self) -> None:
        self.location = _finite_array(self.location, "pose location", (-1, 3))
        K = self.location.shape[0]
        self.rotation = _finite_array(self.rotation, "pose rotation", (K, 4))
        self.scale = np.ones((K, 3)) if self.scale is None else _finite_array(self.scale, "pose scale", (K, 3))
        self.validate()

    def validate(self) -> Pose:
        """Check the pose as it is now (it may have been edited since construction); the
        rotation is renormalized in place. Non-finite values and zero quaternions are refused
        with the blob's index; every finite scale is accepted (``effective_scale``)."""
        K = np.shape(self.location)[0] if np.ndim(self.location) == 2 else -1
        for name, width in (("location", 3), ("rotation", 4), ("scale", 3)):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (K, width):
                raise InputError(f"pose {name} has shape {value.shape}, expected ({K}, {width})")
            bad = ~np.isfinite(value).all(1)
            if bad.any():
                raise InputError(f"pose {name} of blob {int(np.argmax(bad))} is not finite "
                                 f"({value[bad][0].tolist()}); {int(bad.sum())} blob(s) affected")
            setattr(self, name, value)
        norms = np.linalg.norm(self.rotation, axis=1, keepdims=True)
        if np.any(norms < 1e-8):
            raise InputError(f"pose rotation of blob {int(np.argmax(norms[:, 0] < 1e-8))} is a zero quaternion")
        self.rotation = self.rotation / norms
        return self

    def effective_scale(self) -> np.ndarray:
        """The radius multipliers the model uses: a mirror (negative scale) acts as its
        unmirrored size (a blob is a symmetric ellipsoid and cannot reflect a part), and
        the size is clamped to [MIN_SCALE, MAX_SCALE]. Shapes: -> (K, 3)"""
        return np.clip(np.abs(self.scale), MIN_SCALE, MAX_SCALE)

    @property
    def n_blobs(self) -> int:
        return self.location.shape[0]

    def to_dict(self) -> dict[str, list]:
        return {"location": self.location.tolist(), "rotation": self.rotation.tolist(),
                "scale": self.scale.tolist()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Pose:
        if not isinstance(data, dict) or "location" not in data or "rotation" not in data:
            raise InputError("a pose needs 'location' and 'rotation' lists (and optionally 'scale')")
        return cls(data["location"], data["rotation"], data.get("scale"))


@dataclass
class Rig:
    """A rigged shape: its blobs, its surface samples and its normalization.

    Everything the decoder needs to reproduce the identity can be rebuilt from
    ``to_dict()`` (plain JSON), given the same checkpoint.
    """

    blobs: Blobs  # (1, K), normalized space: the rest pose and the identity
    points: np.ndarray  # (N, P) float32 surface samples, normalized space (P = 6: with unit normals)
    normalization: Normalization
    model_id: str  # fingerprint of the checkpoint that encoded it
    seed: int = 0
    # The samples of the rig's other draws (seeds seed + 1, ...), each like ``points``: the
    # decoded field averages over them (``FIELD_DRAWS``). Empty: a rig of one draw.
    draw_points: tuple[np.ndarray, ...] = ()
    _features: torch.Tensor | None = field(default=None, repr=False, compare=False)
    _draw_features: list | None = field(default=None, repr=False, compare=False)

    @property
    def n_blobs(self) -> int:
        return self.blobs.n_blobs

    def rest_pose(self) -> Pose:
        """The encoded pose, in object space."""
        b = self.blobs.to_numpy()
        n = self.normalization
        return Pose(n.to_object(b["x"][0]), b["r"][0], np.ones((self.n_blobs, 3)))

    def radii(self) -> np.ndarray:
        """Rest radii in object space, (K, 3) (a single radius repeated on each axis)."""
        s = self.blobs.to_numpy()["s"][0].astype(np.float64) * self.normalization.extent
        return np.broadcast_to(s, (self.n_blobs, 3)).copy()

    def opacity(self) -> np.ndarray:
        return self.blobs.to_numpy()["o"][0].astype(np.float64)

    def to_dict(self) -> dict[str, Any]:
        return {"format_version": RIG_FORMAT_VERSION, "model_id": self.model_id, "seed": self.seed,
                "normalization": {"center": list(self.normalization.center),
                                  "extent": self.normalization.extent},
                "blobs": self.blobs.to_dict(), "points": _float32_lists(self.points)} | (
                {"draw_points": [_float32_lists(p) for p in self.draw_points]} if self.draw_points else {})

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Rig:
        try:
            if data["format_version"] > RIG_FORMAT_VERSION:
                raise InputError(f"rig format {data['format_version']} is newer than this canor_core")
            norm = Normalization(tuple(float(c) for c in data["normalization"]["center"]),
                                 float(data["normalization"]["extent"]))
            points = _rig_points(data["points"], "rig points")
            more = data.get("draw_points", [])
            if not isinstance(more, list):
                raise InputError("rig draw_points is not a list of point arrays")
            draws = tuple(_rig_points(p, f"rig draw_points[{i}]", points.shape) for i, p in enumerate(more))
            return cls(Blobs.from_dict(data["blobs"]), points, norm, str(data["model_id"]),
                       int(data.get("seed", 0)), draws)
        except (KeyError, TypeError) as exc:
            raise InputError(f"rig data is incomplete or malformed ({exc!r})") from None


def _float32_lists(array: np.ndarray) -> list[list[float]]:
    """Rows of float32 values as JSON-ready lists, each at the shortest decimal that reads back
    as the same float32 (about half the text of the float64 repr, nothing lost)."""
    array = np.asarray(array, np.float32)
    return np.array([float(x) for x in array.ravel().astype(str)]).reshape(array.shape).tolist()


def _check_draws(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer; got {value!r}")


def _rig_points(values: Any, what: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A rig's stored surface samples, checked (``shape``: the first draw's, which the others
    must match). Shapes: -> (N, 3) or (N, 6) float32"""
    try:
        raw = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what} is not a numeric array") from None
    if raw.ndim != 2 or raw.shape[1] not in (3, 6):  # xyz, or xyz and unit normal
        raise InputError(f"{what} has shape {raw.shape}, expected (N, 3) or (N, 6)")
    if shape is not None and raw.shape != shape:
        raise InputError(f"{what} has shape {raw.shape}, the rig's points {shape}")
    return _finite_array(raw, what, (-1, raw.shape[1])).astype(np.float32)


def _finite_array(values: Any, what: str, shape: tuple[int, int]) -> np.ndarray:
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what} is not a numeric array") from None
    if array.ndim != 2 or (shape[0] != -1 and array.shape[0] != shape[0]) or array.shape[1] != shape[1]:
        want = f"({'N' if shape[0] == -1 else shape[0]}, {shape[1]})"
        raise InputError(f"{what} has shape {array.shape}, expected {want}")
    if not np.all(np.isfinite(array)):
        bad = int((~np.isfinite(array).all(1)).sum())
        raise InputError(f"{what} contains NaN or infinite values ({bad} of {array.shape[0]} rows); "
                         "remove or fix them first")
    return array


def _as_vertices_faces(shape: ShapeInput) -> tuple[np.ndarray, np.ndarray | None]:
    if isinstance(shape, trimesh.Trimesh):
        return np.asarray(shape.vertices, np.float64), np.asarray(shape.faces, np.int64)
    if isinstance(shape, tuple) and len(shape) == 2:
        vertices, faces = shape
        return np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    if isinstance(shape, (np.ndarray, list, torch.Tensor)):
        return np.asarray(shape, np.float64), None
    raise InputError(f"cannot rig a {type(shape).__name__}: pass a trimesh.Trimesh, "
                     "a (vertices, faces) pair or an (N, 3) point cloud")


def surface_samples(shape: ShapeInput, n: int, seed: int, normals: bool = False) -> np.ndarray:
    """n points on a mesh's surface (area-weighted) or drawn from a point cloud; seeded.
    ``normals``: each point also carries the unit normal of its face, which needs a mesh; the
    points are the same as without. Normals follow the faces' winding, turned outward as a
    whole when the mesh encloses a negative volume (wound inside out, e.g. a mirrored object).

    Validates the input: clear ``InputError`` for empty, NaN, degenerate or huge shapes.
    Shapes: -> (n, 3) float64, object space; (n, 6) with ``normals``
    """
    vertices, faces = _as_vertices_faces(shape)
    if vertices.size == 0:
        raise InputError("the shape is empty: it has no vertices or points")
    if vertices.shape[0] > MAX_INPUT_POINTS:
        raise InputError(f"the shape has {vertices.shape[0]:,} points; more than {MAX_INPUT_POINTS:,} "
                         "is not supported (decimate it first)")
    vertices = _finite_array(vertices, "the shape's vertices", (-1, 3))
    no_faces = faces is None or faces.size == 0
    if no_faces and vertices.shape[0] < 64 and 1 < len(np.unique(vertices, axis=0)) < 4:
        raise InputError(f"the shape is degenerate: only {len(np.unique(vertices, axis=0))} distinct points and "
                         "no faces; a rig needs a surface (or a point cloud of at least 4 points)")
    if np.abs(vertices).max() > MAX_ABS_COORD:
        raise InputError(f"the shape's coordinates reach {np.abs(vertices).max():.3g}; "
                         f"beyond {MAX_ABS_COORD:.0e} they are not a usable mesh (check the units)")
    rng = np.random.default_rng(seed)
    if faces is None or faces.size == 0:
        if normals:
            raise InputError("this model reads surface normals: give it a mesh with faces, not a point cloud")
        return vertices[rng.choice(vertices.shape[0], n, replace=vertices.shape[0] < n)]
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= vertices.shape[0]:
        raise InputError("the mesh's faces must be triangles indexing its vertices")
    tri, cross = _triangles(vertices, faces)
    if not np.linalg.norm(cross, axis=1).sum() > 0:
        raise InputError("the mesh is degenerate: its faces have zero total area")
    points, face = _area_samples(tri, cross, n, rng)
    if not normals:
        return points
    normal = cross[face] / np.linalg.norm(cross[face], axis=1, keepdims=True)  # sampled faces have area > 0
    if np.sum((tri[:, 0] - vertices.mean(0)) * cross) < 0:  # 6 × the enclosed volume, signed by the winding
        normal = -normal
    return np.concatenate([points, normal], axis=1)


def _triangles(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corners and edge cross products of a mesh's triangles (twice the area, along the normal).
    Shapes: (V, 3), (F, 3) -> (F, 3, 3), (F, 3)"""
    tri = vertices[faces]
    return tri, np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def _area_samples(tri: np.ndarray, cross: np.ndarray, n: int,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n points uniform over the triangles' area, and the triangle of each; the total area
    must be positive. Shapes: (F, 3, 3), (F, 3) -> (n, 3), (n,)"""
    area = 0.5 * np.linalg.norm(cross, axis=1)
    face = rng.choice(len(area), n, p=area / area.sum())
    u, v = rng.random((2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[face]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0]), face


MODELS_DIR = Path(__file__).parent / "models"


def mesh_inside(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, n_samples: int = 4096,
                seed: int = 0) -> np.ndarray:
    """Inside/outside of a triangle mesh at points, from the winding number of ``n_samples``
    area-weighted surface samples (``geometry.point_winding_number``): |w| > 0.5, so a mesh
    whose normals all point in reads the same. Works on open and multi-piece meshes, cost
    independent of the face count. Shapes: (V, 3), (F, 3), points (Q, 3) -> bool (Q,)"""
    verts = _finite_array(vertices, "mesh vertices", (-1, 3))
    tri, cross = _triangles(verts, np.asarray(faces, np.int64).reshape(-1, 3))
    double_area = np.linalg.norm(cross, axis=1)
    if not len(tri) or not double_area.sum() > 0:
        raise InputError("the mesh has no faces of non-zero area: nothing has an inside")
    samples, face = _area_samples(tri, cross, n_samples, np.random.default_rng(seed))
    unit = cross[face] / double_area[face, None]  # (S, 3): a sampled face has non-zero area
    area_normals = unit * (0.5 * double_area.sum() / n_samples)
    w = point_winding_number(*(torch.as_tensor(a, dtype=torch.float32) for a in (points, samples, area_normals)))
    return (w.abs() > 0.5).numpy()


def rest_fit_points(vertices: np.ndarray, faces: np.ndarray, n: int = 8192, pad: float = 0.1,
                    seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points uniform in the bounding box of a mesh's faces padded by ``pad`` × its longest side, and
    whether each is inside (``mesh_inside``): the truth ``Rigger.rest_iou`` scores against.
    Shapes: -> points (n, 3), inside (n,) bool"""
    verts = _finite_array(vertices, "mesh vertices", (-1, 3))
    used = face_vertices(verts, faces)  # stray vertices aside
    norm = Normalization.of_points(used)
    lo, hi = used.min(0) - pad * norm.extent, used.max(0) + pad * norm.extent
    points = np.random.default_rng(seed).uniform(lo, hi, (n, 3))
    return points, mesh_inside(verts, faces, points, seed=seed)


def bundled_models() -> dict[str, Path]:
    """The trained models that ship with canor_core, by category name."""
    return {p.stem: p for p in sorted(MODELS_DIR.glob("*.safetensors"))}


def resolve_model(name_or_path: str | os.PathLike) -> Path:
    """A bundled model's name ("quadruped") or a checkpoint path -> the checkpoint file."""
    path = Path(name_or_path)
    if path.exists() or path.suffix or len(path.parts) > 1:
        return path  # a path; load_checkpoint reports a missing file by name
    models = bundled_models()
    if str(name_or_path) not in models:
        raise InputError(f"no bundled model named {str(name_or_path)!r}; bundled: "
                         f"{', '.join(models) or 'none'} (or give a checkpoint file's path)")
    return models[str(name_or_path)]


def resolve_device(device: str | torch.device) -> torch.device:
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise InputError("device 'cuda' was requested but no CUDA GPU is available; use 'cpu'")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise InputError("device 'mps' was requested but Metal is not available; use 'cpu'")
    return device


# What a checkpoint may set of keep my mesh's tracker: ``SurfaceTracker``'s numeric options (not
# the mesh, the rig, the model's kernel or a callable gate).
TRACKER_OPTIONS = tuple(name for name in inspect.signature(SurfaceTracker).parameters
                        if name not in ("rest_vertices", "faces", "rest", "c", "gate"))


def tracker_options(options: Any, source: str = "the checkpoint's tracker options") -> dict[str, Any]:
    """A checkpoint's "tracker" metadata, checked: a JSON object of ``TRACKER_OPTIONS`` with
    numbers (or null, for the options that can be off). None: no options of its own.
    ``source`` names them in an error. -> the options in sorted order, as a checkpoint's JSON
    header stores them (so a card written when shipping names them as one written from the file)."""
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise CheckpointError(f"{source} are not a JSON object: {options!r}")
    unknown = sorted(set(options) - set(TRACKER_OPTIONS))
    if unknown:
        raise CheckpointError(f"{source} set unknown options {unknown} (known: {', '.join(TRACKER_OPTIONS)})")
    for key, value in options.items():
        if isinstance(value, bool) or not (value is None or isinstance(value, (int, float))):
            raise CheckpointError(f"{source} set {key} to {value!r}, not a number")
    one = Blobs(x=torch.zeros(1, 1, 3), r=torch.tensor([[[1.0, 0.0, 0.0, 0.0]]]), s=torch.full((1, 1, 1), 0.1),
                o=torch.ones(1, 1), f=torch.zeros(1, 1, 1))
    try:  # the tracker's own checks, on a one-point mesh
        SurfaceTracker(np.zeros((1, 3)), None, one, **options)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{source} are invalid: {exc}") from None
    return dict(sorted(options.items()))


class Rigger:
    """A loaded CANOR model with the operations the add-on and scripts need.

    >>> rigger = Rigger.load("quadruped.safetensors")
    >>> rig = rigger.rig(mesh)                       # mesh: trimesh.Trimesh in object space
    >>> pose = rig.rest_pose(); pose.location[3] += (0, 0, 0.1)
    >>> reposed = rigger.repose(rig, pose)           # trimesh.Trimesh in object space
    """

    def __init__(self, model: CanorModel, metadata: dict | None = None, model_id: str = "unsaved",
                 device: str | torch.device = "cpu", support: float | None = SUPPORT, draws: int = BLOB_DRAWS,
                 turns: float | None = CENTRE_TURNS, field_draws: int = FIELD_DRAWS):
        """``support`` (normalized units): the decoded occupancy is faded out farther than
        this from the source surface carried to the pose by the blobs, outside the posed blobs
        (see ``SUPPORT``); None: the decoder's field as it is. ``draws``: how many draws of
        surface samples a rig's blobs and a read pose average (see ``BLOB_DRAWS``; 1: one draw,
        the paper's inference). ``turns``: a read pose's rotations from the motion of the centres
        within about this reach of each blob (see ``CENTRE_TURNS``); None: the network's.
        ``field_draws``: how many of a rig's draws the decoded field averages (see
        ``FIELD_DRAWS``; at most ``draws`` are made, and a rig of fewer gives what it has)."""
        if support is not None and not support > 0:
            raise ValueError(f"support must be positive or None (the decoder alone); got {support!r}")
        _check_draws("draws", draws)
        _check_draws("field_draws", field_draws)
        if turns is not None and (isinstance(turns, bool) or not isinstance(turns, (int, float)) or not turns > 0):
            raise ValueError(f"turns must be a positive reach (normalized units) or None; got {turns!r}")
        self.draws, self.turns, self.field_draws = draws, turns, field_draws
        self.track_draws = TRACK_DRAWS  # the draws keep my mesh tracks (``tracker``)
        # The tracker options this model was shipped with (its card measured keep my mesh with
        # them; ``training.ship --tracker``): the checkpoint's metadata "tracker".
        self.tracker_options = tracker_options((metadata or {}).get("tracker"))
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.metadata = metadata or {}
        self.model_id = model_id
        self.cfg = model.cfg
        self.support = support

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu",
             support: float | None = SUPPORT, draws: int = BLOB_DRAWS, turns: float | None = CENTRE_TURNS,
             field_draws: int = FIELD_DRAWS) -> Rigger:
        """Load a bundled model by name (``bundled_models()``) or a checkpoint file (CPU by
        default; 'cuda' or 'mps' when asked)."""
        path = resolve_model(path)
        device = resolve_device(device)
        model, metadata = load_checkpoint(path, device)
        digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
        try:
            return cls(model, metadata, model_id=digest, device=device, support=support, draws=draws, turns=turns,
                       field_draws=field_draws)
        except CheckpointError as exc:  # its tracker options (the only checkpoint error the constructor raises)
            raise CheckpointError(f"{path}: {exc}") from None

    @torch.no_grad()
    def rig(self, shape: ShapeInput, seed: int = 0) -> Rig:
        """Encode a mesh or point cloud (object space) into a rig. Same input + seed: same rig."""
        samples = self._samples(shape, seed)  # validates the input
        norm = Normalization.of_shape(*_as_vertices_faces(shape))
        blobs, points, features = self._encode(shape, norm, seed, samples)
        kept = min(self.draws, self.field_draws)  # the draws the field reads are stored
        rig = Rig(blobs.detach().to("cpu"), points[0], norm, self.model_id, seed, tuple(points[1:kept]))
        rig._features, rig._draw_features = features[0], features[1:kept]
        return rig

    @torch.no_grad()
    def pose_of(self, shape: ShapeInput, rig: Rig, seed: int = 0) -> Pose:
        """The pose of another shape of the rig's identity (e.g. a later frame), in object
        space, normalized like the rig so that motion is kept."""
        b = self._encode(shape, rig.normalization, seed)[0].to_numpy()
        rotation = b["r"][0]
        if self.turns is not None:
            rest = rig.blobs.to_numpy()
            turn = centre_turns(rest["x"][0], b["x"][0], self.turns)  # (K, 3, 3), rest -> read
            r0 = quaternion_to_matrix(torch.as_tensor(rest["r"][0], dtype=torch.float64)).numpy()
            rotation = np.roll(Rotation.from_matrix(turn @ r0).as_quat(), 1, axis=-1)  # (x, y, z, w) -> (w, x, y, z)
        return Pose(rig.normalization.to_object(b["x"][0]), rotation)

    def _encode(self, shape: ShapeInput, norm: Normalization, seed: int,
                first: np.ndarray | None = None) -> tuple[Blobs, list[np.ndarray], list[torch.Tensor]]:
        """The mean blobs of ``draws`` draws of surface samples (seeds seed, seed + 1, ...; ``first``:
        the first draw's, if sampled already), with each draw's normalized samples and point
        features. Shapes: -> Blobs (1, K), draws x (n_points, P), draws x (1, n_points, C)"""
        draws = [first if i == 0 and first is not None else self._samples(shape, seed + i)
                 for i in range(self.draws)]
        points = [norm.samples_to_normalized(samples).astype(np.float32) for samples in draws]
        encoded = [self.model.encode(torch.from_numpy(p)[None].to(self.device)) for p in points]
        return Blobs.mean([e["blobs"] for e in encoded]), points, [e["features"] for e in encoded]

    def _samples(self, shape: ShapeInput, seed: int) -> np.ndarray:
        """The surface samples the model reads, object space. Shapes: -> (n_points, P)"""
        return surface_samples(shape, self.cfg.n_points, seed, normals=self.cfg.point_normals)

    def _check_rig(self, rig: Rig) -> None:
        if rig.model_id != self.model_id:
            raise InputError(f"this rig was made by model {rig.model_id}, not by the loaded model "
                             f"{self.model_id}; rig the mesh again with this model")
        if rig.n_blobs != self.cfg.n_blobs:
            raise InputError(f"the rig has {rig.n_blobs} blobs, the model {self.cfg.n_blobs}")
        if rig.points.shape[-1] != self.cfg.point_channels:
            raise InputError(f"the rig's surface samples have {rig.points.shape[-1]} channels, the model reads "
                             f"{self.cfg.point_channels}; rig the mesh again with this model")

    def features(self, rig: Rig) -> torch.Tensor:
        """The rig's point features F (cached; recomputed from its points after a reload)."""
        if rig._features is None or rig._features.device != self.device:
            rig._features = self._point_features(rig.points)
        return rig._features

    def _field_draws(self, rig: Rig, draws: int | None = None) -> list[tuple[np.ndarray, torch.Tensor]]:
        """The samples and point features of each draw the field reads (``draws``, default
        ``field_draws``; features cached)."""
        if draws is not None:
            _check_draws("field draws", draws)
        more = rig.draw_points[:(draws or self.field_draws) - 1]
        cached = rig._draw_features or []
        if len(cached) < len(more) or any(f.device != self.device for f in cached[:len(more)]):
            rig._draw_features = cached = [self._point_features(p) for p in more]
        return [(rig.points, self.features(rig)), *zip(more, cached[:len(more)], strict=True)]

    @torch.no_grad()
    def _point_features(self, points: np.ndarray) -> torch.Tensor:
        samples = torch.from_numpy(np.ascontiguousarray(points, np.float32))[None].to(self.device)
        return self.model.encode(samples)["features"]

    def posed_blobs(self, rig: Rig, pose: Pose | None = None) -> Blobs:
        """The rig's identity with a pose (object space) applied; the rest pose when None."""
        blobs = rig.blobs.to(self.device)
        if pose is None:
            return blobs
        pose.validate()  # a Pose may have been edited since it was made
        if pose.n_blobs != rig.n_blobs:
            raise InputError(f"the pose has {pose.n_blobs} blobs, the rig {rig.n_blobs}")
        n = rig.normalization
        location = np.clip(n.to_normalized(pose.location), -MAX_REACH, MAX_REACH)
        x = torch.as_tensor(location, dtype=torch.float32, device=self.device)[None]
        r = torch.as_tensor(pose.rotation, dtype=torch.float32, device=self.device)[None]
        scale = torch.as_tensor(pose.effective_scale(), dtype=torch.float32, device=self.device)[None]  # (1, K, 3)
        if blobs.s.shape[-1] == 1:
            scale = scale.log().mean(-1, keepdim=True).exp()  # geometric mean, (1, K, 1)
        return Blobs(x=x, r=r, s=blobs.s * scale, o=blobs.o, f=blobs.f)

    def _decode(self, rig: Rig, posed: Blobs, draws: int | None = None) -> dict:
        """The decoded pose: of one draw, or ``{"draws": [...]}``, one decoded pose per draw."""
        decoded = [self._decode_draw(rig, posed, points, features)
                   for points, features in self._field_draws(rig, draws)]
        return decoded[0] if len(decoded) == 1 else {"draws": decoded}

    def _decode_draw(self, rig: Rig, posed: Blobs, samples: np.ndarray, features: torch.Tensor) -> dict:
        points = torch.from_numpy(np.ascontiguousarray(samples, np.float32))[None].to(self.device)
        rest = rig.blobs.to(self.device)
        decoded = self.model.decode(posed, features, source=(points, rest))
        if self.support is not None:
            local = decoded.get("local")
            if local is not None:  # the local path carried them already
                carried = local[0][..., :3]
            else:
                xyz = points[..., :3]
                carried = carry_points(xyz, skinning_weights(xyz, rest, self.cfg.kernel_c), rest, posed)
            decoded["support"] = (carried[0], posed)  # (N, 3), the posed blobs
        return decoded

    @torch.no_grad()
    def decode(self, rig: Rig, pose: Pose | None = None, draws: int | None = None) -> dict:
        """The decoded pose (grid tokens, the carried source points of a model with a local
        path, and those that bound the field's support); reuse it for many occupancy queries
        (``occupancy``, ``field``). ``draws``: how many of the rig's draws the field averages
        (default ``field_draws``; fewer is faster, e.g. for a live preview); with more than one,
        ``{"draws": [...]}`` holds one such dict per draw.

        Shapes: -> {"tokens": (1, G, C), "local": None or ((1, N, P), (1, N, C)),
                    "support": ((N, 3), posed blobs) when ``support`` is set, ...}
        """
        self._check_rig(rig)
        return self._decode(rig, self.posed_blobs(rig, pose), draws)

    def rest_iou(self, rig: Rig, points: np.ndarray, inside: np.ndarray) -> float:
        """How well the decoder reproduces the rigged shape in its own pose: IoU of the decoded
        rest occupancy against the truth ``inside`` at ``points`` (object space; e.g. uniform in
        the shape's padded box, ``mesh_inside``). Shapes: (Q, 3), (Q,) bool -> float"""
        occupied = self.occupancy(rig, points) > 0.5
        union = (occupied | inside).sum()
        return float((occupied & inside).sum() / union) if union else 0.0

    @torch.no_grad()
    def blob_cover(self, rig: Rig, points: np.ndarray, inside: np.ndarray) -> float:
        """How well the rig's blobs tile the shape: the cosine between the summed blob kernels
        and the truth ``inside`` at ``points`` (object space), the voxel-weight regularizer's
        measure (1 − L_vox) taken at these points. High when every part holds a blob of its size
        and no blob lies outside the shape. Shapes: (Q, 3), (Q,) bool -> float in [0, 1]"""
        self._check_rig(rig)
        q = self._queries(rig, points)[None]
        weights = self.model.blob_weight_sum(rig.blobs.to(self.device), q)[0].double().cpu().numpy()
        truth = np.asarray(inside, np.float64)
        norm = np.linalg.norm(weights) * np.linalg.norm(truth)
        return float(weights @ truth / norm) if norm > 0 else 0.0

    @torch.no_grad()
    def occupancy(self, rig: Rig, points: np.ndarray, pose: Pose | None = None,
                  decoded: dict | None = None) -> np.ndarray:
        """Occupancy probabilities at object-space points. Shapes: (Q, 3) -> (Q,)"""
        decoded = self.decode(rig, pose) if decoded is None else decoded
        return torch.sigmoid(self.field(decoded)(self._queries(rig, points))).cpu().numpy()

    def _queries(self, rig: Rig, points: np.ndarray) -> torch.Tensor:
        """Object-space query points, checked, in the rig's normalized space. Shapes: (Q, 3) -> (Q, 3)"""
        normalized = rig.normalization.to_normalized(_finite_array(points, "query points", (-1, 3)))
        return torch.as_tensor(normalized, dtype=torch.float32, device=self.device)

    @torch.no_grad()
    def repose(self, rig: Rig, pose: Pose | None = None, resolution: int = 128,
               method: str = "coarse_to_fine", bound: float | None = None, draws: int | None = None,
               slope: float | None = MESH_SLOPE, edge_steps: int = MESH_EDGE_STEPS,
               fit: bool = MESH_FIT) -> trimesh.Trimesh:
        """The rig's shape in a new pose, as a marching-cubes mesh in object space.

        ``bound`` (normalized units, default the decoder's half-extent) is the half-side of
        the meshed cube. An empty mesh means the decoder saw no surface in that pose.
        ``draws``: as for ``decode``. ``slope``: the logits' slope bound coarse-to-fine meshing
        assumes (see ``MESH_SLOPE``); None: refine where coarse samples disagree only (faster,
        but a part thinner than a coarse cell can be lost). ``edge_steps``: root-finding steps
        that move each vertex along its lattice edge onto the field's level (``MESH_EDGE_STEPS``;
        0: where marching cubes' linear interpolation puts it). ``fit``: ``resolution`` cells
        across the decoded shape's own cube within that one (``MESH_FIT``), not across all of it.
        """
        mesh, _ = extract_mesh(self.field(self.decode(rig, pose, draws)), resolution, bound or self.cfg.half_extent,
                               method, lipschitz=slope, edge_steps=edge_steps, fit=fit)
        mesh.vertices = rig.normalization.to_object(mesh.vertices)
        return mesh

    @torch.no_grad()
    def mesh_bound(self, rig: Rig, pose: Pose | None = None, resolution: int = 128,
                   draws: int | None = None, slope: float | None = MESH_SLOPE) -> float:
        """The half-side (normalized units) of the cube ``repose`` meshes a pose in with ``fit``:
        the smallest about the origin that holds its decoded surface (``meshing.fitted_bound``).
        A sequence meshed in the largest of its frames' (``repose(..., bound=..., fit=False)``)
        keeps one lattice for all of them, so what does not move comes out as the same
        triangles in every frame instead of re-cut by a cube that follows what moves.
        0.0 where the pose decodes no surface (that frame needs no room)."""
        field = self.field(self.decode(rig, pose, draws))
        return fitted_bound(field, resolution, self.cfg.half_extent, slope)[0]

    def tracker(self, rig: Rig, vertices: np.ndarray, faces: np.ndarray | None = None,
                relative_to_rest: bool = True, draws: int | None = None,
                **options: Any) -> Callable[[Pose | None], np.ndarray]:
        """A function re-posing one object-space mesh (the user's own vertices) per pose:
        blob skinning, then tracking onto the decoded surface (``canor_core.deform``).
        ``relative_to_rest``: track only the change of the decoded surface from the rest pose
        (the rest pose gives the mesh back unchanged; see ``SurfaceTracker.set_rest_field``).
        ``draws``: how many of the rig's draws the tracked field averages (default ``track_draws``,
        ``TRACK_DRAWS``).
        ``options`` go to ``SurfaceTracker`` (``iterations=0`` for skinning only), over the
        model's own (``tracker_options``, from its checkpoint).

        Shapes: vertices (V, 3), faces (F, 3); the function maps a pose to (V, 3).
        """
        self._check_rig(rig)
        verts = _finite_array(vertices, "mesh vertices", (-1, 3))
        if faces is not None:
            faces = np.asarray(faces, np.int64).reshape(-1, 3)
            if faces.size and (faces.min() < 0 or faces.max() >= len(verts)):
                raise InputError("mesh faces index vertices that do not exist")
        norm = rig.normalization
        track = SurfaceTracker(norm.to_normalized(verts), faces, rig.blobs, c=self.cfg.kernel_c,
                               **{**self.tracker_options, **options})

        draws = self.track_draws if draws is None else draws
        _check_draws("field draws", draws)

        def decoded(posed: Blobs):
            return self.field(self._decode(rig, posed, draws))

        if track.iterations and relative_to_rest:
            with torch.no_grad():
                track.set_rest_field(decoded(self.posed_blobs(rig, None)))

        @torch.no_grad()
        def repose_vertices(pose: Pose | None) -> np.ndarray:
            posed = self.posed_blobs(rig, pose)
            out = norm.to_object(track(posed, decoded(posed) if track.iterations else None))
            if not np.isfinite(out).all():  # never hand a cache a NaN (the pose was validated)
                raise InputError(f"re-posing gave {int((~np.isfinite(out).all(1)).sum())} non-finite vertices")
            return out

        return repose_vertices

    def field(self, decoded: dict):
        """Occupancy logits of a decoded pose (``decode``) as a function of normalized points (Q, 3):
        with several draws, the logit of their mean probability."""
        if "draws" in decoded:
            return DrawsField([self.field(d) for d in decoded["draws"]])
        tokens, local, support = decoded["tokens"], decoded.get("local"), decoded.get("support")

        def logits(points: torch.Tensor) -> torch.Tensor:
            points = points.to(self.device)
            out = self.model.occupancy(tokens, points[None], local=local)[0]
            if support is not None and self.support is not None:
                out = out - SUPPORT_SLOPE * self._beyond_support(points, *support)
            return out
        return logits

    def _beyond_support(self, points: torch.Tensor, carried: torch.Tensor, posed: Blobs,
                        budget: int = 2 ** 22) -> torch.Tensor:
        """How far each point lies beyond the support (``SUPPORT``), times how far outside
        the posed blobs it is (1 where their summed kernels are 0, 0 from ``SUPPORT_KERNEL``
        on), the kernels in chunks of at most ``budget`` floats. Shapes: (Q, 3), (N, 3) -> (Q,)"""
        beyond = (nearest_distance(points, carried) - self.support).clamp(min=0.0)
        chunk = max(256, budget // max(posed.x.shape[1] * 16, 1))
        kernels = torch.cat([self.model.blob_weight_sum(posed, part[None])[0] for part in points.split(chunk)])
        return beyond * (1.0 - kernels / SUPPORT_KERNEL).clamp(min=0.0)


class DrawsField:
    """The field of several draws: called, the logit of their mean probability (Q, 3) -> (Q,);
    ``each`` gives every draw's own logits, (Q, 3) -> (D, Q) (how far the draws disagree)."""

    def __init__(self, fields: list[Callable[[torch.Tensor], torch.Tensor]]):
        self.fields = fields

    def each(self, points: torch.Tensor) -> torch.Tensor:
        return torch.stack([f(points) for f in self.fields])

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        each = self.each(points)  # (D, Q)
        # logit(mean sigmoid(l)) = log mean sigmoid(l) - log mean sigmoid(-l), stable
        return (torch.nn.functional.logsigmoid(each).logsumexp(0)
                - torch.nn.functional.logsigmoid(-each).logsumexp(0))


def load(path: str | os.PathLike, device: str | torch.device = "cpu", support: float | None = SUPPORT,
         draws: int = BLOB_DRAWS, turns: float | None = CENTRE_TURNS, field_draws: int = FIELD_DRAWS) -> Rigger:
    """Load a bundled model by name, or a checkpoint file, into a ``Rigger`` (see ``Rigger.load``)."""
    return Rigger.load(path, device, support=support, draws=draws, turns=turns, field_draws=field_draws)
