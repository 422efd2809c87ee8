"""Reading and writing 3D pose graphs in the g2o text format.

(Longer than the ~600 lines a module should have: the reader is one vectorised pass whose
hostile-input rules below are each a few lines of the same parsing state; split, they would
pass that state between modules. The writer is the last 50 lines.)

Supported lines (fields separated by white space, one element a line):

* ``VERTEX_SE3:QUAT id x y z qx qy qz qw`` -- a pose, quaternion ``(x, y, z, w)``.
* ``VERTEX3 id x y z roll pitch yaw`` -- a pose with ``R = Rz(yaw) Ry(pitch) Rx(roll)``
  (the tag of the gtsam / HOG-Man data files; g2o's ``VertexSE3Euler``).
* ``EDGE_SE3:QUAT i j x y z qx qy qz qw I11 I12 .. I16 I22 .. I66`` -- the measurement
  ``Z_ij`` of ``X_i^-1 X_j`` and the 21 upper-triangular entries, row by row, of the 6x6
  information matrix over ``(x, y, z, qx, qy, qz)`` (g2o ``EdgeSE3``).
* ``EDGE3 i j x y z roll pitch yaw I11 .. I66`` -- the same with the measurement in Euler
  angles and the information over ``(x, y, z, roll, pitch, yaw)`` (g2o ``EdgeSE3Euler``).
  The information is converted to the quaternion parametrisation exactly as g2o's
  ``EdgeSE3Euler::read`` does: ``Omega = J^T Omega_euler J`` with ``J`` the Jacobian of
  ``(t, roll, pitch, yaw)`` with respect to ``(t, qx, qy, qz)`` of the (normalised)
  measurement quaternion, ``qw`` held. This reproduces the ``EDGE_SE3:QUAT`` version of
  ``sphere2500`` distributed with SE-Sync from gtsam's ``sphere2500.txt`` to the printed
  digits. gtsam's own ``readG2o`` reads the same measurement but uses the 6x6 unchanged as
  an information over its tangent space ordered *rotation first*, so its translation and
  rotation weights are swapped with respect to g2o's on that file.
* ``FIX id [id ...]`` -- vertices held constant (the gauge).

Conventions of the reader:

* Numbers are read with C-like grammar (numpy's ``loadtxt`` parser): ids are ASCII
  decimal integers ``[+-]?[0-9]+`` in the int64 range (negative ids are accepted; g2o's
  are C ``int``); values are decimal or exponent floats. Python-only spellings
  (``1_000``, non-ASCII digits) are errors; fields are separated by any white space
  (Unicode included, as ``str.split`` does), and a field with a non-ASCII character is
  never handed to numpy (whose ``loadtxt`` misreads or crashes on some code points).
  ``nan``/``inf`` and numbers that overflow (``1e400``) are rejected as non-finite.
* Quaternions are normalised on read (as g2o and gtsam do); a (near-)zero one is an error.
* Vertices may be declared anywhere in the file (gtsam accepts this; g2o itself needs
  them before the edges that use them); every id an edge or ``FIX`` names must be
  declared by some ``VERTEX`` line, else the error names the edge's (or FIX's) line.
  Vertex order in the graph is the order of the ``VERTEX`` lines, edge order that of
  the ``EDGE`` lines.
* Edge kinds: an edge ``i -> j`` is :data:`EDGE_KIND_ODOMETRY` when ``j == i + 1``
  (vertex *ids*, not indices, without int64 wrap-around), otherwise
  :data:`EDGE_KIND_LOOP_CLOSURE`.
* Lines end at ``\\n`` only (so line numbers are those of editors and ``grep -n``).
  Blank lines and everything after a ``#`` are ignored; an empty or comment-only file
  is an empty graph. Lines with any other tag (``VERTEX_SE2``, ``PARAMS_SE3OFFSET``,
  ...) are skipped, and reported once per file by a single warning that counts them per
  tag (the most frequent ones, with the line of each tag's first occurrence): passed to
  ``on_warning(message)`` when given, else issued with :func:`warnings.warn` as
  :class:`G2oSkippedLinesWarning`. A file that has skipped lines but *no* line of a
  supported tag is not a 3D pose graph (a 2D g2o file, random text): that is an error
  at its first line.
* Hostile input: a line holding a NUL byte or bytes that are not UTF-8 (read as U+FFFD)
  outside a comment means the file is not text, and a line longer than
  ``2**20`` characters is not a g2o line; both are errors at that line, and reading
  stops there (so ``/dev/zero`` or a multi-gigabyte binary fails at once). Tokens and
  tags quoted in messages are shortened and ``repr``-escaped.
* Malformed input raises :class:`~pgo_chordal.core.errors.G2oFormatError` whose message is
  ``"<file>:<line>: <reason>"``. Numbers are parsed in bulk per tag, so errors are found
  in two passes: syntax (field counts, numbers that do not parse or are not finite)
  first, then meaning (quaternion norm, information not positive definite, duplicate
  ids, unknown ids, self loops); within a pass the earliest line is reported.
* Cost: time and memory linear in the file size. Each line is split once at its tag;
  the fields of each tag are converted by one ``loadtxt`` call. Locating a bad row
  after a bulk conversion (or a batched Cholesky) failed halves the failing range
  (``n/2 + n/4 + ... = n`` rows re-parsed), so the error path stays linear too.
  Measured on the project machine (test/io/test_hostile_input.py): 25-36 MB/s on valid
  files, peak memory ~3.6x the file size (the fields' text, released before the
  meaning pass, and the parsed arrays); garbage of unknown tags ~1 us per line.

The writer emits ``VERTEX_SE3:QUAT``, one ``FIX`` line for the fixed vertices, and
``EDGE_SE3:QUAT`` lines, every number with ``repr`` (shortest exact round trip), so a
graph written and read back has the same poses and information up to the
rotation -> quaternion -> rotation round off (~1e-16).
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from pgo_chordal.core.errors import G2oFormatError, GraphError
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY, PoseGraph
from pgo_chordal.core.se3 import euler_to_rotmat, quat_to_rotmat, rotmat_to_quat

__all__ = [
    "DISABLED_EDGE_PREFIX",
    "G2oSkippedLinesWarning",
    "format_g2o",
    "parse_g2o_lines",
    "read_g2o",
    "write_g2o",
]

VERTEX_QUAT = "VERTEX_SE3:QUAT"
VERTEX_EULER = "VERTEX3"
EDGE_QUAT = "EDGE_SE3:QUAT"
EDGE_EULER = "EDGE3"
FIX = "FIX"

# tag -> (number of integer ids, number of real values) after the tag
_LAYOUT = {
    VERTEX_QUAT: (1, 7),
    VERTEX_EULER: (1, 6),
    EDGE_QUAT: (2, 7 + 21),
    EDGE_EULER: (2, 6 + 21),
}
_UPPER = np.triu_indices(6)
# entry (r, c) of a symmetric 6x6 -> its position among the 21 row-major upper-triangle values
_SYMMETRIC_FROM_UPPER = np.empty((6, 6), dtype=np.intp)
_SYMMETRIC_FROM_UPPER[_UPPER] = np.arange(21)
_SYMMETRIC_FROM_UPPER[_UPPER[1], _UPPER[0]] = np.arange(21)
_SYMMETRIC_FROM_UPPER = _SYMMETRIC_FROM_UPPER.reshape(36)
_MIN_QUATERNION_NORM = 1e-12
_MIN_COS_PITCH = 1e-6
# A valid line is ~30 numbers; anything near this long is binary or garbage.
MAX_LINE_CHARS = 1 << 20
_REPORTED_TAGS = 10        # tags named in the skipped-lines warning
_COUNTED_TAGS = 1000       # distinct skipped tags counted one by one (garbage has millions)
_INT64_TOKEN = re.compile(r"[+-]?[0-9]{1,19}")  # the grammar of loadtxt's int64 parser
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1

WarningCallback = Callable[[str], None]


class G2oSkippedLinesWarning(UserWarning):
    """Lines with tags this reader does not handle were skipped."""


@dataclass
class _TagLines:
    """The lines of one tag: 1-based line numbers and the text after the tag (comment removed)."""

    line_numbers: list[int] = field(default_factory=list)
    bodies: list[str] = field(default_factory=list)


@dataclass
class _SkippedTags:
    """Lines with unsupported tags: per-tag counts and first lines, capped for garbage input."""

    counts: dict[str, int] = field(default_factory=dict)
    first_line: dict[str, int] = field(default_factory=dict)
    uncounted: int = 0  # lines whose tag arrived after _COUNTED_TAGS distinct ones
    first: int = 0      # the first skipped line

    @property
    def total(self) -> int:
        return sum(self.counts.values()) + self.uncounted

    def add(self, tag: str, line: int) -> None:
        if not self.first:
            self.first = line
        count = self.counts.get(tag)
        if count is not None:
            self.counts[tag] = count + 1
        elif len(self.counts) < _COUNTED_TAGS:
            self.counts[tag] = 1
            self.first_line[tag] = line
        else:
            self.uncounted += 1


@dataclass(frozen=True)
class _Rows:
    """Bulk-parsed numeric lines of one tag."""

    tag: str
    lines: np.ndarray  # (K,) line numbers
    ids: np.ndarray  # (K, n_ids) int64
    values: np.ndarray  # (K, n_values) float


class _Problems:
    """Collects candidate errors of one pass and raises the earliest."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.found: list[tuple[int, str]] = []

    def add(self, line: int, reason: str) -> None:
        self.found.append((int(line), reason))

    def add_first(self, bad: np.ndarray, lines: np.ndarray, reason: Callable[[int], str]) -> None:
        """Record the first row flagged by the boolean mask ``bad`` (rows in line order)."""
        rows = np.flatnonzero(bad)
        if rows.size:
            k = int(rows[np.argmin(lines[rows])])
            self.add(lines[k], reason(k))

    def raise_earliest(self) -> None:
        if self.found:
            line, reason = min(self.found, key=lambda p: p[0])
            raise G2oFormatError(self.source, line, reason)


