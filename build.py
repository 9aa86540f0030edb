"""Build the installable Blender extension: one zip per platform, with its wheels.

    python build.py                          # linux-x64, every wheel (torch CPU build)
    python build.py --platform windows-x64 --platform macos-arm64
    python build.py --deps none              # only the canor wheel (for a Python that has the rest)
    python build.py --lock --platform linux-x64   # re-resolve the pins into locks/linux-x64.txt

Stages ``canor_blender`` as the extension's package, builds the ``canor`` wheel (``canor_core``
and the bundled models only: ``training`` is not what the add-on imports) from this checkout,
downloads the runtime wheels of each platform exactly as ``locks/<platform>.txt`` lists them
(every wheel by name, version and sha256, so two builds of one commit hold the same files; pip
refuses a wheel whose hash differs), writes the wheel list into the *staged* manifest (the
committed one is never modified), validates it and builds with Blender's own extension tool,
which ships inside the bpy wheel.

Wheels come from where a user's machine gets them: PyPI, and for Linux the PyTorch CPU wheel
index too (PyPI's Linux torch is the multi-GB CUDA build), with no flag to type. ``--lock``
resolves pyproject.toml's runtime pins (Python 3.11, the ABI of Blender 4.2 to 5.0; numpy and
setuptools are left out: Blender bundles them) with every transitive dependency, and writes
the lock.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent
LOCKS = ROOT / "locks"
TORCH_CPU_INDEX = "https://download.pytorch.org/whl/cpu"  # Linux torch CPU wheels (torch==X+cpu)
PLATFORMS = {  # Blender platform -> pip platform tags
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64", "linux_x86_64"],
    "linux-arm64": ["manylinux_2_28_aarch64", "manylinux_2_17_aarch64", "manylinux2014_aarch64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": [f"macosx_{v}_0_arm64" for v in (14, 13, 12, 11)],
}
# Blender's Python has these; a second copy (and setuptools' distutils .pth hook) in the
# extension's site-packages would shadow or break them.
BUNDLED_BY_BLENDER = {"numpy", "setuptools"}
TRAINING_ONLY = {"libigl"}  # canor_core does not import these


def runtime_requirements() -> list[str]:
    """The add-on's runtime pins, read from pyproject.toml (one place for versions)."""
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    name = lambda req: re.split(r"[=<>!~\[; ]", req, maxsplit=1)[0].lower()  # noqa: E731
    return [d for d in deps if name(d) not in BUNDLED_BY_BLENDER | TRAINING_ONLY]


