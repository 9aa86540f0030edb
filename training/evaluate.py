"""Evaluate a checkpoint with the paper's protocol (section 4.2) and DESIGN.md's metrics.

    python -m training.evaluate runs/quadruped-tiny/checkpoint.safetensors --out runs/quadruped-tiny/eval

Per test sequence, frame 0 is the source and every later frame a target; the source is
re-posed with the pose blobs regressed from the target (identity from the source). Shapes
are compared in the sequence's normalized space. Next to CANOR, on the same frames:

* **source unchanged**: the source shape itself (how much motion there is to recover);
* **blob skinning**: the source mesh's vertices moved by the blobs' rigid motions blended
  with their normalized kernel weights (no decoder).
* **keep my mesh**: what the add-on bakes by default, the source mesh re-posed vertex by vertex
  by the tracker (blob skinning, then pulled onto the decoded surface); with it the number of
  faces it turned over (normal more than 90° from skinning's), as a fraction of all faces.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh

from canor_core import Rigger
from canor_core.deform import blob_skinning
from canor_core.inference import MESH_EDGE_STEPS, MESH_FIT, MESH_SLOPE, surface_samples

from .data import SampleSpec, sdf_frame_mesh
from .geometry import nearest_parts, winding_inside
from .metrics import BOX_PAD, CHAMFER_POINTS, IOU_POINTS, chamfer, union_box, union_box_points, volumetric_iou
from .procedural import CATEGORIES, longest_test_sequences, spare_identities, split_identities

METHODS = ("canor", "source_unchanged", "blob_skinning", "keep_my_mesh")
SPLITS = ("test", "val", "train", "spare")  # what run_test_sequences builds
METHOD_NAMES = {"canor": "CANOR", "source_unchanged": "source unchanged", "blob_skinning": "blob skinning",
                "keep_my_mesh": "keep my mesh"}
METRICS = ("iou", "cd_l1", "cd_l2")
# Where each target's IoU points are drawn (normalized space; the same for every method).
IOU_BOX = (f"per target, uniform in the union of the bounding boxes of the target, the source, the skinned "
           f"mesh and the decoded shape (occupancy > 0.5 on a 24^3 lattice), padded by {BOX_PAD}")


@dataclass
class FrameParts:
    """Ground-truth parts of a procedural frame (``Category.frame_parts``), object space."""
    names: list[str]
    segments: np.ndarray  # (P, 2, 3)
    frames: np.ndarray  # (P, 4, 4) rigid part frames


@dataclass
class SkinParts:
    """Ground-truth parts of a skinned frame: each vertex's dominant bone, from the file's
    skin (``MeshSequence.labels``). Measurement only."""
    names: list[str]
    labels: np.ndarray  # (V,) index into names; -1: no bone weighs the vertex


@dataclass
class EvalFrame:
    mesh: trimesh.Trimesh  # object space
    inside: Callable[[np.ndarray], np.ndarray]  # object-space points -> bool
    parts: FrameParts | None = None  # procedural frames
    skin: SkinParts | None = None  # skinned real frames

    @property
    def part_names(self) -> list[str] | None:
        return self.parts.names if self.parts is not None else self.skin.names if self.skin is not None else None

    def part_of(self, points: np.ndarray) -> np.ndarray:
        """The ground-truth part each object-space point (K, 3) sits on -> (K,) indices into
        ``part_names``: the nearest part segment (procedural), or the dominant bone of the
        nearest weighted vertex (skinned)."""
        if self.parts is not None:
            return nearest_parts(points, self.parts.segments)
        if self.skin is None:
            raise ValueError("this frame has no ground-truth parts")
        weighted = np.flatnonzero(self.skin.labels >= 0)
        verts = np.asarray(self.mesh.vertices)[weighted]
        nearest = np.linalg.norm(verts[None] - np.asarray(points)[:, None], axis=-1).argmin(1)
        return self.skin.labels[weighted[nearest]]

    def parts_held(self, points: np.ndarray) -> list[str]:
        """The parts that hold one of ``points`` (blob centres), in ``part_names`` order."""
        held = set(self.part_of(points).tolist())
        return [name for i, name in enumerate(self.part_names) if i in held]


def part_shares(held: list[list[str]], names: list[list[str]]) -> dict[str, float]:
    """For each part name, the share of items (identities, sequences) whose parts hold a blob
    there, over the items that have that part (skins of one category may differ by a bone).
    ``held``: per item the parts holding a blob; ``names``: per item all its parts."""
    order = list(dict.fromkeys(n for item in names for n in item))
    return {n: float(np.mean([n in h for h, have in zip(held, names, strict=True) if n in have])) for n in order}


@dataclass
class EvalSequence:
    name: str
    frames: list[EvalFrame]


def procedural_test_sequences(category: str, n_identities: int, sequences_per_identity: int | None = None,
                              max_frames: int | None = None, mesh_res: int = 128,
                              limit: int | None = None, split: str = "test") -> list[EvalSequence]:
    """The test split of a procedural category: the five longest sequences of the held-out
    test identities (``procedural.longest_test_sequences``); only the first ``limit`` are built.
    ``split`` "val": the same of the validation identities; "spare": every sequence of identities
    past the run's (``procedural.spare_identities``), which no split of the run holds."""
    cat = CATEGORIES[category]
    out = []
    if split == "spare":
        n_seq = sequences_per_identity or cat.n_sequences
        pairs = [(i, s) for i in spare_identities(n_identities) for s in range(n_seq)]
    else:
        pairs = longest_test_sequences(category, split_identities(n_identities)[split], sequences_per_identity)
    for identity, seq in pairs[:limit]:
        n = cat.sequence_spec(identity, seq).n_frames
        n = min(n, max_frames) if max_frames else n
        frames = [procedural_frame(category, identity, seq, t, mesh_res) for t in range(n)]
        out.append(EvalSequence(f"{category}/id{identity:03d}/seq{seq}", frames))
    return out


