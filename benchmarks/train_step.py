"""Training-step benchmark: seconds per step and pairs per second, per preset, fp32 and bf16.

    python benchmarks/train_step.py                         # tiny and base, fp32 and bf16 autocast
    python benchmarks/train_step.py --preset tiny --model local_k=8 --steps 10

One full optimizer step (forward of source and target, BCE + L_vox, backward, AdamW) on
random point clouds and queries, each variant measured interleaved with the others in the
same run (the machine is shared: compare the ratios, not the seconds). bf16 is CPU autocast;
on a CPU with AMX-BF16 its matmuls run several times faster than fp32, the rest of a step
(elementwise work, gathers, softmax) does not.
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

from canor_core import PRESETS, CanorModel  # noqa: E402
from training.losses import canor_loss  # noqa: E402
from training.train import TRAIN_PRESETS  # noqa: E402


def make_step(preset: str, model_overrides: dict, bf16: bool, batch: int, queries: int, seed: int = 0):
    torch.manual_seed(seed)
    cfg = PRESETS[preset].replace(**model_overrides)
    model = CanorModel(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(seed)
    src = torch.rand(batch, cfg.n_points, 3, generator=g) - 0.5
    tgt = src + 0.02 * torch.randn(batch, cfg.n_points, 3, generator=g)
    q = (torch.rand(batch, queries, 3, generator=g) * 2 - 1) * cfg.half_extent
    occ = (q.norm(dim=-1) < 0.3).float()
    grid = torch.rand(batch, cfg.grid_res ** 3, generator=g)

    def step() -> float:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = model(src, tgt, q)
        out = {k: (v.float() if isinstance(v, torch.Tensor) else v) for k, v in out.items()}
        loss = canor_loss(out, occ, grid, 0.1)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return float(loss)

    return step, model.num_parameters()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", action="append", choices=sorted(PRESETS), help="default: tiny and base")
    parser.add_argument("--model", nargs="*", default=[], help="CanorConfig overrides, e.g. local_k=8")
    parser.add_argument("--steps", type=int, default=6, help="timed steps per variant (after 2 warm-up steps)")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    overrides = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.model)}
    presets = args.preset or ["tiny", "base"]
    variants = {}
    for preset in presets:
        train = TRAIN_PRESETS.get(preset, TRAIN_PRESETS["tiny"])
        batch, queries = train.get("batch_size", 8), train.get("n_queries", 1024)
        if preset == "base":
            batch, queries = 8, 1024  # the CPU-sized batch, as the measurement
        for bf16 in (False, True):
            step, n = make_step(preset, overrides, bf16, batch, queries)
            for _ in range(2):
                step()
            variants[(preset, bf16)] = {"step": step, "times": [], "batch": batch, "params": n}
    for _ in range(args.steps):  # interleaved, so load changes hit every variant alike
        for v in variants.values():
            t = time.perf_counter()
            v["step"]()
            v["times"].append(time.perf_counter() - t)
    print(f"{args.threads} threads, {args.steps} steps per variant, model overrides {overrides or 'none'}")
    print("| preset | params | precision | s / step | pairs / s | × fp32 |")
    print("|---|---|---|---|---|---|")
    for (preset, bf16), v in variants.items():
        t = float(np.median(v["times"]))
        base = float(np.median(variants[(preset, False)]["times"]))
        print(f"| {preset} | {v['params']:,} | {'bf16 autocast' if bf16 else 'fp32'} | {t:.3f} | "
              f"{v['batch'] / t:.1f} | {base / t:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
