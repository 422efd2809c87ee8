"""Hostile and fuzzed input: g2o files, ROS message adapters, MCAP bags.

Organised by property:

* the g2o reader either parses or raises ``G2oFormatError("<file>:<line>: <reason>")`` at
  the line an independent line-by-line statement of its rules (``reference_error_line``)
  designates -- for truncations, non-finite numbers, hostile ids, duplicates, non-PSD
  information, binary and garbage files, random mutations (hypothesis) -- and never
  raises anything else or hangs: time and memory are measured against file size;
* the message validators return a reason or accept, never raise, and an accepted
  message survives a round trip through the message builders (hypothesis);
* the bag reader raises ``BagError`` naming the file for broken files, skips and
  reports channels it cannot use, orders log times, and fails fast on garbage.

Timing bounds are derived from rates measured on the project machine (2 shared cores),
with wide margins so that load from other processes does not make them flaky:

* valid g2o: 50 MB (16 renumbered copies of torus3D, 224,768 lines) parses in 1.4-2.0 s
  (25-36 MB/s, 6-9 us/line), peak resident memory grows by ~3.6x the file size; a
  quarter of it takes ~1/4 of the time and memory (linear);
* garbage g2o: 10^6 lines of random tokens in ~1.1 s (~1 us/line: a line is only split
  at its tag), 10^6 random-byte lines stop at the first non-text line (milliseconds);
* bounds asserted: valid < 0.3 s/MB and 15 s absolute; garbage per line <= 2x the valid
  per-line cost and < 10 s per 10^6 lines; full/quarter ratio < 8 in time and memory
  (quadratic would be 16); memory < 8x the file size; 10 MB garbage .mcap < 2 s.
"""

from __future__ import annotations

import json
import math
import os
import struct
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import REPO, dataset_path
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from nav_msgs.msg import Odometry
from rclpy.serialization import serialize_message

from msg_adapters.bag import (
    BagSkippedChannelWarning,
    BagWriter,
    bag_topics,
    deserialize,
    inspect_bag,
    message_class,
    message_definition,
    read_bag,
)
from msg_adapters.loop_closure import (
    format_loop_closure_frame_id,
    loop_closure_message,
    parse_loop_closure,
    parse_loop_closure_frame_id,
)
from msg_adapters.odometry import odometry_message, odometry_to_pose
from msg_adapters.validation import (
    MAX_COVARIANCE,
    MAX_POSITION,
    Reason,
    ValidationResult,
    validate_covariance,
    validate_pose,
    validate_stamp,
)
from pgo_chordal.core import se3
from pgo_chordal.core.errors import BagError, G2oFormatError
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY, PoseGraph
from pgo_chordal.io.g2o import (
    MAX_LINE_CHARS,
    euler_information_to_quaternion,
    format_g2o,
    parse_g2o_lines,
    read_g2o,
)

# PGO_FUZZ_SCALE=20 runs 20x the examples (a deep run; the default keeps the file fast)
FUZZ_SCALE = float(os.environ.get("PGO_FUZZ_SCALE", "1"))


