"""Recorded runs in which agents come and go (``--spawn``, ``--retire``), and ``--verify``
against everything an agent learns a peer's position from.

The runs here are in-memory (``--transport memory``): lockstep, deterministic, no router.
"""

import json

import numpy as np
import pytest

from viscover.cli import main
from viscover.control.law import control
from viscover.control.problem import parse_scenario
from viscover.protocol import messages as m
from viscover.tools import analysis
from viscover.tools.launcher import RunOptions, run_distributed

BOX = {"name": "box", "boundary": [[0, 0], [10, 0], [10, 10], [0, 10]], "obstacles": [],
       "delta": 0.15, "sensing_range": None, "density": {"kind": "uniform"},
       "agents": [[1, 1], [5, 5], [8, 2]]}


@pytest.fixture(scope="module")
def spawned_run(tmp_path_factory):
    """12 ticks of the box; agent 3 spawned at tick 3, agent 1 retired at tick 8."""
    tmp = tmp_path_factory.mktemp("spawn")
    scenario = tmp / "box.json"
    scenario.write_text(json.dumps(BOX))
    mcap = tmp / "sp.mcap"
    summary = run_distributed(RunOptions(scenario=str(scenario), steps=12, record=str(mcap),
                                         transport="memory", spawn=[(3, 3.0, 7.0)],
                                         retire=[(8, 1)]))
    run = analysis.load_run(mcap)
    assert 3 in run.states[run.ticks[-1]] and 1 not in run.states[run.ticks[-1]]
    return mcap, summary, run


def _live_ticks(run, i):
    """The ticks worldsim sent agent ``i`` a state: those it was on the map."""
    return [t for t in run.ticks if i in run.states[t]]


def _capture_plot_run(monkeypatch):
    """Replace tools.plot.plot_run (imported at call time) by one that records its
    arguments and writes a stand-in file."""
    seen = {}

    def fake(env, positions, cells, H, path, *, title="", sensing_range=None):
        seen.update(positions=np.asarray(positions), cells=list(cells), H=list(H), title=title)
        with open(path, "wb") as f:
            f.write(b"png")
    monkeypatch.setattr("viscover.tools.plot.plot_run", fake)
    return seen


