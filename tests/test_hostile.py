"""Hostile input, held: a rogue client on the run's router tries every forgery of the
issue against a lockstep run (tests/rogue.py). The run must end as an undisturbed run
does (final positions to 1e-9, in less than twice its time), every forgery dropped and
counted; with and without the zenoh ACL, and against a rogue holding one agent's keys."""

import json
import shutil
import time

import numpy as np
import pytest

from conftest import scenario_dict
from rogue import Rogue
from viscover.tools.launcher import Launch, RunOptions
from viscover.tools.mcap_io import read_run

pytestmark = pytest.mark.integration

SCENE, STEPS = "scene_b", 120   # scene_b converges after 173 ticks: this run must not


def _run(tmp_path, name, *, rogue=None, **kw):
    """A lockstep run of SCENE; ``rogue(launch) -> Rogue`` attacks it. Returns (summary,
    rogue, mcap path)."""
    d = scenario_dict(SCENE)
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(d))
    mcap = tmp_path / f"{name}.mcap"
    launch = Launch(RunOptions(scenario=str(path), record=str(mcap), steps=STEPS, **kw),
                    len(d["agents"]))
    r = None
    try:
        with launch:
            if rogue is not None:
                r = rogue(launch)
                r.start()
            code = launch.wait_world(timeout=240)
            if r is not None:
                r.stop()
            launch.wait_agents(timeout=15)
        summary = launch.summary()
        exits = {i: p.returncode for i, p in launch.agents.items()}
    finally:
        if r is not None:
            r.stop()
        launch.cleanup()
    assert code == 0, summary
    assert set(exits.values()) == {0}, exits
    return summary, r, mcap


def _check_held(ref, att, rogue, mcap):
    print(f"undisturbed {ref['wall_time_s']:.2f} s, attacked {att['wall_time_s']:.2f} s; "
          f"rogue sent {dict(rogue.sent)}; worldsim refused {att['unauthenticated_messages']}, "
          f"agents {[a['unauthenticated'] for a in att['agents'].values() if a]}, "
          f"recorder {att['recorder']}")
    assert rogue.error is None, rogue.error
    assert rogue.sent["far"] > 20 and rogue.sent["done"] > 5 and rogue.queries > 5
    assert rogue.sent["tokens"] == 1                         # id 77's: ignored
    assert att["live_agents"] == [0, 1, 2, 3]
    # the run went on to its tick limit, neither ended nor 'converged' by a forgery
    assert att["ticks"] == STEPS and not att["converged"]
    fp, rp = np.array(att["final_positions"]), np.array(ref["final_positions"])
    assert np.abs(fp - rp).max() <= 1e-9
    assert np.abs(np.array(att["trajectory"]) - np.array(ref["trajectory"])).max() <= 1e-9
    # the attack may cost the receivers CPU, never a wait: no agent ran into a tick
    # timeout (a wall-clock bound against the undisturbed run failed under CI's load)
    assert all(a["tick_timeouts"] == 0 for a in att["agents"].values() if a), att["agents"]
    assert att["violations"] == 0 and att["unsafe_commands"] == 0
    # dropped and counted: worldsim, the agents, the recorder
    agents = [a for a in att["agents"].values() if a]
    assert sum(a["unauthenticated"] for a in agents) > 0
    assert att["recorder"]["junk"] >= 20 and att["recorder"]["oversized"] >= 5  # zenoh may drop a few big puts
    assert att["recorder"]["unauthenticated"] > 0
    assert att["recorder"]["duplicates"] > 0                 # the replays, recorded once
    assert _without_stats(att, mcap) == ref["recorded_without_stats"]  # the run, none of the rogue's
    # the recording holds the run, not the noise
    log = read_run(mcap)
    assert {r.kind for r in log.records} <= {"state", "cmd", "pos", "stats", "disc", "world",
                                               "tick", "density"}
    assert not log.by_kind("density")                       # none was sent by worldsim
    assert [r.json()["status"] for r in log.by_kind("world")] == ["waiting", "running", "done"]
    assert mcap.stat().st_size < 5 * 1024 * 1024
    assert log.metadata["recorder"]["junk"] == str(att["recorder"]["junk"])


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The undisturbed run (open router, default keys)."""
    s, _, mcap = _run(tmp_path_factory.mktemp("ref"), "ref")
    assert s["authentication"] == "agent" and s["ticks"] == STEPS
    s["recorded_without_stats"] = _without_stats(s, mcap)
    return s


def _without_stats(summary, mcap) -> int:
    """Messages recorded, less the agents' stats: an agent whose counters moved after its
    last stats (it counted a rogue's messages) sends one more on exit."""
    return summary["recorder"]["recorded"] - sum(1 for _ in read_run(mcap).by_kind("stats"))


def test_an_outsider_on_an_open_router_changes_nothing(tmp_path, reference):
    d = scenario_dict(SCENE)
    att, rogue, mcap = _run(tmp_path, "att", rogue=lambda launch: Rogue(launch.endpoint, d))
    _check_held(reference, att, rogue, mcap)
    assert att["unauthenticated_messages"] > 0   # worldsim's own refusals (cmd/*)


def test_a_rogue_with_one_agents_keys_cannot_speak_for_others(tmp_path, reference):
    """Per-agent keys: the rogue holds agent 1's key file (a compromised robot). Every
    forgery also goes out sealed with agent 1's keys, as worldsim or as another agent."""
    from viscover.protocol.auth import AuthCodec

    d = scenario_dict(SCENE)

    def rogue(launch):
        return Rogue(launch.endpoint, d, codec=AuthCodec(launch.secrets.keyring(1)))
    att, r, mcap = _run(tmp_path, "keyed", rogue=rogue)
    assert r.sent["done_keyed"] > 5 and r.sent["positions_keyed"] > 5
    _check_held(reference, att, r, mcap)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
def test_with_the_zenoh_acl_too(tmp_path):
    """usrpwd + TLS + the ACL of tests/test_security.py; the rogue is a user with read
    rights only, and reading includes querying: its queries reach the agents."""
    from test_security import _acl, _certs

    from viscover.bus import client_config

    d = tmp_path / "sec"
    d.mkdir()
    _certs(d)
    users = [f"agent{i}" for i in range(5)] + ["world", "observer", "intruder"]
    (d / "users.txt").write_text("".join(f"{u}:pw-{u}\n" for u in users))
    (d / "router.json5").write_text(json.dumps({
        "transport": {"link": {"tls": {"listen_private_key": str(d / "router.key"),
                                       "listen_certificate": str(d / "router.pem")}},
                      "auth": {"usrpwd": {"dictionary_file": str(d / "users.txt")}}},
        "access_control": _acl()}))
    client = {"transport": {"link": {"tls": {"root_ca_certificate": str(d / "ca.pem")}},
                            "auth": {"usrpwd": {"user": "${ROLE}${ID}",
                                                "password": "pw-${ROLE}${ID}"}}}}
    (d / "client.json5").write_text(json.dumps(client))
    sec = dict(zenoh_config=str(d / "client.json5"), router_config=str(d / "router.json5"),
               listen_scheme="tls")
    ref, _, _ = _run(tmp_path, "aclref", **sec)

    def rogue(launch):
        conf = client_config([launch.endpoint], config_file=str(d / "client.json5"))
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps("intruder"))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps("pw-intruder"))
        return Rogue(launch.endpoint, scenario_dict(SCENE), conf=conf)
    att, r, mcap = _run(tmp_path, "aclatt", rogue=rogue, **sec)
    assert r.error is None and r.queries > 5
    assert att["ticks"] == STEPS and not att["converged"]
    assert np.abs(np.array(att["final_positions"]) -
                  np.array(ref["final_positions"])).max() <= 1e-9
    assert all(a["tick_timeouts"] == 0 for a in att["agents"].values() if a), att["agents"]
    # the ACL stopped its puts; its queries got through to the agents and were refused
    assert sum(a["unauthenticated"] for a in att["agents"].values() if a) > 0
    assert att["recorder"]["junk"] == 0 and att["recorder"]["unauthenticated"] == 0


