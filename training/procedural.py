"""Procedural categories: seeded identities and motions with exact occupancy.

Three categories of different character, none needing a download:

* ``quadruped``: body, four two-segment legs, neck, head and tail, smoothly blended so the
  joints bend like skin; walk, trot and idle motions with head nods and tail wags.
* ``fish``: a tapered body with a dorsal fin and a tail fin that bends along its whole
  length with a travelling wave (non-rigid, no joints at all).
* ``laptop``: a rigid base and a lid on a hinge; the lid opens and closes, and when closed
  it vanishes into the base from the outside view.

Every shape is a signed distance function in torch (negative inside, object units, Z up),
so the occupancy of any point is exact. Identities and sequences are drawn from seeded
generators: the same (category, identity, sequence) indices give the same shapes anywhere.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np
import torch

from canor_core.shapes import capsule_sdf, smooth_union


def box_sdf(p: torch.Tensor, half: tuple[float, float, float], radius: float = 0.0) -> torch.Tensor:
    """Signed distance to an axis-aligned box centered at the origin (rounded by radius)."""
    q = p.abs() - torch.tensor(half, dtype=p.dtype) + radius
    return q.clamp_min(0).norm(dim=-1) + q.max(dim=-1).values.clamp_max(0) - radius


def _rot_x(a: float) -> torch.Tensor:
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=torch.float64)


def _vec(*v) -> torch.Tensor:
    return torch.tensor(v, dtype=torch.float64)


def part_frame(a: np.ndarray, b: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """A rigid frame (4, 4) at a with x along a -> b, z along (a -> b) x ref, y = z x x."""
    x = (b - a) / np.linalg.norm(b - a)
    z = np.cross(x, ref)
    z /= np.linalg.norm(z)
    frame = np.eye(4)
    frame[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    frame[:3, 3] = a
    return frame


@dataclass(frozen=True)
class SequenceSpec:
    identity: int
    sequence: int
    n_frames: int


class Category:
    """A family of shapes: seeded identity parameters (``identity_ranges``), sequences and
    their poses (``sequence_params``, ``pose_params``), and ``sdf(points, identity, pose)``."""

    name = "category"
    n_sequences = 3  # sequences per identity
    frame_range = (12, 40)  # frames per sequence are drawn in this range

    def rng(self, *key: int) -> np.random.Generator:
        # crc32, not hash(): str hashes change between processes.
        return np.random.default_rng([zlib.crc32(self.name.encode()), *key])

    identity_ranges: dict[str, tuple[float, float]] = {}  # identity parameter -> (low, high)

    def identity_params(self, identity: int) -> dict:
        r = self.rng(identity)
        return {name: float(r.uniform(lo, hi)) for name, (lo, hi) in self.identity_ranges.items()}

    def sequence_params(self, identity: int, sequence: int) -> dict:
        raise NotImplementedError

    def pose_params(self, seq: dict, t: int) -> dict:
        raise NotImplementedError

    def sdf(self, p: torch.Tensor, ident: dict, pose: dict) -> torch.Tensor:
        raise NotImplementedError

    def parts(self, ident: dict, pose: dict) -> dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """The shape's parts as segments: name -> (start a, end b, reference axis). A part's
        frame (``part_frame``) has its x axis along a -> b and its z axis normal to the axis
        and the reference; the part moves rigidly with that frame (per segment, for bending
        bodies). Ground truth for blob sanity: where a blob sits on its part."""
        raise NotImplementedError

    def frame_parts(self, identity: int, sequence: int, t: int) -> tuple[list[str], np.ndarray, np.ndarray]:
        """One frame's parts: names, segments (P, 2, 3) and frames (P, 4, 4), object space."""
        ident = self.identity_params(identity)
        parts = self.parts(ident, self.pose_params(self.sequence_params(identity, sequence), t))
        segments = np.stack([torch.stack([a, b]).numpy() for a, b, _ in parts.values()])
        frames = np.stack([part_frame(a.numpy(), b.numpy(), ref.numpy()) for a, b, ref in parts.values()])
        return list(parts), segments, frames

    def sequence_spec(self, identity: int, sequence: int) -> SequenceSpec:
        lo, hi = self.frame_range
        n = int(self.rng(identity, sequence, 7).integers(lo, hi + 1))
        return SequenceSpec(identity, sequence, n)

    def frame_sdf(self, identity: int, sequence: int, t: int):
        """The SDF of one frame as a function of object-space points (..., 3) -> (...)."""
        ident = self.identity_params(identity)
        pose = self.pose_params(self.sequence_params(identity, sequence), t)

        def sdf(p: torch.Tensor) -> torch.Tensor:
            return self.sdf(p.to(torch.float64), ident, pose).to(p.dtype)
        return sdf


