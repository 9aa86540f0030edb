"""How well a model reproduces each test clip's source at rest, beside what its bake gained.

    python benchmarks/rest_fit_by_clip.py fish quadruped

Per test clip of each bundled model (the split its card reports): the decoded rest pose's IoU
against the source mesh's own inside/outside (``Rigger.rest_iou`` at ``rest_fit_points``, the
rest-reconstruction factor of Auto's score, ``canor_blender.models.rank_models``), and, from the
card, keep my mesh minus blob skinning (IoU, CD-L1) and the decoded re-pose minus skinning (IoU).
It asks whether a clip's rest fit, known at inference, tells where the tracker's correction
should be trusted less (issue 11).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core import Rigger  # noqa: E402
from canor_core.inference import MODELS_DIR, rest_fit_points  # noqa: E402
from training.evaluate import run_test_sequences  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", nargs="+", help="bundled model names")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print("| model | clip | rest IoU | keep − skinning IoU | CD-L1 | decoded − skinning IoU |")
    print("|---|---|---|---|---|---|")
    for name in args.models:
        rigger = Rigger.load(name)
        card = json.loads((MODELS_DIR / f"{name}.json").read_text())["evaluation"]["sequences"]
        for seq in run_test_sequences(rigger.metadata["train_config"], log=lambda *_: None):
            mesh = seq.frames[0].mesh
            points, inside = rest_fit_points(np.asarray(mesh.vertices), np.asarray(mesh.faces))
            rest = rigger.rest_iou(rigger.rig(mesh), points, inside)
            row = card[seq.name]
            keep, skin = row["keep_my_mesh"], row["blob_skinning"]
            print(f"| {name} | {seq.name} | {rest:.3f} | {keep['iou'] - skin['iou']:+.4f} | "
                  f"{keep['cd_l1'] - skin['cd_l1']:+.5f} | {row['canor']['iou'] - skin['iou']:+.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
