"""The package's layering: which sub-package may import which, no import cycles, no ROS below the node.

The import graph is read from the source (every ``import`` statement, also those inside functions), so a
lazy import cannot hide a dependency.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys

from conftest import REPO

# sub-package -> the sub-packages it may import (besides itself)
ALLOWED = {
    "core": set(),
    "io": {"core"},
    "backend": {"core", "io"},
    "msg_adapters": {"core"},
    "sim": {"core"},
    "node": {"core", "io", "backend", "msg_adapters"},
    "experiments": {"core", "io"},
    "bench": {"core", "io", "sim"},  # sim: the simulated garage graph, one of the benchmark's datasets
    "cli": {"core", "io", "backend", "node", "msg_adapters", "sim", "experiments", "bench"},
    "": set(),  # pgo_chordal/__init__.py
}
ROS_MODULES = ("rclpy", "rosidl_runtime_py", "rosidl_parser", "nav_msgs", "geometry_msgs", "std_msgs", "std_srvs",
               "diagnostic_msgs", "visualization_msgs", "rosgraph_msgs", "builtin_interfaces", "rcl_interfaces",
               "tf2_ros", "tf2_msgs")


def _module_files() -> dict[str, object]:
    files = {}
    for root in ("pgo_chordal", "msg_adapters"):
        for path in sorted((REPO / root).rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            files[".".join(parts)] = path
    return files


def _imports(module: str, path, known: set[str]) -> set[str]:
    """Project modules ``module`` imports (a ``from pkg import name`` of a sub-module counts as that module)."""
    is_package = path.name == "__init__.py"
    package = module if is_package else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = [target] + [f"{target}.{alias.name}" for alias in node.names]
        else:
            continue
        for name in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name and name != module:
                found.add(name)
    return found


def _import_graph() -> dict[str, set[str]]:
    files = _module_files()
    return {module: _imports(module, path, set(files)) for module, path in files.items()}


def _subpackage(module: str) -> str:
    if module.startswith("msg_adapters"):
        return "msg_adapters"
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` (a list of nodes, first == last), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def _without_package_inits(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """Imports of a package's own ``__init__`` (re-exports) are not dependencies between files."""
    return {m: {d for d in deps if not m.startswith(d + ".")} for m, deps in graph.items()}


def test_no_import_cycle_between_files():
    assert _cycle(_without_package_inits(_import_graph())) is None


def test_no_import_cycle_between_subpackages_and_each_imports_only_what_it_may():
    graph = _import_graph()
    between: dict[str, set[str]] = {}
    wrong = []
    for module, deps in graph.items():
        source = _subpackage(module)
        for dep in deps:
            target = _subpackage(dep)
            if target == source or dep == "pgo_chordal":
                continue
            between.setdefault(source, set()).add(target)
            if target not in ALLOWED[source]:
                wrong.append(f"{module} imports {dep}")
    assert not wrong, "\n".join(sorted(wrong))
    assert _cycle(between) is None


def test_the_graph_reader_sees_lazy_and_relative_imports(tmp_path):
    """The checks above cannot pass by not seeing imports: a lazy relative import and a cycle are found."""
    a = tmp_path / "a.py"
    a.write_text("def f():\n    from .b import g\n    return g\n")
    b = tmp_path / "b.py"
    b.write_text("import pkg.a\n")
    known = {"pkg.a", "pkg.b"}
    assert _imports("pkg.a", a, known) == {"pkg.b"}
    assert _imports("pkg.b", b, known) == {"pkg.a"}
    assert _cycle({"pkg.a": {"pkg.b"}, "pkg.b": {"pkg.a"}}) == ["pkg.a", "pkg.b", "pkg.a"]


def test_core_io_and_backend_import_without_ros():
    """Every module of core, io and backend imports in a process where importing ROS raises."""
    modules = sorted(m for m in _module_files() if _subpackage(m) in ("core", "io", "backend"))
    code = f"""
import importlib, importlib.abc, sys
BLOCKED = {ROS_MODULES!r}
class NoRos(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"ROS module {{name}} imported")
sys.meta_path.insert(0, NoRos())
for module in {modules!r}:
    importlib.import_module(module)
loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
assert not loaded, loaded
print(len({modules!r}))
"""
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert int(done.stdout) == len(modules) > 20


# a path of the repository cited in code, tests or docs (generated measurement logs excepted)
_CITED_PATH = re.compile(r"(?<![\w./-])((?:docs|test|scripts|pgo_chordal|msg_adapters|config|bags|launch)/"
                         r"[\w/.-]*\w\.(?:py|md|yaml|mcap|c|json|rviz))")
_CITING_SUFFIXES = (".py", ".md", ".c", ".yaml", ".cfg")
_FIXTURE_TREES = {"test/test_packaging.py"}  # cites the files of the source tree it builds in a temporary directory


def test_every_repository_file_a_docstring_or_doc_cites_exists():
    tracked = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    missing = []
    for relative in tracked:
        if not relative.endswith(_CITING_SUFFIXES) or relative in _FIXTURE_TREES or relative == "docs/notebook.md":
            continue
        text = (REPO / relative).read_text(errors="replace")
        missing += [f"{relative}: {cited}" for cited in _CITED_PATH.findall(text) if not (REPO / cited).exists()]
    assert not missing, "\n".join(sorted(set(missing)))
