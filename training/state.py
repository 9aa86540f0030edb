"""Resumable training state as safetensors + JSON (no pickle: loading never runs code).

The optimizer's per-parameter tensors and the torch RNG go into the tensor file; step,
scheduler, sampler RNG and optimizer hyper-parameters into its JSON metadata. Python's JSON
writes floats by repr, so a resumed run continues bit for bit.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors

from canor_core.errors import CheckpointError
from canor_core.files import atomic_write_bytes

KEY = "canor_train_state"


def save_train_state(path: Path, optimizer: torch.optim.Optimizer, extra: dict[str, Any]) -> None:
    opt = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {"torch_rng": torch.get_rng_state()}
    scalars: dict[str, dict[str, Any]] = {}
    for idx, state in opt["state"].items():
        for name, value in state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"opt.{idx}.{name}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(idx), {})[name] = value
    doc = {"param_groups": opt["param_groups"], "scalars": scalars, "extra": extra}
    atomic_write_bytes(Path(path), save_safetensors(tensors, metadata={KEY: json.dumps(doc)}))


def read_train_state(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """A training state file's tensors and JSON document, read without restoring anything."""
    path = Path(path)
    try:
        data = path.read_bytes()
        tensors = load_safetensors(data)
        header = json.loads(data[8:8 + int.from_bytes(data[:8], "little")])
        return tensors, json.loads(header["__metadata__"][KEY])
    except (OSError, SafetensorError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: not a readable training state ({exc})") from None


def load_train_state(path: Path, optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """Restore the optimizer and torch RNG in place; returns the ``extra`` saved with them."""
    tensors, doc = read_train_state(path)
    state: dict[int, dict[str, Any]] = {}
    for name, tensor in tensors.items():
        if name.startswith("opt."):
            _, idx, key = name.split(".", 2)
            state.setdefault(int(idx), {})[key] = tensor
    for idx, values in doc["scalars"].items():
        state.setdefault(int(idx), {}).update(values)
    optimizer.load_state_dict({"state": state, "param_groups": doc["param_groups"]})
    torch.set_rng_state(tensors["torch_rng"])
    return doc["extra"]
