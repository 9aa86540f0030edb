"""A learned trust for keep my mesh's pull: fitted on the validation clips, scored on the test clips.

    python benchmarks/learned_gate.py characters --val-clips 12

The hand-made gates (the rest error, the blend spread, a noise floor, the draws' disagreement)
cannot tell the pulls that help from those that hurt (``docs/experiments/2026-12-14-keep-my-mesh.md``).
This asks whether the decoder's own query features can. On the validation clips (the identities'
clips the model chooses its checkpoint by, never the test split), each target is re-posed by blob
skinning and by the tracker as the add-on runs it, and every welded vertex's change of distance to
the true surface (keep my mesh minus skinning) is set against the decoder's query feature at the
skinned vertex in that pose (the input of its occupancy head, ``norm_query``). A logistic trust
g = sigmoid(w · feature + b) is fitted to minimize the mean of g × change (the change a correction
scaled by g would make, to first order) plus an L2 penalty. The tracker then scales each queried
pull by g (``SurfaceTracker(gate=...)``) on the card's test clips, scored by
``training.evaluate.evaluate_sequence`` next to the card's blob skinning and keep my mesh (the
same seeds). Nothing here is timed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core import Rigger  # noqa: E402
from canor_core.deform import weld_vertices  # noqa: E402
from canor_core.inference import MODELS_DIR, Normalization, surface_samples  # noqa: E402
from training.evaluate import card_test_clips, evaluate_sequence, run_test_sequences, target_frames  # noqa: E402


def query_features(rigger: Rigger, field, points: torch.Tensor) -> torch.Tensor:
    """The decoder's query features (its occupancy head's input) at points. (S, 3) -> (S, C)"""
    captured = []
    hook = rigger.model.decoder.norm_query.register_forward_hook(lambda m, i, out: captured.append(out[0]))
    try:
        with torch.no_grad():
            field(points)
    finally:
        hook.remove()
    features = torch.cat(captured).float()
    if len(features) != len(points):  # a field of several draws reads the head once a draw
        raise ValueError(f"expected a field of one draw: {len(features)} features for {len(points)} points")
    return features


def clip_rows(rigger: Rigger, seq, max_targets: int) -> tuple[np.ndarray, np.ndarray]:
    """Per welded vertex and target: (features (n, C), change of distance to the truth (n,))."""
    src = seq.frames[0]
    norm = Normalization.of_points(np.asarray(src.mesh.vertices))
    rig = rigger.rig(src.mesh, seed=0)
    ungated = rigger.tracker(rig, src.mesh.vertices, src.mesh.faces)
    skinned = rigger.tracker(rig, src.mesh.vertices, src.mesh.faces, iterations=0)
    feats, change = [], []
    copies = None
    for t in target_frames(len(seq.frames), max_targets):
        target = seq.frames[t]
        pose = rigger.pose_of(target.mesh, rig, seed=0)
        posed = rigger.posed_blobs(rig, pose).to("cpu")
        truth = cKDTree(norm.to_normalized(surface_samples(target.mesh, 200_000, 7)))
        d_keep = truth.query(norm.to_normalized(ungated(pose)))[0]
        p_skin = norm.to_normalized(skinned(pose))
        d_skin = truth.query(p_skin)[0]
        if copies is None:  # welded points, as the tracker welds them; the first copy of each
            copies = weld_vertices(norm.to_normalized(src.mesh.vertices), 1e-6)[0]
            first = np.unique(copies, return_index=True)[1]
        delta = np.bincount(copies, d_keep - d_skin) / np.bincount(copies)
        with torch.no_grad():
            field = rigger.field(rigger._decode(rig, posed, 1))
        feats.append(query_features(rigger, field, torch.as_tensor(p_skin[first], dtype=torch.float32)).numpy())
        change.append(delta)
    return np.concatenate(feats), np.concatenate(change)


def fit_trust(x: np.ndarray, change: np.ndarray, l2: float, steps: int = 300):
    """w, b minimizing mean(sigmoid(x w + b) * change) + l2 |w|^2 (x standardized inside)."""
    mean, std = x.mean(0), x.std(0) + 1e-6
    X = torch.as_tensor((x - mean) / std, dtype=torch.float64)
    y = torch.as_tensor(change / max(float(np.abs(change).mean()), 1e-12), dtype=torch.float64)
    w = torch.zeros(X.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.tensor(2.0, dtype=torch.float64, requires_grad=True)  # start near trusting everything
    opt = torch.optim.LBFGS([w, b], max_iter=steps, line_search_fn="strong_wolfe")

    def loss():
        opt.zero_grad()
        value = (torch.sigmoid(X @ w + b) * y).mean() + l2 * (w * w).sum()
        value.backward()
        return value
    opt.step(loss)
    w_, b_ = w.detach().float(), float(b.detach())
    mean_t, std_t = torch.as_tensor(mean, dtype=torch.float32), torch.as_tensor(std, dtype=torch.float32)
    return lambda feats: torch.sigmoid(((feats - mean_t) / std_t) @ w_ + b_)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="bundled model name (its card gives the test clips' scores)")
    parser.add_argument("--val-clips", type=int, default=12, help="clips to fit the trust on")
    parser.add_argument("--fit-split", choices=("val", "train"), default="val",
                        help="the split those clips are spread over (train: many motions; the model fitted them)")
    parser.add_argument("--l2", type=float, nargs="*", default=[1e-3, 1e-2])
    parser.add_argument("--max-targets", type=int, help="targets per clip (default: the card's)")
    parser.add_argument("--limit", type=int, help="first N test clips only")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rigger = Rigger.load(args.model)
    tests, max_targets = card_test_clips(args.model, rigger, args.max_targets, args.limit)
    val = run_test_sequences(rigger.metadata["train_config"], log=lambda *_: None, split=args.fit_split)
    val = [val[i] for i in np.linspace(0, len(val) - 1, min(args.val_clips, len(val))).round().astype(int)]
    xs, cs = [], []
    for seq in val:
        x, c = clip_rows(rigger, seq, max_targets)
        xs.append(x), cs.append(c)
        print(f"[{args.fit_split}] {seq.name}: {len(c)} rows, mean change {c.mean() * 1e4:+.2f}e-4", flush=True)
    x, c = np.concatenate(xs), np.concatenate(cs)
    card = json.loads((MODELS_DIR / f"{args.model}.json").read_text())["evaluation"]["sequences"]
    for l2 in args.l2:
        trust = fit_trust(x, c, l2)
        g = trust(torch.as_tensor(x)).numpy()
        print(f"\nl2 {l2}: on the validation rows, mean trust {g.mean():.3f}, change {c.mean() * 1e4:+.3f}e-4 "
              f"-> {(g * c).mean() * 1e4:+.3f}e-4 (to first order)")

        def gate(field, start, trust=trust):
            return trust(query_features(rigger, field, start))
        below, rows = 0, []
        for seq in tests:
            row = evaluate_sequence(rigger, seq, max_targets, methods=("keep_my_mesh",),
                                    tracker_options={"gate": gate})["keep_my_mesh"]
            skin, keep = card[seq.name]["blob_skinning"], card[seq.name]["keep_my_mesh"]
            worse = row["iou"] < skin["iou"] or row["cd_l1"] > skin["cd_l1"]
            below += worse
            rows.append((row["iou"], row["cd_l1"], keep["iou"], keep["cd_l1"], skin["iou"], skin["cd_l1"]))
            print(f"  {seq.name:34s} gated {row['iou']:.4f}/{row['cd_l1']:.5f}  card keep {keep['iou']:.4f}/"
                  f"{keep['cd_l1']:.5f}  skinning {skin['iou']:.4f}/{skin['cd_l1']:.5f}{'  below' if worse else ''}",
                  flush=True)
        m = np.mean(rows, axis=0)
        print(f"  mean: gated {m[0]:.4f}/{m[1]:.5f}, keep {m[2]:.4f}/{m[3]:.5f}, skinning {m[4]:.4f}/{m[5]:.5f}; "
              f"gated below skinning on {below} of {len(rows)} clips")
    return 0


if __name__ == "__main__":
    sys.exit(main())
