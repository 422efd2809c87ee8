"""ament_python packaging of pgo_chordal (``colcon build`` or ``pip install``).

Installed layout (the ROS 2 conventions ``ros2 run`` and ``ament_index`` rely on):
``lib/pgo_chordal/{pgo_node,pgo-chordal}`` (see setup.cfg), ``share/pgo_chordal/package.xml``,
``share/pgo_chordal/config/*.yaml`` (with the RViz and Foxglove set-ups),
``share/pgo_chordal/launch/pgo_chordal.launch.py``, ``share/pgo_chordal/bags/...`` (tree kept as is, so
rosbag2 bag directories stay whole) and the marker
``share/ament_index/resource_index/packages/pgo_chordal``.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

from setuptools import Extension, find_packages, setup

PACKAGE = "pgo_chordal"
HERE = Path(__file__).resolve().parent


def read_version() -> str:
    """``__version__`` of pgo_chordal/__init__.py, read as text so building never imports the package."""
    text = (HERE / PACKAGE / "__init__.py").read_text(encoding="utf-8")
    match = re.search(r'^__version__\s*=\s*["\']([^"\']+)["\']', text, re.MULTILINE)
    if match is None:
        raise RuntimeError("pgo_chordal/__init__.py defines no __version__")
    return match.group(1)


def tree_data_files(source: str, destination: str) -> list[tuple[str, list[str]]]:
    """``data_files`` entries installing every non-hidden file under ``source`` at ``destination``.

    Sub-directories are kept (one entry per directory); an empty or missing ``source``
    gives no entry. Paths are relative to this file, as setuptools wants them.
    """
    root = HERE / source
    by_directory: dict[str, list[str]] = {}
    for path in sorted(root.rglob("*")) if root.is_dir() else []:
        relative = path.relative_to(root)
        if not path.is_file() or any(part.startswith(".") for part in relative.parts):
            continue
        target = "/".join((destination, *relative.parent.parts))
        by_directory.setdefault(target, []).append(path.relative_to(HERE).as_posix())
    return sorted(by_directory.items())


def kernels_source_stamp() -> str:
    """The first 16 hex digits of ``_kernels.c``'s sha256, compiled in: ``pgo_chordal.core.accel`` tells a stale
    build by it."""
    source = HERE / PACKAGE / "core" / "accel" / "_kernels.c"
    return hashlib.sha256(source.read_bytes()).hexdigest()[:16] if source.is_file() else "unstamped"


setup(
    name=PACKAGE,
    version=read_version(),
    description="3D pose-graph optimisation with the chordal error function (ROS 2 Jazzy back-end)",
    license="Apache-2.0",
    maintainer="pgo_chordal maintainers",
    maintainer_email="pgo_chordal@example.com",
    python_requires=">=3.10",
    packages=find_packages(include=["pgo_chordal", "pgo_chordal.*", "msg_adapters", "msg_adapters.*"],
                           exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(p.relative_to(HERE).as_posix() for p in (HERE / "config").iterdir()
                                           if p.suffix in (".yaml", ".rviz", ".json"))),
        (f"share/{PACKAGE}/launch",
         sorted(p.relative_to(HERE).as_posix() for p in (HERE / "launch").glob("*.launch.py"))),
        *tree_data_files("bags", f"share/{PACKAGE}/bags"),
    ],
    install_requires=["numpy", "scipy", "mcap", "rerun-sdk", "pyyaml", "rosbags"],
    # the inner loop's per-edge kernels (pgo_chordal/core/accel/__init__.py); optional: without a C compiler the
    # package installs and runs on its numpy fallback
    ext_modules=[Extension(f"{PACKAGE}.core.accel._kernels", [f"{PACKAGE}/core/accel/_kernels.c"],
                           extra_compile_args=["-O3"],
                           define_macros=[("PGO_KERNELS_SOURCE_STAMP", f'"{kernels_source_stamp()}"')],
                           optional=True)],
    zip_safe=False,
    entry_points={
        "console_scripts": [
            "pgo_node = pgo_chordal.node.pgo_node:main",
            "pgo-chordal = pgo_chordal.cli:main",
        ],
    },
)
