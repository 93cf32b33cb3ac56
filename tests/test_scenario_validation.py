"""Every rejection listed in the issue: one line, naming the field and the reason, exit 2."""

import json
import subprocess
import sys

import pytest

from conftest import ROOT, scenario_dict
from viscover.cli import main

BASE = scenario_dict("scene_b")


def _with(**changes):
    d = dict(BASE)
    d.update(changes)
    return d


CASES = [
    ("self-intersecting boundary", _with(boundary=[[0, 0], [15, 10], [15, 0], [0, 10]]),
     "boundary", "self-intersecting"),
    ("degenerate boundary", _with(boundary=[[0, 0], [5, 0], [10, 0]]), "boundary", "degenerate"),
    ("repeated vertex", _with(boundary=[[0, 0], [15, 0], [15, 0], [15, 10], [0, 10]]),
     "boundary", "degenerate"),
    ("self-intersecting obstacle",
     _with(obstacles=[[[3, 2], [5, 6], [5, 2], [3, 6]]]), "obstacles[0]", "self-intersecting"),
    ("obstacle outside", _with(obstacles=[[[14, 2], [17, 2], [17, 4], [14, 4]]]),
     "obstacles[0]", "not inside the boundary"),
    ("obstacles overlap", _with(obstacles=[[[3, 2], [5, 2], [5, 6], [3, 6]],
                                           [[4, 3], [6, 3], [6, 5], [4, 5]]]),
     "obstacles[1]", "overlaps"),
    ("delta zero", _with(delta=0), "delta", "greater than 0"),
    ("delta negative", _with(delta=-1), "delta", "greater than 0"),
    ("range zero", _with(sensing_range=0), "sensing_range", "greater than 0"),
    ("negative base density", _with(density={"kind": "gaussian_mixture", "base": -1,
                                             "components": []}), "density.base", "greater than or equal"),
    ("negative peak", _with(density={"kind": "gaussian_mixture", "base": 1, "components": [
        {"mean": [1, 1], "variance": [1, 1], "peak": -2}]}), "density.components[0].peak",
     "greater than or equal"),
    ("agent in obstacle", _with(agents=[[1, 1], [4, 4], [12, 3], [8, 5]]), "agents[1]",
     "outside Q_delta"),
    ("agent too close to wall", _with(agents=[[1, 1], [1.5, 8.5], [14.9, 3], [6, 4]]), "agents[2]",
     "outside Q_delta by"),
    ("coincident agents", _with(agents=[[1, 1], [6, 8], [1, 1]]), "agents", "same point"),
    ("typo", _with(senssing_range=3), "senssing_range", "unknown field"),
    ("non-finite", '{"name":"x","boundary":[[0,0],[1,0],[1,1]],"delta":NaN,"agents":[[0.5,0.2]]}',
     "delta", "finite"),
    ("infinite", '{"name":"x","boundary":[[0,0],[1e999,0],[1,1]],"delta":0.1,"agents":[[0.5,0.2]]}',
     "boundary[1][0]", "finite"),
    ("bad density kind", _with(density={"kind": "lognormal"}), "density", "kind"),
    # a peak whose moments overflow (an agent crashed on NaN before): refused up front
    ("huge peak", _with(density={"kind": "gaussian_mixture", "base": 0, "components": [
        {"mean": [5, 5], "variance": [1, 1], "peak": 1e308}]}), "density.components[0].peak",
     "at most 1e100"),
    ("huge base", _with(density={"kind": "gaussian_mixture", "base": 1e200, "components": []}),
     "density.base", "at most 1e100"),
    # a clearance finer than the map's coordinates resolve (the contraction failed, exit 1)
    ("delta below resolution", _with(delta=1e-40), "delta", "below 1e-09 of the map's size"),
    ("delta denormal", _with(delta=1e-320), "delta", "below 1e-09 of the map's size"),
    # names are printed by every command: no forged lines, escapes or reordering
    ("newline in name", _with(name="a\nviscover: error: fake"), "name", "control"),
    ("escape in name", _with(name="a\u001b[31mred"), "name", "control"),
    ("bidi override in name", _with(name="abc\u202edef"), "name", "bidi-override"),
    # an obstacle on a wall: GEOS's "Self-intersection" named no obstacle before
    ("obstacle on a wall", _with(obstacles=[[[3, 0], [5, 0], [5, 2], [3, 2]]]), "obstacles[0]",
     "touches the boundary at"),
    ("obstacle across the room", _with(obstacles=[[[3, 0], [4, 0], [4, 10], [3, 10]]]),
     "obstacles[0]", "touches the boundary"),
    # far outside: said as such, without an overflow warning on the way
    ("agent at 1e300", _with(agents=[[1, 1], [1e300, 3], [6, 4], [14, 1]]), "agents[1]",
     "beyond 1e+12"),
]


