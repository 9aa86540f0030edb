"""The built extension zip installs into a throwaway Blender user folder as a user's would."""

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parents[1]

INSTALL = r"""
import json, sys
import bpy, addon_utils
zip_path, checkpoint = sys.argv[1:3]
out = {}
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
name = "bl_ext.user_default.canor"
out["installed"] = list(addon_utils.check(name))  # FINISHED is reported even on failure: check
for _ in range(2):
    addon_utils.disable(name)
    out.setdefault("disabled", []).append(hasattr(bpy.types, "CANOR_OT_rig"))
    addon_utils.enable(name, default_set=True)
    out.setdefault("enabled", []).append(hasattr(bpy.types, "CANOR_OT_rig"))
import canor_core
out["canor_core"] = canor_core.__file__
for o in list(bpy.data.objects):  # (factory settings would disable the add-on)
    bpy.data.objects.remove(o)
bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2)
out["rig"] = list(bpy.ops.canor.rig(model=checkpoint))
out["blobs"] = sum(o.canor.role == "BLOB" for o in bpy.data.objects)
print("RESULT " + json.dumps(out))
"""


def test_built_zip_installs_enables_and_rigs(tmp_path, fitted):
    from canor_core import save_checkpoint

    manifest_before = (ROOT / "blender_manifest.toml").read_text()
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, str(ROOT / "build.py"), "--deps", "none", "--out", str(dist)], check=True,
                   capture_output=True)
    assert (ROOT / "blender_manifest.toml").read_text() == manifest_before  # only the staged copy lists wheels
    staged = tomllib.loads((dist / "stage" / "canor" / "blender_manifest.toml").read_text())
    assert staged["id"] == "canor" and staged["wheels"] == ["./wheels/canor-0.1.0-py3-none-any.whl"]
    (zip_path,) = dist.glob("canor-0.1.0-*.zip")

    checkpoint = save_checkpoint(tmp_path / "toy.safetensors", fitted[0], {})
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}
    run = subprocess.run([sys.executable, "-c", INSTALL, str(zip_path), str(checkpoint)], env=env,
                         capture_output=True, text=True, cwd=tmp_path, timeout=600)
    lines = [ln for ln in run.stdout.splitlines() if ln.startswith("RESULT ")]
    assert run.returncode == 0 and lines, run.stdout[-2000:] + run.stderr[-2000:]
    out = json.loads(lines[-1][len("RESULT "):])
    assert out["installed"] == [True, True]
    assert out["disabled"] == [False, False] and out["enabled"] == [True, True]
    assert out["canor_core"].startswith(str(tmp_path / "blender_user"))  # from the bundled wheel
    assert out["rig"] == ["FINISHED"] and out["blobs"] == fitted[0].cfg.n_blobs
