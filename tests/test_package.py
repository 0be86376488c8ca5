"""The package as installed: one import namespace (servocell.*), defaults found as package data, no
import-path edits, and a module graph without cycles (function-local imports included)."""

from __future__ import annotations

import ast
import importlib
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import servocell
from servocell.cell.config import DEFAULT_CONFIG, ConfigError, load_config, shipped_config, shipped_configs
from servocell.sim.scenario import SCENARIOS_DIR, list_scenarios
from servocell.sim.scene import SCENES_DIR, list_scenes

REPO = Path(__file__).resolve().parents[1]
FOLDERS = ("servo", "tracking", "drivers", "calibration", "sim", "cell")


def _modules() -> list[str]:
    names = []
    for folder in FOLDERS:
        pkg = importlib.import_module(f"servocell.{folder}")
        names.append(pkg.__name__)
        names += [m.name for m in pkgutil.walk_packages(pkg.__path__, prefix=f"{pkg.__name__}.")]
    return names


def test_every_module_imports_under_the_servocell_namespace_only():
    before = set(sys.modules)
    for name in _modules():
        importlib.import_module(name)
    leaked = sorted(m for m in set(sys.modules) - before if m.split(".")[0] in FOLDERS)
    assert not leaked, f"modules imported outside the servocell namespace: {leaked}"
    assert len(_modules()) > 60  # the walk found the package, not an empty shell


def test_the_bare_folder_names_are_not_importable_outside_the_checkout(tmp_path):
    code = ("import importlib.util, json; print(json.dumps({n: importlib.util.find_spec(n) is not None "
            f"for n in {list(FOLDERS)!r}}})); import servocell.servo.geometry")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=60)
    assert out.returncode == 0, out.stderr
    found = {k for k, v in __import__("json").loads(out.stdout).items() if v}
    # a foreign distribution could own such a name; ours never does
    for name in found:
        spec = importlib.util.find_spec(name)
        assert spec is None or REPO not in Path(spec.origin or "/").parents, name


def test_no_import_path_edits_anywhere():
    offenders = []
    for path in REPO.rglob("*.py"):
        if ".venv" in path.parts or "build" in path.parts or path.name == "test_package.py":
            continue
        text = path.read_text()
        for needle in ("sys.path.insert", "sys.path.append", "PYTHONPATH"):
            if needle in text:
                offenders.append(f"{path.relative_to(REPO)}: {needle}")
    assert not offenders, offenders


def test_shipped_defaults_are_package_data_found_by_name():
    root = Path(servocell.__file__).parent
    assert DEFAULT_CONFIG.is_file() and root in DEFAULT_CONFIG.parents
    assert {"sim", "sim-lines", "calibration-sim", "workcell.example"} <= set(shipped_configs())
    assert load_config("sim").source == load_config(DEFAULT_CONFIG).source
    assert shipped_config("sim-lines.toml") == shipped_config("sim-lines")
    with pytest.raises(ConfigError, match="no shipped configuration.*sim-lines"):
        shipped_config("sim-typo")
    with pytest.raises(ConfigError, match="no such configuration file.*shipped configurations: .*sim"):
        load_config("/nonexistent/sim.toml")
    assert SCENES_DIR.is_dir() and SCENARIOS_DIR.is_dir()
    assert "board12" in list_scenes() and "generic_displacement" in list_scenarios()


def _imports(path: Path) -> set[str]:
    """servocell modules the file imports, at module level or inside a function (a function-local
    import hides a dependency; it must not hide a cycle either)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("servocell.")}
        elif isinstance(node, ast.ImportFrom) and not node.level and (node.module or "").startswith("servocell"):
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                out.add(sub if _is_module(sub) else node.module)
    return out


def _is_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def test_no_import_cycles_between_modules():
    graph: dict[str, set[str]] = {}
    for name in _modules():
        spec = importlib.util.find_spec(name)
        graph[name] = {m for m in _imports(Path(spec.origin)) if m != name}
    # a package's __init__ importing its own submodules is not a cycle of concern; drop parent edges
    for name, deps in graph.items():
        graph[name] = {d for d in deps if not name.startswith(d + ".")}
    cycles, state = [], {}

    def visit(n, stack):
        state[n] = 1
        stack.append(n)
        for d in sorted(graph.get(n, ())):
            if state.get(d) == 1:
                cycles.append(stack[stack.index(d):] + [d])
            elif d in graph and not state.get(d):
                visit(d, stack)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if not state.get(n):
            visit(n, [])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_pyproject_lists_every_subpackage():
    """pyproject.toml names each package of the mapping; a new folder with an __init__.py that is not
    listed would be missing from the wheel (the editable install finds it anyway)."""
    from servocell.cell.config import tomllib

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {"servocell"}
    for folder in FOLDERS:
        for init in (REPO / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO)
            found.add(".".join(("servocell",) + rel.parts))
    assert listed == found, f"missing from pyproject: {sorted(found - listed)}; listed but absent: {sorted(listed - found)}"


def _resolves(dotted: str) -> bool:
    parts = dotted.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ImportError:
            continue
        try:
            for attr in parts[k:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return False
        return True
    return False


def test_the_docs_name_modules_and_objects_that_exist():
    """Every `servocell.x.y` the README and docs/ name is importable (a module, or an attribute of
    one): a moved or renamed piece of code leaves no stale name behind. The message encoding
    `servocell.v1` and the recording's metadata names `servocell.nodes`, `servocell.foxglove` are
    names, not code."""
    not_code = {"servocell.v1", "servocell.nodes", "servocell.foxglove"}
    stale = []
    for doc in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        for m in __import__("re").finditer(r"`(servocell(?:\.[A-Za-z_][A-Za-z0-9_]*)+)", doc.read_text()):
            if m.group(1) not in not_code and not _resolves(m.group(1)):
                stale.append(f"{doc.name}: {m.group(1)}")
    assert not stale, stale
