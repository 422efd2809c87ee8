"""The package builds and installs the way a ROS 2 user builds it (colcon, ament_python layout)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = "pgo_chordal"


def package_xml_version() -> str:
    return ET.parse(REPO / "package.xml").getroot().findtext("version")


def isolated_env(tmp_path: Path) -> dict[str, str]:
    """Environment without the repo on the path and without colcon user defaults."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "AMENT_PREFIX_PATH", "COLCON_PREFIX_PATH")}
    env["COLCON_HOME"] = str(tmp_path / "colcon_home")
    return env


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory) -> Path:
    """``colcon build`` of the repository into a temporary build/install/log base; returns install/."""
    tmp = tmp_path_factory.mktemp("colcon")
    command = [sys.executable, "-m", "colcon", "--log-base", str(tmp / "log"), "build",
               "--base-paths", str(REPO), "--build-base", str(tmp / "build"), "--install-base", str(tmp / "install")]
    done = subprocess.run(command, cwd=tmp, env=isolated_env(tmp), capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "Summary: 1 package finished" in done.stdout, done.stdout
    return tmp / "install"


def test_colcon_installs_executables_where_ros2_run_looks(colcon_install):
    lib = colcon_install / PACKAGE / "lib" / PACKAGE
    for name in ("pgo_node", "pgo-chordal"):
        script = lib / name
        assert script.is_file() and os.access(script, os.X_OK), script
        lines = script.read_text().splitlines()
        assert lines[0] == f"#!{sys.executable}" and f"'console_scripts','{name}'" in "".join(lines)
    entry_points = next((colcon_install / PACKAGE / "lib").glob("python3.*/site-packages/*.egg-info/entry_points.txt"))
    text = entry_points.read_text()
    assert "pgo_node = pgo_chordal.node.pgo_node:main" in text and "pgo-chordal = pgo_chordal.cli:main" in text


def test_colcon_installs_package_xml_resource_marker_and_data(colcon_install):
    prefix = colcon_install / PACKAGE
    share = prefix / "share" / PACKAGE
    assert (share / "package.xml").read_bytes() == (REPO / "package.xml").read_bytes()
    marker = prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE
    assert marker.is_file() and marker.read_bytes() == b""
    for config in (REPO / "config").iterdir():  # parameter files, the RViz and Foxglove set-ups
        assert (share / "config" / config.name).read_bytes() == config.read_bytes(), config.name
    assert (share / "launch" / "pgo_chordal.launch.py").read_bytes() == (REPO / "launch" /
                                                                        "pgo_chordal.launch.py").read_bytes()
    for bag_file in (p for p in (REPO / "bags").rglob("*") if p.is_file() and not p.name.startswith(".")):
        assert (share / "bags" / bag_file.relative_to(REPO / "bags")).is_file(), bag_file


def test_colcon_installs_the_python_packages_and_the_cli_runs_from_them(colcon_install, tmp_path):
    site = next((colcon_install / PACKAGE / "lib").glob("python3.*/site-packages"))
    assert (site / "pgo_chordal" / "core" / "se3.py").is_file()
    assert (site / "pgo_chordal" / "cli" / "__init__.py").is_file()
    assert (site / "msg_adapters" / "covariance.py").is_file()
    assert not (site / "test").exists()
    env = isolated_env(tmp_path) | {"PYTHONPATH": str(site)}
    env.pop("PGO_CHORDAL_KERNELS", None)
    where = subprocess.run([sys.executable, "-c", "import pgo_chordal, msg_adapters; "
                            "from pgo_chordal.core import accel as kernels; print(pgo_chordal.__file__); "
                            "print(msg_adapters.__file__); print(kernels.ACTIVE)"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert where.returncode == 0, where.stderr
    *paths, kernels_active = where.stdout.split()
    assert all(Path(line).is_relative_to(site) for line in paths)
    # the C extension is built and installed beside the modules (the numpy fallback would also run, slower)
    built = next((site / "pgo_chordal" / "core" / "accel").glob("_kernels*.so"), None)
    assert kernels_active == "compiled" and built is not None
    cli = subprocess.run([str(colcon_install / PACKAGE / "lib" / PACKAGE / "pgo-chordal"), "--help"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert cli.returncode == 0, cli.stderr
    assert cli.stdout.startswith("usage: pgo-chordal")


def test_versions_agree_between_setup_py_package_xml_and_the_module():
    from pgo_chordal import __version__

    done = subprocess.run([sys.executable, "setup.py", "--version"], cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == package_xml_version() == __version__


def test_egg_info_metadata_lists_packages_entry_points_and_requirements(tmp_path):
    done = subprocess.run([sys.executable, "setup.py", "-q", "egg_info", "--egg-base", str(tmp_path)], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    info = tmp_path / "pgo_chordal.egg-info"
    assert set(info.joinpath("top_level.txt").read_text().split()) == {"msg_adapters", "pgo_chordal"}
    sources = info.joinpath("SOURCES.txt").read_text().split()
    assert "pgo_chordal/cli/__init__.py" in sources and "msg_adapters/__init__.py" in sources
    requires = set(info.joinpath("requires.txt").read_text().split())
    assert requires == {"numpy", "scipy", "mcap", "rerun-sdk", "pyyaml", "rosbags"}


# setup.py run with setuptools.setup replaced, printing the keyword arguments it was given.
CAPTURE_SETUP = """
import json, runpy, setuptools
captured = {}
setuptools.setup = lambda **kw: captured.update(kw)
runpy.run_path("setup.py", run_name="__main__")
print(json.dumps({"data_files": captured["data_files"]}))
"""


def declared_setup(source: Path) -> dict:
    done = subprocess.run([sys.executable, "-c", CAPTURE_SETUP], cwd=source, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def minimal_source_tree(root: Path) -> Path:
    """setup.py with just what it reads, so bags/ and config/ can be arranged at will."""
    root.mkdir()
    for name in ("setup.py", "setup.cfg", "package.xml", "resource"):
        (shutil.copytree if (REPO / name).is_dir() else shutil.copy)(REPO / name, root / name)
    (root / "pgo_chordal").mkdir()
    shutil.copy(REPO / "pgo_chordal" / "__init__.py", root / "pgo_chordal" / "__init__.py")
    (root / "config").mkdir()
    (root / "config" / "default.yaml").write_text("x: 1\n")
    (root / "config" / "notes.txt").write_text("not a parameter file\n")
    (root / "launch").mkdir()
    (root / "launch" / "x.launch.py").write_text("")
    return root


def test_data_files_keep_rosbag2_directories_and_skip_hidden_files(tmp_path):
    root = minimal_source_tree(tmp_path / "src")
    (root / "bags" / "loop_run").mkdir(parents=True)
    (root / "bags" / "single.mcap").write_bytes(b"m")
    (root / "bags" / "loop_run" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (root / "bags" / "loop_run" / "loop_run_0.mcap").write_bytes(b"m")
    (root / "bags" / ".gitkeep").write_text("")
    data_files = {dest: sorted(files) for dest, files in declared_setup(root)["data_files"]}
    assert data_files == {
        "share/ament_index/resource_index/packages": ["resource/pgo_chordal"],
        "share/pgo_chordal": ["package.xml"],
        "share/pgo_chordal/config": ["config/default.yaml"],
        "share/pgo_chordal/launch": ["launch/x.launch.py"],
        "share/pgo_chordal/bags": ["bags/single.mcap"],
        "share/pgo_chordal/bags/loop_run": ["bags/loop_run/loop_run_0.mcap", "bags/loop_run/metadata.yaml"],
    }


@pytest.mark.parametrize("bags", ["empty", "missing"])
def test_data_files_without_bags(tmp_path, bags):
    root = minimal_source_tree(tmp_path / "src")
    if bags == "empty":
        (root / "bags").mkdir()
    destinations = [dest for dest, _files in declared_setup(root)["data_files"]]
    assert not any(dest.startswith("share/pgo_chordal/bags") for dest in destinations)
    assert "share/pgo_chordal" in destinations
