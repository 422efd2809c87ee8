"""g2o reader / writer: agreement with g2o and gtsam, exact round trips, located errors."""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import g2opy
import gtsam
import numpy as np
import pytest
from conftest import dataset_path

from pgo_chordal.core import se3
from pgo_chordal.core.errors import G2oFormatError, GraphError
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY, PoseGraph
from pgo_chordal.core.metrics import standard_chi2
from pgo_chordal.io.g2o import (
    DISABLED_EDGE_PREFIX,
    EDGE_QUAT,
    G2oSkippedLinesWarning,
    euler_information_to_quaternion,
    format_g2o,
    parse_g2o_lines,
    read_g2o,
    write_g2o,
)

DATASETS = ["tinyGrid3D", "smallGrid3D", "parking-garage", "sphere2500", "torus3D"]
GTSAM_DATA = Path(gtsam.__file__).resolve().parent / "Data"
IDENTITY_UPPER = "1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1"
UPPER = np.triu_indices(6)


def symmetric(upper) -> np.ndarray:
    M = np.zeros((6, 6))
    M[UPPER] = upper
    return M + np.triu(M, 1).T


def assert_graphs_equal(a: PoseGraph, b: PoseGraph, atol: float = 1e-12) -> None:
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.fixed, b.fixed)
    np.testing.assert_array_equal(a.edge_i, b.edge_i)
    np.testing.assert_array_equal(a.edge_j, b.edge_j)
    np.testing.assert_array_equal(a.edge_kinds, b.edge_kinds)
    np.testing.assert_allclose(a.rotations, b.rotations, rtol=0, atol=atol)
    np.testing.assert_allclose(a.translations, b.translations, rtol=0, atol=atol)
    np.testing.assert_allclose(a.measurement_rotations, b.measurement_rotations, rtol=0, atol=atol)
    np.testing.assert_allclose(a.measurement_translations, b.measurement_translations, rtol=0, atol=atol)
    np.testing.assert_allclose(a.information, b.information, rtol=atol, atol=0)


# ------------------------------------------------------------- agreement with g2o
def g2opy_arrays(path: Path):
    """Vertices by id and edges sorted by (i, j, t) as g2o itself loads them."""
    optimizer = g2opy.SparseOptimizer()
    assert optimizer.load(str(path))
    vertices = {vid: (v.estimate().matrix(), v.fixed()) for vid, v in optimizer.vertices().items()}
    edges = [(e.vertices()[0].id(), e.vertices()[1].id(), e.measurement().matrix(), e.information())
             for e in optimizer.edges()]
    ij = np.array([(i, j) for i, j, _, _ in edges])
    T = np.array([T for _, _, T, _ in edges])
    info = np.array([info for _, _, _, info in edges])
    order = np.lexsort((T[:, 2, 3], T[:, 1, 3], T[:, 0, 3], ij[:, 1], ij[:, 0]))
    return vertices, ij[order], T[order], info[order]


def our_edges_sorted(graph: PoseGraph):
    ids = graph.ids
    ij = np.stack([ids[graph.edge_i], ids[graph.edge_j]], axis=1)
    t = graph.measurement_translations
    order = np.lexsort((t[:, 2], t[:, 1], t[:, 0], ij[:, 1], ij[:, 0]))
    return ij[order], graph.measurement_rotations[order], t[order], graph.information[order]


def unnormalised_rotation_to_ours(R_g2o: np.ndarray, q_norm2: np.ndarray) -> np.ndarray:
    """g2o (2.3, VertexSE3 and EdgeSE3) builds ``R`` from the file's quaternion ``q`` without
    normalising it, which gives ``I + |q|^2 (R(q/|q|) - I)``: undo that."""
    return np.eye(3) + (R_g2o - np.eye(3)) / q_norm2[:, None, None]


