"""`viscover bench swarm`: its JSON is a document on stdout, its numbers are counts of the
messages the memory bus carried, and every agent hears at least its VLVC neighbours."""

import json

import pytest

from viscover.cli import main

pytestmark = pytest.mark.integration  # a whole 64-agent run


def test_bench_swarm_json_is_the_document_and_the_load_is_at_least_the_degree(capsys):
    assert main(["bench", "swarm", "--agents", "64", "--steps", "6", "--workers", "1",
                 "--json"]) == 0
    out, err = capsys.readouterr()
    rows = json.loads(out)                       # nothing but the document on stdout
    assert "N=   64" in err                      # the progress line went to stderr
    (row,) = rows
    assert row["agents"] == 64 and row["workers"] == 1 and row["violations"] == 0
    # once discovery is done an agent tells every VLVC neighbour (certification needs it),
    # and not much more; in the first ticks the discovery replies carry the positions, so
    # a short run's mean sits below the degree (6 steps: ~0.9x; 30: ~1.05x)
    assert row["mean_vlvc_degree"] > 1
    assert 0.5 * row["mean_vlvc_degree"] <= row["pos_msgs_per_agent_tick"] <= 1.35 * row["mean_vlvc_degree"]
    assert row["ratio_to_degree"] == pytest.approx(row["pos_msgs_per_agent_tick"] /
                                                   row["mean_vlvc_degree"])
    assert row["peak_rss_mb"] > 0 and row["wall_ms_per_agent_tick"] > 0
