""""Keep my mesh" against blob skinning on a model's test split, tracker variants side by side.

    python benchmarks/keep_my_mesh.py animals --variant ungated:rest_tolerance=null --variant default:

Per test clip (the split the model's card reports, frame 0 the source, ``--max-targets``
later frames the targets, the card's number by default), every variant re-poses the source
mesh with the same rig and the same poses, scored by ``training.evaluate.evaluate_sequence``
against the target and compared with blob skinning. A variant is ``name:key=value,...`` of ``SurfaceTracker``
options (``name:`` alone is the add-on's default; ``draws=N``: the tracked field of the rig's first N
draws, ``Rigger.tracker``). Prints, per variant, the mean IoU and CD-L1 and the clips on which
it is worse than skinning (IoU lower or CD-L1 higher); with ``--json`` the per-clip rows as well.
``--split val`` measures the run's validation clips instead (choose a variant there, confirm it on
the test split); ``--metric-seed N`` draws the metric's points again, rig and poses unchanged (is a
clip's deficit more than the metric's sampling?).
This measures accuracy, so timings are not reported.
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


def parse_variant(text: str) -> tuple[str, dict]:
    name, _, rest = text.partition(":")
    options = {}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        options[key] = json.loads(value)
    return name, options


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="bundled model name or checkpoint path")
    parser.add_argument("--variant", action="append", default=[], help="name:key=value,... (SurfaceTracker options)")
    parser.add_argument("--max-targets", type=int, help="targets per clip (default: the card's, else 6)")
    parser.add_argument("--limit", type=int, default=None, help="first N test clips only")
    parser.add_argument("--clips", nargs="*", help="only the clips whose name contains one of these")
    parser.add_argument("--split", choices=("test", "val"), default="test",
                        help="the card's test split (default) or the run's validation split, to choose on")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", help="write the per-clip rows here")
    parser.add_argument("--metric-seed", type=int, default=None,
                        help="seed of the metric's draws (IoU points, surface samples); rig and poses unchanged")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    parsed = [parse_variant(v) for v in (args.variant or ["default:"])]
    variants = dict(parsed)
    if len(variants) < len(parsed) or "skinning" in variants:
        parser.error("variant names must differ from each other and from 'skinning' (the baseline)")
    rigger = Rigger.load(args.model)
    sequences, args.max_targets = card_test_clips(args.model, rigger, args.max_targets, args.limit, args.clips,
                                                   args.split)
    if not sequences:
        parser.error("no test clip to measure (see --clips, --limit)")
    rows: dict[str, dict] = {}
    for i, seq in enumerate(sequences, 1):
        t0 = time.perf_counter()
        # training.evaluate's own scoring (same seeds, same rig and poses for every variant):
        # the default variant gives the card's keep-my-mesh column.
        row = evaluate_sequence(rigger, seq, args.max_targets, methods=("blob_skinning",),
                                metric_seed=args.metric_seed)
        rows[seq.name] = {"skinning": row["blob_skinning"]}
        for name, options in variants.items():
            row = evaluate_sequence(rigger, seq, args.max_targets, methods=("keep_my_mesh",),
                                    tracker_options=options, metric_seed=args.metric_seed)
            rows[seq.name][name] = row["keep_my_mesh"]
        line = " ".join(f"{n} {r['iou']:.4f}/{r['cd_l1']:.4f}" for n, r in rows[seq.name].items())
        print(f"[{i}/{len(sequences)}] {seq.name}: {line} ({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"\n{args.model}: {len(rows)} {args.split} clips, at most {args.max_targets} targets each")
    print("| variant | IoU | CD-L1 | clips worse than skinning (IoU / CD-L1) | worst IoU deficit |")
    print("|---|---|---|---|---|")
    for name in ["skinning", *variants]:
        iou = np.mean([r[name]["iou"] for r in rows.values()])
        cd = np.mean([r[name]["cd_l1"] for r in rows.values()])
        d_iou = np.array([r[name]["iou"] - r["skinning"]["iou"] for r in rows.values()])
        d_cd = np.array([r[name]["cd_l1"] - r["skinning"]["cd_l1"] for r in rows.values()])
        worse = f"{(d_iou < 0).sum()} / {(d_cd > 0).sum()}"
        print(f"| {name} | {iou:.4f} | {cd:.4f} | {worse} | {min(d_iou.min(), 0):.4f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"model": args.model, "variants": variants, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
