"""Learning gauges that can tell a fix from noise: rest reconstruction and re-pose IoU.

    python -m training.gauges runs/abl/base/checkpoint.safetensors --held-out 45 46 47 48 49 --seen 0 1 2

For each procedural identity, its longest sequence: frame 0 is the source.

* **rest**: the source decoded in its own pose (source = target). Every re-pose is capped by
  it; on identities the model trained on it is the overfit check.
* **re-pose**: the source re-posed with the pose regressed from each target (the paper's
  protocol), next to the source left unchanged and blob skinning on the same points.

The decoded occupancy is read directly (no meshing), and each IoU is estimated at points
uniform in the union of the shapes' bounding boxes (truth, source, skinned mesh, and where the
decoder puts occupancy on a 24³ lattice of its cube) padded by 0.05 normalized units
(DESIGN.md): the same expectation as in any box that holds them all, far lower variance
than the cube.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import trimesh

from canor_core import Rigger
from canor_core.deform import blob_skinning
from canor_core.inference import Normalization

from .evaluate import EvalSequence, decoded_points, part_shares, procedural_frame
from .geometry import winding_inside
from .metrics import BOX_PAD, union_box_points, volumetric_iou
from .procedural import CATEGORIES

GAUGE_POINTS = 100_000


def _predicted_points(rigger: Rigger, rig, pose) -> np.ndarray:
    """``decoded_points`` in object space."""
    return rig.normalization.to_object(decoded_points(rigger, rig, pose))


def rest_points(rigger: Rigger, rig, vertices: np.ndarray, norm: Normalization, n: int = GAUGE_POINTS,
                seed: int = 0) -> np.ndarray:
    """The points the rest reconstruction is measured at (object space): uniform in the union
    of the shape's box and the decoded rest shape's, padded by ``BOX_PAD``. Shapes: -> (n, 3)"""
    return union_box_points(vertices, _predicted_points(rigger, rig, None), n=n, seed=seed, pad=BOX_PAD * norm.extent)


def gauge_sequences(category: str, identities: list[int], max_frames: int | None = 16,
                    mesh_res: int = 96) -> list[EvalSequence]:
    """The longest sequence of each identity (at most ``max_frames`` frames)."""
    cat = CATEGORIES[category]
    out = []
    for i in identities:
        seq = max(range(cat.n_sequences), key=lambda s: (cat.sequence_spec(i, s).n_frames, -s))
        n = cat.sequence_spec(i, seq).n_frames
        n = min(n, max_frames) if max_frames else n
        frames = [procedural_frame(category, i, seq, t, mesh_res) for t in range(n)]
        out.append(EvalSequence(f"{category}/id{i:03d}/seq{seq}", frames))
    return out


def gauge_sequence(rigger: Rigger, seq: EvalSequence, n_targets: int = 4, n_points: int = GAUGE_POINTS,
                   seed: int = 0) -> dict[str, float]:
    """Rest IoU, and mean re-pose / unchanged / blob-skinning IoU over evenly spaced targets."""
    source = seq.frames[0]
    rig = rigger.rig(source.mesh, seed=seed)
    norm = rig.normalization
    src_v = np.asarray(source.mesh.vertices)
    pad = BOX_PAD * norm.extent  # BOX_PAD is in normalized units
    pts = rest_points(rigger, rig, src_v, norm, n_points, seed)
    rest = volumetric_iou(rigger.occupancy(rig, pts) > 0.5, source.inside(pts))
    radii = rig.blobs.to_numpy()["s"][0].astype(np.float64).ravel()  # normalized units
    blob_info = {"radius_min": float(radii.min()), "radius_median": float(np.median(radii)),
                 "radius_max": float(radii.max())}
    if source.part_names is not None:  # which parts hold a blob at rest (a blob centre nearest to it)
        blob_info["parts_held"] = source.parts_held(rig.rest_pose().location)
        blob_info["part_names"] = list(source.part_names)
    targets = sorted(set(np.linspace(1, len(seq.frames) - 1, n_targets).round().astype(int).tolist()))
    rows = []
    rest_verts = norm.to_normalized(src_v)
    for t in targets:
        target = seq.frames[t]
        pose = rigger.pose_of(target.mesh, rig, seed=seed)
        skinned = norm.to_object(blob_skinning(rest_verts, rig.blobs, rigger.posed_blobs(rig, pose).to("cpu")))
        pts = union_box_points(src_v, np.asarray(target.mesh.vertices), skinned, _predicted_points(rigger, rig, pose),
                               n=n_points, seed=seed + t, pad=pad)
        truth = target.inside(pts)
        rows.append({
            "repose": volumetric_iou(rigger.occupancy(rig, pts, pose) > 0.5, truth),
            "unchanged": volumetric_iou(source.inside(pts), truth),
            "skinning": volumetric_iou(winding_inside(trimesh.Trimesh(skinned, source.mesh.faces, process=False),
                                                      pts), truth)})
    if not rows:
        return {"rest": rest, "repose": float("nan"), "unchanged": float("nan"), "skinning": float("nan"),
                "targets": 0, **blob_info}
    return {"rest": rest, **{k: float(np.mean([r[k] for r in rows])) for k in rows[0]}, "targets": len(rows),
            **blob_info}


def gauges(rigger: Rigger, sequences: list[EvalSequence], n_targets: int = 4, log=print) -> dict:
    rows = {}
    for seq in sequences:
        rows[seq.name] = gauge_sequence(rigger, seq, n_targets)
        log(f"[gauge] {seq.name}: " + " ".join(f"{k} {v:.4f}" for k, v in rows[seq.name].items()
                                               if isinstance(v, float)))
    keys = ("rest", "repose", "unchanged", "skinning", "radius_min", "radius_median", "radius_max")
    out = {"sequences": rows, "mean": {k: float(np.mean([r[k] for r in rows.values()])) for k in keys}}
    with_parts = [r for r in rows.values() if "parts_held" in r]
    if with_parts:  # the share of sequences on which each part holds a blob (blob sanity)
        out["parts_held"] = part_shares([r["parts_held"] for r in with_parts], [r["part_names"] for r in with_parts])
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint")
    parser.add_argument("--category", help="procedural category (default: the checkpoint's)")
    parser.add_argument("--held-out", type=int, nargs="*", default=[45, 46, 47, 48, 49],
                        help="identities the run never saw (a run of n identities trains on ids < n)")
    parser.add_argument("--seen", type=int, nargs="*", default=[0, 1, 2], help="training identities")
    parser.add_argument("--targets", type=int, default=4)
    parser.add_argument("--json", help="write the result here")
    args = parser.parse_args(argv)
    rigger = Rigger.load(args.checkpoint)
    tc = rigger.metadata.get("train_config") or {}
    category = args.category or tc.get("category")
    if category not in CATEGORIES or tc.get("data_dir"):
        print(f"error: the gauges need a procedural category; got {category!r}", file=sys.stderr)
        return 2
    n_train = tc.get("n_identities")
    if n_train is not None and any(i < n_train for i in args.held_out):
        print(f"error: the run trained on identities below {n_train}; --held-out must be >= {n_train}",
              file=sys.stderr)
        return 2
    if n_train is not None and any(not 0 <= i < n_train for i in args.seen):
        print(f"error: --seen must name training identities, below {n_train}", file=sys.stderr)
        return 2
    result = {"checkpoint": args.checkpoint, "step": rigger.metadata.get("step")}
    for split, ids in (("held_out", args.held_out), ("seen", args.seen)):
        if ids:
            result[split] = gauges(rigger, gauge_sequences(category, ids), args.targets)
            print(f"[gauge] {split} mean: " + " ".join(f"{k} {v:.4f}" for k, v in result[split]["mean"].items()))
            if "parts_held" in result[split]:
                print(f"[gauge] {split} parts holding a blob (share of identities): "
                      + ", ".join(f"{k} {v:.2f}" for k, v in result[split]["parts_held"].items()))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
