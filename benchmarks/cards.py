"""The models' evaluation, read from their cards: the README's table and counts, or a comparison
of candidate cards.

    python benchmarks/cards.py
    python benchmarks/cards.py canor_core/models/animals.json runs/long/animals24/card/animals.json \\
        --clips Stag/ --parts '^(Front|Back)(Upper|Lower)?Leg\\.'

Per card (default: every ``canor_core/models/<name>.json``, written by ``training.ship``): the
mean IoU / CD-L1 of each method on its test split, and the clips on which "keep my mesh" is below
blob skinning on IoU or above it on CD-L1, with the largest such gaps. ``--clips PREFIX`` adds the
mean over the clips whose name starts with PREFIX (e.g. one held-out identity); ``--parts REGEX``
adds the mean share of identities on which the parts matching REGEX hold a blob at rest (the card's
blob sanity, parts read from the skin). Nothing is measured here.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core.inference import MODELS_DIR  # noqa: E402
from training.evaluate import METHOD_NAMES, METHODS, keep_below_skinning  # noqa: E402


def parts_share(card: dict, pattern: str) -> tuple[float, int] | None:
    """Mean share of identities holding a blob on the parts matching ``pattern``, and how many parts."""
    held = card.get("blob_sanity", {}).get("parts_held")
    if not held:
        return None
    shares = [share for part, share in held["share"].items() if re.search(pattern, part)]
    return (float(np.mean(shares)), len(shares)) if shares else None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("cards", nargs="*", type=Path, help="card JSON files (default: the bundled models')")
    parser.add_argument("--clips", help="also the mean over the clips whose name starts with this")
    parser.add_argument("--parts", help="also the mean share of identities holding a blob on these parts (regex)")
    args = parser.parse_args(argv)
    paths = args.cards or sorted(MODELS_DIR.glob("*.json"))
    extra = ([f"{METHOD_NAMES[m]}, {args.clips}*" for m in METHODS] if args.clips else [])
    extra += ["parts held"] if args.parts else []
    header = ["card"] + [METHOD_NAMES[m] for m in METHODS] + extra + ["keep my mesh below skinning"]
    print("| " + " | ".join(header) + " |")
    print("|---" * len(header) + "|")
    total = below = below_iou = 0
    gap_iou = gap_cd = 0.0
    folds: list[tuple[float, str]] = []  # (fold fraction, clip) of the bakes that fold a face
    for path in paths:
        try:
            card = json.loads(path.read_text())
            evaluation = card["evaluation"]
        except (OSError, ValueError, KeyError) as exc:
            print(f"error: {path} is not a model card's JSON ({exc})", file=sys.stderr)
            return 2
        clips = evaluation["sequences"]
        worse = keep_below_skinning(clips)
        for _, d_iou, d_cd in worse:
            gap_iou, gap_cd = max(gap_iou, d_iou), max(gap_cd, d_cd)
        below_iou += sum(d_iou > 0 for _, d_iou, _ in worse)
        folds += [(row["keep_my_mesh"].get("folds", 0.0), f"{card.get('name', path)} {name}")
                  for name, row in clips.items() if row["keep_my_mesh"].get("folds", 0.0) > 0]
        total, below = total + len(clips), below + len(worse)
        mean = evaluation["mean"]
        cells = [f"{mean[m]['iou']:.3f} / {mean[m]['cd_l1']:.4f}" for m in METHODS]
        if args.clips:
            subset = [row for name, row in clips.items() if name.startswith(args.clips)]
            for m in METHODS:
                cells.append(f"{np.mean([r[m]['iou'] for r in subset]):.3f} / "
                             f"{np.mean([r[m]['cd_l1'] for r in subset]):.4f} ({len(subset)})" if subset else "—")
        if args.parts:
            share = parts_share(card, args.parts)
            cells.append(f"{share[0]:.0%} of {share[1]} parts" if share else "—")
        label = f"`{card['name']}`" if not args.cards else f"`{path}`"
        print(f"| {label} ({len(clips)} clips) | " + " | ".join(cells) + f" | {len(worse)} |")
    print(f"\nkeep my mesh below blob skinning on {below} of {total} clips ({below_iou} of them on IoU); at most "
          f"{gap_iou:.4f} IoU below, {gap_cd:.5f} CD-L1 above")
    print("keep my mesh folds faces on " + (", ".join(f"{c} ({f:.4%} of its faces)" for f, c in sorted(folds)[::-1])
                                            if folds else "no clip"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