def procedural_frame(category: str, identity: int, sequence: int, t: int, mesh_res: int = 128) -> EvalFrame:
    """One procedural frame: its marching-cubes mesh, exact inside test and parts."""
    cat = CATEGORIES[category]
    sdf = cat.frame_sdf(identity, sequence, t)
    inside = lambda p: (sdf(torch.from_numpy(np.asarray(p, np.float64))) < 0).numpy()  # noqa: E731
    return EvalFrame(sdf_frame_mesh(sdf, SampleSpec(mesh_res=mesh_res)), inside,
                     FrameParts(*cat.frame_parts(identity, sequence, t)))


def procedural_identity_frames(category: str, n_identities: int, mesh_res: int = 96) -> list[EvalFrame]:
    """The first frame of every identity's first sequence (all splits): one pose, many
    identities, for checking that a blob sits on the same part of each."""
    return [procedural_frame(category, i, 0, 0, mesh_res) for i in range(n_identities)]


def mesh_test_sequences(data_dir: str, test_identities, frame_step: int = 1, max_frames: int | None = None,
                        log=print, test_clips: int | None = None, seen_test: bool = True,
                        split: str = "test", val_clips: str = "longest") -> list[EvalSequence]:
    """The test split of a real category folder (see ``training.data.split_mesh_sequences``,
    which ``val_clips`` is passed to): the meshes only, no training pools; with ``seen_test``
    off only the held-out identities' files are read. ``split`` "val" or "train": those clips
    instead (every file is read); "spare": the held-out identities' clips that the test split
    leaves out (``test_clips``), which nothing trains or tests on (their files only)."""
    from .data import split_mesh_sequences
    from .mesh_io import iter_category
    held_out_only = split == "spare" or (split == "test" and not seen_test)
    meshes = list(iter_category(data_dir, frame_step, max_frames, log=log,
                                identities=set(test_identities) if held_out_only else None))
    splits = split_mesh_sequences(meshes, test_identities, test_clips, seen_test, need_train=False,
                                  val_clips=val_clips)
    out = []
    for seq in splits[split]:
        skin = SkinParts(list(seq.label_names), seq.labels) if seq.labels is not None else None
        frames = [seq.frame(t) for t in range(seq.n_frames)]
        out.append(EvalSequence(seq.name, [EvalFrame(m, lambda p, m=m: winding_inside(m, p), skin=skin)
                                           for m in frames]))
    return out


