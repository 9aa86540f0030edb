"""How noisy the IoU estimate is: the [-1, 1]³ cube against the evaluation's box, same shapes.

    python benchmarks/iou_noise.py quadruped --clips id037/seq2 --seeds 8

For each test clip of a model's card (its first target after frame 0 and its last), blob skinning
and keep my mesh are scored against the target with 100,000 IoU points drawn with each of
``--seeds`` seeds, once uniform in the cube ``training.metrics.iou_points`` and once in the box
``training.evaluate`` draws them in (the padded union of the target's, the source's, the skinned
mesh's and the decoded shape's boxes, ``training.evaluate.target_iou_points``). Prints, per clip and
per box, the mean and standard deviation over seeds of skinning's IoU and of keep my mesh minus
skinning (the difference a card's "clips below skinning" count reads), and the share of the points
that fall inside the target; and, with the cube's points, the share of the decoded shape's volume
(occupancy > 0.5) that lies outside the box, which the box's IoU of the decoded re-pose cannot see.
Nothing here is timed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core import Rigger  # noqa: E402
from canor_core.deform import blob_skinning  # noqa: E402
from canor_core.inference import Normalization  # noqa: E402
from training.evaluate import card_test_clips, target_iou_points  # noqa: E402
from training.geometry import winding_inside  # noqa: E402
from training.metrics import IOU_POINTS, iou_points, volumetric_iou  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="bundled model name or checkpoint path")
    parser.add_argument("--clips", nargs="*", help="only the clips whose name contains one of these")
    parser.add_argument("--limit", type=int, default=None, help="first N test clips only")
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rigger = Rigger.load(args.model)
    sequences, _ = card_test_clips(args.model, rigger, None, args.limit, args.clips)
    print("| clip | target | points | inside the target | skinning IoU (mean ± sd) | keep − skinning (mean ± sd) "
          "| decoded volume outside the box (of the cube's points inside it) |")
    print("|---|---|---|---|---|---|---|")
    for seq in sequences:
        source = seq.frames[0].mesh
        norm = Normalization.of_points(np.asarray(source.vertices))
        rest = norm.to_normalized(source.vertices)
        rig = rigger.rig(source)
        track = rigger.tracker(rig, source.vertices, source.faces)
        for t in sorted({1, len(seq.frames) - 1}):
            target = seq.frames[t]
            pose = rigger.pose_of(target.mesh, rig)
            skinned = trimesh.Trimesh(blob_skinning(rest, rig.blobs, rigger.posed_blobs(rig, pose).to("cpu")),
                                      source.faces, process=False)
            kept = trimesh.Trimesh(norm.to_normalized(track(pose)), source.faces, process=False)
            decoded = rigger.decode(rig, pose)
            box_of = {s: target_iou_points(rigger, rig, pose, decoded, norm.to_normalized(target.mesh.vertices),
                                           rest, skinned.vertices, seed=(s, t)) for s in range(args.seeds)}
            lo, hi = box_of[0][1]
            cube = iou_points(IOU_POINTS, 0)
            occupied = cube[rigger.occupancy(rig, norm.to_object(cube), decoded=decoded) > 0.5]
            outside = ((occupied < lo) | (occupied > hi)).any(1).sum() / max(len(occupied), 1)
            for box in ("cube", "box"):
                iou, diff, inside = [], [], []
                for s in range(args.seeds):
                    p = iou_points(IOU_POINTS, s) if box == "cube" else box_of[s][0]
                    truth = target.inside(norm.to_object(p))
                    a = volumetric_iou(winding_inside(skinned, p), truth)
                    b = volumetric_iou(winding_inside(kept, p), truth)
                    iou.append(a)
                    diff.append(b - a)
                    inside.append(truth.mean())
                print(f"| {seq.name} | {t} | {box} | {np.mean(inside):.1%} | {np.mean(iou):.4f} ± {np.std(iou):.4f} "
                      f"| {np.mean(diff):+.5f} ± {np.std(diff):.5f} | "
                      f"{f'{outside:.2%} of {len(occupied)}' if box == 'box' else ''} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
