"""Does fitting a rig's identity to its own rest mesh help the re-pose? (issue 10; dropped)

    python benchmarks/rest_refine.py animals --only Stag/ --limit 1 --steps 0 80 --lr 0.1

The user's mesh gives its inside/outside at rest for free, so a rig could be refined on it at
inference (test-time optimization, as auto-decoders do): a few Adam steps on the blobs' identity
features f (the pose x, r and the radii and opacities stay as encoded) against the BCE of the
decoded rest occupancy at points near the surface (Gaussian, σ = 0.02 of the longest side) and
uniform in the padded box, labelled by the exact winding number (libigl). Each refined rig is
then scored on the test protocol of the model's card (``training.evaluate.evaluate_sequence``,
``--targets`` targets a clip) beside its rest IoU (exact labels at ``rest_fit_points``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from canor_core import Rigger  # noqa: E402
from canor_core.blobs import Blobs  # noqa: E402
from canor_core.inference import rest_fit_points, surface_samples  # noqa: E402
from training.evaluate import evaluate_sequence, run_test_sequences  # noqa: E402
from training.geometry import winding_inside  # noqa: E402


class RefiningRigger(Rigger):
    """A Rigger whose ``rig`` refines the identity features on the rigged mesh's rest occupancy."""

    steps, lr, queries = 0, 0.1, 4096

    def rig(self, shape, seed: int = 0):
        rig = super().rig(shape, seed)
        if self.steps:
            rig.blobs = self._refined(rig, shape, seed)
        return rig

    def _refined(self, rig, mesh, seed: int) -> Blobs:
        norm, rng = rig.normalization, np.random.default_rng(seed + 77)
        surface = surface_samples(mesh, 8192, seed + 78)[:, :3]
        near = surface + rng.normal(0.0, 0.02 * norm.extent, surface.shape)
        uniform = rest_fit_points(np.asarray(mesh.vertices), np.asarray(mesh.faces), 8192, seed=seed + 79)[0]
        points = np.concatenate([near, uniform])
        q = torch.as_tensor(norm.to_normalized(points), dtype=torch.float32)
        y = torch.as_tensor(winding_inside(mesh, points), dtype=torch.float32)
        b = rig.blobs
        f = torch.nn.Parameter(b.f.detach().clone())
        opt = torch.optim.Adam([f], lr=self.lr)
        samples = torch.from_numpy(np.ascontiguousarray(rig.points, np.float32))[None]
        features, g = self.features(rig), torch.Generator().manual_seed(seed)
        for _ in range(self.steps):
            blobs = Blobs(x=b.x, r=b.r, s=b.s, o=b.o, f=f)
            decoded = self.model.decode(blobs, features, source=(samples, blobs))
            pick = torch.randint(len(q), (self.queries,), generator=g)
            logits = self.model.occupancy(decoded["tokens"], q[pick][None], local=decoded["local"])[0]
            loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, y[pick])
            opt.zero_grad()
            loss.backward()
            opt.step()
        return Blobs(x=b.x, r=b.r, s=b.s, o=b.o, f=f.detach().clone())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="bundled model name or checkpoint path")
    parser.add_argument("--steps", type=int, nargs="+", default=[0, 80], help="refinement steps to compare")
    parser.add_argument("--lr", type=float, default=0.1)
    parser.add_argument("--only", default="", help="only the test clips whose name contains this")
    parser.add_argument("--limit", type=int, default=None, help="at most this many clips")
    parser.add_argument("--targets", type=int, default=4, help="targets a clip (the cards' --max-targets)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rigger = RefiningRigger.load(args.model)
    rigger.lr = args.lr
    sequences = [s for s in run_test_sequences(rigger.metadata["train_config"], log=lambda *_: None)
                 if args.only in s.name][:args.limit]
    print("| steps | clip | rest IoU | decoded IoU / CD-L1 | blob skinning IoU | keep my mesh IoU / CD-L1 |")
    print("|---|---|---|---|---|---|")
    for steps in args.steps:
        rigger.steps = steps
        for seq in sequences:
            t0 = time.perf_counter()
            mesh = seq.frames[0].mesh
            points = rest_fit_points(np.asarray(mesh.vertices), np.asarray(mesh.faces), seed=5)[0]
            rest = rigger.rest_iou(rigger.rig(mesh), points, winding_inside(mesh, points))
            row = evaluate_sequence(rigger, seq, args.targets, methods=("canor", "blob_skinning", "keep_my_mesh"))
            dec, skin, keep = row["canor"], row["blob_skinning"], row["keep_my_mesh"]
            print(f"| {steps} | {seq.name} | {rest:.4f} | {dec['iou']:.4f} / {dec['cd_l1']:.4f} | {skin['iou']:.4f} | "
                  f"{keep['iou']:.4f} / {keep['cd_l1']:.5f} |", flush=True)
            print(f"{seq.name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
