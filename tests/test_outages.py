"""The router killed and restarted, and one agent cut off by a network partition.

Both run real processes over zenoh: a standalone router (``viscover router``) that the
test can kill, worldsim and the agents as its clients (``--connect``).
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pytest

from viscover.bus.config import free_port
from conftest import ROOT
from viscover.protocol import messages as m
from runtime_helpers import commands_by_tick, positions_by_tick
from viscover.tools.launcher import Launch, RunOptions
from viscover.tools.mcap_io import read_run
from viscover.control.problem import parse_scenario
from viscover.tools.scenegen import swarm_scenario


pytestmark = pytest.mark.integration  # starts routers and processes


def start_router(*endpoints, config=None, netns_exec=()):
    cmd = [*netns_exec, sys.executable, "-m", "viscover", "router"]
    for ep in endpoints:
        cmd += ["--listen", ep]
    if config:
        cmd += ["--router-config", str(config)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline()  # "zenoh router <id> listening on ..." once it listens
    assert "listening" in line, line
    return proc


def stop(proc):
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=10)


def on_tick(launch, fn):
    def cb(sample):
        try:
            msg = launch.tick_summary(sample.payload.to_bytes())
        except m.DecodeError:
            return
        fn(msg)
    return launch.observer().declare_subscriber(launch.keys.tick(), cb)


def swarm(tmp_path, n, steps):
    d = swarm_scenario(n, seed=3)
    d["tolerance"] = 1e-12  # run every tick
    path = tmp_path / "swarm.json"
    path.write_text(json.dumps(d))
    return d, path


def test_router_kill9_holds_the_run_and_it_resumes_in_step(tmp_path):
    """kill -9 of the router at tick 30, a new one on the same port 2 s later: everybody
    holds still meanwhile, reconnects, and the run goes on exactly as if nothing happened
    (lockstep trajectory == in-process simulation)."""
    from viscover.worldsim.simulate import simulate

    n, steps = 8, 90
    d, path = swarm(tmp_path, n, steps)
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(ep)
    mcap = tmp_path / "r.mcap"
    launch = Launch(RunOptions(scenario=str(path), record=str(mcap), steps=steps, connect=[ep]), n)
    killed = threading.Event()
    seen = []
    try:
        with launch:
            def fn(msg):
                seen.append((time.monotonic(), msg.tick))
                if msg.tick == 30 and not killed.is_set():
                    os.kill(router.pid, signal.SIGKILL)
                    killed.set()
            sub = on_tick(launch, fn)
            assert killed.wait(timeout=180)
            router.wait(timeout=10)
            t_kill = time.monotonic()
            time.sleep(2.0)  # the fault: the router stays dead for 2 s
            router = start_router(ep)
            t_back = time.monotonic()
            code = launch.wait_world(timeout=300)
            sub.undeclare()
        summary = launch.summary()
    finally:
        stop(router)
        launch.cleanup()
    assert code == 0
    assert summary["router_outages"] == 1
    assert summary["ticks"] == steps and summary["live_agents"] == list(range(n))
    assert summary["violations"] == 0
    ref = simulate(parse_scenario(d), steps=steps)
    traj = np.array(summary["trajectory"])
    assert np.abs(traj - np.array(ref.positions)).max() <= 1e-9
    # the run held: no tick while the router was gone
    during = [t for when, t in seen if t_kill + 0.2 < when < t_back]
    assert not during, during
    resumed = min(when for when, t in seen if when > t_back)
    print(f"router down {t_back - t_kill:.1f}s; first tick {resumed - t_back:.2f}s after the "
          "new router listened")
    log = read_run(mcap)  # finished, readable, with a gap at the outage
    assert not log.truncated and len(positions_by_tick(log)) == steps + 1


def test_a_router_that_never_returns_ends_the_run_after_the_router_timeout(tmp_path):
    """kill -9 of the router with agents mid-tick (agent 0 is stopped with SIGSTOP, so
    its neighbours wait for its position) and no new router: after --router-timeout
    every daemon exits with status 3, none spins or hangs, and the MCAP is finished."""
    n, timeout = 6, 3.0
    d, path = swarm(tmp_path, n, 400)
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(ep)
    mcap = tmp_path / "gone.mcap"
    launch = Launch(RunOptions(scenario=str(path), record=str(mcap), steps=400, connect=[ep],
                               router_timeout=timeout), n)
    killed = threading.Event()
    try:
        with launch:
            def fn(msg):
                if msg.tick == 20 and not killed.is_set():
                    os.kill(launch.agents[0].pid, signal.SIGSTOP)
                    killed.set()
            on_tick(launch, fn)
            seen21 = threading.Event()
            pos_sub = launch.observer().declare_subscriber(
                f"{launch.keys.prefix}/pos/0/*",
                lambda smp: b'"tick":21,' in smp.payload.to_bytes() and seen21.set())
            assert killed.wait(timeout=180)
            # tick 21: the others sent their positions and wait for 0's
            assert seen21.wait(timeout=60)
            pos_sub.undeclare()
            os.kill(router.pid, signal.SIGKILL)
            t_kill = time.monotonic()
            code = launch.wait_world(timeout=timeout + 30)
            others = {i: p for i, p in launch.agents.items() if i != 0}
            for p in others.values():
                try:
                    p.wait(timeout=max(0.1, t_kill + timeout + 30 - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
            t_end = time.monotonic()
            codes = {i: p.poll() for i, p in others.items()}
            os.kill(launch.agents[0].pid, signal.SIGCONT)
            launch.agents[0].wait(timeout=timeout + 30)
            codes[0] = launch.agents[0].returncode
        summary = launch.summary()
    finally:
        stop(router)
        launch.cleanup()
    assert code == 3, code
    assert codes == {i: 3 for i in range(n)}, codes
    assert summary["router_gave_up"] and summary["router_outages"] == 1
    assert 20 <= summary["ticks"] < 400
    print(f"all daemons gone {t_end - t_kill:.1f}s after the router (timeout {timeout}s)")
    log = read_run(mcap)
    assert not log.truncated and len(positions_by_tick(log)) >= 20


# -- partition ------------------------------------------------------------------------

def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=10)


@pytest.fixture
def netns():
    """A network namespace joined to ours by a veth pair: (namespace, our-side ip, device)."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 for network namespaces")
    tag = uuid.uuid4().hex[:6]
    ns, host_if, ns_if = f"vc{tag}", f"vch{tag}", f"vcn{tag}"
    octet = 16 + int(tag[:2], 16) % 200
    host_ip, ns_ip = f"10.{octet}.77.1", f"10.{octet}.77.2"
    try:
        _ip("netns", "add", ns)
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"cannot create a network namespace here: {exc.stderr.strip()}")
    try:
        _ip("link", "add", host_if, "type", "veth", "peer", "name", ns_if)
        _ip("link", "set", ns_if, "netns", ns)
        _ip("addr", "add", f"{host_ip}/24", "dev", host_if)
        _ip("link", "set", host_if, "up")
        _ip("-n", ns, "addr", "add", f"{ns_ip}/24", "dev", ns_if)
        _ip("-n", ns, "link", "set", ns_if, "up")
        _ip("-n", ns, "link", "set", "lo", "up")
        yield ns, host_ip, host_if
    finally:
        _ip("link", "del", host_if, check=False)
        _ip("netns", "del", ns, check=False)


