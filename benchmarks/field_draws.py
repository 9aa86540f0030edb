"""The decoded re-pose with its field averaged over several draws of the source's surface
samples (``Rigger(field_draws=...)``, ``canor_core.inference.FIELD_DRAWS``), on a model's test split.

    python benchmarks/field_draws.py animals --draws 1 2 4

A rig's blobs are the mean of ``BLOB_DRAWS`` draws (seeds seed, seed + 1, ...); its decoded field
is the mean occupancy probability of the decoder read with the point features of each of its
first ``field_draws`` draws (the same blobs, rig and poses for every variant). Per clip the decoded
mesh (``training.evaluate``'s ``canor`` column) is scored; printed: the mean IoU / CD-L1 per
variant and per clip. Accuracy only; ``benchmarks/bake.py`` and ``benchmarks/inference.py`` time it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core import Rigger  # noqa: E402
from training.evaluate import card_test_clips, evaluate_sequence  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model")
    parser.add_argument("--draws", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--max-targets", type=int)
    parser.add_argument("--clips", nargs="*")
    parser.add_argument("--limit", type=int)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rigger = Rigger.load(args.model)
    sequences, args.max_targets = card_test_clips(args.model, rigger, args.max_targets, args.limit, args.clips)
    rows: dict[str, dict] = {}
    for i, seq in enumerate(sequences, 1):
        t0 = time.perf_counter()
        rows[seq.name] = {}
        for k in args.draws:
            rigger.field_draws = k
            rows[seq.name][k] = evaluate_sequence(rigger, seq, args.max_targets, methods=("canor",))["canor"]
        line = " ".join(f"d{k} {r['iou']:.4f}/{r['cd_l1']:.4f}" for k, r in rows[seq.name].items())
        print(f"[{i}/{len(sequences)}] {seq.name}: {line} ({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"\n{args.model}: {len(rows)} clips, at most {args.max_targets} targets each")
    print("| field draws | IoU | CD-L1 | clips below 1 draw (IoU) |")
    print("|---|---|---|---|")
    for k in args.draws:
        iou = np.mean([r[k]["iou"] for r in rows.values()])
        cd = np.mean([r[k]["cd_l1"] for r in rows.values()])
        below = sum(r[k]["iou"] < r[args.draws[0]]["iou"] for r in rows.values())
        print(f"| {k} | {iou:.4f} | {cd:.4f} | {below} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
