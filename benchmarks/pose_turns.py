"""Blob skinning with a read pose's rotations from the network or from the centres' motion.

    python benchmarks/pose_turns.py animals --reaches 0.15 0.2 --split test
    python benchmarks/pose_turns.py animals --reaches 0.15 0.2 --split val

For a model (bundled name or checkpoint), the blob-skinning IoU of each clip of its run's test
(or validation) split, at most ``--max-targets`` target frames each, with the pose read by the
network (its rotation head) and with each blob's turn read from the centres around it
(``Rigger(turns=reach)``, ``canor_core.deform.centre_turns``), side by side in one run. Blob
skinning alone: the decoder is not run, so a model takes seconds to minutes. Choose a reach
on ``--split val``; the test split is for reporting.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core import Rigger  # noqa: E402
from training.evaluate import evaluate_sequence, run_test_sequences  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="a bundled model's name or a checkpoint path")
    parser.add_argument("--reaches", type=float, nargs="+", default=[0.15, 0.2, 0.3],
                        help="centre-turn reaches to compare with the network (normalized units)")
    parser.add_argument("--split", choices=("test", "val"), default="test")
    parser.add_argument("--max-targets", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    network = Rigger.load(args.model, turns=None)
    sequences = run_test_sequences(network.metadata["train_config"], log=lambda *a: None, split=args.split)
    print(f"{args.model}: blob skinning IoU on {len(sequences)} {args.split} clips, at most {args.max_targets} "
          f"targets each ({', '.join(s.name for s in sequences)})")
    for reach in [None, *args.reaches]:
        rigger = Rigger(network.model, network.metadata, model_id=network.model_id, turns=reach)
        t0 = time.perf_counter()
        iou = [evaluate_sequence(rigger, s, args.max_targets, methods=("blob_skinning",))["blob_skinning"]["iou"]
               for s in sequences]
        name = "network rotations" if reach is None else f"centre turns, reach {reach:g}"
        print(f"  {name:28s} mean {np.mean(iou):.4f}   " + " ".join(f"{v:.3f}" for v in iou)
              + f"  ({time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