class Quadruped(Category):
    name = "quadruped"

    identity_ranges = {  # each drawn uniformly, in this order
        "body_len": (0.34, 0.52),
        "body_r": (0.08, 0.13),
        "leg_len": (0.2, 0.34),
        "knee": (0.4, 0.6),
        "leg_r": (0.028, 0.045),
        "neck_len": (0.12, 0.22),
        "neck_r": (0.035, 0.06),
        "head_len": (0.08, 0.16),
        "head_r": (0.045, 0.075),
        "tail_len": (0.08, 0.22),
        "tail_r": (0.012, 0.025),
        "width": (0.06, 0.1),
        "neck_angle": (0.6, 1.1),
    }

    def sequence_params(self, identity: int, sequence: int) -> dict:
        r = self.rng(identity, sequence)
        gait = ("walk", "trot", "idle")[sequence % 3]
        return {"gait": gait, "phase0": float(r.uniform(0, 2 * math.pi)),
                "speed": float(r.uniform(0.25, 0.45)), "swing": float(r.uniform(0.25, 0.55)),
                "nod": float(r.uniform(0.1, 0.45)), "wag": float(r.uniform(0.2, 0.8)),
                "nod_speed": float(r.uniform(0.15, 0.35))}

    def pose_params(self, seq: dict, t: int) -> dict:
        phase = seq["phase0"] + seq["speed"] * t
        # Leg phase offsets: walk is a four-beat gait, trot moves diagonal pairs together.
        offsets = {"walk": (0.0, math.pi, 0.5 * math.pi, 1.5 * math.pi),
                   "trot": (0.0, math.pi, math.pi, 0.0), "idle": (0.0, 0.0, 0.0, 0.0)}[seq["gait"]]
        swing = 0.0 if seq["gait"] == "idle" else seq["swing"]
        hips = [swing * math.sin(phase + o) for o in offsets]
        knees = [swing * 1.2 * max(0.0, math.sin(phase + o + 0.5 * math.pi)) for o in offsets]
        slow = seq["phase0"] + seq["nod_speed"] * t
        return {"hips": hips, "knees": knees, "nod": seq["nod"] * math.sin(slow),
                "wag": seq["wag"] * math.sin(2.3 * slow), "bob": 0.01 * math.sin(2 * phase)}

    def capsules(self, ident: dict, pose: dict) -> dict[str, tuple[torch.Tensor, torch.Tensor, float]]:
        """name -> (a, b, radius) of each capsule, in the order the SDF blends them."""
        L, R = ident["body_len"], ident["body_r"]
        z0 = ident["leg_len"] + pose["bob"]  # body height: feet near z = 0 at rest
        front, back = _vec(L / 2, 0, z0), _vec(-L / 2, 0, z0)
        caps = {"body": (back, front, R)}
        w, thigh = ident["width"], ident["leg_len"] * ident["knee"]
        shin = ident["leg_len"] - thigh
        legs = ("front_left", "front_right", "hind_left", "hind_right")
        for i, (x, y) in enumerate([(L / 2, w), (L / 2, -w), (-L / 2, w), (-L / 2, -w)]):
            hip = _vec(x * 0.85, y, z0 - 0.3 * R)
            a = pose["hips"][i]
            knee = hip + thigh * _vec(math.sin(a), 0, -math.cos(a))
            b = a - pose["knees"][i] * (1 if i < 2 else -1)  # front knees bend back, hind forward
            foot = knee + shin * _vec(math.sin(b), 0, -math.cos(b))
            caps[f"{legs[i]}_thigh"] = (hip, knee, ident["leg_r"] * 1.15)
            caps[f"{legs[i]}_shin"] = (knee, foot, ident["leg_r"])
        na = ident["neck_angle"] + pose["nod"] * 0.5
        neck_base = front + _vec(0.3 * R, 0, 0.2 * R)
        neck_top = neck_base + ident["neck_len"] * _vec(math.cos(na), 0, math.sin(na))
        ha = pose["nod"] - 0.2
        head_tip = neck_top + ident["head_len"] * _vec(math.cos(ha), 0, math.sin(ha))
        caps["neck"] = (neck_base, neck_top, ident["neck_r"])
        caps["head"] = (neck_top, head_tip, ident["head_r"])
        tail_base = back - _vec(0.6 * R, 0, -0.3 * R)
        wag = pose["wag"]
        tail_tip = tail_base + ident["tail_len"] * _vec(-math.cos(wag) * 0.8, math.sin(wag) * 0.8, 0.6)
        caps["tail"] = (tail_base, tail_tip, ident["tail_r"])
        return caps

    def sdf(self, p: torch.Tensor, ident: dict, pose: dict) -> torch.Tensor:
        parts = [capsule_sdf(p, a, b, r) for a, b, r in self.capsules(ident, pose).values()]
        return smooth_union(torch.stack(parts, dim=-1), 0.025)

    def parts(self, ident: dict, pose: dict) -> dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        # Every joint turns about y but the tail's, which swings sideways too: y stays off its axis.
        return {name: (a, b, _vec(0, 1, 0)) for name, (a, b, _) in self.capsules(ident, pose).items()}