@pytest.mark.parametrize("label,data,field,reason", CASES, ids=[c[0] for c in CASES])
def test_rejected_with_one_line(label, data, field, reason, write_scenario, capsys):
    path = write_scenario(data)
    assert main(["validate", str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert f"{field}:" in lines[0], lines[0]
    assert reason in lines[0], lines[0]


def test_agent_error_names_agent_and_distance(write_scenario, capsys):
    path = write_scenario(_with(agents=[[1, 1], [1.5, 8.5], [14.95, 3], [6, 4]]))
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert "agent 2" in err
    # 14.95 has clearance 0.05 from the wall x = 15; Q_delta starts ~0.15 inside
    dist = float(err.split("outside Q_delta by ")[1].split()[0])
    assert 0.09 < dist < 0.11


def test_an_agent_at_exactly_delta_is_told_why_the_polygon_refuses_it(write_scenario, capsys):
    """Clearance exactly delta: inside the true Q_delta, but not inside its polygon, which
    the circumscribed corner arcs put a little inside (delta / cos(pi / 4q) - delta on a
    straight part). The line must not read "clearance 0.5 < delta 0.5"."""
    import math

    from viscover.geometry.environment import DEFAULT_ARC_SEGMENTS

    d = {"name": "ring", "boundary": [[0, 0], [10, 0], [10, 10], [0, 10]],
         "obstacles": [[[4, 4], [6, 4], [6, 6], [4, 6]]], "delta": 0.5,
         "agents": [[3.5, 5], [8, 8]]}
    assert main(["validate", str(write_scenario(d))]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "agents[0]:" in err
    assert "is at least delta = 0.5" in err and "farther from the walls" in err and " < " not in err
    dist = float(err.split("outside Q_delta by ")[1].split()[0])
    shift = 0.5 / math.cos(math.pi / (4 * DEFAULT_ARC_SEGMENTS)) - 0.5
    assert shift * 0.99 <= dist <= shift * 1.5   # GEOS may enlarge the offset a hair
    d["agents"] = [[3.6, 5], [8, 8]]             # really too close (0.4 from the obstacle)
    assert main(["validate", str(write_scenario(d))]) == 2
    assert "clearance to the walls 0.4 < delta = 0.5" in capsys.readouterr().err


def test_no_traceback_from_console_script(write_scenario):
    path = write_scenario(_with(delta=-1))
    proc = subprocess.run([sys.executable, "-m", "viscover", "validate", str(path)],
                          capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1


def test_either_orientation_accepted(write_scenario, capsys):
    d = _with(boundary=BASE["boundary"][::-1],
              obstacles=[o[::-1] for o in BASE["obstacles"]])
    assert main(["validate", str(write_scenario(d))]) == 0


def test_missing_file_and_bad_json(tmp_path, capsys):
    assert main(["validate", str(tmp_path / "nope.json")]) == 2
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main(["validate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "cannot read" in err and "not valid JSON" in err


@pytest.mark.parametrize("name", ["scene_a_convex", "scene_a", "scene_b", "scene_b_range",
                                  "scene_c", "office", "forest"])
def test_shipped_scenarios_valid(name, capsys):
    assert main(["validate", str(ROOT / "scenarios" / f"{name}.json")]) == 0
    d = scenario_dict(name)
    assert d["delta"] == 0.15


def _moved(d, scale=1.0, offset=0.0):
    def f(pts):
        return [[x * scale + offset, y * scale + offset] for x, y in pts]
    out = dict(d, boundary=f(d["boundary"]), obstacles=[f(o) for o in d["obstacles"]],
               agents=f(d["agents"]), delta=d["delta"] * scale)
    if out.get("sensing_range"):
        out["sensing_range"] = d["sensing_range"] * scale
    out.pop("density", None)
    return out


@pytest.mark.parametrize("scale, field, reason", [
    (1e100, "boundary", "across, outside"),       # the cells' moments overflowed
    (1e160, "boundary", "across, outside"),       # GEOS refused its coordinates
    (1e-200, "boundary", "across, outside"),      # the area underflowed: "collinear"
])
def test_a_map_beyond_what_floats_carry_is_refused_in_one_line(scale, field, reason,
                                                               write_scenario, capsys):
    assert main(["simulate", str(write_scenario(_moved(BASE, scale=scale))),
                 "--steps", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{field}: the map is" in err[0] and reason in err[0], err


def test_coordinates_far_from_the_origin_are_refused_and_a_georeferenced_map_works(
        write_scenario, capsys):
    from viscover.control.problem import parse_scenario
    from viscover.worldsim.simulate import simulate

    assert main(["validate", str(write_scenario(_moved(BASE, offset=1e13)))]) == 2
    err = capsys.readouterr().err.strip()
    assert "boundary: a coordinate of magnitude 1e+13" in err and "origin" in err
    # a map in UTM-like coordinates (5e6 from the origin) runs as the same map at 0
    here, there = _moved(BASE), _moved(BASE, offset=5e6)
    a = simulate(parse_scenario(here), steps=15)
    b = simulate(parse_scenario(there), steps=15)
    assert a.steps == b.steps
    assert max(abs(x - y) for x, y in zip(a.H_vis, b.H_vis)) <= 1e-6 * max(a.H_vis)
    assert abs((b.positions[-1] - 5e6) - a.positions[-1]).max() <= 1e-6


@pytest.mark.parametrize("changes, field, reason", [
    ({"delta": "0.15"}, "delta", 'must be a JSON number, got "0.15"'),
    ({"delta": True}, "delta", "must be a JSON number, got true"),
    ({"gain": "1"}, "gain", 'must be a JSON number, got "1"'),
    ({"agents": [[1, 1], [6, "8"], [12, 3], [8, 5]]}, "agents[1][1]", 'got "8"'),
    ({"max_steps": 100.0}, "max_steps", "must be a whole JSON number (no decimal point), got 100.0"),
    ({"arc_segments": True}, "arc_segments", "got true"),
])
def test_numbers_must_be_json_numbers(changes, field, reason, write_scenario, capsys):
    """Lax parsing read "0.15" as 0.15 and true as 1.0 (then failed later, naming another
    field): a number in quotes or a boolean is a mistake in the file."""
    assert main(["validate", str(write_scenario(_with(**changes)))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{field}: " in err[0] and reason in err[0], err
    assert main(["validate", str(write_scenario(_with(gain=2, max_steps=50)))]) == 0  # ints are reals


def test_a_key_given_twice_is_refused(write_scenario, capsys):
    text = json.dumps(BASE)[:-1] + ', "delta": 0.3}'   # a second "delta": JSON keeps the last
    assert main(["validate", str(write_scenario(text))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'delta' appears twice" in err[0], err


def test_agents_within_the_coincident_radius_are_refused(write_scenario, capsys):
    """Nearer than 1e-12 of Q_delta's size the cells ignore each other (both got the
    whole free space and never parted); exactly equal points were already refused."""
    a = [list(p) for p in BASE["agents"]]
    twin = [[a[1][0] + 1e-12, a[1][1]]]
    assert main(["validate", str(write_scenario(_with(agents=a[:2] + twin + a[2:])))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "agents[2]: agent 2 is 1e-12 from agent 1" in err[0], err
    near = [[a[1][0] + 1e-9, a[1][1]]]     # 1e-9 apart: two cells, as the geometry tests hold
    assert main(["validate", str(write_scenario(_with(agents=a[:2] + near + a[2:])))]) == 0


def test_a_density_that_weighs_nothing_on_the_map_is_refused(write_scenario, capsys):
    far = {"kind": "gaussian_mixture", "base": 0,
           "components": [{"mean": [400, 400], "variance": [1, 1], "peak": 5}]}
    assert main(["validate", str(write_scenario(_with(density=far)))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "density: its mass over Q_delta is 0" in err[0], err
    near = dict(far, components=[{"mean": [20, 12], "variance": [4, 4], "peak": 5}])
    assert main(["validate", str(write_scenario(_with(density=near)))]) == 0  # a tail weighs


def test_a_tolerance_large_for_the_map_draws_a_warning(write_scenario, caplog):
    from viscover.control.problem import load_scenario

    small = _moved(BASE, scale=1e-3)               # 0.015 across, default tolerance 1e-3
    with caplog.at_level("WARNING", logger="viscover"):
        load_scenario(write_scenario(small))
    assert "tolerance 0.001 is " in caplog.text and "% of the map's size" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="viscover"):
        load_scenario(write_scenario(dict(small, tolerance=1e-6)))
        load_scenario(write_scenario(BASE))
    assert "tolerance" not in caplog.text


def test_the_coincident_pair_search_agrees_with_brute_force():
    import numpy as np

    from viscover.geometry.checks import _pair_within

    rng = np.random.default_rng(4)
    for trial in range(200):
        n = int(rng.integers(2, 40))
        pts = rng.uniform(-1, 1, (n, 2)) * 10 ** rng.uniform(-3, 3)
        r = 10 ** rng.uniform(-4, 0) * np.ptp(pts)
        if trial % 3 == 0:  # a near twin, sometimes just inside r, sometimes just outside
            k = int(rng.integers(n))
            step = r * (0.999 if trial % 2 else 1.001)
            pts = np.vstack([pts, pts[k] + step * np.array([np.cos(trial), np.sin(trial)])])
        d = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
        close = [(i, j) for j in range(len(pts)) for i in range(j) if d[i, j] <= r]
        got = _pair_within(pts, r)
        if not close:
            assert got is None, trial
        else:
            assert got is not None and d[got] <= r and got[0] < got[1], trial
            assert got[1] == min(j for _, j in close)   # the first j that has a near i


def test_a_small_map_far_from_the_origin_is_refused(write_scenario, capsys):
    """scene_b shrunk to 1.5e-4 across and moved to 1e9: both absolute limits pass, but
    floats there have ~2e-7 spacing, and every cell lost its mass ('converged' at 0)."""
    assert main(["validate", str(write_scenario(_moved(BASE, scale=1e-5, offset=1e9)))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "more than 1e+06 times the map's size" in err[0], err


def _schedule_file(tmp_path, text):
    p = tmp_path / "sched.json"
    p.write_text(text)
    return p


def test_a_density_schedule_follows_the_scenario_rules(tmp_path):
    from viscover.control.options import OptionError, load_density_schedule
    from viscover.control.problem import parse_scenario

    env = parse_scenario(BASE).env
    near = {"kind": "gaussian_mixture", "base": 0,
            "components": [{"mean": [5, 5], "variance": [2, 2], "peak": 3}]}
    ok = load_density_schedule(_schedule_file(tmp_path, json.dumps(
        {"changes": [{"tick": 3, "density": near}]})), env=env)
    assert ok.changes[0].tick == 3
    twice = '{"changes": [{"tick": 3, "tick": 5, "density": {"kind": "uniform"}}]}'
    with pytest.raises(OptionError, match="'tick' appears twice"):
        load_density_schedule(_schedule_file(tmp_path, twice))
    far = dict(near, components=[{"mean": [1e6, 1e6], "variance": [1, 1], "peak": 3}])
    far_file = _schedule_file(tmp_path, json.dumps(
        {"changes": [{"tick": 3, "density": near}, {"tick": 9, "density": far}]}))
    with pytest.raises(OptionError, match=r"changes\.1\.density: its mass over Q_delta is 0"):
        load_density_schedule(far_file, env=env)
    assert len(load_density_schedule(far_file).changes) == 2   # without a map: not judged
    with pytest.raises(OptionError, match="tick"):
        load_density_schedule(_schedule_file(tmp_path, '{"changes": [{"tick": "3", '
                                                       '"density": {"kind": "uniform"}}]}'))


def test_a_small_delta_the_map_resolves_and_a_unicode_name_are_accepted(write_scenario, capsys):
    path = write_scenario(_with(delta=1e-6, name="salle \u00e9t\u00e9 \u2014 \u65e5\u672c"))
    assert main(["validate", str(path)]) == 0
