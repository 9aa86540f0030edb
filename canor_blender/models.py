"""Model lookup for the add-on; canor_core (and torch) are imported on first use only."""

from __future__ import annotations

import os
from pathlib import Path

_LOADED: dict[tuple[str, float], object] = {}


def bundled_names() -> list[str]:
    try:
        from canor_core.inference import bundled_models
    except ImportError:  # torch missing: the add-on still registers and says so on use
        return []
    return list(bundled_models())


def get_rigger(ref: str):
    """A loaded ``canor_core.Rigger`` for a bundled name or a checkpoint path (cached per
    file and modification time, so a retrained checkpoint is picked up)."""
    from canor_core.inference import Rigger, resolve_model

    path = resolve_model(ref)
    key = (str(Path(path).resolve()), os.path.getmtime(path) if os.path.exists(path) else 0.0)
    if key not in _LOADED:
        _LOADED.clear()  # one model in memory at a time
        _LOADED[key] = Rigger.load(path)
    return _LOADED[key]
