""""Keep my mesh" against blob skinning on a model's test split, tracker variants side by side.

    python benchmarks/keep_my_mesh.py animals --variant ungated:rest_tolerance=null --variant default:

Per test clip (the split the model's card reports, frame 0 the source, ``--max-targets``
later frames the targets, the card's number by default), every variant re-poses the source
mesh with the same rig and the same poses, scored by ``training.evaluate.evaluate_sequence``
against the target and compared with blob skinning. A variant is ``name:key=value,...`` of ``SurfaceTracker``
options (``name:`` alone is the add-on's default; ``draws=N``: the tracked field of the rig's first N
draws, ``Rigger.tracker``). Prints, per variant, the mean IoU and CD-L1 and the clips on which
it is worse than skinning (IoU lower or CD-L1 higher); with ``--json`` the per-clip rows as well.
``--split val`` measures the run's validation clips instead, ``--split spare`` unseen identities'
clips no split scores (real data with ``test_clips``: the held-out identities' other clips; a
procedural category: every sequence of the next identities past the run's), ``--split train``
the training clips (real data; for a model whose validation clips do not tell variants apart,
e.g. one idle clip an identity): choose a variant there, confirm it on the test split.
``--metric-seed N`` draws the metric's points again, rig and poses unchanged (is a clip's
deficit more than the metric's sampling?). The table also counts the clips worse than
skinning by more than the metric resolves (``--resolution IOU,CD_L1``; the default, 0.0016 IoU and
0.5e-4 CD-L1, is what three metric draws on the animals measured: docs/experiments/2026-12-14-keep-my-mesh.md).
``--summarize A.json B.json ...`` prints that table again from saved rows (several runs' clips
together, e.g. a split measured in halves), measuring nothing.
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
from training.evaluate import SPLITS, card_test_clips, evaluate_sequence  # noqa: E402


def parse_variant(text: str) -> tuple[str, dict]:
    name, _, rest = text.partition(":")
    options = {}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        options[key] = json.loads(value)
    return name, options


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", nargs="?", help="bundled model name or checkpoint path")
    parser.add_argument("--variant", action="append", default=[], help="name:key=value,... (SurfaceTracker options)")
    parser.add_argument("--max-targets", type=int, help="targets per clip (default: the card's, else 6)")
    parser.add_argument("--limit", type=int, default=None, help="first N test clips only")
    parser.add_argument("--clips", nargs="*", help="only the clips whose name contains one of these")
    parser.add_argument("--split", choices=SPLITS, default="test",
                        help="the card's test split (default), the run's validation split, the held-out "
                             "identities' other clips (spare) or the training clips (real data), to choose on")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", help="write the per-clip rows here")
    parser.add_argument("--metric-seed", type=int, default=None,
                        help="seed of the metric's draws (IoU points, surface samples); rig and poses unchanged")
    parser.add_argument("--resolution", default="0.0016,0.5e-4", metavar="IOU,CD_L1",
                        help="deficits the metric does not resolve (default: 0.0016,0.5e-4)")
    parser.add_argument("--summarize", nargs="+", metavar="JSON",
                        help="print the table of these --json files' rows, measuring nothing")
    args = parser.parse_args(argv)
    try:
        resolution = tuple(float(v) for v in args.resolution.split(","))
        if len(resolution) != 2 or min(resolution) < 0:
            raise ValueError
    except ValueError:
        parser.error(f"--resolution must be two non-negative numbers, IOU,CD_L1; got {args.resolution!r}")
    if args.summarize:
        return summarize(args.summarize, resolution, parser)
    if args.model is None:
        parser.error("a model to measure (or --summarize JSON files)")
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
    print_table(rows, ["skinning", *variants], resolution)
    if args.json:
        Path(args.json).write_text(json.dumps({"model": args.model, "variants": variants, "rows": rows}, indent=1))
    return 0


def deficit(row: dict, name: str) -> tuple[float, float]:
    """Variant ``name`` of one clip's row against skinning: (IoU difference, CD-L1 difference)."""
    return row[name]["iou"] - row["skinning"]["iou"], row[name]["cd_l1"] - row["skinning"]["cd_l1"]


def beyond(d_iou, d_cd, resolution: tuple[float, float]):
    """Whether a deficit (IoU difference, CD-L1 difference; numbers or arrays) is more than the
    metric resolves."""
    return (d_iou < -resolution[0]) | (d_cd > resolution[1])


def print_table(rows: dict[str, dict], names: list[str], resolution: tuple[float, float]) -> None:
    """Per variant: mean IoU and CD-L1 over ``rows``' clips, the clips worse than skinning, and
    those worse by more than ``resolution`` (IoU, CD-L1) with the worst deficits."""
    tol_iou, tol_cd = resolution
    print(f"| variant | IoU | CD-L1 | clips worse than skinning (IoU / CD-L1) | beyond resolution "
          f"(IoU < -{tol_iou:g} or CD-L1 > +{tol_cd:g}) | worst IoU deficit | worst CD-L1 excess |")
    print("|---|---|---|---|---|---|---|")
    for name in names:
        have = [r for r in rows.values() if name in r]
        iou = np.mean([r[name]["iou"] for r in have])
        cd = np.mean([r[name]["cd_l1"] for r in have])
        d_iou, d_cd = np.array([deficit(r, name) for r in have]).reshape(-1, 2).T
        n_beyond = int(beyond(d_iou, d_cd, resolution).sum())
        count = "" if len(have) == len(rows) else f" ({len(have)} clips)"
        print(f"| {name}{count} | {iou:.4f} | {cd:.5f} | {(d_iou < 0).sum()} / {(d_cd > 0).sum()} | {n_beyond} | "
              f"{min(d_iou.min(), 0):.4f} | {max(d_cd.max(), 0):+.2e} |")


def summarize(paths: list[str], resolution: tuple[float, float], parser: argparse.ArgumentParser) -> int:
    """The table of saved ``--json`` rows (later files' clips replace earlier ones of the same name)."""
    rows: dict[str, dict] = {}
    names: list[str] = ["skinning"]
    for path in paths:
        try:
            doc = json.loads(Path(path).read_text())
            got, variants = doc["rows"], list(doc["variants"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            parser.error(f"{path} is not a keep_my_mesh.py --json file: {exc}")
        rows.update(got)
        names += [v for v in variants if v not in names]
    print(f"{', '.join(paths)}: {len(rows)} clips")
    print_table(rows, names, resolution)
    for name, row in rows.items():
        deficits = [f"{v} {d_iou:+.4f} / {d_cd:+.2e}" for v in names[1:] if v in row
                    for d_iou, d_cd in [deficit(row, v)] if beyond(d_iou, d_cd, resolution)]
        if deficits:
            print(f"  {name}: {'; '.join(deficits)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
