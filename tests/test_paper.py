"""Baselines and the paper report (reduced settings)."""

import re

import numpy as np
import pytest

from conftest import ROOT
from viscover.tools.paper import run_paper
from viscover.control.problem import load_scenario
from viscover.worldsim.simulate import simulate


pytestmark = pytest.mark.integration  # runs every controller over zenoh


@pytest.mark.integration
@pytest.mark.integration
@pytest.mark.parametrize("controller", ["vlvc", "lloyd", "projected"])
def test_each_controller_runs_on_a_small_scene(controller):
    pb = load_scenario(ROOT / "scenarios" / "scene_a_convex.json")
    res = simulate(pb, steps=40, controller=controller)
    assert res.steps == 40 or res.converged
    # in a convex room every controller behaves: no collision, H_vis goes down
    assert res.collisions == 0 and res.violations == 0
    assert res.H_vis[-1] < res.H_vis[0]


def test_lloyd_collides_on_a_nonconvex_scene_and_vlvc_never_does():
    pb = load_scenario(ROOT / "scenarios" / "scene_b.json")
    lloyd = simulate(pb, steps=150, controller="lloyd")
    vlvc = simulate(pb, steps=150, controller="vlvc")
    assert lloyd.collisions > 0 and lloyd.violations > 0
    assert vlvc.collisions == 0 and vlvc.violations == 0
    # a Lloyd agent really goes inside an obstacle (outside Q), not just near a wall
    allp = np.concatenate(lloyd.positions)
    assert (pb.env.clearance(allp) < 0).any()


def test_report_has_every_section_with_numbers(tmp_path):
    report = run_paper(tmp_path, scenes=["scene_b"], controllers=["vlvc", "lloyd"], steps=60)
    text = report.read_text()
    for heading in ["## Claims", "### Theorem 1", "### Convergence", "### H_vis progression",
                    "### Range-limited pruning", "## Table I, measured", "## Figures"]:
        assert heading in text
    assert re.search(r"at commit `[0-9a-f]+|unknown`", text) or "commit" in text
    table = text.split("## Table I, measured")[1].split("\n\n")[1].splitlines()
    rows = {line.split("|")[1].strip(): line for line in table[2:]}
    assert set(rows) == {"vlvc", "lloyd"}
    # lloyd's row counts its collisions (measured by worldsim over zenoh); vlvc's is 0
    lloyd_bad = int(rows["lloyd"].split("|")[4])
    vlvc_bad = int(rows["vlvc"].split("|")[4])
    assert lloyd_bad > 0 and vlvc_bad == 0
    for ctl in ("vlvc", "lloyd"):
        assert (tmp_path / f"scene_b-{ctl}.png").stat().st_size > 10_000
        assert (tmp_path / f"scene_b-{ctl}.mcap").exists()
