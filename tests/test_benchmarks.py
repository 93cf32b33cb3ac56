"""The distributed benchmark's bookkeeping (its speeds are printed, never asserted)."""

import pytest

from viscover.benchmarks.bench_run import _targets, bench_n


def test_targets_say_met_or_missed_from_the_measured_numbers():
    rows = [{"agents": 4, "slowdown": 9.0, "agent_rss_mb_peak": 50.0},
            {"agents": 16, "slowdown": 1.4, "agent_rss_mb_peak": 61.0}]
    lines = _targets(rows)
    assert lines[0].endswith("1.40x, met")
    assert lines[1].endswith("61 MB, MISSED")
    assert _targets([{"agents": 8, "slowdown": 2.0, "agent_rss_mb_peak": 59.0}]) == [
        "target: agent RSS <= 60 MB: 59 MB, met"]


@pytest.mark.integration
def test_a_small_distributed_benchmark_counts_what_the_mcap_holds(tmp_path):
    r = bench_n(4, 5, tmp_path, repeat=2)
    assert r["ticks"] == 6 and r["repeats"] == 2
    assert r["distributed_steps_per_s"] > 0 and r["in_process_steps_per_s"] > 0
    # 4 agents in a strip: each has 1 to 3 Voronoi neighbours
    assert 1.0 <= r["pos_msgs_per_agent_tick"] <= 3.0
    assert r["pos_bytes_per_agent_tick"] > 50 * r["pos_msgs_per_agent_tick"]
    assert 0 < r["agent_pss_mb_peak"] <= r["agent_rss_mb_peak"]