def _show(token: str, limit: int = 40) -> str:
    """``repr`` of a token for a message, cut to ``limit`` characters (garbage can be huge)."""
    if len(token) <= limit:
        return repr(token)
    return f"{token[:limit]!r}... ({len(token)} characters)"


def _show_tag(tag: str) -> str:
    """A skipped tag as written when it looks like one, else escaped and shortened."""
    return tag if tag.isprintable() and len(tag) <= 40 else _show(tag)


def _first_failing(ok: Callable[[int, int], bool], n: int) -> int:
    """Index of the first row for which a batched check fails, given that ``ok(0, n)`` is false.

    ``ok(lo, hi)`` checks rows ``lo .. hi-1`` at once and must be the conjunction of per-row
    checks. Halving the failing range re-checks ``n/2 + n/4 + ... < n`` rows in total.
    """
    lo, hi = 0, n
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if ok(lo, mid):
            lo = mid
        else:
            hi = mid
    return lo


# ------------------------------------------------------------------------- reading
def read_g2o(path: str | os.PathLike, *, on_warning: WarningCallback | None = None) -> PoseGraph:
    """Read a g2o file into a :class:`PoseGraph` (see the module docstring for the rules).

    Raises :class:`G2oFormatError` on malformed input and :class:`OSError` (whose message
    names the path) if the file cannot be read (missing, a directory, no permission).
    Bytes that are not UTF-8 become U+FFFD, so they surface as a line-numbered format
    error rather than a decoding error. The file is read line by line, each line at most
    :data:`MAX_LINE_CHARS` at a time, so no line is ever held whole beyond that length.
    """
    with open(path, encoding="utf-8", errors="replace", newline="\n") as stream:
        return _parse(_bounded_lines(stream), str(path), on_warning, stacklevel=3)


