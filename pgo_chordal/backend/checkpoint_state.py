"""What a checkpoint holds besides the arrays: format, version, configuration, and their checks.

A checkpoint (docs/design.md §5.8) is ``(arrays, meta)``: the arrays of the graph, the keyframes and
the odometry history (:meth:`~pgo_chordal.backend.keyframes.KeyframeGraph.state`), and a JSON-ready
``meta`` with the format and version, the configuration, the counters and the optimisation state;
:mod:`pgo_chordal.io.checkpoint` writes them as one file. Fed the same inputs afterwards, a back-end
rebuilt from it computes what the uninterrupted one computes.

Version 2 writes the configuration with the parameter names and units of
:class:`~pgo_chordal.backend.config.BackendConfig` (seconds, ``error_function``, ``solver``,
``robust_delta`` 0 for the kernel's default). Version 1 files (nanosecond fields ``*_ns``,
``solver_error``, ``solver_algorithm``, ``robust_delta`` null) are read, their configuration translated.
"""

from __future__ import annotations

from dataclasses import asdict, fields

from pgo_chordal.backend.config import NS_PER_S, BackendConfig
from pgo_chordal.core.errors import PgoError

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "check_header", "config_differences", "config_from_meta",
           "config_json"]

CHECKPOINT_FORMAT = "pgo_chordal.backend"
CHECKPOINT_VERSION = 2
_READABLE_VERSIONS = (1, 2)
_V1_RENAMED = {"solver_error": "error_function", "solver_algorithm": "solver"}


def config_json(config: BackendConfig) -> dict:
    """The configuration as a JSON round trip gives it back (tuples as lists)."""
    return _json_ready(asdict(config))


def check_header(meta: dict) -> None:
    """Raise :class:`PgoError` unless ``meta`` is of a checkpoint this version reads."""
    if meta.get("format") != CHECKPOINT_FORMAT or meta.get("version") not in _READABLE_VERSIONS:
        raise PgoError(f"not a {CHECKPOINT_FORMAT} checkpoint of version {' or '.join(map(str, _READABLE_VERSIONS))} "
                       f"(format {meta.get('format')!r}, version {meta.get('version')!r})")


def _current_names(meta: dict) -> dict:
    """The checkpoint's configuration values under today's names and units."""
    values = dict(meta.get("config", {}))
    if meta.get("version") == 1:
        for old, new in _V1_RENAMED.items():
            if old in values:
                values[new] = values.pop(old)
        for name in [name for name in values if name.endswith("_ns")]:
            values[name[:-3] + "_s"] = values.pop(name) / NS_PER_S
        if values.get("robust_delta", 0.0) is None:
            values["robust_delta"] = 0.0
    return values


def config_from_meta(meta: dict) -> BackendConfig:
    """The configuration a checkpoint was written with."""
    known = {f.name for f in fields(BackendConfig)}
    values = _current_names(meta)
    return BackendConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items() if k in known})


def config_differences(config: BackendConfig, meta: dict) -> list[str]:
    """The configuration fields whose checkpointed value differs from ``config``'s."""
    ours, theirs = config_json(config), _json_ready(_current_names(meta))
    return sorted(name for name in set(ours) | set(theirs) if ours.get(name) != theirs.get(name))


def _json_ready(value):
    """Tuples to lists (what a JSON round trip gives), so configurations compare equal after one."""
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    return value
