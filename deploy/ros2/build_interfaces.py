"""Build the two ROS 2 interface packages the agent needs and no wheel brings.

`tf2_msgs` (TFMessage: /tf, /tf_static) and `nav2_msgs` (the NavigateToPose action) are
generated from their definitions in deploy/ros2/interfaces/ with the rosidl generator
wheels of the `ros2` extra, and installed into this Python's environment (sys.prefix), laid
out as the ROS 2 wheels lay out theirs: libraries in lib/, Python packages in site-packages,
the ament index in share/. Run it with the venv's Python after `pip install '.[ros2]'`:

    .venv/bin/python deploy/ros2/build_interfaces.py

A package that is already importable from elsewhere (a sourced ROS 2 install) is left to
it; one built here from the same sources is not built again. Needs cmake and a C/C++
compiler (about 15 s a package on two cores).
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

SOURCES = Path(__file__).resolve().parent / "interfaces"
PACKAGES = ("tf2_msgs", "nav2_msgs")
STAMP_DIR = Path("share") / "sacplanner_interfaces"  # under the prefix: what was built, from what
BUILD_TIMEOUT_S = 600


def source_digest(package: str) -> str:
    """A hash of the package's sources and the shared CMake include."""
    digest = hashlib.sha256()
    files = sorted((SOURCES / package).rglob("*")) + [SOURCES / "wheel_includes.cmake"]
    for path in files:
        if path.is_file():
            digest.update(path.relative_to(SOURCES).as_posix().encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def provided_elsewhere(package: str, prefix: Path) -> Path | None:
    """Where a ROS 2 install already provides `package`, if not this prefix."""
    spec = importlib.util.find_spec(package)
    if spec is None or spec.origin is None:
        return None
    origin = Path(spec.origin).resolve()
    return None if origin.is_relative_to(prefix.resolve()) else origin


def build(package: str, prefix: Path, jobs: int) -> None:
    env = dict(os.environ)
    env["AMENT_PREFIX_PATH"] = os.pathsep.join(
        p for p in (str(prefix), env.get("AMENT_PREFIX_PATH", "")) if p
    )
    env["PATH"] = os.pathsep.join((str(Path(sys.executable).parent), env.get("PATH", "")))
    with tempfile.TemporaryDirectory(prefix=f"sacp-{package}-") as build_dir:
        configure = [
            "cmake",
            "-S",
            str(SOURCES / package),
            "-B",
            build_dir,
            f"-DCMAKE_PREFIX_PATH={prefix}",
            f"-DCMAKE_INSTALL_PREFIX={prefix}",
            f"-DPython3_EXECUTABLE={sys.executable}",
            "-DBUILD_TESTING=OFF",
        ]
        for step in (
            configure,
            ["cmake", "--build", build_dir, "-j", str(jobs)],
            ["cmake", "--install", build_dir],
        ):
            done = subprocess.run(
                step, env=env, capture_output=True, text=True, timeout=BUILD_TIMEOUT_S
            )
            if done.returncode != 0:
                tail = "\n".join((done.stdout + done.stderr).splitlines()[-30:])
                raise SystemExit(f"error: building {package} failed at `{' '.join(step)}`:\n{tail}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--prefix", type=Path, default=Path(sys.prefix), help="install here")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args(argv)
    if shutil.which("cmake") is None:
        print("error: cmake is needed (apt-get install cmake g++)", file=sys.stderr)
        return 2
    if (
        importlib.util.find_spec("rosidl_cmake") is None
        and not (args.prefix / "share" / "rosidl_default_generators").exists()
    ):
        print(
            "error: the rosidl generators are missing: pip install '.[ros2]' first",
            file=sys.stderr,
        )
        return 2
    stamps = args.prefix / STAMP_DIR
    stamps.mkdir(parents=True, exist_ok=True)
    for package in PACKAGES:
        elsewhere = provided_elsewhere(package, args.prefix)
        if elsewhere is not None:
            print(f"{package}: provided by {elsewhere}, not built")
            continue
        stamp, digest = stamps / package, source_digest(package)
        if stamp.exists() and stamp.read_text() == digest and importlib.util.find_spec(package):
            print(f"{package}: up to date")
            continue
        print(f"{package}: building into {args.prefix}", flush=True)
        build(package, args.prefix, args.jobs)
        stamp.write_text(digest)
    site = sysconfig.get_paths()["purelib"]
    print(f"done; Python packages in {site}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