def _bounded_lines(stream) -> Iterator[str]:
    """The lines of a text stream; a line longer than MAX_LINE_CHARS comes in pieces of that length."""
    while True:
        line = stream.readline(MAX_LINE_CHARS + 1)
        if not line:
            return
        yield line


def parse_g2o_lines(lines: Iterable[str] | str, source_name: str = "<g2o>", *,
                    on_warning: WarningCallback | None = None) -> PoseGraph:
    """Parse g2o lines (without or with their newlines); ``source_name`` prefixes errors.

    A single ``str`` is taken as the whole text and split at ``\\n``.
    """
    if isinstance(lines, str):
        lines = lines.split("\n")
    return _parse(lines, source_name, on_warning, stacklevel=3)


def _parse(lines: Iterable[str], source: str, on_warning: WarningCallback | None,
           stacklevel: int) -> PoseGraph:
    syntax = _Problems(source)
    by_tag, skipped = _split_by_tag(lines, syntax)
    recognised = any(group.line_numbers for group in by_tag.values())
    if skipped.total and not recognised:
        tag = next(iter(skipped.counts), "")
        syntax.add(skipped.first, (
            f"no line of a supported tag ({', '.join((*_LAYOUT, FIX))}) in the input, which is not a "
            f"3D g2o pose graph: {skipped.total} line(s) with other tags, the first {_show(tag)}"))
    elif skipped.total:
        _report_skipped(source, skipped, on_warning, stacklevel + 1)

    rows = {tag: _parse_numeric(tag, by_tag[tag], syntax) for tag in _LAYOUT}
    fix_lines, fix_ids = _parse_fix(by_tag[FIX], syntax)
    del by_tag  # the text of the fields (about the file's size) is not needed any more
    syntax.raise_earliest()

    semantic = _Problems(source)
    vertex_lines, ids, R, t = _vertices(rows[VERTEX_QUAT], rows[VERTEX_EULER], semantic)
    edge_lines, ei_ids, ej_ids, ZR, Zt, info = _edges(rows[EDGE_QUAT], rows[EDGE_EULER], semantic)
    sorted_ids, order = _check_vertex_ids(vertex_lines, ids, semantic)
    _check_references(edge_lines, ei_ids, ej_ids, fix_lines, fix_ids, sorted_ids, semantic)
    semantic.raise_earliest()

    fixed = np.zeros(ids.shape[0], dtype=bool)
    if fix_ids.size:
        fixed[order[np.searchsorted(sorted_ids, fix_ids)]] = True
    # ej > ei first: the int64 difference of far-apart ids wraps around
    consecutive = (ej_ids > ei_ids) & (ej_ids - ei_ids == 1)
    kinds = np.where(consecutive, EDGE_KIND_ODOMETRY, EDGE_KIND_LOOP_CLOSURE)
    return PoseGraph.from_arrays(ids, R, t, fixed, ei_ids, ej_ids, ZR, Zt, info, kinds)


