"""Shared fixtures: tiny models and a toy shape that train in seconds on one CPU core."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from canor_core import PRESETS, CanorModel
from training.toy import TOY_POSES, fit_toy, toy_rest

torch.set_num_threads(2)


@pytest.fixture
def cfg():
    return PRESETS["test"]


@pytest.fixture
def model(cfg):
    torch.manual_seed(0)
    return CanorModel(cfg).eval()


@pytest.fixture
def toy_mesh():
    """The toy quadruped at rest, a new mesh for each test (a test may move or edit it; the
    shape itself is computed once, ``training.toy``)."""
    return toy_rest()


@pytest.fixture(scope="session")
def fitted():
    """A test-size model fitted to the toy quadruped's poses, and its loss curve (trained once)."""
    torch.manual_seed(0)
    model = CanorModel(PRESETS["test"])
    losses = fit_toy(model, steps=400, poses=TOY_POSES)
    return model, losses


def brute_force_knn(points: np.ndarray, k: int) -> np.ndarray:
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    return np.argsort(d, axis=1, kind="stable")[:, :k]
