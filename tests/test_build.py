"""build.py's lock file: exact wheels with hashes, from a local wheel folder standing in for
the package index; and the canor wheel holds only what the add-on imports."""

import hashlib
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import build  # noqa: E402


def make_wheel(tmp: Path, name: str, version: str, out: Path, requires: list[str] = (), payload: str = "") -> Path:
    src = tmp / f"src-{name}-{len(list(tmp.iterdir()))}"
    (src / name).mkdir(parents=True)
    (src / name / "__init__.py").write_text(f"VALUE = {payload!r}\n")
    deps = ", ".join(f'"{r}"' for r in requires)
    (src / "pyproject.toml").write_text(
        f'[build-system]\nrequires = ["setuptools"]\nbuild-backend = "setuptools.build_meta"\n'
        f'[project]\nname = "{name}"\nversion = "{version}"\ndependencies = [{deps}]\n')
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "--wheel-dir", str(out), str(src)], check=True)
    return next(out.glob(f"{name}-{version}-*.whl"))


def test_lock_pins_every_wheel_by_hash_and_a_changed_wheel_is_refused(tmp_path):
    index = tmp_path / "index"
    work = tmp_path / "work"
    work.mkdir()
    a = make_wheel(work, "canorlockdemo_a", "1.0", index, requires=["canorlockdemo_b==2.0"])
    b = make_wheel(work, "canorlockdemo_b", "2.0", index)
    offline = ["--no-index", "--find-links", str(index)]
    lock = build.write_lock("linux-x64", tmp_path / "locks" / "linux-x64.txt", offline,
                            requirements=["canorlockdemo_a==1.0"])
    lines = [line for line in lock.read_text().splitlines() if not line.startswith("#")]
    assert lines == [f"canorlockdemo-a==1.0 --hash=sha256:{hashlib.sha256(a.read_bytes()).hexdigest()}",
                     f"canorlockdemo-b==2.0 --hash=sha256:{hashlib.sha256(b.read_bytes()).hexdigest()}"]
    got = tmp_path / "got"
    build.download_locked("linux-x64", lock, got, offline)
    assert sorted(p.name for p in got.iterdir()) == sorted([a.name, b.name])
    # The same name and version with other contents (a re-upload, a tampered mirror) fails.
    b.unlink()
    make_wheel(work, "canorlockdemo_b", "2.0", index, payload="changed")
    with pytest.raises(subprocess.CalledProcessError):
        build.download_locked("linux-x64", lock, tmp_path / "again", offline)
    with pytest.raises(SystemExit, match="no lock file"):
        build.download_locked("windows-x64", tmp_path / "locks" / "windows-x64.txt", got, offline)


@pytest.mark.parametrize("platform", sorted(p.stem for p in (ROOT / "locks").glob("*.txt")))
def test_committed_locks_pin_every_runtime_wheel_by_hash(platform):
    import re

    text = (ROOT / "locks" / f"{platform}.txt").read_text()
    entries = re.split(r"\n(?=[a-z0-9])", re.sub(r"(?m)^#.*\n?", "", text).strip())  # one per package
    pins = {}
    for entry in entries:
        name, version = re.match(r"([a-z0-9-]+)==(\S+)", entry).groups()
        assert "--hash=sha256:" in entry, entry
        pins[name] = version
    assert "numpy" not in pins and "setuptools" not in pins and "libigl" not in pins
    assert pins["torch"].endswith("+cpu") == platform.startswith("linux")  # the CPU build, by its label
    for req in build.runtime_requirements():  # every runtime pin is locked at its version
        name, version = req.split("==")
        assert pins[name.lower()].split("+")[0] == version


def test_canor_wheel_holds_canor_core_and_its_models_only(tmp_path):
    wheel = build.build_canor_wheel(tmp_path)
    names = zipfile.ZipFile(wheel).namelist()
    assert any(n.startswith("canor_core/models/") and n.endswith(".safetensors") for n in names)
    assert "canor_core/inference.py" in names
    assert not any(n.startswith(("training/", "tests/", "canor_blender/")) for n in names)
