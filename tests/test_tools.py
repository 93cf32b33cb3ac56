"""Tools over recorded runs: replay, verify, plot, animate, publish, commload, Foxglove."""

import json
import subprocess
import sys
import threading
import time

import jsonschema
import numpy as np
import pytest
import zenoh
from PIL import Image

from viscover.bus import client_config, open_router
from conftest import ROOT, scenario_dict
from runtime_helpers import run
from viscover.cli import main
from viscover.tools.mcap_io import read_run


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rec")
    summary, log = run(tmp, ROOT / "scenarios" / "scene_b_range.json", name="rec", steps=40)
    return tmp / "rec.mcap", summary, log


def test_replay_summary_json(recorded, capsys):
    path, summary, log = recorded
    assert main(["replay", str(path), "--json", "--verify"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["scenario"] == "scene_b_range" and rep["agents"] == 4
    assert rep["ticks"] == summary["ticks"] == 40
    assert rep["violations"] == 0 and not rep["truncated"]
    assert rep["H_vis_first"] > 0 and rep["H_vis_last"] > 0
    assert rep["final_positions"]["0"] == summary["final_positions"][0]
    sent = sum(v["sent"] for v in rep["position_messages"].values())
    assert sent == len(log.by_kind("pos"))
    # the log is evidence: cells recomputed from what each agent received match
    assert rep["verify"]["checked"] == 41 * 4
    assert rep["verify"]["max_centroid_deviation"] <= 1e-9


def test_verify_catches_a_tampered_log(recorded, tmp_path, capsys):
    """Change one reported centroid in a copy of the log: --verify must see it."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    src, _, _ = recorded
    dst = tmp_path / "tampered.mcap"
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g)
        w.start()
        chans, schemas = {}, {}
        for md in reader.iter_metadata():
            w.add_metadata(md.name, md.metadata)
        done = False
        for schema, ch, msg in reader.iter_messages():
            if schema and schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if ch.id not in chans:
                chans[ch.id] = w.register_channel(ch.topic, ch.message_encoding,
                                                  schemas.get(ch.schema_id, 0))
            data = msg.data
            if not done and "/cmd/" in ch.topic and json.loads(data)["tick"] == 20:
                d = json.loads(data)
                d["centroid"] = [d["centroid"][0] + 0.01, d["centroid"][1]]
                data = json.dumps(d).encode()
                done = True
            w.add_message(chans[ch.id], msg.log_time, data, msg.publish_time)
        w.finish()
    assert main(["replay", str(dst), "--json", "--verify"]) == 0
    v = json.loads(capsys.readouterr().out)["verify"]
    assert v["max_centroid_deviation"] == pytest.approx(0.01, rel=1e-6)
    assert v["worst"]["tick"] == 20


def test_replay_plot_and_animation(recorded, tmp_path, capsys):
    path, _, _ = recorded
    png, gif = tmp_path / "r.png", tmp_path / "r.gif"
    assert main(["replay", str(path), "--plot", str(png), "--animate", str(gif)]) == 0
    assert Image.open(png).size[0] > 500
    im = Image.open(gif)
    assert im.n_frames > 10


def test_commload_from_raw_traffic_and_counters(recorded, tmp_path, capsys):
    path, summary, log = recorded
    png = tmp_path / "load.png"
    assert main(["commload", str(path), "--json", "--plot", str(png)]) == 0
    rep = json.loads(capsys.readouterr().out.split("wrote")[0])
    assert rep["broadcast_peers"] == 3
    assert rep["disagreements"] == [] and rep["counters_checked"] == 4
    sent = {}
    for r in log.by_kind("pos"):
        sender = int(r.topic.split("/")[4])
        sent[sender] = sent.get(sender, 0) + 1
    for i, a in rep["agents"].items():
        assert a["sent_msgs"]["mean"] == pytest.approx(sent.get(int(i), 0) / a["ticks"])
        assert a["peers"]["max"] <= 3
    assert Image.open(png).size[0] > 500
    assert main(["commload", str(path)]) == 0
    assert "agrees with the counters" in capsys.readouterr().out


def test_truncated_log_is_read_with_a_warning(recorded, tmp_path, capsys):
    path, _, log = recorded
    raw = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: int(len(raw) * 0.6)])
    assert main(["replay", str(cut), "--json"]) == 0
    out, err = capsys.readouterr()
    assert "truncated" in err
    rep = json.loads(out)
    assert rep["truncated"] and 0 < rep["ticks"] < 40


def test_a_log_cut_in_its_last_chunk_counts_what_the_recorder_wrote(tmp_path):
    # the recorder's counts are written when it closes, before its last chunk: a cut
    # inside that chunk keeps them, and the messages it took are counted as missing
    from viscover.protocol import messages as m
    from viscover.protocol.keys import RunKeys
    from viscover.worldsim.recorder import Recorder

    keys = RunKeys("cut")
    path = tmp_path / "whole.mcap"
    rec = Recorder(path, keys, chunk_size=2048)
    for t in range(60):
        msg = m.Position(sender=1, tick=t, position=(1.0 + 0.01 * t, 2.0), listen=[1.0] * 16)
        rec.put(keys.pos(0, 1), m.encode(msg))
    rec.close()
    raw = path.read_bytes()
    whole = read_run(path)
    assert len(whole.records) == 60 and whole.missing_messages == 0
    at = raw.rfind(b"recorded")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: at + 120])
    log = read_run(cut)
    assert log.truncated and log.metadata["recorder"]["recorded"] == "60"
    assert 0 < len(log.records) < 60 and log.missing_messages == 60 - len(log.records)
    assert any("messages the recorder wrote are not in the file" in p for p in log.problems)


@pytest.mark.parametrize("argv,says", [(["--speed", "2"], "--speed needs --publish or --foxglove"),
                                       (["--wait", "1"], "--wait needs --publish"),
                                       (["--connect", "tcp/127.0.0.1:7447"], "--connect needs --publish")])
def test_replay_options_that_need_publish_are_refused_without_it(recorded, argv, says, capsys):
    path, _, _ = recorded
    assert main(["replay", str(path), *argv]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and says in err


def test_bad_files_one_line_exit_2(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap")
    assert main(["replay", str(junk)]) == 2
    assert main(["commload", str(tmp_path / "missing.mcap")]) == 2
    from mcap.writer import Writer

    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        c = w.register_channel("/camera", "json", 0)
        w.add_message(c, 1, b"{}", 1)
        w.finish()
    assert main(["replay", str(other)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("viscover: error:") for line in err)
    assert "not an MCAP" in err[0] and "cannot read" in err[1] and "no viscover channels" in err[2]


def test_the_recording_carries_the_typed_foxglove_scene(recorded):
    """The SDK's canonical schemas on stable topics, one scene per tick, decodable by the
    schema the MCAP itself carries (no viscover code on the reading side)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    _, summary, log = recorded
    counts, first = {}, {}
    with open(log.path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.topic.startswith("/viscover/"):
                assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                first.setdefault(channel.topic, (schema, message.data))
    ticks = summary["ticks"] + 1
    assert counts["/viscover/environment"] == 1
    assert counts["/viscover/scene"] == ticks and counts["/viscover/agents"] == ticks
    schema, data = first["/viscover/scene"]
    assert schema.name == "foxglove.SceneUpdate"
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    scene = cls.FromString(data)
    ids = {e.id for e in scene.entities}
    n = len(summary["final_positions"])
    assert all(any(str(i) in e for e in ids) for i in range(n)), ids

def test_publish_replays_traffic_with_timing(recorded):
    path, _, log = recorded
    with open_router() as (endpoint, _):
        got = []
        with zenoh.open(client_config([endpoint])) as s:
            sub = s.declare_subscriber(f"viscover/{log.run_id}/**", lambda smp: got.append(
                time.monotonic()))
            proc = subprocess.run([sys.executable, "-m", "viscover", "replay", str(path),
                                   "--publish", "--speed", "4", "--connect", endpoint],
                                  cwd=ROOT, capture_output=True, text=True, timeout=120)
            deadline = time.monotonic() + 10
            while len(got) < len(log.records) and time.monotonic() < deadline:
                time.sleep(0.05)
            sub.undeclare()
    assert proc.returncode == 0, proc.stderr
    assert len(got) == len(log.records)
    span = (max(r.log_time for r in log.records) - min(r.log_time for r in log.records)) / 1e9
    assert got[-1] - got[0] == pytest.approx(span / 4, rel=0.3, abs=0.3)


def test_animation_mp4_with_bundled_ffmpeg(recorded, tmp_path, capsys):
    import imageio_ffmpeg

    path, _, _ = recorded
    mp4 = tmp_path / "r.mp4"
    assert main(["replay", str(path), "--animate", str(mp4)]) == 0
    out = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-i", str(mp4)], capture_output=True,
                         text=True).stderr
    assert "Video: h264" in out


def test_mcap_warnings_say_what_was_found_and_where(recorded, tmp_path, capsys):
    """A flipped byte costs one chunk (named by offset), not the rest of the file; two
    recordings concatenated are trailing data; a cut file is truncated at an offset."""
    path, _, log = recorded
    raw = path.read_bytes()
    from viscover.tools.mcap_io import read_run

    flipped = bytearray(raw)
    flipped[len(raw) // 3] ^= 0xFF
    (tmp_path / "flip.mcap").write_bytes(flipped)
    got = read_run(tmp_path / "flip.mcap")
    assert got.unreadable_chunks == 1 and not got.truncated
    assert any("at offset" in p and "chunk unreadable" in p for p in got.problems)
    # the other chunks are read: most of the run survives one bad byte
    assert len(got.records) > 0.6 * len(log.records)
    assert got.missing_messages == len(log.records) + len(log.views) - \
        len(got.records) - len(got.views)

    (tmp_path / "cat.mcap").write_bytes(raw + raw)
    got = read_run(tmp_path / "cat.mcap")
    assert got.trailing_bytes == len(raw) and len(got.records) == len(log.records)
    assert any("trailing data after the footer" in p for p in got.problems)

    (tmp_path / "cut.mcap").write_bytes(raw[: len(raw) // 2])
    got = read_run(tmp_path / "cut.mcap")
    assert got.truncated and any(p.startswith("truncated at offset") for p in got.problems)
    assert main(["replay", str(tmp_path / "cut.mcap")]) == 0
    err = capsys.readouterr().err
    assert "truncated at offset" in err and "Traceback" not in err


def test_a_run_whose_agent_failed_exits_1_and_names_it(capsys):
    # an agent that stopped on an internal error (1) or bad arguments (2) fails the run;
    # one killed (negative status) or left after worldsim (3) is what the swarm survives
    from viscover.tools.run_cli import _agents_failed

    assert _agents_failed({"agent_exits": {"0": 0, "1": -9, "2": 3}}) == 0
    assert capsys.readouterr().err == ""
    assert _agents_failed({"agent_exits": {"0": 0, "2": 1, "10": 2}}) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "agents 2 (status 1), 10 (status 2) failed" in err
    assert _agents_failed({}) == 0


def test_a_margin_that_empties_q_delta_names_the_option(capsys):
    assert main(["simulate", str(ROOT / "scenarios" / "scene_b.json"), "--delta-margin", "100",
                 "--steps", "1"]) == 2
    out, err = capsys.readouterr()
    assert err.count("\n") == 1 and "--delta-margin" in err and "empty" in err
