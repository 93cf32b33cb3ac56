"""The distributed benchmark's bookkeeping (its speeds are printed, never asserted)."""

import pytest

from viscover.benchmarks.bench_run import _targets, bench_n, budget, describe_budget


def test_targets_say_met_or_missed_from_the_measured_numbers():
    rows = [{"agents": 4, "slowdown": 9.0, "agent_rss_mb_peak": 50.0},
            {"agents": 16, "slowdown": 1.4, "agent_rss_mb_peak": 61.0}]
    lines = _targets(rows)
    assert lines[0].endswith("1.40x, met")
    assert lines[1].endswith("61 MB, MISSED")
    assert _targets([{"agents": 8, "slowdown": 2.0, "agent_rss_mb_peak": 59.0}]) == [
        "target: agent RSS <= 60 MB: 59 MB, met"]
    rows[1]["budget"] = {"bus_and_cells_ratio": 2.5}
    assert _targets(rows)[0].endswith("1.40x, met (the measured bound alone, bus and cells: 2.50x)")


def test_the_floor_estimate_counts_every_end_a_message_touches():
    # 10 positions (sender, recipient, recorder) and 6 others (sender, one receiver) at
    # 50 us an end (round trips of 100 us CPU at each end: a send and a receive), beside
    # an in-process step of 4 ms, on 2 cores: (4 + (30 + 12) * 0.05) / 2 / 4 = 0.7625
    row = {"agents": 2, "msgs_per_tick": 16.0, "pos_msgs_per_tick": 10.0,
           "in_process_steps_per_s": 250.0, "distributed_steps_per_s": 50.0,
           "agent_cpu_us_per_tick": {"cpu": 3000.0, "messaging": 900.0, "cell": 700.0},
           "world_cpu_us_per_tick": 2000.0, "world_threads_cpu_us_per_tick": 500.0,
           "router_cpu_us_per_tick": 300.0,
           "launcher_cpu_us_per_tick": 1000.0}
    b = budget(row, {"cpu_us_per_roundtrip_ping": 100.0, "cpu_us_per_roundtrip_pong": 100.0}, 2)
    assert b["per_end_us"] == 50.0 and b["bus_floor_us_per_tick"] == pytest.approx(2100.0)
    assert b["floor_ratio"] == pytest.approx((4000.0 + 2100.0) / 2 / 4000.0)
    assert b["agents_us_per_tick"] == 6000.0 and b["tick_us"] == pytest.approx(20000.0)
    measured, floor, bound = describe_budget(row, b)
    assert "= 9.0 ms on 2 cores" in measured and "20.0 ms of wall time" in measured
    assert "faster than 0.76x" in floor
    # the agents' zenoh threads and cells, 2 x (0.9 + 0.7) ms, worldsim's other threads
    # 0.5 ms, the router's 0.3 ms: 4.0 ms on 2 cores against 4 ms
    assert b["bus_and_cells_ratio"] == pytest.approx((2 * 1600.0 + 800.0) / 2 / 4000.0)
    assert "= 4.0 ms of CPU per tick" in bound and "are 0.50x the in-process step" in bound


@pytest.mark.integration
def test_a_small_distributed_benchmark_counts_what_the_mcap_holds(tmp_path):
    r = bench_n(4, 5, tmp_path, repeat=2)
    assert r["ticks"] == 6 and r["repeats"] == 2
    assert r["distributed_steps_per_s"] > 0 and r["in_process_steps_per_s"] > 0
    # 4 agents in a strip: each has 1 to 3 Voronoi neighbours
    assert 1.0 <= r["pos_msgs_per_agent_tick"] <= 3.0
    assert r["pos_bytes_per_agent_tick"] > 50 * r["pos_msgs_per_agent_tick"]
    assert 0 < r["agent_pss_mb_peak"] <= r["agent_rss_mb_peak"]
    # every message of the bus is in the MCAP: at least the positions, a state and a
    # command per agent-tick
    assert r["msgs_per_tick"] >= r["pos_msgs_per_tick"] + 2 * 4
    assert r["pos_msgs_per_tick"] == pytest.approx(4 * r["pos_msgs_per_agent_tick"])
    # the CPU of the steady state (after tick 0 for agents, tick 1 for worldsim)
    assert r["world_cpu_us_per_tick"] > 0 and r["launcher_cpu_us_per_tick"] > 0
    assert 0 < r["world_threads_cpu_us_per_tick"] < r["world_cpu_us_per_tick"]
    # the router's threads are part of the launcher's process (read from /proc in clock
    # ticks of 10 ms: a run this short may show none)
    assert 0 <= r["router_cpu_us_per_tick"] <= r["launcher_cpu_us_per_tick"]
    c = r["agent_cpu_us_per_tick"]
    assert c["agents"] == 8 and c["cpu"] >= c["cell"] > 0
