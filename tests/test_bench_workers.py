"""`viscover bench workers`: pairs of runs on 1 and W workers, the ratios of each pair."""

import json

import pytest

from viscover.cli import main


def test_bench_workers_json_is_the_document_of_alternating_pairs(capsys):
    assert main(["bench", "workers", "--agents", "48", "--steps", "3", "--runs", "2",
                 "--workers", "2", "--json"]) == 0
    out, err = capsys.readouterr()
    (rep,) = json.loads(out)                    # nothing but the document on stdout
    assert "pair 1/2" in err and "pair 2/2" in err and "median of the pairs" in err
    assert "target" not in err                  # the 1.7x target is about 1,024 agents
    assert rep["agents"] == 48 and rep["workers"] == 2 and rep["steps"] == 3
    assert rep["edges"] > 4
    assert len(rep["pairs"]) == 2
    for p in rep["pairs"]:
        assert p["ratio"] == pytest.approx(p["one_s"] / p["many_s"])
        assert p["step_ratio"] == pytest.approx(p["one_step_s"] / p["many_step_s"])
        assert 0 < p["one_step_s"] < p["one_s"] and 0 < p["many_step_s"] < p["many_s"]
    assert min(p["ratio"] for p in rep["pairs"]) <= rep["ratio"] <= max(p["ratio"] for p in rep["pairs"])


def test_bench_workers_refuses_a_bad_option_in_one_line(capsys):
    assert main(["bench", "workers", "--runs", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--runs" in err[0]


def test_bench_workers_refuses_one_worker_and_an_unbuildable_swarm(capsys):
    assert main(["bench", "workers", "--workers", "1"]) == 2
    assert "give W >= 2" in capsys.readouterr().err
    # one agent: the generator's obstacle fills the 2 x 2 room (it looped forever)
    assert main(["bench", "workers", "--agents", "1", "--steps", "1", "--runs", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--agents: cannot place 1 agent" in err[0], err
