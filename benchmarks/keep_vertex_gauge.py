"""Where does keep my mesh's correction help, vertex by vertex, and can the tracker tell?

    python benchmarks/keep_vertex_gauge.py animals --clips Stag/Eating Stag/Idle_HitReact2

Real test clips are animated meshes of one topology, so every source vertex has a true place in
each target frame. Per test clip (the card's split and targets, ``card_test_clips``), each target
is re-posed by blob skinning and by the tracker as the add-on runs it (the rest field subtracted,
every vertex queried), and each vertex's distance to the true target surface (200,000 samples) is
measured for both. Prints, per clip, the mean change (keep my mesh minus skinning, in 1e-4
normalized units; negative: the correction brought the mesh closer), and per quantity the
tracker knows at a vertex (its rest error, the raw and the residual pull, the blobs' spread, how
far the blobs moved it, the decoded logit and gradient norm at the skinned vertex, the
correction's length, the change of strain it makes: ``SurfaceTracker.strain_tolerance``, the
mesh's local thickness at the vertex at rest: ``local_thickness``), the
mean change in each fifth of the corrected vertices. A quantity that
could gate the correction has fifths of opposite sign on every clip alike. ``--by-blob``: the
mean change per blob instead (vertices by the blob whose kernel leads them at rest), and per blob
the share of clips on which it has its more frequent sign: a blob (a part, as the codebook reads
it on every shape) whose correction always hurts could be gated.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core import Rigger  # noqa: E402
from canor_core.deform import SurfaceTracker, _blob_motions, blend_spread, local_thickness  # noqa: E402
from canor_core.inference import Normalization, surface_samples  # noqa: E402
from training.evaluate import SPLITS, card_test_clips, target_frames  # noqa: E402

QUANTITIES = ("rest_err", "raw", "resid", "spread", "moved", "logit", "grad", "corr", "strain", "thick")


def clip_rows(rigger: Rigger, seq, max_targets: int) -> dict[str, np.ndarray]:
    """Per vertex and target (concatenated): the quantities and both distances to the truth."""
    src = seq.frames[0]
    norm = Normalization.of_points(np.asarray(src.mesh.vertices))
    rig = rigger.rig(src.mesh, seed=0)
    track = rigger.tracker(rig, src.mesh.vertices, src.mesh.faces, max_queries=10**9)  # the add-on's, all queried
    probe = SurfaceTracker(norm.to_normalized(src.mesh.vertices), src.mesh.faces, rig.blobs, c=rigger.cfg.kernel_c,
                           max_queries=10**9, strain_tolerance=1.0)  # the gate's edges, for the strain column
    with torch.no_grad():
        probe.set_rest_field(rigger.field(rigger._decode(rig, rigger.posed_blobs(rig, None), 1)))
    first = np.unique(probe.copies, return_index=True)[1]  # a vertex of each welded point
    thick = local_thickness(probe.points.numpy(), probe.faces.numpy())[probe.copies]  # at rest, welded
    rows = []
    for t in target_frames(len(seq.frames), max_targets):
        target = seq.frames[t]
        pose = rigger.pose_of(target.mesh, rig, seed=0)
        posed = rigger.posed_blobs(rig, pose).to("cpu")
        with torch.no_grad():
            field = rigger.field(rigger._decode(rig, posed, 1))
        p = probe.skin(posed)
        raw = probe._pull(field, p)
        A = _blob_motions(probe.rest, posed)[0][0]
        resid = raw - torch.einsum("sij,sj->si", torch.einsum("sk,kij->sij", probe.weights, A.to(p)),
                                   probe.rest_pull)
        q = p.clone().requires_grad_(True)
        with torch.enable_grad():
            logit = field(q)
            (grad,) = torch.autograd.grad(logit.sum(), q)
        kept = norm.to_normalized(track(pose))
        skinned = probe._unweld(p)
        truth = cKDTree(norm.to_normalized(surface_samples(target.mesh, 200_000, 7)))
        c = probe.copies
        rows.append({"blob": probe.weights.argmax(-1).numpy()[c],
                     "rest_err": probe.rest_pull.norm(dim=-1).numpy()[c], "raw": raw.norm(dim=-1).numpy()[c],
                     "resid": resid.norm(dim=-1).numpy()[c],
                     "spread": blend_spread(probe.points, probe.weights, probe.rest, posed, p).numpy()[c],
                     "moved": (p - probe.points).norm(dim=-1).numpy()[c], "logit": logit.detach().numpy()[c],
                     "grad": grad.norm(dim=-1).numpy()[c], "corr": np.linalg.norm(kept - skinned, axis=1),
                     "strain": (probe._strain(torch.as_tensor(kept[first], dtype=torch.float32))
                                - probe._strain(p)).numpy()[c],
                     "thick": thick, "d_skin": truth.query(skinned)[0], "d_keep": truth.query(kept)[0]})
    return {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="bundled model name or checkpoint path")
    parser.add_argument("--clips", nargs="*", help="only the clips whose name contains one of these")
    parser.add_argument("--max-targets", type=int, help="targets per clip (default: the card's)")
    parser.add_argument("--split", choices=SPLITS, default="test",
                        help="the card's test clips, or the run's validation, spare or training clips")
    parser.add_argument("--by-blob", action="store_true", help="the change per blob, not per quantity")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rigger = Rigger.load(args.model)
    sequences, max_targets = card_test_clips(args.model, rigger, args.max_targets, None, args.clips, args.split)
    if not sequences:
        parser.error(f"no {args.split} clip to measure (see --clips)")
    print(f"{args.model}: change of the distance to the true surface, keep my mesh - skinning, 1e-4 units; "
          + ("per clip, its mean | per blob" if args.by_blob
             else "per quantity, its fifths of the corrected vertices (low to high)"))
    per_blob = []
    for seq in sequences:
        r = clip_rows(rigger, seq, max_targets)
        delta = (r["d_keep"] - r["d_skin"]) * 1e4
        moved = r["corr"] > 1e-4
        if args.by_blob:
            per_blob.append([delta[r["blob"] == k].mean() if (r["blob"] == k).any() else np.nan
                             for k in range(rigger.cfg.n_blobs)])
            print(f"{seq.name:28s} {delta.mean():+6.2f} |" + " ".join(f"{v:+6.1f}" for v in per_blob[-1]), flush=True)
            continue
        print(f"\n{seq.name}: mean {delta.mean():+.2f}, corrected vertices {moved.mean():.0%}")
        for name in QUANTITIES:
            x, y = r[name][moved], delta[moved]
            edges = np.quantile(x, np.linspace(0, 1, 6))
            fifths = [y[(x >= lo) & (x <= hi)].mean() for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
            print(f"  {name:8s} " + " ".join(f"{v:+7.2f}" for v in fifths)
                  + f"   (edges {' '.join(f'{e:.3g}' for e in edges)})")
    if args.by_blob:
        a = np.array(per_blob)
        agree = [max(np.mean(a[:, k] > 0), np.mean(a[:, k] < 0)) for k in range(a.shape[1])]
        print(f"{'sign agreement':28s}        |" + " ".join(f"{v:6.2f}" for v in agree))
    return 0


if __name__ == "__main__":
    sys.exit(main())
