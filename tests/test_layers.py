"""The layers import downward only, and no private name crosses a package boundary.

Every import in the package's code (module level and inside functions) is read with
``ast``; a package may import only the packages below it:

    protocol   geometry          (the wire format; pure geometry)
        \\      /
        control                   (the problem, options, control laws)
           |
          bus                     (events, outage rules, memory bus, zenoh plumbing)
        /     \\
    agentd   worldsim             (the cores and their zenoh shells; neither imports the other)
        \\     /
         tools                    (launcher, in-memory transport, logs, plots, CLI commands)
           |
       benchmarks
           |
        viscover                  (the top: the CLI that assembles everything)
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from conftest import ROOT

#: What each package may import (besides itself and third-party code).
ALLOWED = {
    "protocol": set(),
    "geometry": set(),
    "scenarios": set(),
    "control": {"protocol", "geometry", "scenarios"},
    "bus": {"protocol"},
    "agentd": {"protocol", "geometry", "control", "bus", "scenarios"},
    "worldsim": {"protocol", "geometry", "control", "bus", "scenarios"},
    "tools": {"protocol", "geometry", "control", "bus", "agentd", "worldsim", "scenarios"},
    "benchmarks": {"protocol", "geometry", "control", "bus", "agentd", "worldsim", "tools",
                   "scenarios"},
    "viscover": {"protocol", "geometry", "control", "bus", "agentd", "worldsim", "tools",
                 "benchmarks", "scenarios"},
}


def _modules():
    for pkg in ALLOWED:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            yield pkg, path


def _imports(path: Path, pkg: str):
    """(target package, imported names, line) for every viscover import in a file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    rel_parts = path.relative_to(ROOT / pkg).with_suffix("").parts
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                if parts[0] == "viscover" and len(parts) > 1:
                    yield (parts[1] if parts[1] in ALLOWED else "viscover"), [], node.lineno
        elif isinstance(node, ast.ImportFrom):
            names = [a.name for a in node.names]
            if node.level:  # relative: within the same package (or climbing out of it)
                depth = len(rel_parts) - node.level
                if depth < 0:
                    target = (node.module or "").split(".")[0] or "viscover"
                    yield target, names, node.lineno
                continue
            parts = (node.module or "").split(".")
            if parts[0] != "viscover":
                continue
            if len(parts) == 1:  # from viscover import x
                yield ("viscover" if names == ["__version__"] else names[0]), names, node.lineno
            elif parts[1] not in ALLOWED:  # a module of the top package (viscover.cli)
                yield "viscover", names, node.lineno
            else:
                yield parts[1], names, node.lineno


@pytest.mark.parametrize("pkg", sorted(ALLOWED))
def test_packages_import_only_the_layers_below(pkg):
    bad = []
    for owner, path in _modules():
        if owner != pkg:
            continue
        for target, _, line in _imports(path, owner):
            if target == "viscover" and owner != "viscover":
                continue  # viscover.__version__ is fine from anywhere
            if target != owner and target not in ALLOWED[owner]:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports viscover.{target}")
    assert not bad, "\n".join(bad)


def test_no_private_name_crosses_a_package():
    bad = []
    for owner, path in _modules():
        for target, names, line in _imports(path, owner):
            if target == owner:
                continue
            for n in names:
                if n.startswith("_") and not n.startswith("__"):
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {n} from viscover.{target}")
    assert not bad, "\n".join(bad)


def test_the_cores_and_the_pure_bus_modules_import_no_zenoh():
    pure = [ROOT / "agentd" / "core.py", ROOT / "agentd" / "knowledge.py",
            ROOT / "agentd" / "compute.py", ROOT / "worldsim" / "core.py",
            ROOT / "bus" / "events.py", ROOT / "bus" / "outage.py", ROOT / "bus" / "memory.py",
            ROOT / "bus" / "__init__.py", ROOT / "protocol" / "codec.py"]
    for path in pure:
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            mods = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            assert not any(m.split(".")[0] == "zenoh" for m in mods), path
