"""The built wheel is self-contained: one top-level package (``viscover``) with its
scenarios as package data, so it sits beside PyPI's ``protocol`` and ``tools`` and runs
the demo from an empty folder.

The wheel is built with ``python -m build`` and installed without dependencies into a
folder of its own, ahead of stand-ins for those two packages on ``PYTHONPATH``; the
dependencies come from the test environment (installing them afresh would download
~100 MB, which the point under test does not need)."""

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from conftest import ROOT

pytestmark = pytest.mark.integration  # builds a wheel and runs the demo over zenoh


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    pytest.importorskip("build", reason="python -m build is a test dependency")
    out = tmp_path_factory.mktemp("dist")
    src = tmp_path_factory.mktemp("src") / "viscover"
    # build from a copy: setuptools leaves build/ and *.egg-info beside the sources
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        ".venv", ".git", "out", "build", "*.egg-info", "__pycache__", ".pytest_cache"))
    subprocess.run([sys.executable, "-m", "build", "--wheel",
                    "--outdir", str(out), str(src)], check=True, capture_output=True,
                   timeout=300)
    (whl,) = out.glob("viscover-*.whl")
    return whl


def test_the_wheel_has_one_top_level_package_and_the_scenarios(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"viscover"}
    shipped = {Path(n).stem for n in names if n.startswith("viscover/scenarios/")
               and n.endswith(".json")}
    assert {p.stem for p in (ROOT / "scenarios").glob("*.json")} <= shipped
    for pkg in ("geometry", "protocol", "agentd", "worldsim", "control", "bus", "tools"):
        assert f"viscover/{pkg}/__init__.py" in names, pkg


def test_the_wheel_runs_the_demo_from_an_empty_folder_beside_protocol_and_tools(wheel, tmp_path):
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                    "--target", str(site), str(wheel)], check=True, timeout=300)
    others = tmp_path / "others"  # what PyPI's protocol and tools put at the top level
    for name in ("protocol", "tools"):
        (others / name).mkdir(parents=True)
        (others / name / "__init__.py").write_text(f"raise ImportError('{name} of PyPI')\n")
    empty = tmp_path / "empty"
    empty.mkdir()
    env = {**os.environ, "PYTHONPATH": f"{site}{os.pathsep}{others}"}
    where = subprocess.run([sys.executable, "-c", "import viscover; print(viscover.__file__)"],
                           cwd=empty, env=env, capture_output=True, text=True, timeout=60)
    assert where.stdout.strip().startswith(str(site)), where  # the wheel's, not the checkout's
    version = subprocess.run([sys.executable, "-m", "viscover", "--version"], cwd=empty,
                             env=env, capture_output=True, text=True, timeout=60)
    assert version.returncode == 0 and version.stdout.startswith("viscover ")
    demo = subprocess.run([sys.executable, "-m", "viscover", "demo", "--out-dir", "out",
                           "--steps", "40"], cwd=empty, env=env, capture_output=True,
                          text=True, timeout=600)
    assert demo.returncode == 0, demo.stderr[-2000:]
    summary = json.loads((empty / "out" / "SUMMARY.json").read_text())
    assert summary["scenario"] == "scene_b" and summary["violations"] == 0
    assert (empty / "out" / "RUN.mcap").stat().st_size > 0
    assert (empty / "out" / "RUN.png").stat().st_size > 0
