"""What a ROS user opens first: the launch file and the RViz / Foxglove set-ups installed with the package.

* ``launch/pgo_chordal.launch.py`` is read as Python source (``launch`` / ``launch_ros`` are not on the
  package registry this project installs from, so it is not executed here): it starts ``pgo_node`` of
  ``pgo_chordal`` as node ``pgo_chordal`` with the installed ``config/pgo.yaml``, remappings and
  ``use_sim_time`` as launch arguments; the parameter file loads in the node (test_node_params).
* Every topic ``config/pgo_chordal.rviz`` and ``config/foxglove_layout.json`` show is one a running
  node publishes (or ``/tf``; the input ``/odom`` the node subscribes to).
"""

from __future__ import annotations

import ast
import json
import re
import time

import pytest
import rclpy
import yaml
from conftest import REPO
from test_node_integration import ros_env, start_node  # noqa: F401  (ros_env: the fixture)

LAUNCH = REPO / "launch" / "pgo_chordal.launch.py"
RVIZ = REPO / "config" / "pgo_chordal.rviz"
FOXGLOVE = REPO / "config" / "foxglove_layout.json"
NOT_PUBLISHED_BUT_SHOWN = {"/tf", "/odom"}


def _calls(tree: ast.AST, name: str) -> list[ast.Call]:
    return [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", None) == name]


def test_launch_file_starts_pgo_node_with_the_installed_parameter_file():
    tree = ast.parse(LAUNCH.read_text())
    (node,) = _calls(tree, "Node")
    keywords = {k.arg: k.value for k in node.keywords}
    assert ast.literal_eval(keywords["package"]) == "pgo_chordal"
    assert ast.literal_eval(keywords["executable"]) == "pgo_node"
    assert ast.literal_eval(keywords["name"]) == "pgo_chordal"
    arguments = {ast.literal_eval(c.args[0]): c for c in _calls(tree, "DeclareLaunchArgument")}
    assert {"params_file", "odom_topic", "loop_closure_topic", "use_sim_time"} <= set(arguments)
    default = ast.unparse(next(k.value for k in arguments["params_file"].keywords if k.arg == "default_value"))
    assert default == "os.path.join(share, 'config', 'pgo.yaml')"
    assert (REPO / "config" / "pgo.yaml").is_file()
    remapped = {ast.literal_eval(t.elts[0]) for t in keywords["remappings"].elts}
    assert remapped == {"odom", "loop_closure"}
    setup = (REPO / "setup.py").read_text()
    assert '"launch"' in setup and "launch.py" in setup  # installed to share/pgo_chordal/launch


def _rviz_topics() -> set[str]:
    config = yaml.safe_load(RVIZ.read_text())
    return {d["Topic"]["Value"] for d in config["Visualization Manager"]["Displays"] if "Topic" in d}


def _foxglove_topics() -> set[str]:
    layout = json.loads(FOXGLOVE.read_text())
    found = set()
    for panel in layout["configById"].values():
        found |= set(panel.get("topics", {}))
        found |= {panel[k] for k in ("topicToRender", "topicPath") if k in panel}
        found |= {p["value"] for p in panel.get("paths", [])}
    return {re.match(r"/[A-Za-z0-9_/]+?(?=\.|$)", t).group(0) for t in found}


def test_viewer_configs_parse_and_name_topics():
    assert _rviz_topics() >= {"/pgo_chordal/path", "/pgo_chordal/graph_markers"}
    assert _foxglove_topics() >= {"/pgo_chordal/path", "/pgo_chordal/graph_markers", "/diagnostics"}


@pytest.mark.timeout(90)
def test_every_topic_the_viewers_show_is_published_by_the_node(ros_env, tmp_path):  # noqa: F811
    node, log = start_node(ros_env, tmp_path)
    context = rclpy.Context()
    rclpy.init(context=context)
    probe = rclpy.create_node("viewer_config_probe", context=context)
    try:
        wanted = (_rviz_topics() | _foxglove_topics()) - NOT_PUBLISHED_BUT_SHOWN
        deadline = time.monotonic() + 60
        published: set[str] = set()
        while time.monotonic() < deadline and not wanted <= published:
            node.check_alive()
            names = probe.get_node_names_and_namespaces()
            if ("pgo_chordal", "/") in names:
                published = {t for t, _ in probe.get_publisher_names_and_types_by_node("pgo_chordal", "/")}
            time.sleep(0.2)
        assert wanted <= published, f"not published: {sorted(wanted - published)}; log: {log.read_text()[-500:]}"
    finally:
        probe.destroy_node()
        rclpy.shutdown(context=context)
        node.stop()
