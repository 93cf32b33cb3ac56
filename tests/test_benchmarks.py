"""The distributed benchmark's bookkeeping (its speeds are printed, never asserted)."""

import ctypes
import threading
import time

import pytest

from viscover.benchmarks.bench_run import (_targets, bench_n, budget, cpu_delta_s,
                                           describe_budget, steady_router_s,
                                           zenoh_threads_cpu_ns)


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


def _burn(seconds: float) -> None:
    t = time.thread_time()
    while time.thread_time() - t < seconds:
        pass


def test_the_router_threads_are_told_apart_by_name_and_counted_by_their_own_clock():
    # a side thread named like one of zenoh's burns 0.3 s of CPU while the main thread
    # burns as much: only the side thread's shows
    libc = ctypes.CDLL(None, use_errno=True)
    ready, go, done, release = (threading.Event() for _ in range(4))

    def side():
        libc.prctl(15, b"tx-bench-test", 0, 0, 0)  # PR_SET_NAME: this thread's comm
        ready.set()
        go.wait(5)
        _burn(0.3)
        done.set()
        release.wait(10)  # alive until it has been read

    th = threading.Thread(target=side, daemon=True)
    th.start()
    assert ready.wait(5)
    before = zenoh_threads_cpu_ns(("tx-bench-test",))
    go.set()
    _burn(0.3)
    assert done.wait(10)
    after = zenoh_threads_cpu_ns(("tx-bench-test",))
    release.set()
    th.join(5)
    assert len(after) == 1
    assert 0.2 <= cpu_delta_s(before, after) <= 0.45


def test_cpu_deltas_count_new_threads_whole_and_never_go_negative():
    # thread 1 ran 1 s more, 2 is new (1 s), 3 is gone; a tid reused by a fresh thread
    # (4: less than before) counts from 0
    before = {1: 5 * 10**9, 3: 7 * 10**9, 4: 9 * 10**9}
    after = {1: 6 * 10**9, 2: 10**9, 4: 2 * 10**9}
    assert cpu_delta_s(before, after) == pytest.approx(1.0 + 1.0 + 2.0)
    # the steady window: from the sample nearest the middle (t = 2) to the last (t = 4)
    samples = [(t, {1: int(c * 1e9)}) for t, c in [(0, 0.0), (1, 3.0), (2, 3.5), (3, 4.0), (4, 4.5)]]
    assert steady_router_s(samples) == (pytest.approx(1.0), 2)
    assert steady_router_s(samples[:1]) == (0.0, 0.0)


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
    # the router's threads are part of the launcher's process (its steady half: a run
    # this short may have none)
    assert r["router_cpu_us_per_tick"] is None or \
        0 <= r["router_cpu_us_per_tick"] <= r["launcher_cpu_us_per_tick"]
    # PSS counts an agent's shared libraries in part: well above a bare start-up's
    assert r["agent_pss_mb_peak"] >= 0.3 * r["agent_rss_mb_peak"]
    c = r["agent_cpu_us_per_tick"]
    assert c["agents"] == 8 and c["cpu"] >= c["cell"] > 0
