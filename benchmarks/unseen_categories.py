"""The bundled models on categories none of them trained on, as a user gets them: Auto picks.

    python benchmarks/unseen_categories.py ../shared/data/quaternius/monsters/Big \\
        ../shared/data/quaternius/monsters/Blob ../shared/data/quaternius/monsters/Flying \\
        --identities 5 --out runs/unseen/monsters.json

For every file (an identity) of each folder, its longest clip (``--clips``: that many): the
add-on's *Auto* ranks the bundled models on the clip's first frame (``canor_blender.models.
rank_models``, what *Rig* does with the model left on Auto), and the picked model is evaluated on
the clip with the cards' protocol (``training.evaluate.evaluate_sequence``: frame 0 the source,
``--max-targets`` later frames the targets; decoded re-pose, source unchanged, blob skinning and
keep my mesh, IoU and CD-L1). Prints one row a clip and the mean per folder; ``--out`` keeps
them as JSON. Nothing here trains or tunes on these folders.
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

from canor_blender.models import get_rigger, rank_models  # noqa: E402
from training.evaluate import evaluate_sequence, mesh_test_sequences  # noqa: E402
from training.mesh_io import BLENDER_SUFFIXES  # noqa: E402

COLUMNS = (("canor", "decoded"), ("source_unchanged", "unchanged"), ("blob_skinning", "skinning"),
           ("keep_my_mesh", "keep my mesh"))


def identities(folder: str) -> list[str]:
    """The identities of a category folder: its animated files' names (what ``iter_category`` reads)."""
    return sorted(p.stem for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in BLENDER_SUFFIXES)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="+", help="category folders of animated files (one identity a file)")
    parser.add_argument("--clips", type=int, default=1, help="longest clips per identity")
    parser.add_argument("--identities", type=int, default=None,
                        help="the first N identities of each folder by name (default: all)")
    parser.add_argument("--max-targets", type=int, default=4)
    parser.add_argument("--frame-step", type=int, default=3)
    parser.add_argument("--max-frames", type=int, default=None,
                        help="frames kept a clip (default: all, so that the longest clip is the longest)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", help="JSON file for every row")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    rows = []
    for folder in args.folders:
        names = identities(folder)[:args.identities]
        sequences = mesh_test_sequences(folder, names, args.frame_step, args.max_frames, log=lambda *_: None,
                                        test_clips=args.clips, seen_test=False)
        print(f"## {Path(folder).name}: {len(sequences)} clips of {len(names)} identities", flush=True)
        for seq in sequences:
            t0 = time.perf_counter()
            source = seq.frames[0].mesh
            ranking = rank_models(np.asarray(source.vertices, np.float32), np.asarray(source.faces))
            pick = ranking[0][0]
            metrics = evaluate_sequence(get_rigger(pick), seq, args.max_targets)
            row = {"folder": Path(folder).name, "clip": seq.name, "pick": pick,
                   "ranking": [[n, round(s, 4)] for n, s in ranking], **metrics}
            rows.append(row)
            cells = " | ".join(f"{row[m]['iou']:.3f} / {row[m]['cd_l1']:.4f}" for m, _ in COLUMNS)
            print(f"| {seq.name} | {pick} | {cells} | {time.perf_counter() - t0:.0f} s", flush=True)
            if args.out:
                Path(args.out).parent.mkdir(parents=True, exist_ok=True)
                Path(args.out).write_text(json.dumps(rows, indent=1))

    print("\n| folder | clips | Auto's picks | " + " | ".join(name for _, name in COLUMNS)
          + " | keep my mesh ≥ skinning (IoU and CD-L1) |")
    print("|---|---|---|" + "---|" * len(COLUMNS) + "---|")
    for folder in dict.fromkeys(r["folder"] for r in rows):
        sub = [r for r in rows if r["folder"] == folder]
        picks = ", ".join(f"{n} {sum(r['pick'] == n for r in sub)}" for n in sorted({r["pick"] for r in sub}))
        means = " | ".join(f"{np.mean([r[m]['iou'] for r in sub]):.3f} / {np.mean([r[m]['cd_l1'] for r in sub]):.4f}"
                           for m, _ in COLUMNS)
        held = sum(r["keep_my_mesh"]["iou"] >= r["blob_skinning"]["iou"]
                   and r["keep_my_mesh"]["cd_l1"] <= r["blob_skinning"]["cd_l1"] for r in sub)
        print(f"| {folder} | {len(sub)} | {picks} | {means} | {held} of {len(sub)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