def card_test_clips(model: str, rigger: Rigger, max_targets: int | None = None, limit: int | None = None,
                    clips: Sequence[str] | None = None, split: str = "test") -> tuple[list[EvalSequence], int]:
    """The test clips a model's card reports (its first ``limit``; those whose name contains one
    of ``clips``) and the targets a clip: ``max_targets``, else the bundled card's, else 6. For
    the benchmarks that compare variants on a card's split; ``split`` "val", "spare" or "train": the
    run's validation clips, its held-out identities' other clips or its training clips instead
    (``run_test_sequences``), to choose a variant by before the test split confirms it. -> (sequences, max_targets)"""
    from canor_core.inference import MODELS_DIR

    if max_targets is None:
        card = MODELS_DIR / f"{model}.json"
        max_targets = json.loads(card.read_text())["max_targets"] if card.exists() else 6
    sequences = run_test_sequences(rigger.metadata["train_config"], log=lambda *_: None, limit=limit, split=split)
    if clips:
        sequences = [s for s in sequences if any(c in s.name for c in clips)]
    return sequences, max_targets


def run_test_sequences(train_config: dict, log=print, limit: int | None = None,
                       split: str = "test") -> list[EvalSequence]:
    """The held-out test split of a training run, from its ``TrainConfig`` as a dict (what a
    checkpoint's metadata records under "train_config"); its first ``limit`` sequences.
    ``split`` "val": its validation sequences, built the same way (to choose by, unlike test);
    "train": its training sequences (real data only), for what is fitted after the model;
    "spare": unseen identities that the test split does not score, to choose an inference
    setting by: of real data, the held-out identities' clips beyond ``test_clips``; of a
    procedural category, every sequence of identities past the run's."""
    if split not in SPLITS:
        raise ValueError(f"split must be {', '.join(map(repr, SPLITS[:-1]))} or {SPLITS[-1]!r}; got {split!r}")
    tc = train_config
    if split == "train" and not tc.get("data_dir"):
        raise ValueError(f"the {split} split is read from real data (a data_dir)")
    if tc.get("data_dir"):
        return mesh_test_sequences(tc["data_dir"], tc.get("test_identities", []), tc.get("frame_step", 1),
                                   tc.get("max_frames"), log=log, test_clips=tc.get("test_clips"),
                                   seen_test=tc.get("test_seen_clips", True), split=split,
                                   val_clips=tc.get("val_clips", "longest"))[:limit]
    return procedural_test_sequences(tc["category"], tc["n_identities"], tc.get("sequences_per_identity"),
                                     tc.get("max_frames"), limit=limit, split=split)


def _scores(pred_inside: np.ndarray, pred_surface: np.ndarray, true_inside: np.ndarray,
            true_surface: np.ndarray) -> dict[str, float]:
    return {"iou": volumetric_iou(pred_inside, true_inside), **chamfer(pred_surface, true_surface)}


def target_frames(n_frames: int, max_targets: int | None = None) -> list[int]:
    """The target frames of a sequence of ``n_frames`` (frame 0 is the source): every later
    frame, or ``max_targets`` of them evenly spaced, the last included."""
    targets = list(range(1, n_frames))
    if max_targets and len(targets) > max_targets:
        targets = sorted(set(np.linspace(1, n_frames - 1, max_targets).round().astype(int).tolist()))
    return targets