def fuzz(examples: int):
    return settings(max_examples=max(1, int(examples * FUZZ_SCALE)), deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


FUZZ = fuzz(150)

# ============================================================================ g2o
INFO = "100 1 0 0 0 0 100 0 0 0 0 100 0 0 0 400 2 0 400 0 400"  # PD, 21 upper-triangular entries
BASE_LINES = [
    "# hostile-input base graph",
    "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1",
    "VERTEX_SE3:QUAT 1 1 0 0 0 0 0.1 0.995",
    "VERTEX3 2 2 0.5 0 0.1 -0.2 0.3",
    "VERTEX_SE3:QUAT 3 3 1 0 0.2 0 0 0.98  # trailing comment",
    "FIX 0",
    f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0.1 0.995 {INFO}",
    f"EDGE3 1 2 1 0.5 0 0.1 -0.2 0.3 {INFO}",
    f"EDGE_SE3:QUAT 2 3 1 0.5 0 0.2 0 0 0.98 {INFO}",
    f"EDGE_SE3:QUAT 0 3 3 1 0 0.2 0 0 0.98 {INFO}",
    "",
]
BASE_TEXT = "\n".join(BASE_LINES)
DATA_LINES = [k for k, line in enumerate(BASE_LINES, start=1) if line.startswith(("VERTEX", "EDGE"))]
LAYOUT = {"VERTEX_SE3:QUAT": (1, 7), "VERTEX3": (1, 6), "EDGE_SE3:QUAT": (2, 28), "EDGE3": (2, 27)}


def parse(text: str, name: str = "g.g2o") -> PoseGraph:
    """Parse in memory; skipped-tag warnings are collected, not issued."""
    return parse_g2o_lines(text, name, on_warning=lambda message: None)


def replaced(line_number: int, field: int, token: str, lines=BASE_LINES) -> str:
    """BASE text with field ``field`` (0 = tag) of line ``line_number`` replaced by ``token``."""
    out = list(lines)
    fields = out[line_number - 1].split("#")[0].split()
    fields[field] = token
    out[line_number - 1] = " ".join(fields)
    return "\n".join(out)


def error_of(text: str, name: str = "g.g2o") -> G2oFormatError:
    with pytest.raises(G2oFormatError) as info:
        parse(text, name)
    error = info.value
    assert str(error) == f"{name}:{error.line}: {error.reason}"
    assert len(str(error)) < 400, "messages stay short whatever the input"
    return error


# ---------------------------------------------------------------- independent reference
def _ref_int(token: str) -> int | None:
    """ASCII decimal integer in the int64 range (the documented id grammar)."""
    body = token[1:] if token[:1] in "+-" else token
    if not (body.isascii() and body.isdigit()):
        return None
    value = int(token)
    return value if -(2**63) <= value < 2**63 else None


def _ref_float(token: str) -> float | None:
    """Python's float grammar restricted to ASCII without '_' (what the documented C-like grammar is)."""
    if not token.isascii() or "_" in token:
        return None
    try:
        return float(token)
    except ValueError:
        return None


def _cholesky_ok(matrix: np.ndarray) -> bool:
    if not np.isfinite(matrix).all():
        return False
    try:
        np.linalg.cholesky(matrix)
    except np.linalg.LinAlgError:
        return False
    return True


def _symmetric(upper: list[float]) -> np.ndarray:
    M = np.zeros((6, 6))
    M[np.triu_indices(6)] = upper
    return M + np.triu(M, 1).T


def reference_error_line(text: str) -> int | None:
    """The line the reader must report for ``text`` (None: it must parse), rule by rule, line by line.

    An independent restatement of the module docstring of ``pgo_chordal.io.g2o``: a syntax
    pass (binary / over-long line stops reading; field counts, id and number grammar,
    finiteness; a file with only unsupported tags), then a meaning pass (quaternion norm,
    information positive definite, gimbal lock and the converted EDGE3 information,
    duplicate ids at their later line, unknown ids, self loops, unknown FIX ids); the
    earliest line of the first pass with a problem.
    """
    syntax: list[int] = []
    rows: list[tuple[int, str, list[int], list[float]]] = []
    fixes: list[tuple[int, list[int]]] = []
    recognised, first_skipped = False, None
    for number, line in enumerate(text.split("\n"), start=1):
        if len(line) > MAX_LINE_CHARS:
            syntax.append(number)
            break
        content = line.split("#", 1)[0]
        if "\x00" in content or "\ufffd" in content:
            syntax.append(number)
            break
        fields = content.split()
        if not fields:
            continue
        tag, rest = fields[0], fields[1:]
        if tag == "FIX":
            recognised = True
            ids = [_ref_int(token) for token in rest]
            if not rest or None in ids:
                syntax.append(number)
            else:
                fixes.append((number, ids))
            continue
        if tag not in LAYOUT:
            first_skipped = first_skipped or number
            continue
        recognised = True
        n_ids, n_values = LAYOUT[tag]
        if len(rest) != n_ids + n_values:
            syntax.append(number)
            continue
        ids = [_ref_int(token) for token in rest[:n_ids]]
        values = [_ref_float(token) for token in rest[n_ids:]]
        if None in ids or None in values or not all(math.isfinite(v) for v in values):
            syntax.append(number)
            continue
        rows.append((number, tag, ids, values))
    if first_skipped is not None and not recognised:
        syntax.append(first_skipped)
    if syntax:
        return min(syntax)

    meaning: list[int] = []
    declared: set[int] = set()
    for number, tag, ids, values in rows:
        if tag.startswith("VERTEX"):
            if tag == "VERTEX_SE3:QUAT" and math.hypot(*values[3:7]) < 1e-12:
                meaning.append(number)
            if ids[0] in declared:
                meaning.append(number)
            declared.add(ids[0])
    for number, tag, ids, values in rows:
        if tag == "EDGE_SE3:QUAT":
            if math.hypot(*values[3:7]) < 1e-12 or not _cholesky_ok(_symmetric(values[7:])):
                meaning.append(number)
        elif tag == "EDGE3":
            info = _symmetric(values[6:])
            if not _cholesky_ok(info) or abs(math.cos(values[4])) < 1e-6:
                meaning.append(number)
            else:
                R = se3.euler_to_rotmat(np.array(values[3:6]))
                if not _cholesky_ok(euler_information_to_quaternion(info, R)):
                    meaning.append(number)
        if tag.startswith("EDGE") and (ids[0] not in declared or ids[1] not in declared or ids[0] == ids[1]):
            meaning.append(number)
    for number, ids in fixes:
        if any(i not in declared for i in ids):
            meaning.append(number)
    return min(meaning) if meaning else None


def check_against_reference(text: str) -> None:
    expected = reference_error_line(text)
    try:
        parse(text, "m.g2o")
    except G2oFormatError as error:
        assert error.line == expected, (str(error), expected)
        assert str(error).startswith(f"m.g2o:{error.line}: ") and len(str(error)) < 400
    else:
        assert expected is None, f"parsed, but line {expected} is wrong"


def test_reference_agrees_on_the_base_file_and_bites():
    assert reference_error_line(BASE_TEXT) is None
    parse(BASE_TEXT)
    assert reference_error_line(replaced(4, 4, "nan")) == 4
    assert reference_error_line(BASE_TEXT.replace("FIX 0", "FIX 7")) == 6


# ---------------------------------------------------------------- truncation
def test_every_truncation_parses_or_fails_at_its_last_line():
    for cut in range(len(BASE_TEXT) + 1):
        prefix = BASE_TEXT[:cut]
        try:
            parse(prefix, "cut.g2o")
        except G2oFormatError as error:
            assert error.line == prefix.count("\n") + 1, (cut, str(error))
        check_against_reference(prefix)


def test_truncated_dataset_lines_fail_at_their_line(rng):
    text = dataset_path("smallGrid3D").read_text()
    for cut in rng.integers(100, len(text), size=12):
        start = text.rfind("\n", 0, cut) + 1
        end = text.find("\n", cut)
        middle = (start + text.rfind(" ", start, end)) // 2 + 1  # whole fields missing
        prefix = text[:middle]
        error = error_of(prefix)
        assert error.line == prefix.count("\n") + 1
        assert "fields after the tag, found" in error.reason


# ---------------------------------------------------------------- numbers
NON_FINITE = ["nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e400", "-1e999"]


def test_non_finite_value_in_any_column_is_named_at_its_line():
    cases = 0
    for line_number in DATA_LINES:
        tag = BASE_LINES[line_number - 1].split()[0]
        n_ids, n_values = LAYOUT[tag]
        for column in range(n_values):
            token = NON_FINITE[cases % len(NON_FINITE)]
            error = error_of(replaced(line_number, 1 + n_ids + column, token))
            assert error.line == line_number
            assert error.reason == f"{tag}: non-finite value {token!r}"
            cases += 1
    assert cases == 3 * 7 + 6 + 3 * 28 + 27


@pytest.mark.parametrize("token, reason", [
    ("18446744073709551616", "does not fit a 64-bit integer"),   # 2^64
    ("9223372036854775808", "does not fit a 64-bit integer"),    # 2^63
    ("-9223372036854775809", "does not fit a 64-bit integer"),
    ("9" * 5000, "does not fit a 64-bit integer"),                # beyond Python's int() digit limit
    ("1e300", "is not an integer"),
    ("1.5", "is not an integer"),
    ("1.0", "is not an integer"),
    ("0x10", "is not an integer"),
    ("٣", "is not an integer"),                                   # Arabic-Indic 3: int() would take it
    ("1_0", "is not an integer"),                                 # int() would take it
    ("+-1", "is not an integer"),
    ("nan", "is not an integer"),
])
def test_hostile_ids_are_located_errors(token, reason):
    for line_number, field in ((3, 1), (7, 1), (7, 2), (8, 2)):
        error = error_of(replaced(line_number, field, token))
        assert error.line == line_number
        assert error.reason.endswith(f"vertex id {token[:40]!r}{'' if len(token) <= 40 else '... (5000 characters)'} "
                                     f"{reason}"), error.reason
    error = error_of(BASE_TEXT.replace("FIX 0", f"FIX 1 {token}"))
    assert error.line == 6 and error.reason.startswith("FIX: vertex id") and error.reason.endswith(reason)


_NON_ASCII_IDS = """
import sys
from pgo_chordal.core.errors import G2oFormatError
from pgo_chordal.io.g2o import parse_g2o_lines
for code_point in (0x10FFFF, 0x365C9, 0x1F600, 0xD800, 0x663):
    for line in (f"VERTEX_SE3:QUAT {chr(code_point)} 0 0 0 0 0 0 1", f"VERTEX_SE3:QUAT 1 {chr(code_point)} 0 0 0 0 0 1",
                 f"EDGE_SE3:QUAT 1 2{chr(code_point)} 0 0 0 0 0 0 1 " + " ".join(["1"] * 21)):
        try:
            parse_g2o_lines([line], "u.g2o")
        except G2oFormatError as error:
            assert error.line == 1 and "is not" in error.reason, error
        else:
            sys.exit(f"accepted {line!r}")
print("ok")
"""


def test_non_ascii_in_numbers_never_reaches_numpy():
    # numpy 2.4's loadtxt parses U+365C9 as the integer 222617 and segfaults on U+10FFFF (C isdigit on
    # a code point), so this runs in a child process: a crash is a clean failure, not a dead session
    result = subprocess.run([sys.executable, "-c", _NON_ASCII_IDS], capture_output=True, text=True, cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    assert (result.returncode, result.stdout.strip()) == (0, "ok"), (result.returncode, result.stderr[-2000:])
    # Unicode white space separates fields, as for str.split
    graph = parse("VERTEX_SE3:QUAT\u30007\u00a00 0 0 0 0 0 1")
    assert graph.ids.tolist() == [7]


@pytest.mark.parametrize("token", ["-5", "+7", "007", "9223372036854775807", "-9223372036854775808"])
def test_any_int64_id_is_accepted(token):
    lines = [line.replace("VERTEX_SE3:QUAT 3 ", f"VERTEX_SE3:QUAT {token} ") for line in BASE_LINES]
    lines = [line.replace("EDGE_SE3:QUAT 2 3 ", f"EDGE_SE3:QUAT 2 {token} ")
             .replace("EDGE_SE3:QUAT 0 3 ", f"EDGE_SE3:QUAT 0 {token} ") for line in lines]
    graph = parse("\n".join(lines))
    assert graph.ids.tolist() == [0, 1, 2, int(token)]
    assert graph.ids[graph.edge_j[2]] == int(token)


@pytest.mark.parametrize("token", ["1_0", "٣", "0x1p3", "1d5", "1,5", "\u00b9", "--1", "e5", "."])
def test_python_only_number_spellings_are_not_numbers(token):
    error = error_of(replaced(2, 3, token))
    assert (error.line, error.reason) == (2, f"VERTEX_SE3:QUAT: {token!r} is not a number")


def test_extreme_ids_do_not_wrap_around_in_edge_kinds():
    hi, lo = 2**63 - 1, -(2**63)
    text = "\n".join([f"VERTEX_SE3:QUAT {hi} 0 0 0 0 0 0 1", f"VERTEX_SE3:QUAT {lo} 0 0 0 0 0 0 1",
                      f"VERTEX_SE3:QUAT {lo + 1} 0 0 0 0 0 0 1",
                      f"EDGE_SE3:QUAT {hi} {lo} 0 0 0 0 0 0 1 {INFO}",       # lo == hi + 1 in int64 wrap
                      f"EDGE_SE3:QUAT {lo} {lo + 1} 0 0 0 0 0 0 1 {INFO}"])
    graph = parse(text)
    assert graph.edge_kinds.tolist() == [EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY]


def test_huge_and_tiny_quaternions_normalise_without_overflow():
    graph = parse("VERTEX_SE3:QUAT 1 0 0 0 1e308 1e308 0 1e308\nVERTEX_SE3:QUAT 2 0 0 0 0 3e-10 0 4e-10")
    s = 1 / math.sqrt(3)
    np.testing.assert_allclose(se3.rotmat_to_quat(graph.rotations), [[s, s, 0, s], [0, 0.6, 0, 0.8]], atol=1e-15)
    assert np.isfinite(graph.rotations).all()
    # below the 1e-12 threshold: an error, and the norm is reported without underflow to 0
    error = error_of("VERTEX_SE3:QUAT 1 0 0 0 0 3e-200 0 4e-200")
    assert error.reason == "VERTEX_SE3:QUAT: vertex quaternion has zero norm (5e-200)"


# ---------------------------------------------------------------- duplicates, order
def test_duplicate_ids_fail_at_the_later_line_naming_the_first():
    cases = {
        "same tag": (replaced(5, 1, "1"), 5, "duplicate vertex id 1 (first declared at line 3)"),
        "across tags": (replaced(4, 1, "0"), 4, "duplicate vertex id 0 (first declared at line 2)"),
        "far apart": (BASE_TEXT + "\n" * 1000 + "VERTEX3 2 0 0 0 0 0 0", len(BASE_LINES) + 1000,
                      "duplicate vertex id 2 (first declared at line 4)"),
        "first of several": (replaced(5, 1, "2").replace("VERTEX_SE3:QUAT 1 1", "VERTEX_SE3:QUAT 0 1"), 3,
                             "duplicate vertex id 0 (first declared at line 2)"),
    }
    for name, (text, line, reason) in cases.items():
        error = error_of(text)
        assert (error.line, error.reason) == (line, reason), name
        check_against_reference(text)


def test_edges_and_fix_before_vertices_give_the_same_graph():
    vertices = [line for line in BASE_LINES if line.startswith("VERTEX")]
    others = [line for line in BASE_LINES if line and not line.startswith(("VERTEX", "#"))]
    reordered = parse("\n".join(others + vertices))
    graph = parse(BASE_TEXT)
    for name in ("ids", "fixed", "edge_i", "edge_j", "edge_kinds", "information", "measurement_translations"):
        np.testing.assert_array_equal(getattr(reordered, name), getattr(graph, name), err_msg=name)
    np.testing.assert_allclose(reordered.rotations, graph.rotations, atol=1e-15)


# ---------------------------------------------------------------- information
@pytest.mark.parametrize("upper, reason", [
    ("-1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1", "not symmetric positive definite"),   # negative diagonal
    ("1 2 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1", "not symmetric positive definite"),    # indefinite
    ("0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0", "not symmetric positive definite"),    # zero
    ("1 1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1", "not symmetric positive definite"),    # PSD, rank 5
    ("1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 -1e-300", "not symmetric positive definite"),
])
def test_non_positive_definite_information_is_located(upper, reason):
    for line_number, tag in ((7, "EDGE_SE3:QUAT"), (8, "EDGE3")):
        lines = list(BASE_LINES)
        lines[line_number - 1] = " ".join(lines[line_number - 1].split()[:-21]) + " " + upper
        error = error_of("\n".join(lines))
        assert error.line == line_number and error.reason.startswith(f"{tag}: information matrix is {reason}")


def test_euler_information_that_overflows_on_conversion_is_located():
    lines = list(BASE_LINES)
    diagonal = " ".join(["1e308 0 0 0 0 0", "1e308 0 0 0 0", "1e308 0 0 0", "1e308 0 0", "1e308 0", "1e308"])
    lines[7] = "EDGE3 1 2 1 0.5 0 0.1 -0.2 0.3 " + diagonal  # finite, definite; J^T Omega J overflows
    error = error_of("\n".join(lines))
    assert error.line == 8
    assert error.reason == "EDGE3: information matrix overflows after conversion to the quaternion parametrisation"


def test_first_bad_row_among_many_is_found_in_linear_time():
    good = f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0.1 0.995 {INFO}\n"
    head = "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0.1 0.995\n"
    n, bad_row = 100_000, 77_777
    non_pd = good.replace(INFO, "1 20" + INFO[len("100 1"):])  # [[1, 20], [20, 100]] is indefinite
    text = head + good * bad_row + non_pd + good * (n - bad_row - 1)
    start = time.perf_counter()
    error = error_of(text)
    seconds = time.perf_counter() - start
    assert error.line == 2 + bad_row + 1 and "not symmetric positive definite" in error.reason
    # a nan 22,222 rows earlier than an unparsable token: the earlier (nan) line is the error
    lines = text.split("\n")
    lines[2 + 55_555] = lines[2 + 55_555].replace(" 0.995 ", " nan ")
    lines[2 + 88_888] = lines[2 + 88_888].replace(" 0.995 ", " zero ")
    error = error_of("\n".join(lines))
    assert (error.line, error.reason) == (2 + 55_555 + 1, "EDGE_SE3:QUAT: non-finite value 'nan'")
    assert seconds < 10.0, f"{seconds:.2f} s to locate one bad matrix among {n}"


# ---------------------------------------------------------------- empty, garbage, binary
@pytest.mark.parametrize("text", ["", "\n", "\n\n\n", "# only a comment", "# a\n   # b\n\t\n", " \t \r\n"])
def test_empty_or_comment_only_files_are_empty_graphs(text, tmp_path):
    path = tmp_path / "empty.g2o"
    path.write_text(text)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        graph = read_g2o(path)
    assert graph.num_vertices == 0 and graph.num_edges == 0


def test_a_file_without_any_supported_tag_is_an_error():
    text = "# a 2D graph\nVERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n"
    error = error_of(text)
    assert error.line == 2
    assert "not a 3D g2o pose graph: 3 line(s) with other tags, the first 'VERTEX_SE2'" in error.reason


def test_skipped_tag_warning_stays_short_for_garbage_tags():
    rng = np.random.default_rng(7)
    garbage = ["".join(rng.choice(list("ABCDEFGH_:"), size=12)) + " 1 2 3" for _ in range(5000)]
    messages: list[str] = []
    graph = parse_g2o_lines(BASE_TEXT + "\n" + "\n".join(garbage) + "\n\x1b[2J 1 2", "g.g2o",
                            on_warning=messages.append)
    assert graph.num_vertices == 4
    (message,) = messages
    assert message.startswith("g.g2o: skipped 5001 line(s) with unsupported tags: ")
    assert "(first at line 12)" in message and "line(s) with other tags" in message
    assert len(message) < 1500
    assert "\x1b" not in message  # terminal escapes in tags are escaped


def _write_garbage_tokens(path: Path, lines: int, seed: int = 0) -> None:
    """``lines`` lines of 3-6 random ASCII tokens (letters, digits, punctuation)."""
    rng = np.random.default_rng(seed)
    alphabet = np.frombuffer(b"abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789.:_-+", dtype=np.uint8)
    width = 24
    block = alphabet[rng.integers(0, alphabet.size, size=(lines, width))]
    spaces = rng.random((lines, width)) < 0.2
    block[spaces] = ord(" ")
    block[:, 0] = alphabet[rng.integers(0, 26, size=lines)]  # every line has a tag
    out = np.concatenate([block, np.full((lines, 1), ord("\n"), dtype=np.uint8)], axis=1)
    path.write_bytes(out.tobytes())


def test_binary_and_non_text_input_fails_at_the_first_bad_line(tmp_path):
    rng = np.random.default_rng(3)
    random_bytes = tmp_path / "random.g2o"
    lines = rng.integers(0, 256, size=(10**6, 8), dtype=np.uint8)
    lines[:, 7] = ord("\n")
    random_bytes.write_bytes(b"VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n" + lines.tobytes())
    start = time.perf_counter()
    with pytest.raises(G2oFormatError) as info:
        read_g2o(random_bytes)
    assert time.perf_counter() - start < 2.0
    assert info.value.line < 100 and "this is not a g2o text file" in info.value.reason

    cases = {
        b"VERTEX_SE3:QUAT 1 0 0\x00 0 0 0 0 1\n": "NUL byte at column 22: this is not a g2o text file",
        b"VERTEX_SE3:QUAT 1 0 0 \xe9 0 0 0 1\n": ("bytes that are not valid UTF-8 at column 23: "
                                                 "this is not a g2o text file"),
        b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\n": ("bytes that are not valid UTF-8 at column 1: "
                                                 "this is not a g2o text file"),
    }
    for k, (bad_line, reason) in enumerate(cases.items()):
        path = tmp_path / f"binary{k}.g2o"
        path.write_bytes(b"VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n" + bad_line)
        with pytest.raises(G2oFormatError) as info:
            read_g2o(path)
        assert (info.value.line, info.value.reason) == (2, reason), str(info.value)
        assert str(info.value).startswith(f"{path}:2: ")
    # inside a comment, bytes are nobody's business
    commented = tmp_path / "commented.g2o"
    commented.write_bytes(b"VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1 # caf\xe9 \x00\n")
    assert read_g2o(commented).num_vertices == 1


def test_lines_are_numbered_at_newlines_only():
    # \x0c, \x1c, \x85 and U+2028 are line breaks for str.splitlines but not for editors or grep -n
    text = "# a\x0cb\x1cc\x85d\u2028e\nVERTEX_SE3:QUAT 0 0 0 0 0 0 0 nan"
    assert error_of(text).line == 2


def test_over_long_lines_stop_reading_at_once(tmp_path):
    path = tmp_path / "long.g2o"
    with open(path, "w") as f:
        f.write(BASE_TEXT)
        f.write("VERTEX_SE3:QUAT 9 " + "1 " * (3 * MAX_LINE_CHARS))
        f.write("\nVERTEX_SE3:QUAT 10 0 0 0 0 0 0 1\n")
    start = time.perf_counter()
    with pytest.raises(G2oFormatError) as info:
        read_g2o(path)
    assert time.perf_counter() - start < 2.0
    assert info.value.line == len(BASE_LINES)
    assert info.value.reason.startswith(f"line longer than {MAX_LINE_CHARS} characters: not a g2o line")
    assert len(str(info.value)) < 400


def test_dev_zero_fails_fast():
    start = time.perf_counter()
    with pytest.raises(G2oFormatError, match=r"^/dev/zero:1: "):
        read_g2o("/dev/zero")
    assert time.perf_counter() - start < 2.0


def test_missing_file_and_directory_name_the_path(tmp_path, capsys):
    from pgo_chordal.cli import main

    missing = tmp_path / "nope.g2o"
    with pytest.raises(FileNotFoundError, match="nope.g2o"):
        read_g2o(missing)
    with pytest.raises(IsADirectoryError, match=str(tmp_path)):
        read_g2o(tmp_path)
    for path in (missing, tmp_path):
        assert main(["optimize", str(path)]) == 1
        err = capsys.readouterr().err
        assert err.startswith("pgo-chordal optimize: error: ") and str(path) in err
    bad = tmp_path / "bad.g2o"
    bad.write_text(replaced(3, 1, "1.5"))
    assert main(["optimize", str(bad)]) == 1
    assert f"{bad}:3: VERTEX_SE3:QUAT: vertex id '1.5' is not an integer" in capsys.readouterr().err


# ---------------------------------------------------------------- time and memory
def _renumbered_torus(copies: int) -> str:
    """``copies`` copies of torus3D with ids shifted by 5000 per copy (one connected block each)."""
    lines = dataset_path("torus3D").read_text().split("\n")
    out = []
    for k in range(copies):
        offset = 5000 * k
        for line in lines:
            fields = line.split()
            if not fields:
                continue
            n_ids = 1 if fields[0].startswith("VERTEX") else 2
            for f in range(1, 1 + n_ids):
                fields[f] = str(int(fields[f]) + offset)
            out.append(" ".join(fields))
    return "\n".join(out) + "\n"


_MEASURE = """
import json, resource, sys, time
from pgo_chordal.io.g2o import read_g2o
peak = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
out = {"base": peak()}
for name in sys.argv[1:]:
    start = time.perf_counter()
    graph = read_g2o(name)
    out[name] = {"seconds": time.perf_counter() - start, "peak": peak(), "edges": graph.num_edges}
    del graph
print(json.dumps(out))
"""


def test_parse_time_and_memory_grow_linearly(tmp_path):
    text = _renumbered_torus(16)
    quarter_text = text[: text.index("\n", len(text) // 4) + 1]
    full, quarter = tmp_path / "full.g2o", tmp_path / "quarter.g2o"
    full.write_text(text)
    quarter.write_text(quarter_text)
    full_mb, quarter_mb = full.stat().st_size / 1e6, quarter.stat().st_size / 1e6
    full_lines = text.count("\n")
    assert full_mb > 50
    # quarter first: ru_maxrss is a running peak
    result = subprocess.run([sys.executable, "-c", _MEASURE, str(quarter), str(full)], capture_output=True,
                            text=True, check=True, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    measured = json.loads(result.stdout)
    t_full, t_quarter = measured[str(full)]["seconds"], measured[str(quarter)]["seconds"]
    grow_full = measured[str(full)]["peak"] - measured["base"]
    grow_quarter = measured[str(quarter)]["peak"] - measured["base"]
    assert measured[str(full)]["edges"] == 16 * 9048
    assert t_full < 15.0 and t_full / full_mb < 0.3, f"{t_full:.2f} s for {full_mb:.1f} MB"
    assert t_full < 8 * max(t_quarter * full_mb / quarter_mb / 4, 0.05), (t_quarter, t_full)
    assert grow_full < 8 * full_mb * 1e6, f"{grow_full / 1e6:.0f} MB for a {full_mb:.0f} MB file"
    assert grow_full < 8 * max(grow_quarter, 10e6), (grow_quarter / 1e6, grow_full / 1e6)

    valid_seconds_per_line = t_full / full_lines
    garbage = tmp_path / "garbage.g2o"
    _write_garbage_tokens(garbage, 10**6)
    start = time.perf_counter()
    with pytest.raises(G2oFormatError) as info:
        read_g2o(garbage)
    t_garbage = time.perf_counter() - start
    assert info.value.line == 1 and "not a 3D g2o pose graph: 1000000 line(s)" in info.value.reason
    assert t_garbage < 10.0 and t_garbage < 2 * valid_seconds_per_line * 10**6 + 0.5, (
        f"garbage {t_garbage:.2f} s per 10^6 lines, valid {valid_seconds_per_line * 1e6:.2f} us/line")


# ---------------------------------------------------------------- hypothesis: round trip
FINITE = st.floats(allow_nan=False, allow_infinity=False, allow_subnormal=True)


@st.composite
def random_graphs(draw):
    n = draw(st.integers(1, 10))
    if draw(st.booleans()):
        start = draw(st.integers(-(2**63), 2**63 - 1 - n))
        ids = list(range(start, start + n))  # consecutive ids: odometry edges
    else:
        ids = draw(st.lists(st.integers(-(2**63), 2**63 - 1), min_size=n, max_size=n, unique=True))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    translations = np.array(draw(st.lists(FINITE, min_size=3 * n, max_size=3 * n))).reshape(n, 3)
    fixed = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    pairs = [] if n < 2 else draw(st.lists(
        st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)).filter(lambda p: p[0] != p[1]), max_size=12))
    m = len(pairs)
    diagonal = np.array(draw(st.lists(st.floats(1e-6, 1e12), min_size=6 * m, max_size=6 * m))).reshape(m, 6)
    off = rng.uniform(-1, 1, size=(m, 6, 6)) * (diagonal.min(axis=1) / 60)[:, None, None]
    information = np.triu(off, 1) + np.swapaxes(np.triu(off, 1), 1, 2)
    information[:, np.arange(6), np.arange(6)] = diagonal  # diagonally dominant: positive definite

    def rotations(k: int) -> np.ndarray:
        q = rng.normal(size=(k, 4))
        return se3.quat_to_rotmat(q / np.linalg.norm(q, axis=1, keepdims=True))

    measurement_translations = np.array(draw(st.lists(FINITE, min_size=3 * m, max_size=3 * m))).reshape(m, 3)
    i = np.array([ids[a] for a, _ in pairs], dtype=np.int64)
    j = np.array([ids[b] for _, b in pairs], dtype=np.int64)
    kinds = [EDGE_KIND_ODOMETRY if ids[b] == ids[a] + 1 else EDGE_KIND_LOOP_CLOSURE for a, b in pairs]
    return PoseGraph.from_arrays(ids, rotations(n), translations, fixed, i, j, rotations(m),
                                 measurement_translations, information, kinds)


@FUZZ
@given(random_graphs())
def test_random_graphs_round_trip_through_text(graph):
    back = parse_g2o_lines(format_g2o(graph), "rt")
    for name in ("ids", "fixed", "edge_i", "edge_j", "edge_kinds", "translations", "measurement_translations",
                 "information"):
        np.testing.assert_array_equal(getattr(back, name), getattr(graph, name), err_msg=name)
    np.testing.assert_allclose(back.rotations, graph.rotations, rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.measurement_rotations, graph.measurement_rotations, rtol=0, atol=1e-12)


# ---------------------------------------------------------------- hypothesis: mutations
SPECIAL_TOKENS = ["nan", "-inf", "1e400", "1e-400", "0", "-0", "1", "2", "3", "7", "1.5", "1e300",
                  "9223372036854775807", "9223372036854775808", "-9223372036854775809", "٣", "1_0", "0x10",
                  "#", "\x00", "\ufffd", "VERTEX_SE3:QUAT", "VERTEX3", "EDGE_SE3:QUAT", "EDGE3", "FIX", "",
                  "1 2", "\t", "\n", "+7", "0.0", "1.5707963267948966", "-1", "1e-320", "\u00a0", "\x1c"]
GARBAGE = st.one_of(st.sampled_from(SPECIAL_TOKENS), st.text(max_size=8),
                    st.integers(-(2**70), 2**70).map(str), st.floats().map(repr),
                    st.binary(max_size=6).map(lambda b: b.decode("latin-1")))


@st.composite
def mutated_texts(draw):
    lines = list(BASE_LINES)
    for _ in range(draw(st.integers(1, 3))):
        k = draw(st.integers(0, len(lines) - 1))
        tokens = lines[k].split(" ")
        operation = draw(st.sampled_from(["delete", "replace", "replace", "duplicate", "insert"]))
        if operation == "delete":
            del tokens[draw(st.integers(0, len(tokens) - 1))]
            lines[k] = " ".join(tokens)
        elif operation == "replace":
            tokens[draw(st.integers(0, len(tokens) - 1))] = draw(GARBAGE)
            lines[k] = " ".join(tokens)
        elif operation == "duplicate":
            lines.insert(draw(st.integers(0, len(lines))), lines[k])
        else:
            lines.insert(k, " ".join(draw(st.lists(GARBAGE, max_size=4))))
    return "\n".join(lines)


@fuzz(400)
@given(mutated_texts())
def test_mutated_files_parse_or_fail_at_the_reference_line(text):
    check_against_reference(text)


# ============================================================================ message adapters
SPECIAL_FLOATS = [0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, 1e-300, 1e-100, 1e100, 1.5e100, 1e300,
                  1.7976931348623157e308, -1.7976931348623157e308, math.nan, math.inf, -math.inf, 1.0, -1.0,
                  MAX_POSITION, MAX_POSITION * (1 + 1e-15), MAX_COVARIANCE]
WILD = st.one_of(st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True), st.sampled_from(SPECIAL_FLOATS))
SANE = st.floats(-1e6, 1e6, allow_subnormal=True)


def mostly(valid, hostile, odds: int = 5):
    """``valid`` about ``odds`` times as often as ``hostile``: messages with several fields
    must often be wholly valid, or the round trip of accepted messages is never exercised."""
    return st.sampled_from([True] * odds + [False]).flatmap(lambda ok: valid if ok else hostile)


POSITIONS = mostly(st.tuples(SANE, SANE, SANE), st.tuples(WILD, WILD, WILD))


@st.composite
def unit_quaternions(draw):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    q = rng.normal(size=4)
    stretch = draw(mostly(st.sampled_from([0.0, 1e-12, 1e-9, 5e-4, -5e-4]), st.sampled_from([2e-3, -0.5, 1e3])))
    return tuple((q / np.linalg.norm(q) * (1 + stretch)).tolist())


QUATERNIONS = mostly(unit_quaternions(), st.tuples(WILD, WILD, WILD, WILD))


@st.composite
def psd_covariances(draw):
    """``A A^T`` times a scale (some beyond the accepted range), rank 6 mostly; or slightly asymmetric."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    A = rng.normal(size=(6, draw(mostly(st.just(6), st.integers(1, 5)))))
    scale = draw(mostly(st.sampled_from([1e-6, 1e-2, 1.0, 1e3, 1e6]),
                        st.sampled_from([5e-324, 1e-300, 1e-120, 1e50, 1e99, 1e101, 1e154])))
    with np.errstate(over="ignore", under="ignore"):
        C = (A @ A.T) * scale
    if draw(st.integers(0, 5)) == 0:  # symmetric up to round-off, or visibly not
        C = C + np.triu(rng.normal(size=(6, 6)) * draw(st.sampled_from([1e-18, 1e-6])), 1) * np.abs(C).max()
    return C.reshape(36).tolist()


COVARIANCES = mostly(psd_covariances(), st.one_of(
    st.lists(WILD, min_size=36, max_size=36),
    st.just([0.0] * 36),
    st.lists(WILD, min_size=6, max_size=6).map(lambda d: np.diag(d).reshape(36).tolist())), odds=3)


def frame_ids(base=None):
    base = st.text(max_size=12) if base is None else base
    well_formed = st.builds(lambda b, s, n: f"{b}@{s}.{n:09d}", base, st.integers(0, 2**32), st.integers(0, 10**9 - 1))
    return st.one_of(st.text(max_size=40), well_formed,
                     st.sampled_from(["base_link@5.5", "base_link@00000000005.000000000", "@1.000000000",
                                      "base link@1.000000000", "base\x1b[2J@1.000000000", "b@@1.000000000",
                                      "base_link@2147483648.000000000", "base_link@1.0000000000", "٣@1.000000000"]))


def fill_pose(pose, position, quaternion, covariance) -> None:
    pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = position
    o = pose.pose.orientation
    o.x, o.y, o.z, o.w = quaternion
    pose.covariance = np.array(covariance, dtype=float)


STAMP_SEC = st.integers(-(2**31), 2**31 - 1)
STAMP_NANOSEC = mostly(st.integers(0, 10**9 - 1), st.integers(10**9, 2**32 - 1))


def assert_well_formed(result: ValidationResult) -> None:
    assert isinstance(result, ValidationResult) and isinstance(result.reason, Reason)
    assert len(result.detail) < 600 and (result.ok or result.detail)


@FUZZ
@given(POSITIONS, QUATERNIONS, COVARIANCES, STAMP_SEC, STAMP_NANOSEC,
       st.text(max_size=30), st.text(max_size=30), st.booleans())
def test_odometry_validation_never_raises_and_accepted_messages_round_trip(
        position, quaternion, covariance, sec, nanosec, frame_id, child_frame_id, require_definite):
    msg = Odometry()
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    msg.header.frame_id, msg.child_frame_id = frame_id, child_frame_id
    fill_pose(msg.pose, position, quaternion, covariance)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # not even a RuntimeWarning from an overflow
        sample, result = odometry_to_pose(msg, require_definite=require_definite)
    assert_well_formed(result)
    assert (sample is not None) == result.accepted
    if sample is None:
        return
    assert all(abs(v) <= MAX_POSITION for v in position) and nanosec < 10**9
    again, result_again = odometry_to_pose(
        odometry_message(sample.stamp_ns, sample.rotation, sample.translation, sample.frame_id,
                         sample.child_frame_id, sample.covariance_standard), require_definite=require_definite)
    assert result_again.reason is result.reason
    assert (again.stamp_ns, again.frame_id, again.child_frame_id) == (sample.stamp_ns, frame_id, child_frame_id)
    np.testing.assert_array_equal(again.translation, sample.translation)
    np.testing.assert_allclose(again.rotation, sample.rotation, rtol=0, atol=1e-12)
    if sample.covariance_standard is None:
        assert again.covariance_standard is None
    else:
        np.testing.assert_array_equal(again.covariance_standard, sample.covariance_standard)


@st.composite
def loop_frame_ids(draw, sec: int, nanosec: int) -> str:
    """Mostly ``base_link@<an earlier stamp>`` (the accepted form), else anything."""
    if sec >= 0 and nanosec < 10**9 and draw(mostly(st.just(True), st.just(False))):
        stamp_j = sec * 10**9 + nanosec
        earlier = st.integers(max(0, stamp_j - 10**12), stamp_j - 1) if stamp_j else st.just(0)
        stamp_i = draw(mostly(earlier, st.integers(stamp_j, stamp_j + 10)))  # the latter: STAMP_ORDER
        base = draw(mostly(st.just("base_link"), st.sampled_from(["robot_1/base", "b\u00e9se", "other"])))
        return f"{base}@{stamp_i // 10**9}.{stamp_i % 10**9:09d}"
    return draw(frame_ids())


@FUZZ
@given(POSITIONS, QUATERNIONS, COVARIANCES, STAMP_SEC, STAMP_NANOSEC, st.data(),
       st.sampled_from([None, "base_link"]), st.booleans())
def test_loop_closure_validation_never_raises_and_accepted_messages_round_trip(
        position, quaternion, covariance, sec, nanosec, data, expected_base, require_definite):
    frame_id = data.draw(loop_frame_ids(sec, nanosec))
    msg = PoseWithCovarianceStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    msg.header.frame_id = frame_id
    fill_pose(msg.pose, position, quaternion, covariance)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        closure, result = parse_loop_closure(msg, require_definite=require_definite,
                                             expected_base_frame=expected_base)
    assert_well_formed(result)
    assert (closure is not None) == result.accepted
    if closure is None:
        return
    assert closure.stamp_i_ns < closure.stamp_j_ns and closure.base_frame.isprintable()
    again, result_again = parse_loop_closure(
        loop_closure_message(closure.stamp_i_ns, closure.stamp_j_ns, closure.rotation, closure.translation,
                             closure.covariance_standard, closure.base_frame),
        require_definite=require_definite, expected_base_frame=expected_base)
    assert result_again.reason is result.reason
    assert (again.stamp_i_ns, again.stamp_j_ns, again.base_frame) == (
        closure.stamp_i_ns, closure.stamp_j_ns, closure.base_frame)
    np.testing.assert_array_equal(again.translation, closure.translation)
    np.testing.assert_allclose(again.rotation, closure.rotation, rtol=0, atol=1e-12)
    if closure.covariance_standard is None:
        assert again.covariance_standard is None
    else:
        np.testing.assert_array_equal(again.covariance_standard, closure.covariance_standard)


@FUZZ
@given(frame_ids(st.text(max_size=2000)))
def test_frame_id_parser_never_raises_and_round_trips(frame_id):
    parsed, result = parse_loop_closure_frame_id(frame_id)
    assert_well_formed(result)
    assert (parsed is None) == (not result.ok)
    if parsed is not None:
        base, stamp_ns = parsed
        assert parse_loop_closure_frame_id(format_loop_closure_frame_id(base, stamp_ns)) == (parsed, result)


@FUZZ
@given(st.lists(st.one_of(WILD, st.text(max_size=3), st.none()), max_size=40), st.booleans())
def test_covariance_validator_takes_anything(values, require_definite):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = validate_covariance(values, require_definite=require_definite)
    assert_well_formed(result)
    if len(values) != 36 or not all(isinstance(v, float) for v in values):
        assert not result.accepted


def test_validators_on_named_extremes():
    huge = np.diag([1e308] * 6).reshape(36)
    assert validate_covariance(huge).reason is Reason.OUT_OF_RANGE           # LinAlgError before
    assert validate_covariance(np.diag([1e99] * 6).reshape(36), require_definite=True).ok
    small = np.diag([2e-100] * 5 + [5e-101]).reshape(36)                     # well conditioned, tiny
    assert validate_covariance(small).ok                                      # semi-definite use
    result = validate_covariance(small, require_definite=True)                # its inverse would be 2e100
    assert result.reason is Reason.COVARIANCE_SINGULAR and "numerically singular" in result.detail
    for tiny in (1e-101, 1e-300, 5e-324):                                     # subnormal: conversion loses PSD-ness
        result = validate_covariance(np.diag([tiny] * 6).reshape(36))
        assert result.reason is Reason.OUT_OF_RANGE and "no entry above 1e-100" in result.detail
    pose = Odometry().pose.pose
    pose.orientation.w = 1.0
    pose.position.x = 2 * MAX_POSITION
    result = validate_pose(pose)
    assert result.reason is Reason.OUT_OF_RANGE and "pose.pose.position.x" in result.detail
    pose.position.x, pose.orientation.x = 0.0, 1e200   # |q| overflows a naive sum of squares
    assert validate_pose(pose).reason is Reason.QUATERNION_NOT_UNIT
    stamp = Odometry().header.stamp
    stamp.nanosec = 2**32 - 1
    assert validate_stamp(stamp).reason is Reason.BAD_STAMP
    long_frame = "x" * 10**6
    _, result = parse_loop_closure_frame_id(long_frame)
    assert result.reason is Reason.BAD_FRAME_ID and len(result.detail) < 300


# ============================================================================ bags
T0 = 1_700_000_000 * 10**9
ODOM, LOOP = "nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseWithCovarianceStamped"
EXPECTED = {"/odom": ODOM, "/loop_closure": LOOP}


def _odometry(k: int) -> Odometry:
    m = Odometry()
    m.header.stamp.sec, m.header.stamp.nanosec = 1_700_000_000 + k, 5
    m.header.frame_id, m.child_frame_id = "odom", "base_link"
    m.pose.pose.position.x = float(k)
    m.pose.pose.orientation.w = 1.0
    return m


def _loop(k: int) -> PoseWithCovarianceStamped:
    m = PoseWithCovarianceStamped()
    m.header.stamp.sec = 1_700_000_000 + k
    m.header.frame_id = f"base_link@{1_700_000_000}.000000000"
    m.pose.pose.orientation.w = 1.0
    m.pose.pose.position.y = float(k)
    return m


def _sample_bag(path: Path, compression: str | None = "zstd", n: int = 60) -> list[tuple[str, int, bytes]]:
    """A small bag in several chunks; returns (topic, log time, CDR) in write (= log time) order."""
    with BagWriter(path, chunk_size=2000, compression=compression) as bag:
        for k in range(n):
            bag.write("/odom", _odometry(k), T0 + k * 10**8)
            if k % 10 == 5:
                bag.write("/loop_closure", _loop(k), T0 + k * 10**8 + 1)
    return [(m.topic, m.stamp_ns, m.data) for m in read_bag(path)]


@pytest.fixture(scope="module")
def sample_bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    out = {}
    for compression in ("zstd", "lz4", None):
        path = root / f"sample_{compression}.mcap"
        out[compression] = (path, _sample_bag(path, compression))
    return out


def _raw_bag(path: Path, channels, compression=CompressionType.ZSTD) -> None:
    """Write channels ``(topic, schema name or None, schema encoding, schema text, message encoding,
    [(log time, data)])`` with the plain mcap writer (no checks of ours)."""
    with open(path, "wb") as stream:
        writer = McapWriter(stream, compression=compression)
        writer.start(profile="ros2", library="test")
        for topic, schema_name, schema_encoding, schema_text, message_encoding, messages in channels:
            schema_id = 0 if schema_name is None else writer.register_schema(
                schema_name, schema_encoding, schema_text.encode())
            channel_id = writer.register_channel(topic=topic, message_encoding=message_encoding, schema_id=schema_id)
            for log_time, data in messages:
                writer.add_message(channel_id=channel_id, log_time=log_time, publish_time=log_time, data=data)
        writer.finish()


def _cdr(messages) -> list[tuple[int, bytes]]:
    return [(T0 + k, serialize_message(m)) for k, m in enumerate(messages)]


def test_clean_bag_inspection(sample_bags):
    path, written = sample_bags["zstd"]
    inspection = inspect_bag(path, EXPECTED)
    assert inspection.topics() == EXPECTED == bag_topics(path)
    assert {c.topic: c.message_count for c in inspection.channels} == {"/odom": 60, "/loop_closure": 6}
    assert all(c.known_type and c.usable for c in inspection.channels)
    assert inspection.problems == [] and inspection.wrong_type_topics == {} and inspection.missing_topics == []
    assert len(written) == 66
    with open(path, "rb") as f:
        assert len(make_reader(f).get_summary().chunk_indexes) > 3  # the cuts below hit several chunks


@pytest.mark.parametrize("compression", ["zstd", "lz4", None])
def test_truncated_mcap_at_many_offsets(sample_bags, compression, tmp_path):
    path, written = sample_bags[compression]
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    chunk_middles = [c.chunk_start_offset + c.chunk_length // 2 for c in summary.chunk_indexes]
    cuts = sorted({*range(0, 48), *chunk_middles, *range(0, len(data), max(1, len(data) // 60)),
                   len(data) - 38, len(data) - 37, len(data) - 9, len(data) - 8, len(data) - 1})
    recovered_counts = []
    for cut in cuts:
        broken = tmp_path / f"cut{cut}.mcap"
        broken.write_bytes(data[:cut])
        with pytest.raises(BagError) as info:
            list(read_bag(broken))
        assert str(info.value).startswith(f"{broken}: ")
        assert any(word in info.value.reason for word in ("empty file", "magic", "truncated", "unfinished"))
        if cut < 8:
            continue
        reports: list[str] = []
        recovered = [(m.topic, m.stamp_ns, m.data) for m in read_bag(broken, recover=True, on_skip=reports.append)]
        assert recovered == written[:len(recovered)], f"cut at {cut}: not a prefix"
        assert len(reports) == 1 and "unfinished or damaged" in reports[0] and str(broken) in reports[0]
        recovered_counts.append(len(recovered))
    assert recovered_counts == sorted(recovered_counts) and len(set(recovered_counts)) > 3
    assert recovered_counts[-1] == len(written)  # cut just before the footer: every chunk is complete
    for cut in (0, 5):
        with pytest.raises(BagError, match="empty file" if cut == 0 else "magic is incomplete"):
            read_bag(tmp_path / f"cut{cut}.mcap", recover=True)


@pytest.mark.parametrize("compression", ["zstd", "lz4", None])
def test_corrupted_bytes_give_bag_errors_only(sample_bags, compression, tmp_path):
    path, written = sample_bags[compression]
    data = path.read_bytes()
    rng = np.random.default_rng(11)
    outcomes = {"read": 0, "error": 0}
    for _ in range(150):
        damaged = bytearray(data)
        position = int(rng.integers(8, len(data) - 8))
        width = int(rng.integers(1, 9))
        end = min(position + width, len(data) - 8)
        damaged[position:end] = rng.integers(0, 256, size=end - position, dtype=np.uint8).tobytes()
        broken = tmp_path / "flipped.mcap"
        broken.write_bytes(bytes(damaged))
        start = time.perf_counter()
        try:
            messages = list(read_bag(broken, on_skip=lambda message: None))
            outcomes["read"] += 1
        except BagError as error:
            assert str(error).startswith(f"{broken}: ")
            outcomes["error"] += 1
            messages = []
        for message in messages:
            try:
                deserialize(message)
            except BagError:
                pass
        recovered = list(read_bag(broken, recover=True, on_skip=lambda message: None))
        try:
            inspect_bag(broken)
        except BagError:
            pass
        assert len(recovered) <= len(written) + 1
        assert time.perf_counter() - start < 2.0
    assert outcomes["error"] > 30, outcomes  # the damage was noticed, not silently read


def test_garbage_mcap_fails_fast(tmp_path):
    rng = np.random.default_rng(5)
    noise = rng.integers(0, 256, size=10 * 2**20, dtype=np.uint8).tobytes()
    magic = b"\x89MCAP0\r\n"
    cases = {"noise.mcap": noise, "magic_noise.mcap": magic + noise, "magic_noise_magic.mcap": magic + noise + magic,
             "header_then_noise.mcap": magic + b"\x01" + noise}
    for name, content in cases.items():
        path = tmp_path / name
        path.write_bytes(content)
        start = time.perf_counter()
        with pytest.raises(BagError) as info:
            list(read_bag(path))
        assert str(info.value).startswith(f"{path}: ")
        with pytest.raises(BagError):
            inspect_bag(path)
        if content.startswith(magic):
            recovered = list(read_bag(path, recover=True, on_skip=lambda message: None))
            assert recovered == []
        assert time.perf_counter() - start < 2.0, name


def test_empty_and_tiny_files_and_bad_directories(tmp_path, sample_bags):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(BagError, match=r"empty\.mcap: empty file \(0 bytes\)"):
        read_bag(empty)
    with pytest.raises(BagError, match="empty file"):
        inspect_bag(empty)
    directory = tmp_path / "bag"
    directory.mkdir()
    meta = directory / "metadata.yaml"

    def metadata(files) -> None:
        meta.write_text(yaml.safe_dump({"rosbag2_bagfile_information": {
            "storage_identifier": "mcap", "relative_file_paths": files}}))

    metadata(["bag_0.mcap"])
    with pytest.raises(BagError, match=r"bag/bag_0\.mcap: listed in .*metadata\.yaml but missing"):
        read_bag(directory)
    metadata("bag_0.mcap")
    with pytest.raises(BagError, match="relative_file_paths is not a list of file names"):
        read_bag(directory)
    metadata(["../outside.mcap"])
    with pytest.raises(BagError, match="is not a file inside the bag directory"):
        read_bag(directory)
    metadata([str(sample_bags["zstd"][0])])  # absolute
    with pytest.raises(BagError, match="is not a file inside the bag directory"):
        read_bag(directory)
    meta.write_bytes(b"\xff\xfe\x00garbage: [")
    with pytest.raises(BagError, match="unreadable rosbag2 metadata"):
        read_bag(directory)
    meta.write_text("just a string")
    with pytest.raises(BagError, match="unreadable rosbag2 metadata"):
        read_bag(directory)
    metadata(["bag_0.mcap"])
    (directory / "bag_0.mcap").write_bytes(b"")
    with pytest.raises(BagError, match=r"bag_0\.mcap: empty file"):
        read_bag(directory)


def test_unknown_schema_is_read_raw_and_fails_only_to_deserialize(tmp_path):
    path = tmp_path / "custom.mcap"
    foo = [(T0 + k, b"\x00\x01\x00\x00" + bytes([k, 0, 0, 0])) for k in range(3)]
    _raw_bag(path, [
        ("/odom", ODOM, "ros2msg", message_definition(ODOM), "cdr", _cdr(_odometry(k) for k in range(4))),
        ("/foo", "my_pkg/msg/Foo", "ros2msg", "int32 a\nstring b\n", "cdr", foo),
    ])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing is skipped
        messages = list(read_bag(path))
        inspection = inspect_bag(path, EXPECTED)
    assert [m.topic for m in messages].count("/foo") == 3 and [m.topic for m in messages].count("/odom") == 4
    assert [m.data for m in messages if m.topic == "/foo"] == [data for _, data in foo]
    for message in messages:
        if message.topic == "/foo":
            with pytest.raises(BagError, match="my_pkg/msg/Foo"):
                deserialize(message)
        else:
            assert isinstance(deserialize(message), Odometry)
    foo_info = next(c for c in inspection.channels if c.topic == "/foo")
    assert (foo_info.type_name, foo_info.known_type, foo_info.usable) == ("my_pkg/msg/Foo", False, True)
    assert inspection.problems == [f"{path}: channel {foo_info.channel_id} on /foo has type my_pkg/msg/Foo, "
                                   "which is not installed: its messages cannot be deserialized"]
    assert inspection.missing_topics == ["/loop_closure"]


def test_unusable_channels_are_skipped_and_reported_once(tmp_path):
    path = tmp_path / "odd.mcap"
    odometry = _cdr(_odometry(k) for k in range(5))
    _raw_bag(path, [
        ("/odom", ODOM, "ros2msg", message_definition(ODOM), "cdr", odometry),
        ("/no_schema", None, "", "", "cdr", odometry),
        ("/json", ODOM, "ros2msg", message_definition(ODOM), "json", [(T0, b"{}"), (T0 + 1, b"{}")]),
        ("/path_name", "../../etc/passwd", "ros2msg", "int32 a", "cdr", odometry),
        ("/browser", "antigravity/msg/Foo", "ros2msg", "int32 a", "cdr", odometry[:1]),
    ])
    for _ in range(2):  # the same reports on every read
        reports: list[str] = []
        messages = list(read_bag(path, on_skip=reports.append))
        assert sorted({m.topic for m in messages}) == ["/browser", "/odom"]
        assert len(messages) == 6
        assert len(reports) == 3 and all(r.startswith(f"{path}: skipping channel ") for r in reports)
        assert any("/no_schema: it has no schema" in r for r in reports)
        assert any("/json: message encoding 'json' is not cdr" in r for r in reports)
        assert any("/path_name: its schema name '../../etc/passwd' is not a ROS 2 message type" in r for r in reports)
    with pytest.warns(BagSkippedChannelWarning, match="/no_schema"):
        list(read_bag(path, topics=["/no_schema", "/odom"]))
    # a type name from a file never imports an arbitrary module (importing antigravity opens a browser)
    browser = next(m for m in read_bag(path, topics="/browser"))
    with pytest.raises(BagError, match="no installed package antigravity"):
        deserialize(browser)
    assert "antigravity" not in sys.modules
    with pytest.raises(BagError, match="no installed package"):
        message_class("os/msg/Path")
    fake = tmp_path / "site" / "fake_interfaces"
    (fake / "msg").mkdir(parents=True)
    (fake / "__init__.py").write_text("")
    (fake / "msg" / "__init__.py").write_text("Number = 42\nclass Plain:\n    pass\n")
    sys.path.insert(0, str(tmp_path / "site"))
    try:
        for name in ("Number", "Plain"):
            with pytest.raises(BagError, match="not a generated ROS message class"):
                message_class(f"fake_interfaces/msg/{name}")
    finally:
        sys.path.remove(str(tmp_path / "site"))
        sys.modules.pop("fake_interfaces.msg", None)
        sys.modules.pop("fake_interfaces", None)
    inspection = inspect_bag(path)
    assert {c.topic for c in inspection.channels if not c.usable} == {"/no_schema", "/json", "/path_name"}
    assert len(inspection.problems) == 4  # three skipped, one type not installed


def test_wrong_types_on_our_topics_are_reported_and_skipped(tmp_path):
    wrong = tmp_path / "wrong.mcap"
    with BagWriter(wrong) as bag:
        for k in range(4):
            pose = PoseStamped()
            pose.header.stamp.sec = 1_700_000_000 + k
            bag.write("/odom", pose, T0 + k)
            bag.write("/loop_closure", _loop(k), T0 + k)
    inspection = inspect_bag(wrong, EXPECTED)
    assert inspection.wrong_type_topics == {"/odom": "geometry_msgs/msg/PoseStamped"}
    assert inspection.missing_topics == ["/odom"]
    assert inspection.topics() == {"/loop_closure": LOOP}
    (problem,) = inspection.problems
    assert problem.endswith("on /odom is skipped: wrong type: it carries geometry_msgs/msg/PoseStamped, "
                            "but /odom must carry nav_msgs/msg/Odometry")
    reports: list[str] = []
    messages = list(read_bag(wrong, expected_types=EXPECTED, on_skip=reports.append))
    assert [m.topic for m in messages] == ["/loop_closure"] * 4
    assert len(reports) == 1 and "/odom" in reports[0] and "PoseStamped" in reports[0]
    assert len(list(read_bag(wrong))) == 8  # without expectations every channel is usable

    # one topic, two channels: the right one is read, the wrong one skipped
    mixed = tmp_path / "mixed.mcap"
    _raw_bag(mixed, [
        ("/odom", ODOM, "ros2msg", message_definition(ODOM), "cdr", _cdr(_odometry(k) for k in range(3))),
        ("/odom", "geometry_msgs/msg/PoseStamped", "ros2msg", message_definition("geometry_msgs/msg/PoseStamped"),
         "cdr", _cdr(PoseStamped() for _ in range(2))),
    ])
    inspection = inspect_bag(mixed, {"/odom": "nav_msgs/Odometry"})
    assert inspection.topics() == {"/odom": ODOM} and inspection.missing_topics == []
    assert inspection.wrong_type_topics == {"/odom": "geometry_msgs/msg/PoseStamped"}
    messages = list(read_bag(mixed, expected_types={"/odom": ODOM}, on_skip=lambda message: None))
    assert [deserialize(m).pose.pose.position.x for m in messages] == [0.0, 1.0, 2.0]


def test_stamps_out_of_order_duplicated_and_jumping_back(tmp_path):
    log_times = [5, 3, 3, 9, 1, 7, 7, 7, 2, 8, 8, 0, 6, 4, 4, 9]
    path = tmp_path / "times.mcap"
    with BagWriter(path, chunk_size=300) as bag:  # many small chunks overlapping in time
        for k, log_time in enumerate(log_times):
            msg = _odometry(k)
            msg.header.stamp.sec = 1_700_000_000 - k  # header stamps run backwards throughout
            bag.write("/odom", msg, T0 + log_time * 10**6)
    with open(path, "rb") as f:
        assert len(make_reader(f).get_summary().chunk_indexes) > 3
    read = list(read_bag(path))
    order = sorted(range(len(log_times)), key=lambda k: log_times[k])  # stable: ties keep write order
    assert [deserialize(m).pose.pose.position.x for m in read] == [float(k) for k in order]
    assert [m.stamp_ns for m in read] == [T0 + log_times[k] * 10**6 for k in order]
    assert [deserialize(m).header.stamp.sec for m in read] == [1_700_000_000 - k for k in order]
    recovered = list(read_bag(path, recover=True))
    assert [deserialize(m).pose.pose.position.x for m in recovered] == [float(k) for k in range(len(log_times))]
    # the independent reader sees the same messages
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        theirs = sorted((stamp, bytes(raw)) for _, stamp, raw in reader.messages())
    assert theirs == sorted((m.stamp_ns, m.data) for m in read)


def _chunk_indexes(path: Path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary().chunk_indexes


def test_absurd_chunk_sizes_and_indexes_are_refused(sample_bags, tmp_path):
    path, _ = sample_bags[None]
    data = path.read_bytes()
    first = _chunk_indexes(path)[0]
    # the chunk record's own uncompressed_size (after opcode, length, start and end times)
    bomb = bytearray(data)
    bomb[first.chunk_start_offset + 25:first.chunk_start_offset + 33] = struct.pack("<Q", 2**40)
    (tmp_path / "bomb.mcap").write_bytes(bytes(bomb))
    with pytest.raises(BagError, match=rf"corrupt chunk at byte offset {first.chunk_start_offset} \(chunk 1 of "
                                       r"\d+, after 0 message\(s\)\): chunk claims 1099511627776 bytes"):
        list(read_bag(tmp_path / "bomb.mcap"))
    # a summary chunk index pointing past the data section
    times = struct.pack("<QQQ", first.message_start_time, first.message_end_time, first.chunk_start_offset)
    at = data.rindex(times) + len(times)
    assert struct.unpack("<Q", data[at:at + 8])[0] == first.chunk_length
    outside = bytearray(data)
    outside[at:at + 8] = struct.pack("<Q", len(data))
    (tmp_path / "outside.mcap").write_bytes(bytes(outside))
    with pytest.raises(BagError, match="lies outside the data section or overlaps another chunk"):
        read_bag(tmp_path / "outside.mcap")
    with pytest.raises(BagError, match="outside.mcap: "):
        inspect_bag(tmp_path / "outside.mcap")
