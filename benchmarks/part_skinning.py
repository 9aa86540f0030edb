"""Where blob skinning goes wrong, part by part, on a model's skinned test clips.

    python benchmarks/part_skinning.py characters
    python benchmarks/part_skinning.py runs/skin/s3/checkpoint.safetensors --limit 8

For each test clip of the checkpoint's card (its ``train_config``), the first frame is rigged
and each of ``--targets`` later frames re-posed by blob skinning (the pose read from that frame,
as the evaluation does). Real clips are one animated mesh, so every vertex has its true place in
the target. Per part (each vertex's dominant bone, from the file's skin: measurement only):

* **moved**: how far the pose moved the part's vertices (the source left unchanged), mean;
* **skinning error**: how far blob skinning leaves them from their true places, mean;
* **left**: the error as a share of the motion (1: skinning did not move the part at all,
  0: it carried it exactly).

All in units of the source's normalized space (its bounding box's longest side is 1). The
question it answers: does a part without a blob of its own (a forearm) move with its
neighbours anyway, or is it left behind (docs/experiments/2026-12-14-characters.md)?
"""

from __future__ import annotations

import argparse
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core import Rigger  # noqa: E402
from canor_core.deform import blob_skinning  # noqa: E402
from canor_core.inference import Normalization  # noqa: E402
from training.evaluate import run_test_sequences, target_frames  # noqa: E402

BAR = r"^(UpperArm|LowerArm|UpperLeg|LowerLeg)\.[LR]$|^Head$|^Torso$"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="bundled model name or checkpoint path")
    parser.add_argument("--limit", type=int, help="only the first N test clips")
    parser.add_argument("--targets", type=int, default=4, help="target frames per clip")
    parser.add_argument("--parts", default=BAR, help="regex of the part names to list (default: the bar's)")
    args = parser.parse_args(argv)

    rigger = Rigger.load(args.model)
    sequences = [s for s in run_test_sequences(rigger.metadata["train_config"], log=lambda *a: None,
                                               limit=args.limit) if s.frames[0].skin is not None]
    if not sequences:
        print("error: this model's test clips have no skin to take parts from", file=sys.stderr)
        return 2
    moved, error = defaultdict(list), defaultdict(list)  # part -> per-(clip, target) means
    for seq in sequences:
        source = seq.frames[0]
        norm = Normalization.of_points(np.asarray(source.mesh.vertices))
        rig = rigger.rig(source.mesh)
        rest = norm.to_normalized(source.mesh.vertices)
        labels, names = source.skin.labels, source.skin.names
        for t in target_frames(len(seq.frames), args.targets):
            target = seq.frames[t]
            true = norm.to_normalized(target.mesh.vertices)
            if true.shape != rest.shape:
                continue  # not one animated mesh: no vertex has a true place
            posed = rigger.posed_blobs(rig, rigger.pose_of(target.mesh, rig)).to("cpu")
            skinned = blob_skinning(rest, rig.blobs, posed, rigger.cfg.kernel_c)
            for k, name in enumerate(names):
                on = labels == k
                if on.any() and re.search(args.parts, name):
                    moved[name].append(float(np.linalg.norm(true[on] - rest[on], axis=1).mean()))
                    error[name].append(float(np.linalg.norm(true[on] - skinned[on], axis=1).mean()))
    print(f"{args.model}: {len(sequences)} test clips, {args.targets} targets each; normalized units\n")
    print("| part | moved | skinning error | left (error / moved) |\n|---|---|---|---|")
    for name in sorted(moved):
        m, e = np.mean(moved[name]), np.mean(error[name])
        print(f"| {name} | {m:.4f} | {e:.4f} | {e / max(m, 1e-9):.2f} |")
    m_all = np.mean([np.mean(v) for v in moved.values()])
    e_all = np.mean([np.mean(v) for v in error.values()])
    print(f"| (mean of the parts) | {m_all:.4f} | {e_all:.4f} | {e_all / max(m_all, 1e-9):.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
