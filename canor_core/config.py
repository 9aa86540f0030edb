"""The model's hyper-parameters: one dataclass, saved inside every checkpoint."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from .errors import ConfigError

RADIUS_MODES = ("single", "per_axis")


@dataclass(frozen=True)
class CanorConfig:
    """Everything needed to rebuild a CANOR network; a checkpoint stores it as JSON.

    The defaults are the project's standard size: small enough to decode a 64³ preview
    interactively on a laptop CPU, large enough to learn a category.
    """

    n_blobs: int = 16  # n_b, an upper bound on the parts a category needs (paper: 8-24)
    # d, width of point features, blob features and decoder tokens. Occupancy queries cost
    # about d·512 multiply-adds each (cross-attention to the 8³ grid); 96 keeps a 64³
    # preview under 0.3 s on 2 CPU cores (benchmarks/inference.py), 128 does not.
    dim: int = 96
    n_heads: int = 4  # attention heads in every attention block
    n_points: int = 2048  # n_p, surface samples fed to the encoder
    encoder_blocks: int = 2  # PointTransformer blocks at full resolution (the encoder's cost)
    knn: int = 16  # k, neighbours of each point in vector attention
    decoder_layers: int = 4  # each layer: self-attention (+ cross-attention to F) + MLP
    grid_res: int = 8  # the blob feature volume is grid_res³ tokens (paper: 8)
    half_extent: float = 0.75  # h, the decoder volume is the cube [-h, h]³ (normalized space)
    radius_mode: str = "single"  # "single": one radius per blob (paper); "per_axis": three
    identity_conditioning: bool = True  # decoder cross-attends to point features (ablation: off)
    pe_freqs: int = 6  # octaves of the sin/cos positional encoding γ
    kernel_c: float = 1.0  # softness c of the blob kernel exp(-c |local|²)
    init_radius: float = 0.12  # radius a freshly initialized blob starts near (normalized units)
    mlp_ratio: int = 2  # hidden width of transformer MLPs, as a multiple of dim
    # Deviation from the paper (0 = the paper's decoder): each occupancy query also attends to
    # its local_k nearest source points, carried to the pose by the blobs (blob skinning),
    # with their point features, so surface detail need not pass through the 8³ grid.
    local_k: int = 0
    local_scale: float = 0.05  # length unit of the query-to-point offsets of the local path
    # Octaves of γ(local) in the augmented blob features (None: pe_freqs). local is in units
    # of the radius, so high octaves make the loss very steep in s.
    augment_freqs: int | None = None
    # Deviation from the paper (False = points only): surface samples carry their unit normals
    # (channels 3:6 of every point array the model reads). The encoder embeds them with γ(p),
    # and the local path reads each neighbour's normal and the query's signed distance to its
    # tangent plane, so the decoder need not infer the surface's side from point spacing.
    point_normals: bool = False
    # Deviation from the paper (False = γ of the attended points' positions): each blob's
    # rotation head reads γ of the attended points relative to the blob's attention centroid,
    # W · γ(P − centroid), so a part read at a new place (a body lying down) reads as it did.
    relative_rotation: bool = False

    def __post_init__(self) -> None:
        positive = ("n_blobs", "dim", "n_heads", "n_points", "encoder_blocks", "knn",
                    "grid_res", "pe_freqs", "mlp_ratio")
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"config field {name!r} must be a positive integer, got {value!r}")
        if not isinstance(self.decoder_layers, int) or self.decoder_layers < 0:
            raise ConfigError(f"config field 'decoder_layers' must be >= 0, got {self.decoder_layers!r}")
        if self.dim % self.n_heads:
            raise ConfigError(f"dim ({self.dim}) must be divisible by n_heads ({self.n_heads})")
        if self.radius_mode not in RADIUS_MODES:
            raise ConfigError(f"radius_mode must be one of {RADIUS_MODES}, got {self.radius_mode!r}")
        if not self.half_extent > 0 or not self.init_radius > 0 or not self.kernel_c > 0:
            raise ConfigError("half_extent, init_radius and kernel_c must be positive")
        local_k_ok = isinstance(self.local_k, int) and not isinstance(self.local_k, bool)
        if not local_k_ok or not 0 <= self.local_k <= self.n_points:
            raise ConfigError(f"local_k must be an integer in [0, n_points], got {self.local_k!r}")
        if not self.local_scale > 0:
            raise ConfigError("local_scale must be positive")
        if self.augment_freqs is not None and (not isinstance(self.augment_freqs, int) or self.augment_freqs < 0):
            raise ConfigError(f"augment_freqs must be None or an integer >= 0, got {self.augment_freqs!r}")
        if not isinstance(self.point_normals, bool):
            raise ConfigError(f"point_normals must be true or false, got {self.point_normals!r}")
        if not isinstance(self.relative_rotation, bool):
            raise ConfigError(f"relative_rotation must be true or false, got {self.relative_rotation!r}")
        if self.knn > self.n_points:
            raise ConfigError(f"knn ({self.knn}) cannot exceed n_points ({self.n_points})")

    @property
    def radius_dims(self) -> int:
        return 1 if self.radius_mode == "single" else 3

    @property
    def pe_dim(self) -> int:
        """Width of γ(p) for a 3-D point: the point itself plus sin and cos per octave."""
        return 3 + 3 * 2 * self.pe_freqs

    @property
    def point_channels(self) -> int:
        """Channels of a surface sample: xyz, then the unit normal when ``point_normals``."""
        return 6 if self.point_normals else 3

    @property
    def augment_octaves(self) -> int:
        return self.pe_freqs if self.augment_freqs is None else self.augment_freqs

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CanorConfig:
        if not isinstance(data, dict):
            raise ConfigError(f"a model config must be a JSON object, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown config fields {unknown}; known fields: {sorted(known)}")
        return cls(**data)

    def replace(self, **changes: Any) -> CanorConfig:
        return dataclasses.replace(self, **changes)


PRESETS: dict[str, CanorConfig] = {
    # Unit tests: trains and decodes in seconds on one CPU core.
    "test": CanorConfig(n_blobs=4, dim=32, n_heads=2, n_points=256, encoder_blocks=1, knn=8,
                        decoder_layers=1, grid_res=8, pe_freqs=4),
    # CPU training in minutes to an hour on 2 cores.
    "tiny": CanorConfig(n_blobs=16, dim=64, n_heads=4, n_points=1024, encoder_blocks=2, knn=12,
                        decoder_layers=2),
    # The project's standard model (the dataclass defaults).
    "base": CanorConfig(),
    # Paper-scale depth (8 attention layers); train it on a GPU.
    "large": CanorConfig(n_blobs=24, dim=256, n_heads=8, encoder_blocks=4, decoder_layers=8),
}
