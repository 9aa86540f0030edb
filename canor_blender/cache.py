"""Mesh-cache files and their names: pure Python, no bpy (tested without Blender).

PC2 (what Blender's Mesh Cache modifier plays): a little-endian header
``"POINTCACHE2\\0", int32 version 1, int32 n_verts, float32 start, float32 sampling,
int32 n_frames``, then float32 xyz per vertex per frame.
"""

from __future__ import annotations

import os
import re
import struct
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from canor_core.files import atomic_path

PC2_HEADER = struct.Struct("<12siiffi")
PC2_MAGIC = b"POINTCACHE2\0"


def write_pc2(path: str | os.PathLike, frames: np.ndarray, start: float, sampling: float = 1.0) -> Path:
    """Write a PC2 file atomically (a finished file or none). Shapes: frames (T, V, 3)"""
    frames = np.ascontiguousarray(frames, dtype="<f4")
    if frames.ndim != 3 or frames.shape[2] != 3 or frames.shape[0] < 1:
        raise ValueError(f"PC2 frames must be (frames, vertices, 3), got {frames.shape}")
    if not np.isfinite(frames).all():
        raise ValueError("PC2 frames contain NaN or infinite coordinates")
    header = PC2_HEADER.pack(PC2_MAGIC, 1, frames.shape[1], float(start), float(sampling), frames.shape[0])
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header)
            fh.write(frames.tobytes())
    return Path(path)


def read_pc2(path: str | os.PathLike) -> tuple[np.ndarray, float, float]:
    """-> frames (T, V, 3) float32, start, sampling."""
    data = Path(path).read_bytes()
    if len(data) < PC2_HEADER.size:
        raise ValueError(f"{path}: too short for a PC2 file")
    magic, version, n_verts, start, sampling, n_frames = PC2_HEADER.unpack_from(data)
    if magic != PC2_MAGIC or version != 1:
        raise ValueError(f"{path}: not a PC2 file")
    if len(data) != PC2_HEADER.size + 12 * n_verts * n_frames:
        raise ValueError(f"{path}: size does not match its header ({n_frames} frames of {n_verts} vertices)")
    frames = np.frombuffer(data, "<f4", offset=PC2_HEADER.size).reshape(n_frames, n_verts, 3)
    return frames.astype(np.float32), start, sampling


def safe_name(name: str) -> str:
    """A file-name-safe version of an object or file name."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "mesh"


def cache_path(folder: str | os.PathLike, blend_stem: str, object_name: str, rig_id: str, kind: str) -> Path:
    """Where a rig's cache lives. The rig's unique id is in the name, so two rigs (in one
    .blend or in two) never write to the same file. kind: "pc2" or "abc"."""
    return Path(folder) / f"{safe_name(blend_stem)}_{safe_name(object_name)}_{rig_id}.{kind}"


class Progress:
    """Prints headless progress at most every ``every`` seconds (and the last step)."""

    def __init__(self, what: str, total: int, printer: Callable[[str], None] = print, every: float = 1.0):
        self.what, self.total, self.printer, self.every = what, total, printer, every
        self._start = self._last = time.monotonic()

    def __call__(self, done: int) -> None:
        now = time.monotonic()
        if done < self.total and now - self._last < self.every:
            return
        self._last = now
        elapsed = now - self._start
        eta = elapsed / done * (self.total - done) if done else float("nan")
        self.printer(f"[canor] {self.what}: {done}/{self.total} frames, {elapsed:.1f} s, ETA {eta:.1f} s")
