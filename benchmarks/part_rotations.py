"""How far each blob's read rotation is from the rotation of the part it sits on.

    python benchmarks/part_rotations.py animals ../shared/data/quaternius/animals/Stag.glb Death 9 18 26

The source is frame 0 of the clip; each blob's part is the skin's dominant bone of the weighted
rest vertex nearest its centre (``EvalFrame.part_of``, as the cards' blob sanity; parts from the
skin, to measure only). At each frame given, the pose
is read from the mesh (``Rigger.pose_of``), and each blob's rotation is compared with its part's
rigid rotation from frame 0 (Kabsch on the part's vertices): the angle of (R_blob · R_blob,restᵀ) ·
R_partᵀ, the blob's turn from its rest rotation against the part's. Prints
the median and largest angle per frame and the four worst blobs. A blob's rotation is not trained
against a part's (the network has no part labels), so this is a diagnostic: a rig whose blobs all
read a rotation far from their parts' turns the skinned mesh the wrong way.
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
from canor_core.deform import kabsch  # noqa: E402
from canor_core.geometry import quaternion_to_matrix  # noqa: E402
from training.evaluate import EvalFrame, SkinParts  # noqa: E402
from training.geometry import winding_inside  # noqa: E402
from training.mesh_io import read_animated_file  # noqa: E402


def rigid_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation R minimizing |R (a - ā) - (b - b̄)| (Kabsch). Shapes: (N, 3), (N, 3) -> (3, 3)"""
    return kabsch(a[None], b[None], np.ones((1, len(a))))[0]


def rotation_angle(r: np.ndarray) -> np.ndarray:
    """Angles in degrees of rotation matrices. Shapes: (..., 3, 3) -> (...)"""
    return np.degrees(np.arccos(np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="a bundled model's name or a checkpoint path")
    parser.add_argument("file", help="a skinned, animated GLB / FBX / .blend")
    parser.add_argument("clip", help="the clip's name (the part after the identity, e.g. Death)")
    parser.add_argument("frames", type=int, nargs="+")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--turns", type=float, default=None,
                        help="each blob's turn from the centres within this reach (Rigger turns), not the network")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    clips = [s for s in read_animated_file(args.file) if s.name.split("/")[-1] == args.clip]
    if not clips:
        print(f"error: no clip {args.clip!r} in {args.file}", file=sys.stderr)
        return 2
    seq = clips[0]
    if seq.labels is None:
        print(f"error: {args.file} has no skin to read parts from", file=sys.stderr)
        return 2
    bad = [t for t in args.frames if not 0 < t < len(seq.vertices)]
    if bad:
        print(f"error: frames {bad} not in 1..{len(seq.vertices) - 1}", file=sys.stderr)
        return 2
    rigger = Rigger.load(args.model, turns=args.turns)
    verts, faces, labels = seq.vertices, seq.faces, seq.labels
    rig = rigger.rig((verts[0], faces))
    rest = trimesh.Trimesh(verts[0], faces, process=False)
    source = EvalFrame(rest, lambda p: winding_inside(rest, p), skin=SkinParts(list(seq.label_names), labels))
    part = source.part_of(np.asarray(rig.rest_pose().location))

    def rotations(pose) -> np.ndarray:  # (K, 3, 3), blob frame -> object space
        return quaternion_to_matrix(torch.as_tensor(np.asarray(pose.rotation), dtype=torch.float64)).numpy()
    rest_r = rotations(rig.rest_pose())
    print(f"  rest rotations: median {np.median(rotation_angle(rest_r)):.0f}° from the identity")
    how = "the network's rotations" if args.turns is None else f"turns from the centres within {args.turns}"
    print(f"{seq.name}, {len(verts)} frames, {rig.n_blobs} blobs, model {args.model}, {how}")
    for t in args.frames:
        pose = rigger.pose_of((verts[t], faces), rig)
        blob = rotations(pose) @ rest_r.transpose(0, 2, 1)  # each blob's turn from the rest pose
        truth = np.stack([rigid_rotation(verts[0][labels == p], verts[t][labels == p]) for p in part])
        err = rotation_angle(blob @ truth.transpose(0, 2, 1))
        worst = ", ".join(f"{seq.label_names[part[k]]} {err[k]:.0f}°" for k in np.argsort(err)[::-1][:4])
        print(f"  frame {t}: median {np.median(err):.0f}°, max {err.max():.0f}° (worst: {worst})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