def evaluate_sequence(rigger: Rigger, seq: EvalSequence, max_targets: int | None = None, resolution: int = 128,
                      seed: int = 0, methods: Sequence[str] = METHODS,
                      tracker_options: dict | None = None, meshing: dict | None = None,
                      metric_seed: int | None = None) -> dict[str, dict[str, float]]:
    """Mean metrics over the targets of one sequence, per method (those of ``methods``).
    ``tracker_options``: ``SurfaceTracker`` options for keep my mesh (default: the add-on's).
    ``meshing``: how the decoded re-pose is meshed (``mesh_options``: ``Rigger.repose``'s ``slope``
    and ``edge_steps``; default the add-on's). ``metric_seed``: the seed of the metric's own draws
    (IoU points, surface samples) instead of ``seed``, the rig and the poses unchanged: how far a
    difference between two methods is the metric's sampling."""
    methods = tuple(methods)
    m_seed = seed if metric_seed is None else metric_seed
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise ValueError(f"unknown methods {unknown} (known: {', '.join(METHODS)})")
    source = seq.frames[0]
    rig = rigger.rig(source.mesh, seed=seed)
    norm = rig.normalization
    rest_verts = norm.to_normalized(source.mesh.vertices)
    if "source_unchanged" in methods:
        src_surface = norm.to_normalized(surface_samples(source.mesh, CHAMFER_POINTS, m_seed + 1))
    if "keep_my_mesh" in methods:
        track = rigger.tracker(rig, source.mesh.vertices, source.mesh.faces, **(tracker_options or {}))
    targets = target_frames(len(seq.frames), max_targets)
    per_method: dict[str, list[dict[str, float]]] = {m: [] for m in METHODS if m in methods}
    for t in targets:
        target = seq.frames[t]
        true_surface = norm.to_normalized(surface_samples(target.mesh, CHAMFER_POINTS, m_seed + 2 + t))
        pose = rigger.pose_of(target.mesh, rig, seed=seed)
        posed = rigger.posed_blobs(rig, pose).to("cpu")
        skinned = trimesh.Trimesh(blob_skinning(rest_verts, rig.blobs, posed), source.mesh.faces, process=False)
        decoded = rigger.decode(rig, pose)
        probe, box = target_iou_points(rigger, rig, pose, decoded, norm.to_normalized(target.mesh.vertices),
                                       rest_verts, skinned.vertices, seed=(m_seed, t))
        probe_obj = norm.to_object(probe)
        true_inside = target.inside(probe_obj)
        if "canor" in methods:
            pred_inside = rigger.occupancy(rig, probe_obj, decoded=decoded) > 0.5
            mesh = rigger.repose(rig, pose, resolution=resolution, **mesh_options(meshing))
            pred_surface = (norm.to_normalized(surface_samples(mesh, CHAMFER_POINTS, m_seed + 3)) if len(mesh.faces)
                            else np.zeros((0, 3)))
            per_method["canor"].append(_scores(pred_inside, pred_surface, true_inside, true_surface))
        if "source_unchanged" in methods:
            per_method["source_unchanged"].append(_scores(source.inside(probe_obj), src_surface,
                                                          true_inside, true_surface))
        # The bake is scored on the draw of surface samples skinning is scored on (one seed: the same
        # faces and barycentric points of one mesh), so a bake that moved nothing scores what skinning
        # does, and the two columns differ by what the bake moved, not by two draws' sampling noise.
        bake_seed = m_seed + 4
        if "blob_skinning" in methods:
            skinned_surface = surface_samples(skinned, CHAMFER_POINTS, bake_seed)
            per_method["blob_skinning"].append(_scores(winding_inside(skinned, probe), skinned_surface, true_inside,
                                                       true_surface))
        if "keep_my_mesh" in methods:
            kept = trimesh.Trimesh(norm.to_normalized(track(pose)), source.mesh.faces, process=False)
            beyond = max(float((box[0] - kept.vertices).max()), float((kept.vertices - box[1]).max()))
            if beyond > 0:  # the box would not hold it: its IoU would be estimated on part of it
                raise ValueError(f"keep my mesh left {seq.name}'s IoU box by {beyond:.3f} at frame {t}: these "
                                 f"tracker options {tracker_options} move the mesh farther from skinning than "
                                 f"the box's pad ({BOX_PAD})")
            per_method["keep_my_mesh"].append(_scores(winding_inside(kept, probe),
                                                      surface_samples(kept, CHAMFER_POINTS, bake_seed),
                                                      true_inside, true_surface)
                                              | {"folds": _fold_fraction(kept, skinned)})
    keys = {m: (rows[0] if rows else dict.fromkeys(METRICS)) for m, rows in per_method.items()}
    return {m: {k: float(np.mean([r[k] for r in rows])) if rows else float("nan") for k in keys[m]}
            | {"targets": len(rows)} for m, rows in per_method.items()}


def target_iou_points(rigger: Rigger, rig, pose, decoded: dict, target: np.ndarray, rest: np.ndarray,
                      skinned: np.ndarray, seed: int | Sequence[int]) -> tuple[np.ndarray, tuple]:
    """A target's IoU points, the same whichever methods are measured: uniform in the union of
    the boxes of the target, the source, the skinned mesh (keep my mesh moves it by two clamped
    steps of 0.02 at most, less than the pad) and where the decoder puts occupancy, padded by
    ``BOX_PAD`` (DESIGN.md). Vertices in normalized space. -> points (IOU_POINTS, 3), (lo, hi)"""
    sets = (target, rest, skinned, decoded_points(rigger, rig, pose, decoded))
    return union_box_points(*sets, n=IOU_POINTS, seed=seed), union_box(*sets)


