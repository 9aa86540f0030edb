""""Keep my mesh" against blob skinning on a model's test split, tracker variants side by side.

    python benchmarks/keep_my_mesh.py animals --variant ungated:rest_tolerance=null --variant default:

Per test clip (the split the model's card reports, frame 0 the source, ``--max-targets``
later frames the targets, the card's number by default, as ``training.evaluate``), every
variant re-poses the source mesh
with the same rig and the same poses; each is scored with the paper's metrics against the
target and against blob skinning. A variant is ``name:key=value,...`` of ``SurfaceTracker``
options (``name:`` alone is the add-on's default). Prints, per variant, the mean IoU and
CD-L1 and the clips on which it is worse than skinning (IoU lower or CD-L1 higher); with
``--json`` the per-clip rows as well. This measures accuracy, so timings are not reported.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core import Rigger  # noqa: E402
from canor_core.deform import blob_skinning  # noqa: E402
from canor_core.inference import MODELS_DIR, Normalization, surface_samples  # noqa: E402
from training.evaluate import run_test_sequences, target_frames  # noqa: E402
from training.geometry import winding_inside  # noqa: E402
from training.metrics import CHAMFER_POINTS, IOU_POINTS, chamfer, iou_points, volumetric_iou  # noqa: E402


def parse_variant(text: str) -> tuple[str, dict]:
    name, _, rest = text.partition(":")
    options = {}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        options[key] = json.loads(value)
    return name, options


def scores(mesh: trimesh.Trimesh, probe: np.ndarray, true_inside: np.ndarray, true_surface: np.ndarray,
           seed: int) -> dict[str, float]:
    surface = surface_samples(mesh, CHAMFER_POINTS, seed)
    return {"iou": volumetric_iou(winding_inside(mesh, probe), true_inside),
            "cd_l1": chamfer(surface, true_surface)["cd_l1"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="bundled model name or checkpoint path")
    parser.add_argument("--variant", action="append", default=[], help="name:key=value,... (SurfaceTracker options)")
    parser.add_argument("--max-targets", type=int, help="targets per clip (default: the card's, else 6)")
    parser.add_argument("--limit", type=int, default=None, help="first N test clips only")
    parser.add_argument("--clips", nargs="*", help="only the clips whose name contains one of these")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", help="write the per-clip rows here")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    parsed = [parse_variant(v) for v in (args.variant or ["default:"])]
    variants = dict(parsed)
    if len(variants) < len(parsed) or "skinning" in variants:
        parser.error("variant names must differ from each other and from 'skinning' (the baseline)")
    rigger = Rigger.load(args.model)
    if args.max_targets is None:
        card = MODELS_DIR / f"{args.model}.json"
        args.max_targets = json.loads(card.read_text())["max_targets"] if card.exists() else 6
    sequences = run_test_sequences(rigger.metadata["train_config"], log=lambda *_: None, limit=args.limit)
    if args.clips:
        sequences = [s for s in sequences if any(c in s.name for c in args.clips)]
    if not sequences:
        parser.error("no test clip to measure (see --clips, --limit)")
    rows: dict[str, dict] = {}
    probe = iou_points(IOU_POINTS, 0)
    for i, seq in enumerate(sequences, 1):
        t0 = time.perf_counter()
        source = seq.frames[0]
        norm = Normalization.of_points(np.asarray(source.mesh.vertices))
        rig = rigger.rig(source.mesh, seed=0)
        rest = norm.to_normalized(source.mesh.vertices)
        tracks = {name: rigger.tracker(rig, source.mesh.vertices, source.mesh.faces, **opts)
                  for name, opts in variants.items()}
        targets = target_frames(len(seq.frames), args.max_targets)
        per: dict[str, list] = {name: [] for name in ["skinning", *variants]}
        for t in targets:
            target = seq.frames[t]
            true_inside = target.inside(norm.to_object(probe))
            # the seeds of training.evaluate.evaluate_sequence: the default variant gives the card's column
            true_surface = norm.to_normalized(surface_samples(target.mesh, CHAMFER_POINTS, 2 + t))
            pose = rigger.pose_of(target.mesh, rig, seed=0)
            skinned = blob_skinning(rest, rig.blobs, rigger.posed_blobs(rig, pose).to("cpu"))
            per["skinning"].append(scores(trimesh.Trimesh(skinned, source.mesh.faces, process=False), probe,
                                          true_inside, true_surface, 4))
            for name, track in tracks.items():
                kept = trimesh.Trimesh(norm.to_normalized(track(pose)), source.mesh.faces, process=False)
                per[name].append(scores(kept, probe, true_inside, true_surface, 5))
        rows[seq.name] = {name: {k: float(np.mean([r[k] for r in rs])) for k in ("iou", "cd_l1")}
                          for name, rs in per.items()}
        line = " ".join(f"{n} {r['iou']:.4f}/{r['cd_l1']:.4f}" for n, r in rows[seq.name].items())
        print(f"[{i}/{len(sequences)}] {seq.name}: {line} ({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"\n{args.model}: {len(rows)} clips, at most {args.max_targets} targets each")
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
