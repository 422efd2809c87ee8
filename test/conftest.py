"""Shared fixtures. Public benchmark graphs are found through ``PGO_DATASETS``."""

from __future__ import annotations

import contextlib
import os
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def datasets_dir() -> Path:
    """``$PGO_DATASETS``, else ``../shared/datasets`` beside the checkout."""
    return Path(os.environ.get("PGO_DATASETS", REPO.parent / "shared" / "datasets"))


def dataset_path(name: str) -> Path:
    path = datasets_dir() / f"{name}.g2o"
    if not path.exists():
        if os.environ.get("CI"):
            raise FileNotFoundError(f"{path} missing: CI must point PGO_DATASETS at the shared datasets")
        pytest.skip(f"{path} not available (set PGO_DATASETS)")
    return path


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(12345)


@contextlib.contextmanager
def private_ros_domain(domain_id: str):
    """This process and its children on a private DDS domain, loopback discovery only; restored after."""
    saved = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
    os.environ.update(ROS_DOMAIN_ID=domain_id, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    try:
        yield dict(os.environ)
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


# markers by what a module uses, read from its source (setup.cfg registers them)
_MARKER_PATTERNS = {
    "ros": re.compile(r"^\s*(from|import) (rclpy|msg_adapters|test_node_integration|fault_injection)\b|cli\.replay"
                      r"|pgo_node|soak\.py", re.MULTILINE),
    "reference": re.compile(r"\bg2o_reference\b|\bg2opy\b|\bg2o\.(?!g2o)|\bgtsam\b|\bevo\b|\brosbags\b"),
}
SLOW_MODULES = {"test_fault_injection", "test_node_integration", "test_crash_safety", "test_soak_smoke",
                "test_replay_hostile", "test_outlier_rejection", "test_experiments", "test_bench", "test_packaging"}
_module_markers: dict[str, list[str]] = {}


def pytest_collection_modifyitems(items):
    for item in items:
        path = Path(str(item.fspath))
        if str(path) not in _module_markers:
            source = path.read_text()
            names = [name for name, pattern in _MARKER_PATTERNS.items() if pattern.search(source)]
            _module_markers[str(path)] = names + (["slow"] if path.stem in SLOW_MODULES else [])
        for name in _module_markers[str(path)]:
            item.add_marker(name)
