import json

import pytest
import torch

from canor_core import Blobs, InputError


def make(B=2, K=3, C=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    return Blobs(x=torch.randn(B, K, 3, generator=g),
                 r=torch.nn.functional.normalize(torch.randn(B, K, 4, generator=g), dim=-1),
                 s=torch.rand(B, K, 1, generator=g) + 0.1, o=torch.rand(B, K, generator=g),
                 f=torch.randn(B, K, C, generator=g))


def test_combine_takes_pose_and_identity_from_the_right_shapes():
    a, b = make(seed=1), make(seed=2)
    c = Blobs.combine(pose_of=a, identity_of=b)
    assert c.x is a.x and c.r is a.r
    assert c.s is b.s and c.o is b.o and c.f is b.f
    assert set(a.pose()) == {"x", "r"} and set(a.identity()) == {"s", "o", "f"}


def test_combine_rejects_mismatched_sets():
    with pytest.raises(InputError):
        Blobs.combine(pose_of=make(K=3), identity_of=make(K=4))


def test_json_round_trip_is_exact():
    a = make()
    text = json.dumps(a.to_dict())
    b = Blobs.from_dict(json.loads(text))
    for name in ("x", "r", "s", "o", "f"):
        assert torch.equal(getattr(a, name), getattr(b, name))


def test_shapes_are_validated_and_bad_data_rejected():
    a = make()
    with pytest.raises(InputError, match="shape"):
        Blobs(x=a.x, r=a.r[..., :3], s=a.s, o=a.o, f=a.f)
    data = a.to_dict()
    data["x"][0][0][0] = float("nan")
    with pytest.raises(InputError, match="NaN"):
        Blobs.from_dict(data)
    with pytest.raises(InputError, match="missing"):
        Blobs.from_dict({"x": data["x"]})


def test_indexing_keeps_the_batch_dimension():
    a = make(B=3)
    assert a[1].x.shape == (1, 3, 3)
    assert torch.equal(a[-1].f, a.f[2:])


def test_mean_of_blob_sets_averages_each_field_in_its_own_way():
    a, b = make(seed=1), make(seed=2)
    flipped = Blobs(x=a.x, r=-a.r, s=a.s, o=a.o, f=a.f)  # -q is the same rotation as q
    same = Blobs.mean([a, flipped])
    assert torch.allclose(same.r, a.r, atol=1e-6) and torch.allclose(same.x, a.x)
    m = Blobs.mean([a, b])
    assert torch.allclose(m.x, (a.x + b.x) / 2) and torch.allclose(m.o, (a.o + b.o) / 2)
    assert torch.allclose(m.f, (a.f + b.f) / 2) and torch.allclose(m.s, (a.s * b.s).sqrt())
    assert torch.allclose(m.r.norm(dim=-1), torch.ones(2, 3))
    assert Blobs.mean([a]) is a
    with pytest.raises(ValueError):
        Blobs.mean([])
