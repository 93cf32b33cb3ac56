"""The same cores over zenoh and over the in-memory bus: the same run, message by message.

A lockstep run is deterministic in what it decides, so the two transports must give the
same position messages (tick by tick, sender by sender, recipient by recipient, same
content), the same commands and states, the same channels, schemas and metadata in the
MCAP, and the same summary; only the wall-clock stamps differ."""

import json
from collections import Counter

import numpy as np
import pytest
from mcap.reader import make_reader

from conftest import ROOT
from viscover.tools.launcher import RunOptions, run_distributed
from viscover.tools.mcap_io import read_run

pytestmark = pytest.mark.integration  # starts a router and processes

# fields that carry a clock or a run id, not a decision
_VOLATILE = {"stamp_ns"}


def _content(record) -> str:
    d = json.loads(record.data)
    for k in _VOLATILE:
        d.pop(k, None)
    return json.dumps(d, sort_keys=True)


def _by_kind(log, kind):
    out = Counter()
    for r in log.by_kind(kind):
        topic = r.topic.split("/", 2)[2]  # without viscover/<run>/
        out[(topic, _content(r))] += 1
    return out


def _structure(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    channels = {}
    for ch in summary.channels.values():
        sch = summary.schemas.get(ch.schema_id)
        if ch.topic.startswith("viscover/"):
            kind = ch.topic.split("/", 2)[2].split("/")[0]   # the run's traffic, by kind
        else:
            kind = ch.topic                                  # a view, e.g. /viscover/scene
        channels[kind] = (ch.message_encoding, sch.name if sch else None,
                          sch.encoding if sch else None, sch.data if sch else None)
    meta["run"].pop("run_id", None)
    meta["run"].pop("scenario_file", None)
    # how many were recorded, less the agents' stats (whose last copy on exit depends on
    # whether their counters moved after the last one: see the stats test)
    rec = meta["recorder"]
    rec["recorded"] = str(int(rec["recorded"]) - _count_stats(path))
    return channels, meta


def _count_stats(path) -> int:
    return sum(1 for _ in read_run(path).by_kind("stats"))


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("transports")
    out = {}
    for transport in ("zenoh", "memory"):
        mcap = tmp / f"{transport}.mcap"
        summary = run_distributed(RunOptions(scenario=str(ROOT / "scenarios" / "scene_b_range.json"),
                                             record=str(mcap), steps=60, transport=transport,
                                             workers=2), timeout=300)
        assert summary.get("worldsim_exit") == 0, summary
        out[transport] = (summary, mcap, read_run(mcap))
    return out


def test_the_position_messages_are_the_same_tick_by_tick_sender_by_recipient(both):
    z, m = _by_kind(both["zenoh"][2], "pos"), _by_kind(both["memory"][2], "pos")
    assert sum(z.values()) > 100
    assert z == m


@pytest.mark.parametrize("kind", ["state", "cmd", "disc", "world", "tick", "stats"])
def test_every_other_kind_of_message_is_the_same(both, kind):
    z, m = _by_kind(both["zenoh"][2], kind), _by_kind(both["memory"][2], kind)
    if kind == "stats":
        # cumulative counters, sent at the same ticks; their values may differ in what the
        # bus did before lockstep began (a retried discovery on a loaded machine), so the
        # totals are compared where they are decided: the summaries' per-agent counters
        # (an agent whose counters moved after its last stats, say by a resend on a loaded
        # machine, sends them once more on exit, at the same tick: hence sets)
        def ticks(c):
            return {(topic, json.loads(content)["tick"]) for topic, content in c}
        assert ticks(z) == ticks(m)
        return
    assert z == m, kind


def test_the_mcaps_have_the_same_channels_schemas_and_metadata(both):
    zc, zm = _structure(both["zenoh"][1])
    mc, mm = _structure(both["memory"][1])
    assert zc == mc
    assert zm == mm
    assert {"pos", "state", "cmd", "/viscover/scene"} <= set(zc)


def test_the_summaries_agree(both):
    zs, ms = both["zenoh"][0], both["memory"][0]
    assert np.abs(np.array(zs["final_positions"]) - np.array(ms["final_positions"])).max() <= 1e-9
    for key in ("ticks", "converged", "violations", "unsafe_commands", "collisions", "live_agents"):
        assert zs[key] == ms[key], key
    # every agent's own counters; over zenoh on a loaded machine an agent may resend a
    # message after a timeout (the receiver keeps the first copy, the recorder one), and a
    # tile's queryable an agent has just left may still be matched at the router when a
    # query comes (zenoh undeclares asynchronously; the querier keeps one answer per
    # agent), so those counts may be a few above the memory bus's, never below
    traffic = ("sent_msgs", "sent_bytes", "recv_msgs", "recv_bytes")
    asked = ("queries", "query_replies")
    assert zs["agents"].keys() == ms["agents"].keys()
    for i, za in zs["agents"].items():
        ma = ms["agents"][i]
        assert {k: v for k, v in za.items() if k not in traffic + asked + ("per_peer",)} == \
            {k: v for k, v in ma.items() if k not in traffic + asked + ("per_peer",)}, i
        for k in traffic:
            assert ma[k] <= za[k] <= 1.01 * ma[k], (i, k, za[k], ma[k])
        for k in asked:
            assert ma[k] <= za[k] <= ma[k] + max(2, 0.01 * ma[k]), (i, k, za[k], ma[k])
    # the transport, and the memory bus's virtual clock, exist on one side only
    assert set(zs) - {"transport"} == set(ms) - {"transport", "virtual_time_s"}
