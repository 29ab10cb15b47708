"""The layers hold: import-linter's contracts (pyproject.toml), plus what it cannot see."""

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "src" / "echogui"

# import-linter does not track the standard library: the core's purity there is checked here.
FORBIDDEN_STDLIB = {
    "core": ("socket", "serial", "select", "selectors"),
    "workflow": ("socket", "select", "selectors"),
}


def imported_modules(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


def test_import_contracts_are_kept():
    """`lint-imports`: cli -> gui -> workflow -> devices -> core, no cycles, Qt only in gui, the
    simulator only through devices.profile (the contracts and their listed exceptions are in
    pyproject.toml)."""
    exe = Path(sys.executable).with_name("lint-imports")
    env = dict(os.environ, PYTHONPATH=str(REPO / "src"))
    r = subprocess.run([str(exe), "--no-cache"], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "0 broken" in r.stdout


@pytest.mark.parametrize("layer", sorted(FORBIDDEN_STDLIB))
def test_layer_does_not_touch_the_network_or_ports(layer):
    offenders = []
    for path in sorted((SRC / layer).rglob("*.py")):
        for mod in imported_modules(path):
            if any(mod == f or mod.startswith(f + ".") for f in FORBIDDEN_STDLIB[layer]):
                offenders.append(f"{path.relative_to(SRC)} imports {mod}")
    assert not offenders, "\n".join(offenders)


def _string_imports(path: Path):
    """Calls that import a module named by a string: importlib.import_module("echogui...."),
    __import__("echogui...."), and import_module(f"echogui.{...}")."""
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call) or not node.args:
            continue
        f = node.func
        name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
        if name not in ("import_module", "__import__", "spec_from_file_location", "find_spec"):
            continue
        arg = node.args[0]
        text = arg.value if isinstance(arg, ast.Constant) and isinstance(arg.value, str) else ast.unparse(arg)
        if "echogui" in text or not isinstance(arg, ast.Constant):  # a computed name could be anything
            yield f"{path.relative_to(SRC)}:{node.lineno} {name}({text})"


def test_no_string_imports_of_echogui_modules():
    """Every arrow between modules is a plain import, so the import graph (and lint-imports) sees it."""
    found = [hit for path in sorted(SRC.rglob("*.py")) for hit in _string_imports(path)]
    assert not found, "\n".join(found)
