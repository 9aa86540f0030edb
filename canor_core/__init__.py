"""CANOR: category-agnostic neural object rigging (CVPR 2025), model and inference.

Public API::

    from canor_core import Rigger
    rigger = Rigger.load("quadruped")             # a bundled model, or a checkpoint path
    rig = rigger.rig(mesh, seed=0)                # blobs of a mesh, object space in and out
    mesh = rigger.repose(rig, pose)               # decoded, marching-cubes mesh
    move = rigger.tracker(rig, verts, faces)      # or the user's own mesh, re-posed
    verts_posed = move(pose)

This package never imports ``bpy`` or ``training``; torch is its only heavy dependency.
"""

from .blobs import Blobs
from .checkpoint import load_checkpoint, save_checkpoint
from .config import PRESETS, CanorConfig
from .errors import CanorError, CheckpointError, ConfigError, InputError
from .inference import Normalization, Pose, Rig, Rigger, bundled_models, load
from .model import CanorModel

__all__ = [
    "Blobs", "CanorConfig", "CanorError", "CanorModel", "CheckpointError", "ConfigError",
    "InputError", "Normalization", "bundled_models", "PRESETS", "Pose", "Rig", "Rigger", "load", "load_checkpoint",
    "save_checkpoint",
]
__version__ = "0.1.0"