@pytest.mark.parametrize("name", DATASETS)
def test_dataset_reads_as_g2o_does(name):
    path = dataset_path(name)
    graph = read_g2o(path)
    vertices, ij, T, info = g2opy_arrays(path)
    # |q|^2 straight from the text, edges sorted like g2opy_arrays sorts them
    rows = [line.split() for line in path.read_text().splitlines()]
    vertex_q2 = np.array([np.sum(np.square(np.array(r[5:9], dtype=float))) for r in rows if r[0][0] == "V"])
    edge_rows = np.array([r[1:10] for r in rows if r[0][0] == "E"], dtype=float)
    edge_order = np.lexsort((edge_rows[:, 4], edge_rows[:, 3], edge_rows[:, 2], edge_rows[:, 1],
                             edge_rows[:, 0]))
    edge_q2 = np.sum(np.square(edge_rows[edge_order, 5:9]), axis=1)

    assert sorted(vertices) == sorted(graph.ids.tolist())
    poses = np.array([vertices[vid][0] for vid in graph.ids.tolist()])
    np.testing.assert_allclose(graph.rotations, unnormalised_rotation_to_ours(poses[:, :3, :3], vertex_q2),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(graph.translations, poses[:, :3, 3], rtol=0, atol=1e-12)
    assert not any(fixed for _, fixed in vertices.values()) and not graph.fixed.any()
    our_ij, ZR, Zt, our_info = our_edges_sorted(graph)
    np.testing.assert_array_equal(our_ij, ij)
    np.testing.assert_allclose(ZR, unnormalised_rotation_to_ours(T[:, :3, :3], edge_q2), rtol=0, atol=1e-12)
    np.testing.assert_allclose(Zt, T[:, :3, 3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(our_info, info, rtol=1e-12, atol=0)


@pytest.mark.parametrize("name", DATASETS)
def test_dataset_round_trip_is_exact(name, tmp_path):
    graph = read_g2o(dataset_path(name))
    graph.set_fixed(int(graph.ids[0]))
    graph.set_fixed(int(graph.ids[-1]))
    out = tmp_path / f"{name}.g2o"
    write_g2o(graph, out)
    back = read_g2o(out)
    assert_graphs_equal(graph, back)
    # the written file is also what g2o reads, FIX included
    vertices, _, _, _ = g2opy_arrays(out)
    assert sorted(vid for vid, (_, fixed) in vertices.items() if fixed) == sorted(
        {int(graph.ids[0]), int(graph.ids[-1])})


def test_edge_kinds_follow_consecutive_ids():
    path = dataset_path("parking-garage")
    graph = read_g2o(path)
    raw = np.array([line.split()[1:3] for line in path.read_text().splitlines()
                    if line.startswith("EDGE")], dtype=np.int64)
    expected = np.where(raw[:, 1] == raw[:, 0] + 1, EDGE_KIND_ODOMETRY, EDGE_KIND_LOOP_CLOSURE)
    np.testing.assert_array_equal(graph.edge_kinds, expected)
    assert 0 < (expected == EDGE_KIND_LOOP_CLOSURE).sum() < expected.size


def test_torus_parses_well_under_a_second():
    path = dataset_path("torus3D")
    best = min(_timed(read_g2o, path) for _ in range(3))
    assert best < 0.5, f"reading torus3D took {best:.3f} s"


def _timed(fn, *args) -> float:
    start = time.perf_counter()
    fn(*args)
    return time.perf_counter() - start


# ------------------------------------------------------------- gtsam's tags
def _gtsam_edge_lines() -> list[str]:
    return [line for line in (GTSAM_DATA / "sphere2500.txt").read_text().splitlines() if line.strip()]


def test_gtsam_edge_only_file_is_rejected_at_its_first_edge():
    # gtsam's sphere2500.txt has EDGE3 lines and no vertex at all
    path = GTSAM_DATA / "sphere2500.txt"
    with pytest.raises(G2oFormatError) as info:
        read_g2o(path)
    assert f"{path}:1:" in str(info.value)
    assert "edge 0->1 refers to vertex 0, which no VERTEX line declares" in str(info.value)


def test_vertex3_edge3_and_quat_tags_match_gtsam(tmp_path):
    """A file mixing all four tags, read by gtsam.readG2o and by us."""
    rng = np.random.default_rng(7)
    reference = read_g2o(dataset_path("sphere2500"))
    ids = reference.ids.tolist()
    rpy = se3.rotmat_to_euler(reference.rotations)
    lines = []
    for k, vid in enumerate(ids):
        t = reference.translations[k]
        if k % 2:
            q = se3.rotmat_to_quat(reference.rotations[k]) * (-2.5 if k % 4 == 1 else 1.0)
            lines.append(f"VERTEX_SE3:QUAT {vid} " + " ".join(map(repr, [*t.tolist(), *q.tolist()])))
        else:
            lines.append(f"VERTEX3 {vid} " + " ".join(map(repr, [*t.tolist(), *rpy[k].tolist()])))
    edge3 = _gtsam_edge_lines()
    lines += edge3[:200]
    # EDGE_SE3:QUAT with dense random information, to pin the block order
    quat_infos = []
    for k in range(50):
        i, j = ids[k], ids[k + 7]
        Ri, ti, Rj, tj = (reference.rotations[k], reference.translations[k],
                          reference.rotations[k + 7], reference.translations[k + 7])
        ZR, Zt = se3.relative(Ri, ti, Rj, tj)
        A = rng.normal(size=(6, 6))
        omega = A @ A.T + 6 * np.eye(6)
        quat_infos.append(omega)
        values = [*Zt.tolist(), *se3.rotmat_to_quat(ZR).tolist(), *omega[UPPER].tolist()]
        lines.append(f"EDGE_SE3:QUAT {i} {j} " + " ".join(map(repr, values)))
    path = tmp_path / "mixed.g2o"
    path.write_text("\n".join(lines) + "\n")

    graph = read_g2o(path)
    factors, values = gtsam.readG2o(str(path), True)
    assert values.size() == graph.num_vertices == len(ids)
    for k, vid in enumerate(ids):
        pose = values.atPose3(vid)
        np.testing.assert_allclose(graph.rotations[k], pose.rotation().matrix(), atol=1e-12)
        np.testing.assert_allclose(graph.translations[k], pose.translation(), atol=1e-12)

    assert factors.size() == graph.num_edges == 250
    for k in range(graph.num_edges):
        factor = factors.at(k)
        assert list(factor.keys()) == [ids[graph.edge_i[k]], ids[graph.edge_j[k]]]
        np.testing.assert_allclose(graph.measurement_rotations[k], factor.measured().rotation().matrix(),
                                   atol=1e-12)
        np.testing.assert_allclose(graph.measurement_translations[k], factor.measured().translation(),
                                   atol=1e-12)
    # EDGE_SE3:QUAT: gtsam reorders g2o's (t, R) information into its (R, t) tangent order
    swap = np.r_[3:6, 0:3]
    for k, omega in zip(range(200, 250), quat_infos):
        gtsam_info = factors.at(k).noiseModel().information()
        np.testing.assert_allclose(graph.information[k], gtsam_info[np.ix_(swap, swap)], rtol=1e-9)
        np.testing.assert_allclose(graph.information[k], omega, rtol=1e-12)
    # EDGE3: gtsam takes the file's 6x6 verbatim (as rotation-first); we convert it like g2o
    for k in range(200):
        raw = symmetric(np.array(edge3[k].split()[9:], dtype=float))
        np.testing.assert_allclose(factors.at(k).noiseModel().information(), raw, rtol=1e-9)
        J = _numerical_euler_jacobian(graph.measurement_rotations[k])
        np.testing.assert_allclose(graph.information[k], J.T @ raw @ J, rtol=1e-6, atol=1e-6)


def _numerical_euler_jacobian(R: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """g2o's ``jac_quat3_euler3``: central differences of rpy w.r.t. (qx, qy, qz), qw held."""
    q = se3.rotmat_to_quat(R)
    J = np.eye(6)
    for c in range(3):
        d = np.zeros(4)
        d[c] = h
        J[3:, 3 + c] = (se3.rotmat_to_euler(se3.quat_to_rotmat(q + d))
                        - se3.rotmat_to_euler(se3.quat_to_rotmat(q - d))) / (2 * h)
    return J


def test_edge3_information_reproduces_the_se_sync_quaternion_file():
    """SE-Sync's sphere2500.g2o is gtsam's sphere2500.txt converted by g2o's EdgeSE3Euler."""
    text = "\n".join(f"VERTEX3 {k} 0 0 0 0 0 0" for k in range(2500)) + "\n"
    text += "\n".join(_gtsam_edge_lines())
    ours = our_edges_sorted(parse_g2o_lines(text.splitlines(), "sphere2500.txt+vertices"))
    se_sync = our_edges_sorted(read_g2o(dataset_path("sphere2500")))  # lists the edges in another order
    np.testing.assert_array_equal(ours[0], se_sync[0])
    np.testing.assert_allclose(ours[2], se_sync[2], atol=1e-12)
    # the .g2o file prints 6 significant digits
    np.testing.assert_allclose(ours[1], se_sync[1], atol=2e-6)
    scale = np.abs(se_sync[3]).max(axis=(1, 2))[:, None, None]
    assert np.max(np.abs(ours[3] - se_sync[3]) / scale) < 2e-5


def test_euler_information_conversion_matches_finite_differences(rng):
    rpy = rng.uniform([-np.pi, -1.4, -np.pi], [np.pi, 1.4, np.pi], size=(20, 3))
    R = se3.euler_to_rotmat(rpy)
    A = rng.normal(size=(20, 6, 6))
    omega = A @ np.swapaxes(A, 1, 2) + np.eye(6)
    converted = euler_information_to_quaternion(omega, R)
    for k in range(20):
        J = _numerical_euler_jacobian(R[k])
        np.testing.assert_allclose(converted[k], J.T @ omega[k] @ J, rtol=1e-6, atol=1e-6)


# ------------------------------------------------------------- reader behaviour
BASE_LINES = [
    "# a small graph",                                                     # 1
    "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1",                                     # 2
    "VERTEX_SE3:QUAT 1 1 0 0 0 0 0 1",                                     # 3
    "VERTEX3 2 2 0 0 0 0 0.5",                                             # 4
    "",                                                                    # 5
    f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {IDENTITY_UPPER}",                   # 6
    f"EDGE3 1 2 1 0 0 0 0 0.5 {IDENTITY_UPPER}",                           # 7
    f"EDGE_SE3:QUAT 0 2 2 0 0 0 0 0.2474039593 0.9689124217 {IDENTITY_UPPER}  # loop",  # 8
    "FIX 0",                                                               # 9
]


def write_lines(tmp_path: Path, lines: list[str]) -> Path:
    path = tmp_path / "graph.g2o"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_base_graph_reads_with_kinds_fix_and_normalised_quaternions(tmp_path):
    graph = read_g2o(write_lines(tmp_path, BASE_LINES))
    assert graph.ids.tolist() == [0, 1, 2]
    assert graph.fixed.tolist() == [True, False, False]
    assert graph.edge_kinds.tolist() == [EDGE_KIND_ODOMETRY, EDGE_KIND_ODOMETRY, EDGE_KIND_LOOP_CLOSURE]
    np.testing.assert_allclose(graph.rotations[2], se3.exp_so3(np.array([0, 0, 0.5])), atol=1e-15)
    np.testing.assert_allclose(se3.log_so3(graph.measurement_rotations[2]), [0, 0, 0.5], atol=1e-9)


def test_edge_kind_uses_ids_not_indices():
    lines = [f"VERTEX3 {vid} 0 0 0 0 0 0" for vid in (10, 11, 20, 21, 2)]
    lines += [f"EDGE3 {i} {j} 1 0 0 0 0 0 {IDENTITY_UPPER}" for i, j in
              ((10, 11), (11, 20), (20, 21), (21, 2), (21, 20))]
    graph = parse_g2o_lines(lines, "kinds")
    # 11->20 and 21->2 join consecutive *indices* but not ids; 21->20 runs backwards
    assert graph.edge_kinds.tolist() == [EDGE_KIND_ODOMETRY, EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY,
                                         EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_LOOP_CLOSURE]


def test_quaternions_are_normalised(tmp_path):
    lines = list(BASE_LINES)
    lines[2] = "VERTEX_SE3:QUAT 1 1 0 0 0 0 0.7071067811865476 0.7071067811865476"
    unit = read_g2o(write_lines(tmp_path, lines))
    lines[2] = "VERTEX_SE3:QUAT 1 1 0 0 0 0 3 3"
    scaled = read_g2o(write_lines(tmp_path, lines))
    np.testing.assert_allclose(scaled.rotations, unit.rotations, atol=1e-15)
    np.testing.assert_allclose(scaled.rotations[1] @ scaled.rotations[1].T, np.eye(3), atol=1e-15)


def test_vertices_may_follow_the_edges_that_use_them(tmp_path):
    lines = BASE_LINES[5:9] + BASE_LINES[:5]
    moved = read_g2o(write_lines(tmp_path, lines))
    assert_graphs_equal(moved, read_g2o(write_lines(tmp_path, BASE_LINES)), atol=0)


def test_skipped_tags_give_one_warning_counted_per_tag(tmp_path):
    lines = BASE_LINES + ["VERTEX_SE2 7 0 0 0", "PARAMS_SE3OFFSET 0 0 0 0 0 0 0 1", "VERTEX_SE2 8 0 0 0"]
    path = write_lines(tmp_path, lines)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        graph = read_g2o(path)
    assert graph.num_vertices == 3
    assert len(caught) == 1
    assert issubclass(caught[0].category, G2oSkippedLinesWarning)
    message = str(caught[0].message)
    assert "skipped 3 line(s)" in message
    assert "VERTEX_SE2 x2" in message and "PARAMS_SE3OFFSET x1" in message
    assert caught[0].filename == __file__  # attributed to the caller

    received: list[str] = []
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the callback replaces warnings.warn
        read_g2o(path, on_warning=received.append)
    assert received == [message]


def test_no_warning_without_unknown_tags(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_g2o(write_lines(tmp_path, BASE_LINES))


def _replace(line_number: int, text: str) -> list[str]:
    lines = list(BASE_LINES)
    lines[line_number - 1] = text
    return lines


MALFORMED = {
    "vertex field count": (_replace(3, "VERTEX_SE3:QUAT 1 1 0 0 0 0 1"), 3,
                           "VERTEX_SE3:QUAT needs 8 fields after the tag, found 7"),
    "edge field count": (_replace(6, f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {IDENTITY_UPPER} 0"), 6,
                         "EDGE_SE3:QUAT needs 30 fields after the tag, found 31"),
    "edge3 field count": (_replace(7, "EDGE3 1 2 1 0 0 0 0 0.5 1 0 0"), 7,
                          "EDGE3 needs 29 fields after the tag, found 11"),
    "non-numeric value": (_replace(4, "VERTEX3 2 2 0 zero 0 0 0.5"), 4, "VERTEX3: 'zero' is not a number"),
    "non-integer id": (_replace(6, f"EDGE_SE3:QUAT 0 1.0 1 0 0 0 0 0 1 {IDENTITY_UPPER}"), 6,
                       "EDGE_SE3:QUAT: vertex id '1.0' is not an integer"),
    "nan value": (_replace(2, "VERTEX_SE3:QUAT 0 0 nan 0 0 0 0 1"), 2,
                  "VERTEX_SE3:QUAT: non-finite value 'nan'"),
    "infinite information": (_replace(7, f"EDGE3 1 2 1 0 0 0 0 0.5 {IDENTITY_UPPER[:-1]}inf"), 7,
                             "EDGE3: non-finite value 'inf'"),
    "zero vertex quaternion": (_replace(3, "VERTEX_SE3:QUAT 1 1 0 0 0 0 0 0"), 3,
                               "VERTEX_SE3:QUAT: vertex quaternion has zero norm"),
    "zero edge quaternion": (_replace(6, f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 0 {IDENTITY_UPPER}"), 6,
                             "EDGE_SE3:QUAT: measurement quaternion has zero norm"),
    "negative information": (_replace(6, "EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 "
                                         "1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 -1 0 1"), 6,
                             "EDGE_SE3:QUAT: information matrix is not symmetric positive definite"),
    "indefinite information": (_replace(7, "EDGE3 1 2 1 0 0 0 0 0.5 "
                                           "1 2 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1"), 7,
                               "EDGE3: information matrix is not symmetric positive definite"),
    "semidefinite information": (_replace(8, "EDGE_SE3:QUAT 0 2 2 0 0 0 0 0 1 "
                                             "1 1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1"), 8,
                                 "EDGE_SE3:QUAT: information matrix is not symmetric positive definite"),
    "unknown edge vertex": (_replace(7, f"EDGE3 1 5 1 0 0 0 0 0.5 {IDENTITY_UPPER}"), 7,
                            "edge 1->5 refers to vertex 5, which no VERTEX line declares"),
    "duplicate vertex id": (_replace(4, "VERTEX3 1 2 0 0 0 0 0.5"), 4,
                            "duplicate vertex id 1 (first declared at line 3)"),
    "self loop": (_replace(8, f"EDGE_SE3:QUAT 2 2 2 0 0 0 0 0 1 {IDENTITY_UPPER}"), 8,
                  "edge 2->2 connects a vertex to itself"),
    "fix unknown vertex": (_replace(9, "FIX 0 9"), 9, "FIX refers to vertex 9, which no VERTEX line declares"),
    "fix non-integer": (_replace(9, "FIX zero"), 9, "FIX: vertex id 'zero' is not an integer"),
    "fix without ids": (_replace(9, "FIX"), 9, "FIX needs at least one vertex id"),
    "gimbal lock": (_replace(7, f"EDGE3 1 2 1 0 0 0 {np.pi / 2!r} 0 {IDENTITY_UPPER}"), 7,
                    "EDGE3: Euler-angle information cannot be converted at pitch 90 deg (gimbal lock"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_input_names_file_line_and_reason(case, tmp_path):
    lines, line, reason = MALFORMED[case]
    path = write_lines(tmp_path, lines)
    with pytest.raises(G2oFormatError) as info:
        read_g2o(path)
    assert info.value.line == line
    assert info.value.path == str(path)
    assert info.value.reason.startswith(reason), info.value.reason
    assert str(info.value).startswith(f"{path}:{line}: {reason}")


def test_earliest_error_of_a_pass_is_reported(tmp_path):
    lines = list(BASE_LINES)
    lines[7] = f"EDGE_SE3:QUAT 0 9 2 0 0 0 0 0 1 {IDENTITY_UPPER}"  # unknown vertex, line 8
    lines[2] = "VERTEX_SE3:QUAT 1 1 0 0 0 0 0 0"                     # zero quaternion, line 3
    with pytest.raises(G2oFormatError, match=r"graph\.g2o:3: VERTEX_SE3:QUAT: vertex quaternion"):
        read_g2o(write_lines(tmp_path, lines))


def test_syntax_errors_are_reported_before_meaning(tmp_path):
    lines = list(BASE_LINES)
    lines[2] = "VERTEX_SE3:QUAT 1 1 0 0 0 0 0 0"  # zero quaternion, line 3
    lines[8] = "FIX one"                          # syntax, line 9
    with pytest.raises(G2oFormatError, match=r"graph\.g2o:9: FIX: vertex id 'one'"):
        read_g2o(write_lines(tmp_path, lines))


@pytest.mark.parametrize("name", ["tinyGrid3D", "torus3D"])
def test_truncated_file_fails_at_its_last_line(name, tmp_path):
    text = dataset_path(name).read_text()
    cut = int(len(text) * 0.6)
    start = text.rfind("\n", 0, cut) + 1
    end = text.find("\n", cut)
    cut = (start + end) // 2  # middle of a line: whole fields are missing
    truncated = text[:cut]
    path = tmp_path / "truncated.g2o"
    path.write_text(truncated)
    last_line = truncated.count("\n") + 1
    with pytest.raises(G2oFormatError) as info:
        read_g2o(path)
    assert str(info.value).startswith(f"{path}:{last_line}: ")
    assert "fields after the tag, found" in info.value.reason


def test_parse_lines_and_format_round_trip_in_memory():
    graph = parse_g2o_lines(BASE_LINES, "memory")
    text = format_g2o(graph)
    assert text.splitlines()[3] == "FIX 0"
    assert_graphs_equal(parse_g2o_lines(text.splitlines(), "again"), graph)
    with pytest.raises(G2oFormatError, match="^memory:3: "):
        parse_g2o_lines(_replace(3, "VERTEX_SE3:QUAT 1"), "memory")


def test_edge_weights_are_written_into_the_information_and_weight_0_as_a_comment():
    """g2o has no edge weight: the file must be the weighted problem (the same chi2 at the same poses)."""
    graph = parse_g2o_lines(BASE_LINES, "memory")
    graph.set_edge_weight(1, 0.25)
    graph.set_edge_weight(2, 0.0)
    text = format_g2o(graph)
    back = parse_g2o_lines(text.splitlines(), "again")
    assert back.num_edges == 2 and text.splitlines()[-1].startswith(f"{DISABLED_EDGE_PREFIX}{EDGE_QUAT} 0 2 ")
    np.testing.assert_array_equal(back.information[0], graph.information[0])  # weight 1: the same bits
    np.testing.assert_allclose(back.information[1], 0.25 * graph.information[1], rtol=1e-15, atol=0)
    R, t = se3.exp_so3(np.array([[0.1, -0.2, 0.3], [0.0, 0.1, 0.0], [0.3, 0.0, -0.1]])), np.eye(3)
    assert standard_chi2(back, R, t) == pytest.approx(standard_chi2(graph, R, t), rel=1e-12)
    # deleting the prefix enables the edge again, with its own information
    enabled = parse_g2o_lines(text.replace(DISABLED_EDGE_PREFIX, "").splitlines(), "enabled")
    np.testing.assert_array_equal(enabled.information[2], graph.information[2])


def test_writer_refuses_non_finite_values(tmp_path):
    graph = parse_g2o_lines(BASE_LINES, "memory")
    translations = graph.translations.copy()
    translations[1, 0] = np.nan
    graph.set_poses(graph.rotations.copy(), translations)
    with pytest.raises(GraphError, match="vertex 1"):
        write_g2o(graph, tmp_path / "bad.g2o")


def test_empty_file_is_an_empty_graph(tmp_path):
    graph = read_g2o(write_lines(tmp_path, ["# nothing", ""]))
    assert graph.num_vertices == 0 and graph.num_edges == 0
    assert format_g2o(graph) == ""


# ------------------------------------------------------------- PoseGraph.from_arrays
def test_from_arrays_equals_incremental_building(rng):
    n, m = 6, 9
    ids = rng.permutation(np.arange(100, 100 + n))
    R = se3.exp_so3(rng.normal(size=(n, 3)))
    t = rng.normal(size=(n, 3))
    fixed = rng.random(n) < 0.3
    ei = rng.integers(0, n, size=m)
    ej = (ei + rng.integers(1, n, size=m)) % n
    ZR = se3.exp_so3(rng.normal(size=(m, 3)))
    Zt = rng.normal(size=(m, 3))
    A = rng.normal(size=(m, 6, 6))
    info = A @ np.swapaxes(A, 1, 2)
    kinds = rng.integers(0, 3, size=m)

    incremental = PoseGraph()
    for k in range(n):
        incremental.add_vertex(ids[k], R[k], t[k], fixed[k])
    for k in range(m):
        incremental.add_edge(ids[ei[k]], ids[ej[k]], ZR[k], Zt[k], info[k], kinds[k])
    bulk = PoseGraph.from_arrays(ids, R, t, fixed, ids[ei], ids[ej], ZR, Zt, info, kinds)
    assert_graphs_equal(bulk, incremental, atol=0)
    assert bulk.topology_version == incremental.topology_version
    assert [bulk.index_of(v) for v in ids] == list(range(n))
    # still growable afterwards
    bulk.add_vertex(7, np.eye(3), np.zeros(3))
    bulk.add_edge(7, int(ids[0]), np.eye(3), np.zeros(3), np.eye(6))
    assert bulk.num_vertices == n + 1 and bulk.num_edges == m + 1


def test_of_indices_is_from_arrays_with_ids_0_to_n(rng):
    n, m = 5, 7
    R, t = se3.exp_so3(rng.normal(size=(n, 3))), rng.normal(size=(n, 3))
    fixed = np.arange(n) == 0
    ei = rng.integers(0, n, size=m)
    ej = (ei + rng.integers(1, n, size=m)) % n
    ZR, Zt = se3.exp_so3(rng.normal(size=(m, 3))), rng.normal(size=(m, 3))
    A = rng.normal(size=(m, 6, 6))
    info = A @ np.swapaxes(A, 1, 2)
    kinds = rng.integers(0, 3, size=m).astype(np.int8)
    weights = rng.random(m)
    bulk = PoseGraph.from_arrays(np.arange(n), R, t, fixed, ei, ej, ZR, Zt, info, kinds, weights)
    handed = PoseGraph.of_indices(R.copy(), t.copy(), fixed.copy(), ei.astype(np.int64), ej.astype(np.int64),
                                  ZR.copy(), Zt.copy(), info.copy(), kinds.copy(), weights.copy())
    assert_graphs_equal(handed, bulk, atol=0)
    np.testing.assert_array_equal(handed.edge_weights, bulk.edge_weights)
    assert handed.topology_version == bulk.topology_version
    assert [handed.index_of(v) for v in range(n)] == list(range(n))
    with pytest.raises(GraphError, match="duplicate vertex id 3"):
        handed.add_vertex(3, np.eye(3), np.zeros(3))
    handed.add_vertex(n, np.eye(3), np.zeros(3))
    assert handed.index_of(n) == n and handed.has_vertex(n) and not handed.has_vertex(n + 1)


@pytest.mark.parametrize(("ids", "edges", "message"), [
    ([1, 2, 1], [(1, 2)], "duplicate vertex id 1"),
    ([1, 2, 3], [(1, 2), (2, 4)], "edge 2->4 refers to unknown vertex 4"),
    ([1, 2, 3], [(3, 3)], "edge 3->3 connects a vertex to itself"),
    ([], [(0, 1)], "edge 0->1 refers to unknown vertex 0"),
])
def test_from_arrays_rejects_what_add_edge_rejects(ids, edges, message):
    n, m = len(ids), len(edges)
    edges = np.array(edges)
    with pytest.raises(GraphError, match=message):
        PoseGraph.from_arrays(ids, np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)), np.zeros(n, bool),
                              edges[:, 0], edges[:, 1], np.tile(np.eye(3), (m, 1, 1)), np.zeros((m, 3)),
                              np.tile(np.eye(6), (m, 1, 1)))