class Fish(Category):
    name = "fish"
    n_spine = 20  # spheres along the spine, blended into one smooth body

    identity_ranges = {  # each drawn uniformly, in this order
        "length": (0.7, 1.0),
        "girth": (0.08, 0.14),
        "flat": (0.55, 0.85),
        "head_pos": (0.2, 0.35),
        "fin_h": (0.05, 0.12),
        "tail_h": (0.1, 0.2),
    }

    def sequence_params(self, identity: int, sequence: int) -> dict:
        r = self.rng(identity, sequence)
        return {"phase0": float(r.uniform(0, 2 * math.pi)), "speed": float(r.uniform(0.3, 0.6)),
                "amp": float(r.uniform(0.05, 0.14)), "wavelength": float(r.uniform(0.7, 1.4)),
                "turn": float(r.uniform(-0.25, 0.25)) if sequence % 3 == 2 else 0.0}

    def pose_params(self, seq: dict, t: int) -> dict:
        return {"phase": seq["phase0"] + seq["speed"] * t, "amp": seq["amp"],
                "wavelength": seq["wavelength"], "turn": seq["turn"] * math.sin(0.1 * t)}

    def spine(self, ident: dict, pose: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Spine points (n, 3) from head (s = 0) to tail (s = 1), and body radii (n,)."""
        s = torch.linspace(0, 1, self.n_spine, dtype=torch.float64)
        L = ident["length"]
        amp = pose["amp"] * (0.2 + 0.8 * s ** 2)  # the tail swings more than the head
        lateral = amp * torch.sin(2 * math.pi * s * L / pose["wavelength"] - pose["phase"])
        lateral = lateral + pose["turn"] * s ** 2
        x = L * (0.5 - s)
        spine = torch.stack([x, lateral, torch.zeros_like(s)], dim=-1)
        h = ident["head_pos"]
        profile = torch.where(s < h, torch.sqrt((s / h).clamp(0.05, 1.0)), 1 - 0.85 * ((s - h) / (1 - h)) ** 1.2)
        return spine, ident["girth"] * profile

    def fins(self, ident: dict, spine: torch.Tensor) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        mid = spine[self.n_spine // 3]
        fin_top = mid + _vec(-0.08, 0, ident["girth"] + ident["fin_h"])
        tail = spine[-1]
        return {"dorsal_fin": (mid + _vec(0.05, 0, 0.5 * ident["girth"]), fin_top),
                "tail_fin_top": (tail, tail + _vec(-0.06, 0, ident["tail_h"])),
                "tail_fin_bottom": (tail, tail + _vec(-0.06, 0, -ident["tail_h"]))}

    def parts(self, ident: dict, pose: dict) -> dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        spine, _ = self.spine(ident, pose)
        parts = {f"spine_{i:02d}": (spine[i], spine[i + 1], _vec(0, 0, 1)) for i in range(self.n_spine - 1)}
        # The fins stand in the xz plane and move with the spine point they sit on, unturned.
        parts.update({name: (a, b, _vec(0, 1, 0)) for name, (a, b) in self.fins(ident, spine).items()})
        return parts

    def sdf(self, p: torch.Tensor, ident: dict, pose: dict) -> torch.Tensor:
        spine, radii = self.spine(ident, pose)
        parts = []
        for i in range(self.n_spine - 1):
            a, b = spine[i], spine[i + 1]
            ra = float((radii[i] + radii[i + 1]) / 2)
            # Stretch space sideways about the segment: an elliptic, laterally flat cross-section.
            d = p - (a + b) / 2
            d = torch.stack([d[..., 0], d[..., 1] / ident["flat"], d[..., 2]], dim=-1) + (a + b) / 2
            parts.append(capsule_sdf(d, a, b, ra))
        fins = self.fins(ident, spine)
        parts.append(capsule_sdf(p, *fins["dorsal_fin"], 0.012))
        parts += [capsule_sdf(p, *fins[name], 0.015) for name in ("tail_fin_top", "tail_fin_bottom")]
        return smooth_union(torch.stack(parts, dim=-1), 0.02)


class Laptop(Category):
    name = "laptop"
    frame_range = (12, 36)

    identity_ranges = {  # each drawn uniformly, in this order
        "width": (0.7, 1.0),
        "depth": (0.45, 0.65),
        "base_h": (0.03, 0.06),
        "lid_h": (0.015, 0.03),
        "lid_depth": (0.85, 1.0),
        "round": (0.003, 0.012),
    }

    def sequence_params(self, identity: int, sequence: int) -> dict:
        r = self.rng(identity, sequence)
        start = float(r.uniform(0.0, 0.6))
        end = float(r.uniform(1.4, 2.0))
        if sequence % 2:
            start, end = end, start  # closing instead of opening
        return {"start": start, "end": end}

    def pose_params(self, seq: dict, t: int) -> dict:
        spec_t = min(1.0, t / 20.0)
        ease = 0.5 - 0.5 * math.cos(math.pi * spec_t)
        return {"angle": seq["start"] + (seq["end"] - seq["start"]) * ease}

    def sdf(self, p: torch.Tensor, ident: dict, pose: dict) -> torch.Tensor:
        W, D, hb, hl = ident["width"], ident["depth"], ident["base_h"], ident["lid_h"]
        base = box_sdf(p - _vec(0, 0, hb / 2), (W / 2, D / 2, hb / 2), ident["round"])
        # The hinge runs along x at the back top edge of the base; angle 0 = closed (lid on base).
        hinge = _vec(0, -D / 2, hb)
        local = (p - hinge) @ _rot_x(pose["angle"]).to(p.dtype)  # rotate points into the lid frame
        lid_d = D * ident["lid_depth"]
        lid = box_sdf(local - _vec(0, lid_d / 2, hl / 2), (W / 2, lid_d / 2, hl / 2), ident["round"])
        # A hinge barrel joins lid and base at every angle, as on a real laptop.
        barrel = capsule_sdf(p, hinge + _vec(-0.4 * W, 0, 0), hinge + _vec(0.4 * W, 0, 0), 0.6 * hl + 0.004)
        return torch.minimum(torch.minimum(base, lid), barrel)

    def parts(self, ident: dict, pose: dict) -> dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Base and lid as their mid-lines from the hinge side out (the lid turns about x)."""
        D, hb, hl = ident["depth"], ident["base_h"], ident["lid_h"]
        hinge = _vec(0, -D / 2, hb)
        lid_dir = _rot_x(pose["angle"]) @ _vec(0, 1, 0)
        lid_up = _rot_x(pose["angle"]) @ _vec(0, 0, hl / 2)
        x = _vec(1, 0, 0)
        return {"base": (_vec(0, -D / 2, hb / 2), _vec(0, D / 2, hb / 2), x),
                "lid": (hinge + lid_up, hinge + lid_up + D * ident["lid_depth"] * lid_dir, x)}


CATEGORIES: dict[str, Category] = {c.name: c for c in (Quadruped(), Fish(), Laptop())}


def split_identities(n_identities: int, val_fraction: float = 0.1, test_fraction: float = 0.1
                     ) -> dict[str, list[int]]:
    """Whole identities per split: the last ones are test, those before them validation."""
    n_test = max(1, round(n_identities * test_fraction))
    n_val = max(1, round(n_identities * val_fraction))
    if n_identities < n_test + n_val + 1:
        raise ValueError(f"{n_identities} identities cannot make train, validation and test splits")
    ids = list(range(n_identities))
    return {"train": ids[:-(n_val + n_test)], "val": ids[-(n_val + n_test):-n_test], "test": ids[-n_test:]}


SPARE_IDENTITIES = 8  # identities of the spare split: past every identity a run generates


def spare_identities(n_identities: int, count: int = SPARE_IDENTITIES) -> list[int]:
    """Identities a run of ``n_identities`` never generates (the next ``count`` seeds, drawn
    from the same distribution): a spare split to choose an inference setting on, which
    neither training, validation nor the test split sees."""
    return list(range(n_identities, n_identities + count))


def longest_test_sequences(category: str, test_ids: list[int], n_sequences: int | None = None,
                   count: int = 5) -> list[tuple[int, int]]:
    """The test split's sequences: the ``count`` longest (paper: the five longest) among
    all sequences of the held-out test identities, as (identity, sequence), in order."""
    cat = CATEGORIES[category]
    n_seq = n_sequences or cat.n_sequences
    pairs = [(i, s) for i in test_ids for s in range(n_seq)]
    longest = sorted(pairs, key=lambda p: -cat.sequence_spec(*p).n_frames)[:count]  # stable: ties keep order
    return sorted(longest)
