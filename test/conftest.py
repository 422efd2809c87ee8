"""Shared fixtures. Public benchmark graphs are found through ``PGO_DATASETS``."""

from __future__ import annotations

import contextlib
import os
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
