"""The bundled models' evaluation, read from their cards: the README's table and counts.

    python benchmarks/cards.py

Per model (``canor_core/models/<name>.json``, written by ``training.ship``): the mean IoU /
CD-L1 of each method on its test split, and the clips on which "keep my mesh" is below blob
skinning on IoU or above it on CD-L1, with the largest such gaps. Nothing is measured here.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core.inference import MODELS_DIR  # noqa: E402
from training.evaluate import METHOD_NAMES, METHODS  # noqa: E402


def main() -> int:
    total = below = 0
    gap_iou = gap_cd = 0.0
    print("| model | " + " | ".join(METHOD_NAMES[m] for m in METHODS) + " | keep my mesh below skinning |")
    print("|---|" + "---|" * (len(METHODS) + 1))
    for path in sorted(MODELS_DIR.glob("*.json")):
        card = json.loads(path.read_text())
        evaluation = card["evaluation"]
        clips = evaluation["sequences"]
        worse = []
        for name, row in clips.items():
            keep, skin = row["keep_my_mesh"], row["blob_skinning"]
            d_iou, d_cd = skin["iou"] - keep["iou"], keep["cd_l1"] - skin["cd_l1"]
            if d_iou > 0 or d_cd > 0:
                worse.append(name)
                gap_iou, gap_cd = max(gap_iou, d_iou), max(gap_cd, d_cd)
        total, below = total + len(clips), below + len(worse)
        mean = evaluation["mean"]
        cells = [f"{mean[m]['iou']:.3f} / {mean[m]['cd_l1']:.4f}" for m in METHODS]
        print(f"| `{card['name']}` ({len(clips)} clips) | " + " | ".join(cells) + f" | {len(worse)} |")
    print(f"\nkeep my mesh below blob skinning on {below} of {total} clips; at most {gap_iou:.4f} IoU "
          f"below, {gap_cd:.5f} CD-L1 above")
    return 0


if __name__ == "__main__":
    sys.exit(main())
