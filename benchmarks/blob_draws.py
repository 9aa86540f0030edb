"""Blobs from one draw of surface samples against the mean of several (``Rigger.draws``).

    python benchmarks/blob_draws.py quadruped --draws 1 4 --clips 5

Per test clip of the model's card (frame 0 the source, ``--max-targets`` later frames the
targets), the source is rigged and every target's pose read with each ``--draws`` setting, and
``training.evaluate.evaluate_sequence`` scores the decoded re-pose and blob skinning (IoU,
CD-L1). Prints per clip and the means. This measures accuracy, so timings are not reported.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core import Rigger  # noqa: E402
from training.evaluate import evaluate_sequence, run_test_sequences  # noqa: E402

METHODS = ("canor", "blob_skinning")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="a bundled model's name or a checkpoint path")
    parser.add_argument("--draws", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--clips", type=int, default=None, help="the first N test clips (default: all)")
    parser.add_argument("--max-targets", type=int, default=4)
    parser.add_argument("--resolution", type=int, default=128, help="marching cubes of the decoded mesh (CD)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    riggers = {d: Rigger.load(args.model, draws=d) for d in args.draws}
    first = riggers[args.draws[0]]
    sequences = run_test_sequences(first.metadata["train_config"], log=lambda *a: None, limit=args.clips)
    rows = {d: [] for d in args.draws}
    for seq in sequences:
        cells = []
        for d, rigger in riggers.items():
            r = evaluate_sequence(rigger, seq, args.max_targets, args.resolution, methods=METHODS)
            rows[d].append(r)
            cells.append(f"draws {d}: decoded {r['canor']['iou']:.3f} / {r['canor']['cd_l1']:.4f}, "
                         f"skinning {r['blob_skinning']['iou']:.3f} / {r['blob_skinning']['cd_l1']:.4f}")
        print(f"{seq.name}: " + "; ".join(cells), flush=True)
    print(f"mean over {len(sequences)} clips, IoU / CD-L1:")
    for d in args.draws:
        mean = {m: {k: np.mean([r[m][k] for r in rows[d]]) for k in ("iou", "cd_l1")} for m in METHODS}
        print(f"  draws {d}: decoded {mean['canor']['iou']:.4f} / {mean['canor']['cd_l1']:.5f}, "
              f"skinning {mean['blob_skinning']['iou']:.4f} / {mean['blob_skinning']['cd_l1']:.5f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