def _not_text_reason(content: str) -> str | None:
    """Why a line (comment removed) is binary rather than g2o text, if it is."""
    nul, replaced = content.find("\x00"), content.find("\ufffd")
    if nul < 0 and replaced < 0:
        return None
    if replaced < 0 or 0 <= nul < replaced:
        return f"NUL byte at column {nul + 1}: this is not a g2o text file"
    return f"bytes that are not valid UTF-8 at column {replaced + 1}: this is not a g2o text file"


def _split_by_tag(lines: Iterable[str], problems: _Problems) -> tuple[dict[str, _TagLines], _SkippedTags]:
    """Split every line once at its tag; group the lines of the known tags, count the others.

    Stops at the first line that is binary or too long (recorded in ``problems``): every
    line before it is grouped, so the earliest error is still found.
    """
    by_tag = {tag: _TagLines() for tag in (*_LAYOUT, FIX)}
    skipped = _SkippedTags()
    for number, line in enumerate(lines, start=1):
        if len(line) > MAX_LINE_CHARS:
            problems.add(number, f"line longer than {MAX_LINE_CHARS} characters: not a g2o line "
                                 f"(it starts {_show(line, 20)})")
            break
        comment = line.find("#")
        content = line if comment < 0 else line[:comment]
        if "\x00" in content or "\ufffd" in content:
            problems.add(number, _not_text_reason(content))
            break
        parts = content.split(None, 1)
        if not parts:
            continue
        group = by_tag.get(parts[0])
        if group is None:
            skipped.add(parts[0], number)
            continue
        body = parts[1].rstrip() if len(parts) > 1 else ""
        if "\n" in body or "\r" in body or not body.isascii():
            # one space between fields (Unicode white space separates them, as for str.split);
            # what is still not ASCII never reaches loadtxt, whose integer parser calls C
            # isdigit() on any code point (numpy 2.4: wrong values, or a segfault for U+10FFFF)
            body = " ".join(body.split())
            if not body.isascii() and parts[0] in _LAYOUT:
                problems.add(number, _row_problem(parts[0], body))
                continue
        group.line_numbers.append(number)
        group.bodies.append(body)
    return by_tag, skipped


def _report_skipped(source: str, skipped: _SkippedTags, on_warning: WarningCallback | None,
                    stacklevel: int) -> None:
    frequent = sorted(skipped.counts.items(), key=lambda item: (-item[1], skipped.first_line[item[0]]))
    named = frequent[:_REPORTED_TAGS]
    per_tag = ", ".join(f"{_show_tag(tag)} x{count} (first at line {skipped.first_line[tag]})"
                        for tag, count in named)
    others = skipped.total - sum(count for _, count in named)
    if others:
        per_tag += f", and {others} line(s) with other tags"
    message = f"{source}: skipped {skipped.total} line(s) with unsupported tags: {per_tag}"
    if on_warning is not None:
        on_warning(message)
    else:
        warnings.warn(message, G2oSkippedLinesWarning, stacklevel=stacklevel)