def decoded_points(rigger: Rigger, rig, pose, decoded: dict | None = None, res: int = 24) -> np.ndarray:
    """Where the decoded shape is: the points of a ``res``³ lattice over the decoder's cube with
    occupancy above 0.5 (normalized space), so that an IoU box also holds what the decoder adds
    (floaters, filled gaps). ``decoded``: the pose's ``Rigger.decode``, if at hand. Shapes: -> (M, 3)"""
    h = rigger.cfg.half_extent
    axis = np.linspace(-h, h, res)
    lattice = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    return lattice[rigger.occupancy(rig, rig.normalization.to_object(lattice), pose, decoded) > 0.5]


def _fold_fraction(mesh: trimesh.Trimesh, reference: trimesh.Trimesh) -> float:
    """Faces whose normal turns more than 90° from the same face of ``reference``, as a fraction."""
    def normals(m):
        t = np.asarray(m.vertices)[np.asarray(m.faces)]
        return np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    return float(((normals(mesh) * normals(reference)).sum(1) < 0).mean()) if len(mesh.faces) else 0.0


def mesh_options(meshing: dict | None = None) -> dict:
    """``Rigger.repose``'s meshing options: the add-on's (``MESH_SLOPE``, ``MESH_EDGE_STEPS``,
    ``MESH_FIT``), with those of ``meshing`` instead where given."""
    return {"slope": MESH_SLOPE, "edge_steps": MESH_EDGE_STEPS, "fit": MESH_FIT} | (meshing or {})


def evaluate(rigger: Rigger, sequences: list[EvalSequence], max_targets: int | None = None, resolution: int = 128,
             log=print, methods: Sequence[str] = METHODS, meshing: dict | None = None) -> dict:
    """Per-sequence and mean metrics for every method (of ``methods``), as a JSON-ready dict.
    ``meshing``: as for ``evaluate_sequence``."""
    rows = {}
    for i, seq in enumerate(sequences, 1):
        t0 = time.perf_counter()
        rows[seq.name] = evaluate_sequence(rigger, seq, max_targets, resolution, methods=methods, meshing=meshing)
        scores = ", ".join(f"{METHOD_NAMES[m]} {r['iou']:.4f}" for m, r in rows[seq.name].items())
        log(f"[eval] {i}/{len(sequences)} {seq.name}: IoU {scores} ({time.perf_counter() - t0:.0f} s)")
    return {"sequences": rows, "mean": mean_rows(rows), "protocol": protocol(rigger, max_targets, resolution, meshing)}


def protocol(rigger: Rigger, max_targets: int | None, resolution: int, meshing: dict | None = None) -> dict:
    """How ``evaluate`` measures: the split's frames, the metrics' samples and the inference
    settings the decoded re-pose depends on (a card measured under another is not reused).
    ``meshing``: as for ``evaluate_sequence``."""
    fields = min(rigger.field_draws, rigger.draws)
    meshing = mesh_options(meshing)
    targets = f"later frames (at most {max_targets})" if max_targets else "all later frames"
    return {"source": "frame 0", "targets": targets,
            "iou_points": IOU_POINTS, "iou_box": IOU_BOX, "chamfer_points": CHAMFER_POINTS,
            "mesh_resolution": resolution, "mesh_slope": meshing["slope"],
            "mesh_edge_steps": meshing["edge_steps"], "mesh_fit": meshing["fit"], "support": rigger.support,
            "blob_draws": rigger.draws,
            **({"centre_turns": rigger.turns} if rigger.turns is not None else {}),
            **({"field_draws": fields} if fields > 1 else {})}


def mean_rows(rows: dict[str, dict]) -> dict[str, dict[str, float]]:
    """The mean over sequences of each metric of every method all sequences have."""
    if not rows:
        return {}
    methods = [m for m in METHODS if all(m in r for r in rows.values())]
    return {m: {k: float(np.mean([r[m][k] for r in rows.values()])) for k in next(iter(rows.values()))[m]
                if k != "targets"} for m in methods}


