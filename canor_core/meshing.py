"""Occupancy on a lattice, dense or coarse-to-fine, and marching cubes to a trimesh mesh.

Coarse-to-fine: evaluate a coarse lattice, then at each finer level evaluate only the
points of cells whose corners disagree about inside/outside (dilated by one cell); every
other point takes the trilinear interpolation of the level above. Every cell with a sign
change at the final level then has exact corner values, so marching cubes returns the
same mesh as a dense evaluation, for a fraction of the queries, provided the coarse lattice
sees every part: a part thinner than a coarse cell can fall between its samples and is lost,
unless a bound on the field's slope (``lipschitz``) also refines the cells whose corners lie
close enough to the level for the surface to pass between them. The decoder's logits get the
bound ``canor_core.inference.MESH_SLOPE``, measured by ``benchmarks/meshing.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
import trimesh
from skimage.measure import marching_cubes

from .errors import InputError

# Occupancy logits: the surface is the 0.5 probability level, logit 0.
LEVEL = 0.0
MAX_RESOLUTION = 1024

Field = Callable[[torch.Tensor], torch.Tensor]  # points (Q, 3) -> logits (Q,)


@dataclass
class LatticeResult:
    values: np.ndarray  # (R+1, R+1, R+1) logits, 'ij' order
    bound: float  # the lattice spans [-bound, bound]³
    n_queries: int  # occupancy queries made


def _points_of(index: torch.Tensor, res: int, bound: float) -> torch.Tensor:
    """Coordinates of lattice points given by integer indices; the one formula both the dense
    and the coarse-to-fine evaluation use, so that they query bit-identical points.

    Shapes: (Q, 3) -> (Q, 3)
    """
    return index.to(torch.float32) / res * (2.0 * bound) - bound  # i/r is exact across levels


def _evaluate(field: Field, points: torch.Tensor, chunk: int) -> torch.Tensor:
    out = [field(points[i:i + chunk]).float().cpu() for i in range(0, points.shape[0], chunk)]
    return torch.cat(out) if out else torch.zeros(0)


def _check_resolution(res: int) -> None:
    if not isinstance(res, int) or isinstance(res, bool) or not 2 <= res <= MAX_RESOLUTION:
        raise InputError(f"mesh resolution must be an integer in [2, {MAX_RESOLUTION}], got {res!r}")


def dense_lattice(field: Field, res: int, bound: float, chunk: int = 65536) -> LatticeResult:
    """Occupancy logits at every point of a (res+1)³ lattice over [-bound, bound]³."""
    _check_resolution(res)
    axis = torch.arange(res + 1)
    index = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)  # (P, 3)
    pts = _points_of(index, res, bound)
    values = _evaluate(field, pts, chunk).reshape(res + 1, res + 1, res + 1)
    return LatticeResult(values.numpy(), bound, pts.shape[0])


def crossing_cells(values: torch.Tensor) -> torch.Tensor:
    """The cells of a lattice whose corners disagree about inside/outside (the surface passes
    through them). Shapes: logits (r+1, r+1, r+1) -> (r, r, r) bool"""
    inside = (values > LEVEL).float()[None, None]
    any_in = F.max_pool3d(inside, 2, stride=1)
    all_in = -F.max_pool3d(-inside, 2, stride=1)
    return (any_in != all_in)[0, 0]


def surface_cells(values: torch.Tensor, bound: float, lipschitz: float | None = None) -> torch.Tensor:
    """The cells of a lattice over [-bound, bound]³ the surface may pass through: those whose
    corners disagree and, with ``lipschitz`` (a bound on the field's slope), those with a corner
    closer to the level than that slope allows the surface to be across the cell.
    Shapes: logits (r+1, r+1, r+1) -> (r, r, r) bool"""
    cells = crossing_cells(values)
    if lipschitz is not None:
        r = values.shape[0] - 1
        closest = -F.max_pool3d(-(values - LEVEL).abs()[None, None], 2, stride=1)[0, 0]
        cells |= closest < lipschitz * math.sqrt(3) * (2.0 * bound / r)
    return cells


def fitted_bound(field: Field, res: int, bound: float, lipschitz: float | None = None,
                 chunk: int = 65536, dense: bool = False) -> tuple[float, int]:
    """The half-side of the smallest cube about the origin, within [-bound, bound]³, that holds
    every cell the surface may pass through (``surface_cells``) of a lattice half as fine over
    [-bound, bound]³ (coarse-to-fine; ``dense``: every point), with two cells of a ``res``
    lattice to spare at each face. -> (half-side, queries made: for coarse-to-fine about a
    quarter of a ``res`` lattice's, the surface being a 2-D set)

    ``bound`` itself when the half-fine lattice is inside anywhere on its faces (the shape is cut
    by the cube: only the whole cube caps it where it did), and below 16 cells. 0.0 when the
    half-fine lattice is outside everywhere (no shape to hold, as far as it sees: a sequence's
    shared lattice, the largest of its frames', is then not widened by a frame that decoded
    nothing; ``extract_mesh`` meshes the whole cube then, in case a part thinner than its cells
    is there).

    A ``res`` lattice over that cube spends its cells on the shape, not on the empty room the
    decoder's cube keeps for poses: a decoded Stag at rest at 128³ fills a cube of half-side 0.56
    of the 0.75 half-extent, so its cells come out 1.35 times finer. Nothing is lost as long as the
    field keeps to ``lipschitz``; without it, a part that the half-fine lattice's sign changes
    miss lies outside the cube."""
    _check_resolution(res)
    if res < 16:
        return bound, 0
    half = (dense_lattice(field, res // 2, bound, chunk) if dense
            else coarse_to_fine_lattice(field, res // 2, bound, chunk=chunk, lipschitz=lipschitz))
    values = torch.from_numpy(half.values)
    faces = torch.ones_like(values, dtype=torch.bool)
    faces[1:-1, 1:-1, 1:-1] = False
    cells = surface_cells(values, bound, lipschitz).nonzero()  # (N, 3)
    if bool((values[faces] > LEVEL).any()):
        return bound, half.n_queries
    if not cells.shape[0]:
        return 0.0, half.n_queries
    corners = _points_of(torch.stack([cells.min(0).values, cells.max(0).values + 1]), res // 2, bound)  # (2, 3)
    return min(bound, float(corners.abs().max()) * res / (res - 4)), half.n_queries


def _default_coarse(res: int) -> int:
    r = res
    while r % 2 == 0 and r // 2 >= 8 and r > res // 4:
        r //= 2
    return r


def coarse_to_fine_lattice(field: Field, res: int, bound: float, coarse_res: int | None = None,
                           chunk: int = 65536, lipschitz: float | None = None) -> LatticeResult:
    """The same lattice as ``dense_lattice``, refining only cells near the surface.

    ``coarse_res`` must divide ``res`` by a power of two; the default halves ``res`` while
    it stays even, at least 8 and above res / 4 (128 -> 32, 48 -> 12, 33 -> 33: dense).
    ``lipschitz``: a bound on the field's slope (1 for a signed distance). When given, a cell
    is also refined when a corner is closer to the level than the slope allows the surface to
    be, so no thin part is missed between coarse samples; without it (a network's logits),
    only cells whose corners disagree are refined.
    """
    _check_resolution(res)
    r = coarse_res or _default_coarse(res)
    if r > res or res % r or (res // r) & (res // r - 1):
        raise InputError(f"coarse resolution {r} must divide resolution {res} by a power of two")
    dense = dense_lattice(field, r, bound, chunk)
    values = torch.from_numpy(dense.values)  # (r+1)³
    exact = torch.ones_like(values, dtype=torch.bool)
    n_queries = dense.n_queries
    while r < res:
        crossing = surface_cells(values, bound, lipschitz)[None, None].float()  # (1, 1, r, r, r)
        marked = F.max_pool3d(crossing, 3, stride=1, padding=1)  # dilate by one cell
        # Fine points covered by a marked cell (cell i covers fine points 2i .. 2i+2).
        marked_up = F.interpolate(marked, scale_factor=2, mode="nearest")  # (1, 1, 2r, 2r, 2r)
        cover = F.max_pool3d(F.pad(marked_up, (1, 1, 1, 1, 1, 1)), 2, stride=1)[0, 0] > 0  # (2r+1)³
        values = F.interpolate(values[None, None], size=(2 * r + 1,) * 3, mode="trilinear",
                               align_corners=True)[0, 0]
        fine_exact = torch.zeros_like(values, dtype=torch.bool)
        fine_exact[::2, ::2, ::2] = exact
        todo = cover & ~fine_exact
        index = todo.nonzero()  # (Q, 3)
        r *= 2
        if index.shape[0]:
            values[todo] = _evaluate(field, _points_of(index, r, bound), chunk)
            n_queries += index.shape[0]
        exact = fine_exact | todo
    return LatticeResult(values.numpy(), bound, n_queries)


def lattice_to_mesh(lattice: LatticeResult, field: Field | None = None, edge_steps: int = 0,
                    chunk: int = 65536) -> trimesh.Trimesh:
    """Marching cubes of the 0.5 occupancy level; an empty mesh when there is no surface.

    Marching cubes puts each vertex on its lattice edge where the line between the edge's two
    corner values crosses the level. ``field`` and ``edge_steps``: then move it to where the
    field itself crosses, by that many regula falsi steps along the edge (``refine_on_edges``).
    """
    values = lattice.values
    if not (values.max() > LEVEL and values.min() < LEVEL):
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)
    res = values.shape[0] - 1
    step = 2.0 * lattice.bound / res
    # A shape that reaches the lattice's faces would come out open there (marching cubes
    # only closes a surface between samples): one layer of far-outside samples around the
    # lattice caps it, the cap lying a negligible fraction of a cell outside, clipped back.
    outside = float(min(values.min(), LEVEL)) - 1e6
    padded = np.pad(values, 1, constant_values=outside)
    verts, faces, _, _ = marching_cubes(padded, level=LEVEL, gradient_direction="ascent")
    # 'ascent' keeps faces counter-clockwise seen from outside for inside-positive fields.
    verts = verts.astype(np.float64) - 1.0  # lattice index coordinates
    if field is not None and edge_steps > 0:
        verts = refine_on_edges(field, values, verts, lattice.bound, edge_steps, chunk)
    verts = np.clip(verts * step - lattice.bound, -lattice.bound, lattice.bound)
    return trimesh.Trimesh(verts, faces, process=False)


def refine_on_edges(field: Field, values: np.ndarray, verts: np.ndarray, bound: float, steps: int,
                    chunk: int = 65536) -> np.ndarray:
    """Marching-cubes vertices moved along their lattice edges to the field's own level crossing.

    Most vertices of ``marching_cubes`` lie on the edge between two lattice points whose values
    straddle the level, at the crossing of the straight line between the two values. A network's
    logits are not linear across a cell, so that point is off the surface by up to a fraction of
    a cell. Each step evaluates the field once per such vertex and keeps the bracket (Illinois
    regula falsi), so a vertex never leaves its edge and the mesh's connectivity and orientation
    are those of marching cubes. The others stay where marching cubes put them: a vertex on a
    lattice point, one inside a cell (Lewiner's marching cubes adds one to resolve an ambiguous
    cell), and one on an edge leaving the lattice (the cap ``lattice_to_mesh`` adds).

    Shapes: values (R+1, R+1, R+1), verts (V, 3) in lattice index coordinates -> (V, 3) float64
    """
    verts = np.asarray(verts, np.float64)
    res = values.shape[0] - 1
    frac = np.abs(verts - np.round(verts))
    axis = frac.argmax(1)
    rows = np.arange(len(verts))
    lo = np.round(verts).astype(np.int64)
    lo[rows, axis] = np.floor(verts[rows, axis]).astype(np.int64)
    hi = lo.copy()
    hi[rows, axis] += 1
    on_edge = (frac > 0).sum(1) == 1  # two whole coordinates: on a lattice edge, not inside a cell
    movable = on_edge & (lo.min(1) >= 0) & (hi.max(1) <= res)
    sel = np.nonzero(movable)[0]
    lo, hi, axis = lo[sel], hi[sel], axis[sel]
    # Brackets [t0, t1] along each edge with the field's values there (float64: the steps divide).
    f0 = values[lo[:, 0], lo[:, 1], lo[:, 2]].astype(np.float64) - LEVEL
    f1 = values[hi[:, 0], hi[:, 1], hi[:, 2]].astype(np.float64) - LEVEL
    straddle = (f0 > 0) != (f1 > 0)
    sel, lo, axis, f0, f1 = sel[straddle], lo[straddle], axis[straddle], f0[straddle], f1[straddle]
    if not len(sel):
        return verts
    i = np.arange(len(sel))
    t0, t1 = np.zeros(len(sel)), np.ones(len(sel))
    t = verts[sel, axis] - lo[i, axis]
    kept = np.zeros(len(sel), np.int8)  # which end the last step kept: +1 the low end, -1 the high end
    scale = 2.0 * bound / res
    for _ in range(steps):
        points = lo.astype(np.float64)
        points[i, axis] += t
        with torch.no_grad():
            ft = _evaluate(field, torch.from_numpy((points * scale - bound).astype(np.float32)), chunk)
        ft = ft.double().numpy() - LEVEL
        low_side = (ft > 0) == (f0 > 0)  # the crossing lies between t and t1
        # Illinois: halve the value of an end kept twice in a row, so the bracket shrinks at both ends.
        f1 = np.where(low_side & (kept == -1), 0.5 * f1, f1)
        f0 = np.where(~low_side & (kept == 1), 0.5 * f0, f0)
        t0, f0 = np.where(low_side, t, t0), np.where(low_side, ft, f0)
        t1, f1 = np.where(low_side, t1, t), np.where(low_side, f1, ft)
        kept = np.where(low_side, -1, 1).astype(np.int8)
        # The ends straddle the level (one above it, one at or below), so f0 - f1 is never 0.
        t = np.clip(t0 + f0 / (f0 - f1) * (t1 - t0), t0, t1)
    out = verts.copy()
    out[sel, axis] = lo[i, axis] + t
    return out


def extract_mesh(field: Field, res: int = 128, bound: float = 1.0, method: str = "coarse_to_fine",
                 chunk: int = 65536, lipschitz: float | None = None,
                 edge_steps: int = 0, fit: bool = False) -> tuple[trimesh.Trimesh, int]:
    """Mesh of a field's 0.5 level over [-bound, bound]³; returns (mesh, queries made).
    ``lipschitz``: as for ``coarse_to_fine_lattice`` (the dense method only uses it for ``fit``).
    ``edge_steps``: as for ``lattice_to_mesh`` (each step queries the field once per vertex).
    ``fit``: mesh the smallest cube about the origin that holds the surface (``fitted_bound``,
    found by the same method), ``res`` cells across it, instead of the whole of [-bound, bound]³."""
    if method not in ("coarse_to_fine", "dense"):
        raise InputError(f"meshing method must be 'coarse_to_fine' or 'dense', got {method!r}")
    fit_queries = 0
    if fit:
        fitted, fit_queries = fitted_bound(field, res, bound, lipschitz, chunk, dense=method == "dense")
        bound = fitted or bound  # nothing found at half resolution: mesh the whole cube
    if method == "coarse_to_fine":
        lattice = coarse_to_fine_lattice(field, res, bound, chunk=chunk, lipschitz=lipschitz)
    else:
        lattice = dense_lattice(field, res, bound, chunk)
    queried = [fit_queries + lattice.n_queries]

    def counted(points: torch.Tensor) -> torch.Tensor:
        queried[0] += points.shape[0]
        return field(points)
    return lattice_to_mesh(lattice, counted, edge_steps, chunk), queried[0]
