"""Checkpoint files of the back-end (and the node around it): one ``.npz``, written atomically.

A checkpoint is **one file**, a numpy ``.npz`` archive (uncompressed, ``allow_pickle``
never needed): the arrays of :meth:`pgo_chordal.backend.pose_graph_backend.PoseGraphBackend.checkpoint_state`
plus an array ``meta_json`` holding the UTF-8 JSON of its ``meta`` dictionary (to which the
node adds a ``"node"`` section). It is written to a temporary file in the same directory,
flushed and ``fsync``-ed, then renamed over the target with :func:`os.replace` (atomic on
POSIX), and the directory is ``fsync``-ed: a reader sees the previous checkpoint or the new
one, never a mixture, whenever the writer is killed (or the machine loses power); a killed
writer may leave the temporary ``.<name>.partial`` behind, which the next write replaces.

Size: about 112 bytes per odometry sample held (8 MB per hour of 20 Hz odometry, up to
``odometry_history_max_samples``), plus about 1.2 KB per keyframe with its odometry edge
(estimate, raw odometry pose, cumulative covariance, measurement, information) and 400 bytes
per loop closure. ``bags/garage_sim.mcap`` (5497 samples, 2013 keyframes, 2057 edges) gives
2.45 MB, snapshotted in 4 ms, written in 11 ms, loaded in 19 ms.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import numpy as np

from pgo_chordal.core.errors import PgoError

__all__ = ["META_KEY", "read_checkpoint", "write_checkpoint"]

META_KEY = "meta_json"


def write_checkpoint(path, arrays: dict[str, np.ndarray], meta: dict) -> Path:
    """Write ``arrays`` and ``meta`` to ``path`` atomically (module docstring); returns the path."""
    path = Path(path)
    if META_KEY in arrays:
        raise PgoError(f"checkpoint array name {META_KEY!r} is reserved")
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")  # one name: a write after a crash replaces a stale one
    payload = {name: np.asarray(value) for name, value in arrays.items()}
    payload[META_KEY] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    try:
        with open(partial, "wb") as stream:
            np.savez(stream, **payload)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(partial, path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    directory = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(directory)  # the rename itself survives a power loss
    finally:
        os.close(directory)
    return path


def read_checkpoint(path) -> tuple[dict[str, np.ndarray], dict]:
    """``(arrays, meta)`` of a checkpoint file; :class:`PgoError` naming the file if it is not one."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except FileNotFoundError:
        raise PgoError(f"checkpoint {path}: no such file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise PgoError(f"checkpoint {path}: not a readable .npz archive ({exc})") from None
    raw = arrays.pop(META_KEY, None)
    if raw is None or raw.dtype != np.uint8 or raw.ndim != 1:
        raise PgoError(f"checkpoint {path}: no {META_KEY} record")
    try:
        meta = json.loads(raw.tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PgoError(f"checkpoint {path}: unreadable {META_KEY} ({exc})") from None
    if not isinstance(meta, dict):
        raise PgoError(f"checkpoint {path}: {META_KEY} is not a JSON object")
    return arrays, meta
