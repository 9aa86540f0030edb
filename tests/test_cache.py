import os
import stat

import numpy as np
import pytest

from canor_blender import cache
from canor_core import PRESETS, CanorModel, save_checkpoint


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_caches_get_the_users_umask_not_a_temp_files_0600(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        path = cache.write_pc2(tmp_path / "a.pc2", np.zeros((2, 3, 3)), start=1.0)
        with cache.atomic_path(tmp_path / "poses.json") as tmp:
            open(tmp, "w").write("{}")
        ckpt = save_checkpoint(tmp_path / "model.safetensors", CanorModel(PRESETS["test"]))  # training's files too
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == mode
    assert stat.S_IMODE((tmp_path / "poses.json").stat().st_mode) == mode
    assert stat.S_IMODE(ckpt.stat().st_mode) == mode
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.pc2", "model.safetensors", "poses.json"]  # no partial


def test_a_failed_write_leaves_the_previous_file(tmp_path):
    path = cache.write_pc2(tmp_path / "a.pc2", np.ones((1, 2, 3)), start=1.0)
    with pytest.raises(ValueError, match="NaN"):
        cache.write_pc2(path, np.full((1, 2, 3), np.nan), start=1.0)
    frames, start, _ = cache.read_pc2(path)
    assert np.array_equal(frames, np.ones((1, 2, 3))) and start == 1.0
    assert [p.name for p in tmp_path.iterdir()] == ["a.pc2"]
