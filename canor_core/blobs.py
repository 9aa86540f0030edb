"""Blobs: the rig. A small typed container, its pose/identity split, and plain-data I/O."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch

from .errors import InputError

POSE_FIELDS = ("x", "r")
IDENTITY_FIELDS = ("s", "o", "f")


@dataclass
class Blobs:
    """A batch of blob sets, batch-first.

    Shapes (B batch, K blobs, C feature width, S = 1 or 3 radii):
        x (B, K, 3) centers, normalized space
        r (B, K, 4) unit quaternions (w, x, y, z), blob frame -> normalized space
        s (B, K, S) radii, positive
        o (B, K)    opacities in [0, 1]
        f (B, K, C) features
    """

    x: torch.Tensor
    r: torch.Tensor
    s: torch.Tensor
    o: torch.Tensor
    f: torch.Tensor

    def __post_init__(self) -> None:
        B, K = self.x.shape[:2]
        expected = {"x": (B, K, 3), "r": (B, K, 4), "o": (B, K)}
        for name, shape in expected.items():
            if tuple(getattr(self, name).shape) != shape:
                raise InputError(f"blob field {name} has shape {tuple(getattr(self, name).shape)}, "
                                 f"expected {shape}")
        if self.s.dim() != 3 or self.s.shape[:2] != (B, K) or self.s.shape[2] not in (1, 3):
            raise InputError(f"blob radii s have shape {tuple(self.s.shape)}, expected ({B}, {K}, 1 or 3)")
        if self.f.dim() != 3 or self.f.shape[:2] != (B, K):
            raise InputError(f"blob features f have shape {tuple(self.f.shape)}, expected ({B}, {K}, C)")

    @property
    def batch_size(self) -> int:
        return self.x.shape[0]

    @property
    def n_blobs(self) -> int:
        return self.x.shape[1]

    def pose(self) -> dict[str, torch.Tensor]:
        """The pose half B_P = (x, r)."""
        return {"x": self.x, "r": self.r}

    def identity(self) -> dict[str, torch.Tensor]:
        """The identity half B_I = (s, o, f)."""
        return {"s": self.s, "o": self.o, "f": self.f}

    @classmethod
    def combine(cls, pose_of: Blobs, identity_of: Blobs) -> Blobs:
        """Blobs with the pose (x, r) of one shape and the identity (s, o, f) of another.

        This is the training tuple of the paper (identity from frame M, pose from M') and
        the re-pose step at inference (identity of the rig, pose from the animator).
        """
        if pose_of.x.shape[:2] != identity_of.x.shape[:2]:
            raise InputError(f"cannot combine blob sets of shapes {tuple(pose_of.x.shape[:2])} "
                             f"and {tuple(identity_of.x.shape[:2])}")
        return cls(**pose_of.pose(), **identity_of.identity())

    @classmethod
    def mean(cls, sets: list[Blobs]) -> Blobs:
        """The mean of blob sets of the same shapes (e.g. one shape encoded from several draws
        of its surface samples): centres, opacities and features averaged, radii by their
        geometric mean, rotations by the normalized mean of their quaternions, each turned to
        the hemisphere of the first set's (q and -q are one rotation)."""
        if not sets:
            raise ValueError("the mean of no blob sets")
        if len(sets) == 1:
            return sets[0]
        stack = {f.name: torch.stack([getattr(b, f.name) for b in sets]) for f in fields(cls)}  # (D, B, K, ...)
        r = stack["r"]
        r = torch.where((r * r[:1]).sum(-1, keepdim=True) < 0, -r, r).mean(0)
        return cls(x=stack["x"].mean(0), r=r / r.norm(dim=-1, keepdim=True).clamp(min=1e-12),
                   s=stack["s"].log().mean(0).exp(), o=stack["o"].mean(0), f=stack["f"].mean(0))

    def with_pose(self, x: torch.Tensor, r: torch.Tensor) -> Blobs:
        return Blobs(x=x, r=r, **self.identity())

    def to(self, *args, **kwargs) -> Blobs:
        return Blobs(**{f.name: getattr(self, f.name).to(*args, **kwargs) for f in fields(self)})

    def detach(self) -> Blobs:
        return Blobs(**{f.name: getattr(self, f.name).detach() for f in fields(self)})

    def __getitem__(self, index) -> Blobs:
        """Select batch entries, keeping the batch dimension (an int gives a batch of one)."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        return Blobs(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    def to_numpy(self) -> dict[str, np.ndarray]:
        """Plain float32 arrays, one per field, batch dimension kept."""
        return {f.name: getattr(self, f.name).detach().cpu().numpy().astype(np.float32)
                for f in fields(self)}

    @classmethod
    def from_numpy(cls, data: dict[str, Any], device=None, dtype=torch.float32) -> Blobs:
        """Inverse of ``to_numpy`` / ``to_dict``; accepts arrays or nested lists."""
        missing = [f.name for f in fields(cls) if f.name not in data]
        if missing:
            raise InputError(f"blob data is missing fields {missing}")
        tensors = {}
        for f in fields(cls):
            try:
                array = np.asarray(data[f.name], dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise InputError(f"blob field {f.name} is not numeric: {exc}") from None
            if not np.all(np.isfinite(array)):
                raise InputError(f"blob field {f.name} contains NaN or infinite values")
            tensors[f.name] = torch.as_tensor(array, dtype=dtype, device=device)
        return cls(**tensors)

    def to_dict(self) -> dict[str, list]:
        """JSON-ready nested lists (for storing a rig in a .blend or a file)."""
        return {name: array.tolist() for name, array in self.to_numpy().items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any], device=None) -> Blobs:
        return cls.from_numpy(data, device=device)