def _loadtxt(bodies: list[str], dtype: np.dtype) -> np.ndarray | None:
    """All rows converted by numpy's C parser, or ``None`` if any row does not convert.

    ``loadtxt`` skips blank rows, so a short result also means failure.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data" on blank-only slices
            table = np.loadtxt(bodies, dtype=dtype, comments=None, ndmin=1)
    except (ValueError, TypeError, OverflowError):
        return None
    return table if table.shape[0] == len(bodies) else None


def _id_problem(token: str) -> str | None:
    """Why a token is not an int64 vertex id (the grammar loadtxt accepts), if it is not."""
    if _INT64_TOKEN.fullmatch(token) is None:
        digits = token[1:] if token[:1] in "+-" else token
        if digits.isascii() and digits.isdigit():
            return f"vertex id {_show(token)} does not fit a 64-bit integer"
        return f"vertex id {_show(token)} is not an integer"
    if not _INT64_MIN <= int(token) <= _INT64_MAX:
        return f"vertex id {_show(token)} does not fit a 64-bit integer"
    return None


def _row_problem(tag: str, body: str) -> str:
    """Why one line of ``tag`` fails the bulk conversion: field count, then the first bad token."""
    n_ids, n_values = _LAYOUT[tag]
    expected = n_ids + n_values
    fields = body.split()
    if len(fields) != expected:
        return f"{tag} needs {expected} fields after the tag, found {len(fields)}"
    for column, token in enumerate(fields):
        if column < n_ids:
            problem = _id_problem(token)
            if problem is not None:
                return f"{tag}: {problem}"
        elif not token.isascii() or _loadtxt([token], np.dtype(np.float64)) is None:
            return f"{tag}: {_show(token)} is not a number"
    return f"{tag}: the fields {_show(body)} cannot be read as numbers"  # pragma: no cover


def _parse_numeric(tag: str, group: _TagLines, problems: _Problems) -> _Rows:
    """Ids and values of all lines of a tag converted by one ``loadtxt`` call."""
    n_ids, n_values = _LAYOUT[tag]
    lines = np.asarray(group.line_numbers, dtype=np.int64)
    empty = _Rows(tag, lines[:0], np.zeros((0, n_ids), np.int64), np.zeros((0, n_values)))
    bodies = group.bodies
    if not bodies:
        return empty
    row_type = np.dtype([("ids", np.int64, (n_ids,)), ("values", np.float64, (n_values,))])
    table = _loadtxt(bodies, row_type)
    if table is None:
        k = _first_failing(lambda lo, hi: _loadtxt(bodies[lo:hi], row_type) is not None, len(bodies))
        problems.add(lines[k], _row_problem(tag, bodies[k]))
        # a non-finite value before row k would be the earlier error: the rows before k convert
        table = _loadtxt(bodies[:k], row_type) if k else None
        if table is not None:
            _report_non_finite(tag, bodies, lines, np.ascontiguousarray(table["values"]).reshape(-1, n_values),
                               n_ids, problems)
        return empty
    ids = np.ascontiguousarray(table["ids"]).reshape(-1, n_ids)
    values = np.ascontiguousarray(table["values"]).reshape(-1, n_values)
    if _report_non_finite(tag, bodies, lines, values, n_ids, problems):
        return empty
    return _Rows(tag, lines, ids, values)


def _report_non_finite(tag: str, bodies: list[str], lines: np.ndarray, values: np.ndarray, n_ids: int,
                       problems: _Problems) -> bool:
    """Record the first row of ``values`` (rows ``0 .. len(values)-1``) with a nan / inf; any found?"""
    not_finite = ~np.isfinite(values).all(axis=1)
    if not not_finite.any():
        return False

    def reason(k: int) -> str:
        column = n_ids + int(np.flatnonzero(~np.isfinite(values[k]))[0])
        return f"{tag}: non-finite value {_show(bodies[k].split()[column])}"

    problems.add_first(not_finite, lines[:values.shape[0]], reason)
    return True


def _parse_fix(group: _TagLines, problems: _Problems) -> tuple[np.ndarray, np.ndarray]:
    """``FIX`` lines, flattened to one (line, id) pair per fixed id."""
    lines: list[int] = []
    ids: list[int] = []
    for number, body in zip(group.line_numbers, group.bodies):
        fields = body.split()
        if not fields:
            problems.add(number, "FIX needs at least one vertex id")
            continue
        for token in fields:
            problem = _id_problem(token)
            if problem is not None:
                problems.add(number, f"FIX: {problem}")
                break
            ids.append(int(token))
            lines.append(number)
    return np.asarray(lines, dtype=np.int64), np.asarray(ids, dtype=np.int64)


def _unit_quaternions(rows: _Rows, columns: slice, problems: _Problems, what: str) -> np.ndarray:
    q = rows.values[:, columns]
    # scaled by the largest component first: |q| of components near 1e308 overflows, near 1e-170 underflows
    scale = np.abs(q).max(axis=1, initial=0.0)
    scaled = q / np.where(scale > 0, scale, 1.0)[:, None]
    scaled_norm = np.linalg.norm(scaled, axis=1)
    with np.errstate(over="ignore"):
        norm = scaled_norm * scale
    small = norm < _MIN_QUATERNION_NORM
    problems.add_first(small, rows.lines, lambda k: (
        f"{rows.tag}: {what} quaternion has zero norm ({norm[k]:.3g})"))
    # rows with an error get the identity, only so that the rest of the pass stays finite
    return np.where(small[:, None], np.array([0.0, 0.0, 0.0, 1.0]),
                    scaled / np.where(small, 1.0, scaled_norm)[:, None])


def _vertices(quat: _Rows, euler: _Rows, problems: _Problems):
    """Both vertex tags merged back into file order: ``(lines, ids, R, t)``."""
    q = _unit_quaternions(quat, slice(3, 7), problems, "vertex")
    merge = _file_order_merger(quat.lines, euler.lines)
    return (merge(quat.lines, euler.lines), merge(quat.ids[:, 0], euler.ids[:, 0]),
            merge(quat_to_rotmat(q), euler_to_rotmat(euler.values[:, 3:6])),
            merge(quat.values[:, :3], euler.values[:, :3]))


def _file_order_merger(lines_a: np.ndarray, lines_b: np.ndarray) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """Merges rows of two tags into file order; no copy when one tag has no rows (the usual file)."""
    if lines_b.size == 0:
        return lambda a, b: a
    if lines_a.size == 0:
        return lambda a, b: b
    order = np.argsort(np.concatenate([lines_a, lines_b]), kind="stable")
    return lambda a, b: np.concatenate([a, b])[order]


def _symmetric_from_upper(upper: np.ndarray) -> np.ndarray:
    """``(K, 21)`` row-major upper triangles to ``(K, 6, 6)`` symmetric matrices (one gather)."""
    return upper[:, _SYMMETRIC_FROM_UPPER].reshape(-1, 6, 6)


def euler_wrt_quaternion_jacobian(q: np.ndarray) -> np.ndarray:
    """``d (roll, pitch, yaw) / d (qx, qy, qz)`` at unit quaternions ``q (..., 4)``, ``qw`` held.

    The Euler angles are those of the *normalised* perturbed quaternion (g2o's
    ``fromVectorQT`` normalises), which is why the pitch row carries the ``-s * 2q``
    term of the normalisation; roll and yaw are ratios and do not see it.
    """
    x, y, z, w = (q[..., k] for k in range(4))
    a_r, b_r = 2 * (y * z + w * x), w * w - x * x - y * y + z * z
    a_y, b_y = 2 * (x * y + w * z), w * w + x * x - y * y - z * z
    s = 2 * (w * y - x * z)
    d_roll = (b_r[..., None] * np.stack([2 * w, 2 * z, 2 * y], -1)
              - a_r[..., None] * np.stack([-2 * x, -2 * y, 2 * z], -1)) / (a_r * a_r + b_r * b_r)[..., None]
    d_s = np.stack([-2 * z, 2 * w, -2 * x], -1) - s[..., None] * np.stack([2 * x, 2 * y, 2 * z], -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        d_pitch = d_s / np.sqrt(1.0 - s * s)[..., None]
    d_yaw = (b_y[..., None] * np.stack([2 * y, 2 * x, 2 * w], -1)
             - a_y[..., None] * np.stack([2 * x, -2 * y, -2 * z], -1)) / (a_y * a_y + b_y * b_y)[..., None]
    return np.stack([d_roll, d_pitch, d_yaw], axis=-2)


def euler_information_to_quaternion(information_euler: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """g2o ``EdgeSE3Euler``: information over ``(t, rpy)`` to one over ``(t, qx, qy, qz)``.

    ``Omega = J^T Omega_euler J``, ``J = blockdiag(I_3, d rpy / d q_xyz)`` evaluated at the
    measurement rotation. Singular at pitch = +-90 degrees (the reader refuses
    ``|cos(pitch)| < 1e-6``).
    """
    J = np.zeros(information_euler.shape[:-2] + (6, 6))
    J[..., :3, :3] = np.eye(3)
    J[..., 3:, 3:] = euler_wrt_quaternion_jacobian(rotmat_to_quat(rotations))
    return np.einsum("...ki,...kl,...lj->...ij", J, information_euler, J)


def _edges(quat: _Rows, euler: _Rows, problems: _Problems):
    """Both edge tags merged back into file order: ``(lines, from, to, ZR, Zt, Omega)``."""
    q = _unit_quaternions(quat, slice(3, 7), problems, "measurement")
    ZR_euler = euler_to_rotmat(euler.values[:, 3:6])
    info_quat = _symmetric_from_upper(quat.values[:, 7:])
    info_euler = _symmetric_from_upper(euler.values[:, 6:])
    _check_positive_definite(info_quat, quat, problems)
    n_euler = info_euler.shape[0]
    first_bad = _check_positive_definite(info_euler, euler, problems)
    # d pitch / d q grows like 1 / cos(pitch): the conversion is meaningless at the pole
    cos_pitch = np.hypot(ZR_euler[:, 2, 1], ZR_euler[:, 2, 2])
    singular = np.flatnonzero(cos_pitch < _MIN_COS_PITCH)
    if singular.size:
        k = int(singular[0])
        first_bad = min(first_bad, k)
        problems.add(euler.lines[k], (
            f"{EDGE_EULER}: Euler-angle information cannot be converted at pitch "
            f"{np.degrees(euler.values[k, 4]):.6g} deg (gimbal lock, |cos(pitch)| < {_MIN_COS_PITCH:g})"))
    # rows before the first bad one are all convertible: the earliest problem is still found
    converted = euler_information_to_quaternion(info_euler[:first_bad], ZR_euler[:first_bad])
    first_bad = min(first_bad, _check_positive_definite(converted, euler, problems, converted=True))
    if first_bad == n_euler:
        info_euler = converted
    merge = _file_order_merger(quat.lines, euler.lines)
    return (merge(quat.lines, euler.lines),
            merge(quat.ids[:, 0], euler.ids[:, 0]),
            merge(quat.ids[:, 1], euler.ids[:, 1]),
            merge(quat_to_rotmat(q), ZR_euler),
            merge(quat.values[:, :3], euler.values[:, :3]),
            merge(info_quat, info_euler))


def _check_positive_definite(info: np.ndarray, rows: _Rows, problems: _Problems,
                             converted: bool = False) -> int:
    """Finite and a successful Cholesky factorisation, batched; the culprit is found by halving.

    ``info`` holds the first ``len(info)`` rows of ``rows``. Returns the index of the first
    bad row (recorded in ``problems``), or ``len(rows.lines)`` when all are good. (LAPACK's
    Cholesky "succeeds" on NaN input, hence the explicit finiteness test: a conversion of
    huge Euler information can overflow.)
    """
    def ok(lo: int, hi: int) -> bool:
        block = info[lo:hi]
        if not np.isfinite(block).all():
            return False
        try:
            np.linalg.cholesky(block)
        except np.linalg.LinAlgError:
            return False
        return True

    if info.shape[0] == 0 or ok(0, info.shape[0]):
        return rows.lines.shape[0]
    k = _first_failing(ok, info.shape[0])
    note = " after conversion to the quaternion parametrisation" if converted else ""
    if not np.isfinite(info[k]).all():
        problems.add(rows.lines[k], f"{rows.tag}: information matrix overflows{note}")
    else:
        problems.add(rows.lines[k], (
            f"{rows.tag}: information matrix is not symmetric positive definite{note} "
            f"(smallest eigenvalue {np.linalg.eigvalsh(info[k])[0]:.6g})"))
    return k


def _check_vertex_ids(lines: np.ndarray, ids: np.ndarray, problems: _Problems):
    """Duplicate ids (error at the later line, naming the first); returns the id lookup."""
    order = np.argsort(ids, kind="stable")  # ties stay in line order
    sorted_ids = ids[order]
    dup = np.flatnonzero(sorted_ids[1:] == sorted_ids[:-1]) + 1
    if dup.size:
        k = dup[np.argmin(lines[order[dup]])]
        vertex_id = int(sorted_ids[k])
        first = int(lines[order[np.searchsorted(sorted_ids, vertex_id)]])
        problems.add(lines[order[k]], f"duplicate vertex id {vertex_id} (first declared at line {first})")
    return sorted_ids, order


def _known(sorted_ids: np.ndarray, query: np.ndarray) -> np.ndarray:
    if sorted_ids.size == 0:
        return np.zeros(query.shape, dtype=bool)
    pos = np.minimum(np.searchsorted(sorted_ids, query), sorted_ids.size - 1)
    return sorted_ids[pos] == query


def _check_references(edge_lines, ei_ids, ej_ids, fix_lines, fix_ids, sorted_ids, problems) -> None:
    known_i, known_j = _known(sorted_ids, ei_ids), _known(sorted_ids, ej_ids)
    problems.add_first(~(known_i & known_j), edge_lines, lambda k: (
        f"edge {int(ei_ids[k])}->{int(ej_ids[k])} refers to vertex "
        f"{int(ei_ids[k] if not known_i[k] else ej_ids[k])}, which no VERTEX line declares"))
    problems.add_first(ei_ids == ej_ids, edge_lines, lambda k: (
        f"edge {int(ei_ids[k])}->{int(ej_ids[k])} connects a vertex to itself"))
    problems.add_first(~_known(sorted_ids, fix_ids), fix_lines, lambda k: (
        f"FIX refers to vertex {int(fix_ids[k])}, which no VERTEX line declares"))


# ------------------------------------------------------------------------- writing
DISABLED_EDGE_PREFIX = "# weight 0, disabled: "


def format_g2o(graph: PoseGraph) -> str:
    """The graph as g2o text: ``VERTEX_SE3:QUAT`` lines, a ``FIX`` line, ``EDGE_SE3:QUAT`` lines.

    The file is the problem the solver sees: g2o has no edge weight, so an edge of weight
    ``w`` is written with the information ``w Omega``, and an edge of weight 0 (disabled,
    e.g. a loop closure the consistency gate rejected) as a comment, prefixed with
    :data:`DISABLED_EDGE_PREFIX`, that keeps its measurement and information (deleting the
    prefix enables it again). Reading the file back gives the graph without the disabled
    edges. Numbers are written with ``repr`` (shortest string that reads back to the same
    double). Raises :class:`GraphError` on a non-finite pose, measurement or information,
    which the reader would reject.
    """
    ids = graph.ids
    weights = graph.edge_weights
    disabled = weights == 0
    # a weight of exactly 1 (nearly every edge) leaves the information's bits as they are
    information = np.where(((weights == 1) | disabled)[:, None, None], graph.information,
                           graph.information * weights[:, None, None])
    vertex_values = np.concatenate([graph.translations, rotmat_to_quat(graph.rotations)], axis=1)
    edge_values = np.concatenate([
        graph.measurement_translations,
        rotmat_to_quat(graph.measurement_rotations),
        information[:, _UPPER[0], _UPPER[1]],
    ], axis=1)
    for what, values, names in (("vertex", vertex_values, ids),
                                ("edge", edge_values, np.arange(graph.num_edges))):
        bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
        if bad.size:
            raise GraphError(f"cannot write {what} {int(names[bad[0]])}: non-finite values")

    out = [f"{VERTEX_QUAT} {vid} {' '.join(map(repr, row))}"
           for vid, row in zip(ids.tolist(), vertex_values.tolist())]
    fixed_ids = ids[graph.fixed]
    if fixed_ids.size:
        out.append(f"{FIX} {' '.join(map(str, fixed_ids.tolist()))}")
    out.extend(f"{DISABLED_EDGE_PREFIX if off else ''}{EDGE_QUAT} {i} {j} {' '.join(map(repr, row))}"
               for i, j, row, off in zip(ids[graph.edge_i].tolist(), ids[graph.edge_j].tolist(),
                                         edge_values.tolist(), disabled.tolist()))
    return "\n".join(out) + "\n" if out else ""


def write_g2o(graph: PoseGraph, path: str | os.PathLike) -> None:
    """Write :func:`format_g2o` of the graph to ``path`` (overwritten)."""
    text = format_g2o(graph)
    with open(path, "w", encoding="utf-8", newline="\n") as stream:
        stream.write(text)