def keep_below_skinning(clips: dict) -> list[tuple[str, float, float]]:
    """(clip, IoU below blob skinning, CD-L1 above it) of the clips where keep my mesh loses to
    blob skinning on either metric (issue 11: it should lose on none)."""
    worse = []
    for name, row in clips.items():
        keep, skin = row["keep_my_mesh"], row["blob_skinning"]
        d_iou, d_cd = skin["iou"] - keep["iou"], keep["cd_l1"] - skin["cd_l1"]
        if d_iou > 0 or d_cd > 0:
            worse.append((name, d_iou, d_cd))
    return worse


def keep_beats_baselines(clips: dict) -> list[str]:
    """The clips on which keep my mesh beats both baselines (source unchanged and blob skinning):
    a higher IoU and a lower CD-L1 than each."""
    return [name for name, row in clips.items()
            if all(row["keep_my_mesh"]["iou"] > row[b]["iou"] and row["keep_my_mesh"]["cd_l1"] < row[b]["cd_l1"]
                   for b in ("source_unchanged", "blob_skinning"))]


def keep_paragraph(result: dict) -> str:
    """The card's clip-by-clip account of keep my mesh (the add-on's bake) against the baselines;
    empty for an evaluation without them."""
    clips = result["sequences"]
    if not clips or any(m not in r for r in clips.values() for m in ("keep_my_mesh", "source_unchanged",
                                                                      "blob_skinning")):
        return ""
    beats, worse = keep_beats_baselines(clips), keep_below_skinning(clips)
    gaps = ", ".join(f"{name} (IoU {0.0 - d_iou:+.1e}, CD-L1 {d_cd + 0.0:+.1e})"
                     for name, d_iou, d_cd in sorted(worse, key=lambda w: (-w[1], -w[2])))
    return (f"Keep my mesh, clip by clip: above both baselines (a higher IoU and a lower CD-L1 than source "
            f"unchanged and than blob skinning) on {len(beats)} of {len(clips)} clips ({len(beats) / len(clips):.0%}); "
            f"below blob skinning on IoU or above it on CD-L1 on {len(worse)}"
            + (f" (keep my mesh minus blob skinning): {gaps}." if worse else "."))


def markdown_table(result: dict) -> str:
    """Rows: each sequence, then the mean; columns: each method's IoU / CD-L1 / CD-L2."""
    methods = [m for m in METHODS if m in result["mean"]]  # cards of older runs lack keep my mesh
    folds = "folds" in result["mean"].get("keep_my_mesh", {})
    head = ("| sequence | " + " | ".join(f"{METHOD_NAMES[m]} IoU ↑ | CD-L1 ↓ | CD-L2 ↓" for m in methods)
            + (" | folds ↓" if folds else "") + " |")
    lines = [head, "|" + "---|" * (1 + 3 * len(methods) + folds)]
    for name, row in [*result["sequences"].items(), ("**mean**", result["mean"])]:
        cells = [f"{row[m]['iou']:.3f} | {row[m]['cd_l1']:.4f} | {row[m]['cd_l2']:.4f}" for m in methods]
        if folds:
            cells.append(f"{row['keep_my_mesh']['folds']:.4f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint")
    parser.add_argument("--out", help="folder for eval.json and eval.md (default: beside the checkpoint)")
    parser.add_argument("--max-targets", type=int, default=None, help="evenly spaced targets per sequence")
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    rigger = Rigger.load(args.checkpoint, args.device)
    tc = rigger.metadata.get("train_config")
    if not tc:
        print(f"error: {args.checkpoint} records no training config, so its test split is unknown", file=sys.stderr)
        return 2
    sequences = run_test_sequences(tc)
    result = evaluate(rigger, sequences, args.max_targets, args.resolution)
    result["checkpoint"] = {"path": args.checkpoint, "model_id": rigger.model_id, "step": rigger.metadata.get("step")}
    out = Path(args.out) if args.out else Path(args.checkpoint).parent
    out.mkdir(parents=True, exist_ok=True)
    (out / "eval.json").write_text(json.dumps(result, indent=1))
    (out / "eval.md").write_text(markdown_table(result))
    print(markdown_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