LEASE_MS = 2000  # the liveliness timeout: how long a silent link lives


def test_partitioned_agent_holds_is_dropped_and_rejoins(tmp_path, netns):
    """Agent 3 runs in its own network namespace; its veth link goes down for 6 s."""
    ns, host_ip, host_if = netns
    n, steps, victim = 8, 20_000, 3  # the test ends the run once agent 3 is back
    d, path = swarm(tmp_path, n, steps)
    port = free_port()
    lease = {"transport": {"link": {"tx": {"lease": LEASE_MS, "keep_alive": 4}}}}
    (tmp_path / "router.json5").write_text(json.dumps(lease))
    (tmp_path / "client.json5").write_text(json.dumps(lease))
    router = start_router(f"tcp/127.0.0.1:{port}", f"tcp/{host_ip}:{port}",
                          config=tmp_path / "router.json5")
    mcap = tmp_path / "p.mcap"
    opts = RunOptions(scenario=str(path), record=str(mcap), steps=steps,
                      connect=[f"tcp/127.0.0.1:{port}"], zenoh_config=str(tmp_path / "client.json5"),
                      agent_ids=[i for i in range(n) if i != victim],
                      log_level="INFO")  # joins, departures, rejoin: the story if it fails
    launch = Launch(opts, n)
    agent = None
    marks = {}
    lives = []
    try:
        with launch:
            cmd = launch.agent_command(victim)
            cmd[cmd.index("--connect") + 1] = f"tcp/{host_ip}:{port}"
            agent = subprocess.Popen(["ip", "netns", "exec", ns, *cmd], cwd=ROOT,
                                     stdin=subprocess.DEVNULL)

            def fn(msg):
                lives.append((time.monotonic(), msg.tick, msg.live))
                if msg.tick == 40 and "down" not in marks:
                    _ip("link", "set", host_if, "down")
                    marks["down"] = (time.monotonic(), msg.tick)
            sub = on_tick(launch, fn)
            deadline = time.monotonic() + 180
            while "down" not in marks and time.monotonic() < deadline:
                time.sleep(0.05)
            assert "down" in marks
            time.sleep(6.0)  # the fault: the link stays down for 6 s
            _ip("link", "set", host_if, "up")
            marks["up"] = (time.monotonic(), None)
            # a fixed tick count raced the reconnection on a fast machine (the others
            # finished 400 ticks 0.3 s before agent 3 was back): run until it has been
            # back for 30 ticks, then stop worldsim (which finishes the MCAP)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and launch.world.poll() is None:
                full = [t for w, t, live in lives if w > marks["up"][0] and live == n]
                if full and full[-1] >= full[0] + 30:
                    break
                time.sleep(0.05)
            launch.world.send_signal(signal.SIGTERM)
            code = launch.wait_world(timeout=60)
            sub.undeclare()
        summary = launch.summary()
    finally:
        if agent is not None:
            agent.send_signal(signal.SIGTERM)
            try:
                agent.wait(timeout=15)
            except subprocess.TimeoutExpired:
                agent.kill()
        stop(router)
        launch.cleanup()
    assert code == 0 and agent.returncode is not None
    t_down, tick_down = marks["down"]
    t_up = marks["up"][0]
    # dropped after the lease: the others go on without it while it is cut off
    dropped = [(w, t) for w, t, live in lives if live == n - 1 and w > t_down]
    assert dropped, "worldsim never dropped the partitioned agent"
    t_drop = dropped[0][0]
    assert LEASE_MS / 1000 * 0.5 < t_drop - t_down < LEASE_MS / 1000 + 3.0
    went_on = [t for w, t, live in lives if t_drop < w < t_up and live == n - 1]
    assert len(went_on) > 10, "the others stalled while agent 3 was cut off"
    # it held still: worldsim did not move it between its last command and its return
    log = read_run(mcap)
    pos = positions_by_tick(log)
    cmds = commands_by_tick(log)
    missing = [t for t in sorted(pos) if t > tick_down and victim not in cmds.get(t, {})]
    assert missing
    gone = [t for k, t in enumerate(missing) if t - k == missing[0]]  # the cut, not the end
    traj = np.array(summary["trajectory"])
    still = traj[gone[0]: gone[-1] + 2, victim]  # no command from gone[0] on: no motion
    assert np.abs(still - still[0]).max() == 0.0, "the partitioned agent moved"
    # it rejoined: all n live again, and it answers with certified cells equal to central
    back = [t for t in sorted(cmds) if t > gone[-1] and victim in cmds[t]]
    assert back and summary["live_agents"] == list(range(n)), summary["live_agents"]
    from viscover.geometry import compute_cell

    pb = parse_scenario(d)
    checked = 0
    complete = [t for t in back if len(cmds[t]) == n]  # the last tick may be cut short
    for t in complete[2:8] + complete[-4:-1]:
        ids = sorted(cmds[t])
        allp = np.array([pos[t][i] for i in ids])
        for k, i in enumerate(ids):
            c = cmds[t][i]
            central = compute_cell(pb.env, allp[k], np.delete(allp, k, 0))
            assert c["certified"], (t, i)
            assert np.abs(np.array(c["centroid"]) - central.centroid).max() <= 1e-9, (t, i)
            checked += 1
    assert checked > 0
    print(f"partition at tick {tick_down}: dropped after {t_drop - t_down:.1f}s "
          f"(lease {LEASE_MS} ms), {len(went_on)} ticks without it, back at tick {back[0]}")
