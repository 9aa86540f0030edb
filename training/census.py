"""Which files of a category folder are whole bodies: each file's vertices per skin part.

    python -m training.census ../shared/data/quaternius/characters \\
        --parts UpperArm.L UpperArm.R LowerArm.L LowerArm.R UpperLeg.L UpperLeg.R \\
                LowerLeg.L LowerLeg.R Head Torso

A part is a bone; a vertex belongs to its dominant bone (``MeshSequence.labels``). A file
whose skin puts no vertex on one of ``--parts`` is not a whole body (an accessory, a prop)
and is reported as such. Prints a Markdown table; exit status 0.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .mesh_io import BLENDER_SUFFIXES, SequenceError, read_animated_file


def census(path: Path, parts: list[str]) -> dict:
    """Vertices, clips and the vertex count of each part of one animated file."""
    clips = read_animated_file(path, frame_step=10**6, max_frames=1)  # each clip's first frame only
    seq = clips[0]
    if seq.labels is None:
        raise SequenceError(f"{path}: no skin to read parts from")
    counts = np.bincount(seq.labels[seq.labels >= 0], minlength=len(seq.label_names))
    by_name = dict(zip(seq.label_names, counts.tolist(), strict=True))
    per_part = {p: by_name.get(p, 0) for p in parts}
    return {"file": path.name, "vertices": seq.vertices.shape[1], "clips": len(clips), "parts": per_part,
            "whole": all(n > 0 for n in per_part.values()), "bones": list(seq.label_names)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder")
    parser.add_argument("--parts", nargs="+", required=True, help="bones every whole body has vertices on")
    args = parser.parse_args(argv)
    files = sorted(p for p in Path(args.folder).iterdir() if p.suffix.lower() in BLENDER_SUFFIXES)
    if not files:
        print(f"error: {args.folder}: no animated files", file=sys.stderr)
        return 2
    print("| file | vertices | clips | " + " | ".join(args.parts) + " | whole body |\n"
          + "|---" * (len(args.parts) + 4) + "|")
    seen: set[str] = set()
    for path in files:
        try:
            row = census(path, args.parts)
        except SequenceError as exc:
            print(f"| {path.name} | - | - | " + " | ".join("-" for _ in args.parts) + f" | unreadable: {exc} |")
            continue
        seen.update(row["bones"])
        print(f"| {row['file']} | {row['vertices']:,} | {row['clips']} | "
              + " | ".join(str(n) for n in row["parts"].values()) + f" | {'yes' if row['whole'] else 'no'} |",
              flush=True)
    missing = [p for p in args.parts if p not in seen]
    if missing:
        print(f"warning: no file has a bone named {', '.join(missing)} (bones seen: {', '.join(sorted(seen))})",
              file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