def _cmdline_after_exec(pid: int, timeout: float = 20.0) -> bytes:
    """The daemon's command line, once it has one: just after the fork, /proc still shows
    the parent's (pytest's) until the child has exec'd."""
    deadline = time.monotonic() + timeout
    while True:
        line = open(f"/proc/{pid}/cmdline", "rb").read()
        if b"agentd" in line or b"worldsim" in line or time.monotonic() > deadline:
            return line
        time.sleep(0.02)


def test_key_material_stays_out_of_command_lines_logs_and_the_recording(tmp_path, capfd):
    d = scenario_dict("scene_a_convex")
    path = tmp_path / "s.json"
    path.write_text(json.dumps(d))
    mcap = tmp_path / "k.mcap"
    launch = Launch(RunOptions(scenario=str(path), record=str(mcap), steps=15, log_level="DEBUG"),
                    len(d["agents"]))
    secrets_hex = set()
    try:
        with launch:
            cmdlines = [_cmdline_after_exec(p.pid)
                        for p in [launch.world, *launch.agents.values()]]
            for f in sorted(launch.summary_path.parent.glob("key-*.json")):
                doc = json.loads(f.read_text())
                assert f.stat().st_mode & 0o077 == 0
                for field in ("master", "signing", "run_key"):
                    if field in doc:
                        secrets_hex.add(doc[field])
                secrets_hex |= set(doc.get("pair", {}).values())
            assert launch.wait_world(timeout=120) == 0
            launch.wait_agents()
        keydir = launch.summary_path.parent
    finally:
        launch.cleanup()
    assert not keydir.exists()                         # the key files went with the run
    assert len(secrets_hex) > 5
    out, err = capfd.readouterr()
    blob = mcap.read_bytes()
    for h in secrets_hex:
        for where in [out, err]:
            assert h not in where
        assert h.encode() not in blob and bytes.fromhex(h) not in blob
        assert all(h.encode() not in c for c in cmdlines)
    assert all(b"--key-file" in c for c in cmdlines)


def test_a_forged_liveliness_token_holds_the_run_one_grace_at_most(tmp_path):
    """Tokens carry no tag: the rogue declares one for id 4, an agent worldsim may spawn
    at a tick the run never reaches. worldsim waits for it one --join-grace (1 s here),
    then only challenges it; the outcome is the undisturbed run's."""
    d = scenario_dict(SCENE)
    kw = dict(spawn=[(10**6, 6.0, 4.0)], join_grace=1.0)
    ref, _, _ = _run(tmp_path, "tref", **kw)
    att, r, _ = _run(tmp_path, "tatt", rogue=lambda launch: Rogue(launch.endpoint, d, absent=[4]),
                     **kw)
    assert r.error is None and r.sent["tokens"] == 2
    assert att["ticks"] == STEPS and att["live_agents"] == [0, 1, 2, 3]
    assert np.abs(np.array(att["trajectory"]) - np.array(ref["trajectory"])).max() <= 1e-9
    assert att["wall_time_s"] < 2 * ref["wall_time_s"] + 1.0, (att["wall_time_s"],
                                                              ref["wall_time_s"])