# -- bug 1: a spawned agent is an agent of the run ---------------------------------------------
def test_replay_counts_a_spawned_agent_and_its_traffic(spawned_run, capsys):
    mcap, _, run = spawned_run
    assert run.n == 4
    assert main(["replay", str(mcap), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["agents"] == 4 and rep["spawned"] == [3] and rep["left"] == [1]
    sent = sum(1 for _, frm, _, _, _ in run.pos if frm == 3)
    assert sent > 0 and rep["position_messages"]["3"]["sent"] == sent
    assert main(["replay", str(mcap)]) == 0
    assert "4 agents (1 spawned during the run: 3)" in capsys.readouterr().out


def test_replay_animates_and_plots_a_spawned_agent(spawned_run, tmp_path, capsys):
    mcap, _, _ = spawned_run
    png, gif = tmp_path / "sp.png", tmp_path / "sp.gif"
    assert main(["replay", str(mcap), "--plot", str(png), "--animate", str(gif)]) == 0
    assert png.stat().st_size > 0 and gif.stat().st_size > 0


def test_replay_plot_draws_each_path_over_its_live_ticks(spawned_run, tmp_path, monkeypatch):
    mcap, _, run = spawned_run
    seen = _capture_plot_run(monkeypatch)
    assert main(["replay", str(mcap), "--plot", str(tmp_path / "p.png")]) == 0
    traj = seen["positions"]
    assert traj.shape == (len(run.ticks), 4, 2)
    # the agents live at the end first (their cells' colours), then the one that left
    first3, first1 = _live_ticks(run, 3)[0], _live_ticks(run, 1)[-1]
    col = {i: traj[:, j] for j, i in enumerate([0, 2, 3, 1])}
    assert len(seen["cells"]) == 3
    assert np.allclose(col[3][0], run.states[first3][3].position)  # starts where it appeared
    assert np.allclose(col[3][-1], run.states[run.ticks[-1]][3].position)
    assert np.allclose(col[1][-1], run.states[first1][1].position)  # ends where it left
    assert seen["H"][0] == pytest.approx(analysis.H_series(run, [0])[0], rel=1e-12)


def test_replay_writes_no_output_when_another_fails(spawned_run, tmp_path, monkeypatch):
    """The PNG is rendered first; a failing animation must not leave it behind."""
    mcap, _, _ = spawned_run

    def broken(run, path, **kw):
        raise RuntimeError("the animation broke")
    monkeypatch.setattr("viscover.tools.animate.animate_run", broken)
    png, gif = tmp_path / "sp.png", tmp_path / "sp.gif"
    assert main(["replay", str(mcap), "--plot", str(png), "--animate", str(gif)]) == 1
    assert list(tmp_path.iterdir()) == []


def test_commload_counts_each_agent_against_the_agents_live_at_each_tick(spawned_run, capsys):
    mcap, _, run = spawned_run
    assert main(["commload", str(mcap), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert set(rep["agents"]) == {"0", "1", "2", "3"}
    a3 = rep["agents"]["3"]
    live3 = _live_ticks(run, 3)
    assert a3["ticks"] == len(live3) and a3["first_tick"] == live3[0] > 0
    assert a3["broadcast_peers"] == pytest.approx(np.mean([len(run.states[t]) - 1 for t in live3]))
    assert a3["sent_msgs"]["mean"] == pytest.approx(
        sum(1 for _, frm, _, _, _ in run.pos if frm == 3) / len(live3))
    for a in rep["agents"].values():  # nobody can talk to more peers than are there
        assert a["vs_broadcast"] is not None and a["vs_broadcast"] <= 1.0
        assert a["peers"]["max"] <= rep["broadcast_peers_max"]
    assert rep["broadcast_peers_max"] == 3 and rep["disagreements"] == []
    assert main(["commload", str(mcap)]) == 0
    out = capsys.readouterr().out
    assert "N = the agents live at that tick" in out and "\n    3 " in out


# -- bug 2: run --plot counts the agents live at each tick -------------------------------------
def test_run_plot_counts_only_the_agents_live_at_each_tick(spawned_run, tmp_path, monkeypatch):
    from viscover.tools.run_cli import _plot

    _, summary, run = spawned_run
    assert len(summary["trajectory"]) == len(run.ticks)
    live = [sorted(run.states[t]) for t in run.ticks]
    seen = _capture_plot_run(monkeypatch)
    H = _plot(run.problem, summary, tmp_path / "run.png", live=live)
    assert H == pytest.approx(analysis.H_series(run, run.ticks), rel=1e-12)
    assert seen["H"] == H and "over memory" in seen["title"]
    # worldsim's summary says who was live, tick by tick, as the recorded states do
    assert summary["live_per_tick"] == live
    H2 = _plot(run.problem, summary, tmp_path / "run2.png")
    assert H2 == H


# -- bug 3: verify knows what the agent knows --------------------------------------------------
def _log(path, records, scenario=BOX):
    """A hand-made recording: the scenario's metadata and ``records`` ((key, message)
    pairs of run r1, in order), read back as ``viscover replay`` reads a run."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("scenario", {"json": json.dumps(scenario)})
        channels = {}
        for k, (topic, msg) in enumerate(records):
            key = f"viscover/r1/{topic}"
            if key not in channels:
                channels[key] = w.register_channel(key, "json", 0)
            w.add_message(channels[key], k, m.encode(msg), k)
        w.finish()
    return analysis.load_run(path)


def _cmd(pb, i, p, neighbors, known, shift=0.0):
    scn = pb.scenario
    nb = np.array(neighbors, float).reshape(-1, 2)
    c = control(pb.env, p, nb, density=pb.density, gain=scn.gain, dt=scn.dt,
                sensing_range=scn.sensing_range).centroid
    return m.Command(sender=i, tick=0, velocity=(0.0, 0.0), centroid=(c[0] + shift, c[1]),
                     position=tuple(p), mass=1.0, rho=1.0, certified=True, known=known)


def _queried_tick(path, *, known0=(1,), with0=True, shift=0.0):
    """Tick 0 of two agents: agent 1 finds agent 0 by a discovery query, and agent 0,
    asked while its tick was open, learns agent 1 from that query (no position message
    passes between them)."""
    pb = parse_scenario(BOX, source="test")
    p0, p1 = (1.0, 1.0), (5.0, 5.0)
    return _log(path, [
        ("state/0", m.State(agent=0, tick=0, position=p0)),
        ("state/1", m.State(agent=1, tick=0, position=p1)),
        ("disc/1", m.DiscoveryRecord(sender=1, tick=0, radius=8.0, tiles=[(0, 0)], found=[0],
                                     positions=[p0])),
        ("cmd/1", _cmd(pb, 1, p1, [p0], [0])),
        ("cmd/0", _cmd(pb, 0, p0, [p1] if with0 else [], list(known0), shift=shift)),
    ])


def test_verify_counts_what_an_agent_learns_from_a_peers_query(tmp_path):
    v = analysis.verify(_queried_tick(tmp_path / "r.mcap"))
    assert v["checked"] == 2 and v["max_centroid_deviation"] == 0.0 and v["unexplained"] == []


def test_verify_still_catches_a_wrong_centroid(tmp_path):
    v = analysis.verify(_queried_tick(tmp_path / "r.mcap", shift=0.01))
    assert v["max_centroid_deviation"] == pytest.approx(0.01, rel=1e-9)
    assert v["worst"] == {"tick": 0, "agent": 0}


def test_verify_catches_a_cell_that_left_out_a_known_peer(tmp_path):
    """Agent 0 says it knew agent 1 but computed its cell without it."""
    v = analysis.verify(_queried_tick(tmp_path / "r.mcap", with0=False))
    assert v["max_centroid_deviation"] > 0.5 and v["worst"]["agent"] == 0


def test_verify_takes_only_the_peers_the_agent_knew_in_time(tmp_path):
    """Agent 0 answered agent 1's query after its own command went out: it did not know
    agent 1, and its cell without it is right."""
    v = analysis.verify(_queried_tick(tmp_path / "r.mcap", known0=(), with0=False))
    assert v["max_centroid_deviation"] == 0.0


def test_verify_names_a_known_peer_nothing_recorded_places(tmp_path):
    pb = parse_scenario(BOX, source="test")
    run = _log(tmp_path / "r.mcap", [("state/0", m.State(agent=0, tick=0, position=(1.0, 1.0))),
                ("cmd/0", _cmd(pb, 0, (1.0, 1.0), [], [2]))])
    assert analysis.verify(run)["unexplained"] == [{"tick": 0, "agent": 0, "peer": 2}]


def test_verify_a_faithful_run_with_a_spawned_agent(spawned_run):
    _, _, run = spawned_run
    v = analysis.verify(run)
    assert v["checked"] == sum(len(c) for c in run.cmds.values())
    assert v["max_centroid_deviation"] <= 1e-9 and v["unexplained"] == []
