"""TUM trajectory files: one pose a line, ``stamp_s x y z qx qy qz qw`` (docs/ros_interface.md, ``~/save_graph``).

Stamps are written exactly, as ``<sec>.<nanosec>`` with nine digits (:func:`stamp_text`), from the
integer nanoseconds the library keeps them in; values with ``%.9g``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pgo_chordal.core import se3

__all__ = ["stamp_text", "write_tum"]


def stamp_text(stamp_ns: int) -> str:
    """Integer nanoseconds as exact decimal seconds, ``"-1.500000000"``."""
    sign = "-" if stamp_ns < 0 else ""
    sec, nsec = divmod(abs(int(stamp_ns)), 1_000_000_000)
    return f"{sign}{sec}.{nsec:09d}"


def write_tum(path, stamps_ns: np.ndarray, R: np.ndarray, t: np.ndarray) -> Path:
    """Write the poses ``(R (N, 3, 3), t (N, 3))`` at ``stamps_ns (N,)``; returns the path."""
    q = se3.rotmat_to_quat(R) if len(stamps_ns) else np.zeros((0, 4))
    lines = [f"{stamp_text(int(s))} " + " ".join(f"{v:.9g}" for v in (*p, *qq)) for s, p, qq in zip(stamps_ns, t, q)]
    path = Path(path)
    path.write_text("".join(line + "\n" for line in lines))
    return path
