"""Checkpoints: one safetensors file whose header carries a JSON document.

The JSON (metadata key ``"canor"``) holds the format name and version, the model config,
and whatever the trainer adds (category, training data summary, metrics). Loading parses
JSON and raw tensors only: it never executes code. Every failure raises one
``CheckpointError`` naming the file and the problem.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors

from .config import CanorConfig
from .errors import CheckpointError, ConfigError
from .files import atomic_write_bytes
from .model import CanorModel

FORMAT_NAME = "canor-checkpoint"
FORMAT_VERSION = 1
METADATA_KEY = "canor"
MAX_HEADER_BYTES = 100 * 1024 * 1024  # safetensors' own limit; larger is not a checkpoint


def save_checkpoint(path: str | os.PathLike, model: CanorModel,
                    metadata: dict[str, Any] | None = None,
                    dtype: torch.dtype = torch.float32) -> Path:
    """Save a model's weights and config (plus JSON-serializable ``metadata``) atomically.

    ``dtype=torch.float16`` halves the file for shipping; weights load back as float32.
    """
    path = Path(path)
    document = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION,
                "config": model.cfg.to_dict(), "metadata": metadata or {}}
    tensors = {name: t.detach().to("cpu", dtype).contiguous() for name, t in model.state_dict().items()}
    return write_checkpoint(path, document, tensors)


def write_checkpoint(path: str | os.PathLike, document: dict[str, Any], tensors: dict[str, torch.Tensor]) -> Path:
    """Write a checkpoint's JSON document and raw tensors (``read_checkpoint``'s pair) atomically,
    the tensors as they are: e.g. a checkpoint's weights, byte for byte, with other metadata."""
    path = Path(path)
    try:
        header = json.dumps(document, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: metadata is not plain JSON: {exc}") from None
    atomic_write_bytes(path, save_safetensors(tensors, metadata={METADATA_KEY: header}))
    return path


def read_checkpoint(path: str | os.PathLike) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """The JSON document and raw tensors of a checkpoint, validated but not yet a model."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"{path}: not a file")
    data = path.read_bytes()
    if len(data) < 8:
        raise CheckpointError(f"{path}: file is empty or truncated ({len(data)} bytes), not a checkpoint")
    header_len = int.from_bytes(data[:8], "little")
    if header_len > MAX_HEADER_BYTES or 8 + header_len > len(data):
        raise CheckpointError(f"{path}: not a safetensors file (bad header length), or truncated")
    try:
        header = json.loads(data[8:8 + header_len])
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise CheckpointError(f"{path}: not a safetensors file (header is not JSON)") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{path}: not a safetensors file (header is not a JSON object)")
    meta = header.get("__metadata__") or {}
    if METADATA_KEY not in meta:
        raise CheckpointError(f"{path}: a safetensors file, but not a CANOR checkpoint "
                              f"(no '{METADATA_KEY}' entry in its metadata)")
    try:
        document = json.loads(meta[METADATA_KEY])
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path}: its CANOR metadata is not valid JSON ({exc})") from None
    if not isinstance(document, dict) or document.get("format") != FORMAT_NAME:
        raise CheckpointError(f"{path}: not a CANOR checkpoint (format is {document.get('format')!r})"
                              if isinstance(document, dict) else f"{path}: malformed CANOR metadata")
    version = document.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {version!r} is not supported "
                              f"(this canor_core reads up to version {FORMAT_VERSION}); update canor_core")
    try:
        tensors = load_safetensors(data)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: corrupt or truncated tensor data ({exc})") from None
    for name, t in tensors.items():
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise CheckpointError(f"{path}: weight {name!r} contains NaN or infinite values")
    return document, tensors


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu"
                    ) -> tuple[CanorModel, dict[str, Any]]:
    """Rebuild the model a checkpoint describes, in eval mode on ``device``.

    Returns the model and the checkpoint's metadata (the trainer's JSON, unchanged).
    """
    path = Path(path)
    document, tensors = read_checkpoint(path)
    try:
        cfg = CanorConfig.from_dict(document.get("config"))
    except (ConfigError, TypeError) as exc:
        raise CheckpointError(f"{path}: invalid model config ({exc})") from None
    model = CanorModel(cfg)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    wrong = sorted(n for n in set(expected) & set(tensors) if expected[n].shape != tensors[n].shape)
    if missing or unexpected or wrong:
        parts = [f"{label}: {names[:5]}{' ...' if len(names) > 5 else ''}"
                 for label, names in (("missing", missing), ("unexpected", unexpected),
                                      ("wrong shape", wrong)) if names]
        raise CheckpointError(f"{path}: weights do not match the config they were saved with ("
                              + "; ".join(parts) + ")")
    model.load_state_dict({n: t.to(expected[n].dtype) for n, t in tensors.items()})
    return model.to(device).eval(), document.get("metadata", {})
