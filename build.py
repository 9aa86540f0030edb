"""Build the installable Blender extension: one zip per platform, with its wheels.

    python build.py                          # linux-x64, every wheel (torch CPU build)
    python build.py --platform windows-x64 --platform macos-arm64
    python build.py --deps none              # only the canor wheel (for a Python that has the rest)

Stages ``canor_blender`` as the extension's package, builds the ``canor`` wheel
(``canor_core`` and the bundled models) from this checkout, downloads the runtime wheels
pinned in pyproject.toml for each platform (Python 3.11, the ABI of Blender 4.2 to 5.0;
numpy and setuptools are left out: Blender bundles them), writes the wheel list into the *staged*
manifest (the committed one is never modified), validates it and builds with Blender's
own extension tool, which ships inside the bpy wheel.
"""

from __future__ import annotations

import argparse
import importlib.util
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent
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


def download_wheels(platform: str, dest: Path, pip_args: list[str]) -> None:
    reqs = runtime_requirements()
    if platform.startswith("linux"):
        # PyPI's Linux torch is the CUDA build (GBs); the CPU build carries the +cpu label
        # (this machine has it on disk; elsewhere: --pip-arg=--extra-index-url=https://download.pytorch.org/whl/cpu).
        reqs = [r + "+cpu" if r.startswith("torch==") else r for r in reqs]
    tags = [x for tag in PLATFORMS[platform] for x in ("--platform", tag)]
    run([sys.executable, "-m", "pip", "download", "--quiet", "--only-binary=:all:", "--python-version", "3.11",
         "--implementation", "cp", *tags, "--dest", str(dest), *pip_args, *reqs])
    for wheel in dest.glob("*.whl"):
        if wheel.name.split("-")[0].lower() in BUNDLED_BY_BLENDER:
            wheel.unlink()


def stage(out: Path, platforms: list[str], deps: str, pip_args: list[str]) -> Path:
    staged = out / "stage" / "canor"
    if staged.exists():
        shutil.rmtree(staged)
    shutil.copytree(ROOT / "canor_blender", staged, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    wheels = staged / "wheels"
    wheels.mkdir()
    run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
         "--wheel-dir", str(wheels), str(ROOT)])
    shutil.rmtree(ROOT / "build" / "lib", ignore_errors=True)  # setuptools' scratch copy
    if deps == "all":
        for platform in platforms:
            download_wheels(platform, wheels, pip_args)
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
    args = parser.parse_args(argv)
    platforms = args.platform or ["linux-x64"]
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