def extension_tool() -> Path:
    spec = importlib.util.find_spec("bpy")
    if spec is None or spec.origin is None:
        sys.exit("error: building needs Blender's extension tool from the bpy wheel: pip install bpy==5.0.1")
    found = sorted(Path(spec.origin).parent.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        sys.exit(f"error: no blender_ext.py inside {Path(spec.origin).parent}")
    return found[-1]


def run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def _pip_download(platform: str, dest: Path, args: list[str]) -> None:
    tags = [x for tag in PLATFORMS[platform] for x in ("--platform", tag)]
    index = ["--extra-index-url", TORCH_CPU_INDEX] if platform.startswith("linux") else []
    run([sys.executable, "-m", "pip", "download", "--quiet", "--only-binary=:all:", "--python-version", "3.11",
         "--implementation", "cp", *tags, *index, "--dest", str(dest), *args])


def _wheel_pin(wheel: Path) -> tuple[str, str]:
    """(normalized name, version) from a wheel's file name."""
    name, version = wheel.name.split("-")[:2]
    return re.sub(r"[-_.]+", "-", name).lower(), version


UV_PLATFORMS = {"windows-x64": "x86_64-pc-windows-msvc", "macos-arm64": "aarch64-apple-darwin",
                "linux-arm64": "aarch64-manylinux_2_28"}


def write_lock(platform: str, path: Path, pip_args: list[str], requirements: list[str] | None = None) -> Path:
    """Resolve the runtime pins (and everything they pull in) for a platform and write a pip
    requirements file of exact versions with their sha256: what ``download_locked`` installs.

    linux-x64 is resolved by downloading (``pip download``, the PyTorch CPU index included);
    the other platforms by ``uv pip compile --python-platform``, because pip evaluates
    dependency markers for the machine it runs on, not the target (torch's Linux-only CUDA
    wheels would be required for Windows)."""
    reqs = requirements if requirements is not None else runtime_requirements()
    if platform in UV_PLATFORMS:
        if shutil.which("uv") is None:
            sys.exit(f"error: locking {platform} needs uv (pip install uv): pip cannot resolve for another platform")
        with tempfile.TemporaryDirectory() as tmp:
            req_in = Path(tmp) / "requirements.in"
            req_in.write_text("\n".join(reqs) + "\n")
            path.parent.mkdir(parents=True, exist_ok=True)
            os.environ.setdefault("MACOSX_DEPLOYMENT_TARGET", "14.0")  # torch's macOS wheels need 14
            run(["uv", "pip", "compile", str(req_in), "--python-platform", UV_PLATFORMS[platform],
                 "--python-version", "3.11", "--generate-hashes", "--no-header", "--quiet",
                 *(f"--no-emit-package={p}" for p in sorted(BUNDLED_BY_BLENDER)), "-o", str(path)])
        body = path.read_text()
        return _write_lock_file(path, platform, " (uv)", body, f"{body.count('==')} packages")
    if platform.startswith("linux"):  # the CPU build carries the +cpu label on the PyTorch index
        reqs = [r + "+cpu" if r.startswith("torch==") and "+" not in r else r for r in reqs]
    with tempfile.TemporaryDirectory() as tmp:
        _pip_download(platform, Path(tmp), [*pip_args, *reqs])
        lines = []
        for wheel in sorted(Path(tmp).glob("*.whl"), key=_wheel_pin):
            name, version = _wheel_pin(wheel)
            if name in BUNDLED_BY_BLENDER:
                continue
            digest = hashlib.sha256(wheel.read_bytes()).hexdigest()
            lines.append(f"{name}=={version} --hash=sha256:{digest}")
    path.parent.mkdir(parents=True, exist_ok=True)
    return _write_lock_file(path, platform, "", "\n".join(lines) + "\n", f"{len(lines)} wheels")


def _write_lock_file(path: Path, platform: str, by: str, body: str, what: str) -> Path:
    """A lock's pins under the header saying what wrote them (``by``: " (uv)" or "")."""
    path.write_text(f"# Wheels of the CANOR extension for Blender on {platform} (Python 3.11), with their hashes.\n"
                    f"# Written by `python build.py --lock --platform {platform}`{by}; do not edit by hand.\n"
                    + body)
    print(f"locked {what} for {platform} in {path}")
    return path


def download_locked(platform: str, lock: Path, dest: Path, pip_args: list[str]) -> None:
    """Download exactly the wheels of a lock file (pip checks every hash; no resolution)."""
    if not lock.exists():
        sys.exit(f"error: no lock file {lock} for {platform}; write it with "
                 f"`python build.py --lock --platform {platform}` and commit it")
    _pip_download(platform, dest, ["--no-deps", "--require-hashes", "-r", str(lock), *pip_args])


def build_canor_wheel(dest: Path) -> Path:
    """The ``canor`` wheel of this checkout with ``canor_core`` (and its bundled models) only."""
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "src"
        src.mkdir()
        shutil.copytree(ROOT / "canor_core", src / "canor_core",
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        shutil.copy(ROOT / "README.md", src / "README.md")
        project = (ROOT / "pyproject.toml").read_text()
        only_core = project.replace('include = ["canor_core*", "training*"]', 'include = ["canor_core*"]')
        if only_core == project:
            sys.exit("error: pyproject.toml's package list changed; update build_canor_wheel")
        (src / "pyproject.toml").write_text(only_core)
        run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
             "--wheel-dir", str(dest), str(src)])
    return next(dest.glob("canor-*.whl"))


def stage(out: Path, platforms: list[str], deps: str, pip_args: list[str]) -> Path:
    staged = out / "stage" / "canor"
    if staged.exists():
        shutil.rmtree(staged)
    shutil.copytree(ROOT / "canor_blender", staged, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    wheels = staged / "wheels"
    wheels.mkdir()
    build_canor_wheel(wheels)
    if deps == "all":
        for platform in platforms:
            download_locked(platform, LOCKS / f"{platform}.txt", wheels, pip_args)
    manifest = (ROOT / "blender_manifest.toml").read_text()
    listed = ",\n".join(f'  "./wheels/{w.name}"' for w in sorted(wheels.glob("*.whl")))
    manifest = manifest.replace("\n[permissions]", f"\nplatforms = {platforms!r}\n"
                                f"wheels = [\n{listed},\n]\n\n[permissions]".replace("'", '"'), 1)
    (staged / "blender_manifest.toml").write_text(manifest)
    return staged


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--platform", action="append", choices=sorted(PLATFORMS),
                        help="Blender platform to build for (repeatable; default linux-x64)")
    parser.add_argument("--deps", choices=("all", "none"), default="all",
                        help="bundle every runtime wheel, or only the canor wheel")
    parser.add_argument("--out", default=str(ROOT / "dist"), help="output folder")
    parser.add_argument("--pip-arg", action="append", default=[], help="extra argument for pip download")
    parser.add_argument("--lock", action="store_true", help="resolve the pins and write locks/<platform>.txt")
    args = parser.parse_args(argv)
    platforms = args.platform or ["linux-x64"]
    if args.lock:
        for platform in platforms:
            write_lock(platform, LOCKS / f"{platform}.txt", args.pip_arg)
        return 0
    out = Path(args.out).resolve()
    staged = stage(out, platforms, args.deps, args.pip_arg)
    tool = extension_tool()
    run([sys.executable, str(tool), "validate", str(staged)])
    run([sys.executable, str(tool), "build", "--source-dir", str(staged), "--output-dir", str(out),
         "--split-platforms"])
    for z in sorted(out.glob("canor-*.zip")):
        print(f"built {z} ({z.stat().st_size / 2**20:.1f} MiB)")
    return 0


if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except subprocess.CalledProcessError as exc:
        sys.exit(f"error: {' '.join(map(str, exc.cmd[:4]))} ... failed with exit code {exc.returncode}")
