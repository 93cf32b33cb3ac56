"""Helpers for tests that start real processes over zenoh (loopback, free ports)."""

import json
import math
from collections import defaultdict

import numpy as np

from viscover.tools.launcher import RunOptions, run_distributed
from viscover.tools.mcap_io import read_run


def run(tmp_path, scenario, *, name="run", timeout=300, **opts):  # noqa: D401
    """Run a scenario (path or dict) distributed; returns (summary, RunLog)."""
    if isinstance(scenario, dict):
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(scenario))
        scenario = path
    mcap = tmp_path / f"{name}.mcap"
    summary = run_distributed(RunOptions(scenario=str(scenario), record=str(mcap), **opts),
                              timeout=timeout)
    assert summary.get("worldsim_exit") == 0, summary
    return summary, read_run(mcap)


def positions_by_tick(log):
    """{tick: {agent: (x, y)}} from worldsim's state messages."""
    out = defaultdict(dict)
    for r in log.by_kind("state"):
        d = r.json()
        out[d["tick"]][d["agent"]] = tuple(d["position"])
    return out


def commands_by_tick(log):
    out = defaultdict(dict)
    for r in log.by_kind("cmd"):
        d = r.json()
        out[d["tick"]][d["sender"]] = d
    return out


def position_traffic(log):
    """[(tick, sender, recipient)] of every position message, from the raw topics."""
    out = []
    for r in log.by_kind("pos"):
        parts = r.topic.split("/")
        d = r.json()
        out.append((d["tick"], int(parts[4]), int(parts[3])))
    return out


def load_per_tick(log, n):
    """Mean position messages sent per agent per tick, and mean VLVC degree."""
    traffic = position_traffic(log)
    ticks = sorted({t for t, _, _ in traffic} | set(commands_by_tick(log)))
    per = defaultdict(int)
    for t, s, _ in traffic:
        per[t] += 1
    msgs = float(np.mean([per[t] / n for t in ticks]))
    deg = [len(c["neighbors"]) for cmds in commands_by_tick(log).values() for c in cmds.values()]
    return msgs, float(np.mean(deg))


def load_per_tick_window(log, n, start):
    """Like load_per_tick, over ticks >= start only."""
    traffic = [x for x in position_traffic(log) if x[0] >= start]
    cmds = {t: c for t, c in commands_by_tick(log).items() if t >= start}
    per = defaultdict(int)
    for t, s, _ in traffic:
        per[t] += 1
    msgs = float(np.mean([per[t] / n for t in cmds]))
    deg = [len(c["neighbors"]) for cc in cmds.values() for c in cc.values()]
    return msgs, float(np.mean(deg))
