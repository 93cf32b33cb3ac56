"""Launching a distributed run: a zenoh router, worldsim and one process per agent.

The router is embedded (eclipse-zenoh in router mode, loopback, a free port, multicast
scouting off) unless ``connect`` names an existing one. Children are plain OS processes
(``python -m agentd.daemon`` ...) connected as zenoh clients. On any exit path, Ctrl-C
included, worldsim gets SIGTERM first (it finishes the MCAP), then the agents; whatever is
still alive after a grace period is killed. No process is left behind.

Authentication (``protocol.auth``) is on unless ``RunOptions.insecure``: the launcher
makes the run's secrets and writes each child its own key file (mode 0600, in the
launch's private temporary folder, removed at the end); a child gets the file's path
(``--key-file``), never a key on its command line.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from viscover.bus import client_config, open_router
from viscover.bus.config import open_client
from viscover.control.robot import NetFaults, RobotModel, lossy_tick_timeout, robot_cli_args
from viscover.protocol import messages as m
from viscover.protocol.keys import RunKeys

__all__ = ["RunOptions", "Launch", "LaunchError", "run_distributed"]


class LaunchError(RuntimeError):
    """The run could not be started (the embedded router did not open, say); one line."""

log = logging.getLogger("viscover.run")


@dataclass
class RunOptions:
    scenario: str
    steps: int | None = None
    record: str | None = None
    mode: str = "lockstep"
    comm: str = "neighbors"
    connect: list[str] = field(default_factory=list)
    hz: float = 20.0
    world_hz: float = 50.0
    time_scale: float = 1.0
    zenoh_config: str | None = None     # client config template (${ROLE}, ${ID})
    router_config: str | None = None    # config of the embedded router (auth, TLS, ACL)
    listen_scheme: str = "tcp"          # "tls" with a router config that has TLS keys
    run_id: str | None = None
    log_level: str = "WARNING"
    start_timeout: float = 120.0
    agent_ids: list[int] | None = None
    foxglove: bool = True
    controller: str = "vlvc"
    spawn: list[tuple[int, float, float]] = field(default_factory=list)   # (tick, x, y)
    retire: list[tuple[int, int]] = field(default_factory=list)           # (tick, agent id)
    density_schedule: str | None = None
    map_mode: str = "known"          # "sensed": agents use only worldsim's scans
    sensor: str = "exact"            # "exact" polygon sensor or "lidar"
    beams: int = 360
    sensor_range: float | None = None
    agent_args: dict[int, list[str]] = field(default_factory=dict)
    world_args: list[str] = field(default_factory=list)  # extra worldsim arguments
    router_timeout: float | None = None  # None: the daemons' default (300 s)
    foxglove_view: tuple[str, int] | None = None  # serve a live Foxglove view on (host, port)
    transport: str = "zenoh"             # "memory": the same cores in this process
    workers: int | None = None           # memory transport: cell jobs on this many cores
    insecure: bool = False               # no authentication (plain messages)
    key_scheme: str = "agent"            # "agent": per-agent keys; "run": one shared key
    join_grace: float | None = None      # worldsim --join-grace (None: its default, 30 s)
    robot: RobotModel = field(default_factory=RobotModel)   # physics and sensing (points)
    faults: NetFaults = field(default_factory=NetFaults)    # lossy, late position messages
    tick_timeout: float | None = None    # None: 30 s, or the lossy default with faults
    on_loss: str = "query"               # agents after a tick timeout: query | justified


def make_secrets(opts: RunOptions, run_id: str, n_agents: int):
    """The run's secrets (``protocol.auth.RunSecrets``) for the scenario's agents and the
    spawned ones, or None when ``opts.insecure``."""
    if opts.insecure:
        return None
    from viscover.protocol.auth import RunSecrets

    return RunSecrets(run_id, n_agents + len(opts.spawn), scheme=opts.key_scheme)


def observer_codec(secrets_):
    """A codec that checks any message of the run (the launcher's view, the tests')."""
    from viscover.protocol.codec import PLAIN

    if secrets_ is None:
        return PLAIN
    from viscover.protocol.auth import AuthCodec

    return AuthCodec(secrets_.keyring("o"))


class Launch:
    """A running distributed run (context manager): router, worldsim, agents."""

    def __init__(self, opts: RunOptions, n_agents: int):
        self.opts = opts
        self.n = n_agents
        self.run_id = opts.run_id or f"r{uuid.uuid4().hex[:10]}"
        self.keys = RunKeys(self.run_id)
        self._router_cm = None
        self.router_session = None
        self.endpoint: str | None = None
        self.world: subprocess.Popen | None = None
        self.agents: dict[int, subprocess.Popen] = {}
        self.stopped_after_run: list[int] = []  # agents wait_agents had to stop
        self._tmp = tempfile.TemporaryDirectory(prefix="viscover-")  # mode 0700
        self.summary_path = Path(self._tmp.name) / "summary.json"
        self.secrets = make_secrets(opts, self.run_id, n_agents)

    # -- keys -----------------------------------------------------------------------
    def _key_args(self, who) -> list[str]:
        """``--key-file`` with this child's own key file (written once), or ``--insecure``."""
        if self.secrets is None:
            return ["--insecure"]
        path = Path(self._tmp.name) / f"key-{who}.json"
        if not path.exists():
            self.secrets.write(who, path)
        return ["--key-file", str(path)]

    def codec(self):
        """A new codec that checks every message of this run (one per thread)."""
        return observer_codec(self.secrets)

    def decode(self, payload: bytes, model, key: str):
        """A message of the run as the launcher sees it (its tag checked); raises
        ``protocol.messages.DecodeError``."""
        return self.codec().decode(payload, model, key=key)

    def tick_summary(self, payload: bytes) -> m.TickSummary:
        """A tick summary from the bus; raises ``protocol.messages.DecodeError``."""
        return self.decode(payload, m.TickSummary, self.keys.tick())

    # -- processes ------------------------------------------------------------------
    def _zenoh_args(self, role: str = "agent", ident: int | None = None) -> list[str]:
        from viscover.bus.config import render_template

        out = []
        for ep in ([self.endpoint] if self.endpoint else []):
            out += ["--connect", ep]
        if self.opts.zenoh_config:
            text = Path(self.opts.zenoh_config).read_text()
            path = Path(self._tmp.name) / f"zenoh-{role}{'' if ident is None else ident}.json5"
            path.write_text(render_template(text, role=role, ident=ident))
            out += ["--zenoh-config", str(path)]
        return out

    def agent_command(self, i: int) -> list[str]:
        o = self.opts
        return [sys.executable, "-m", "viscover.agentd.daemon", "--id", str(i), "--scenario", o.scenario,
                "--run", self.run_id, "--mode", o.mode, "--comm", o.comm,
                *(["--hz", str(o.hz)] if o.mode == "realtime" else []),
                "--log-level", o.log_level, "--controller", o.controller, "--map", o.map_mode,
                "--spawned", str(len(o.spawn)), *self._key_args(i),
                *self._zenoh_args("agent", i), *self._router_timeout_args(),
                *robot_cli_args(o.robot, role="agent"), *self._network_args(),
                *o.agent_args.get(i, [])]

    def _network_args(self) -> list[str]:
        o = self.opts
        out = []
        if o.faults.active:
            out += ["--loss", repr(o.faults.loss), "--delay", f"{o.faults.delay * 1000!r}ms",
                    "--fault-seed", str(o.faults.seed)]
        timeout = o.tick_timeout
        if timeout is None and o.faults.active:
            from viscover.control.problem import load_scenario

            timeout = lossy_tick_timeout(o.faults, load_scenario(o.scenario).scenario.dt)
        if timeout is not None:
            out += ["--tick-timeout", repr(float(timeout))]
        if o.on_loss != "query":
            out += ["--on-loss", o.on_loss]
        return out

    def _router_timeout_args(self) -> list[str]:
        t = self.opts.router_timeout
        return [] if t is None else ["--router-timeout", repr(float(t))]

    def world_command(self) -> list[str]:
        o = self.opts
        cmd = [sys.executable, "-m", "viscover.worldsim.daemon", "--scenario", o.scenario,
               "--run", self.run_id, "--mode", o.mode, "--summary", str(self.summary_path),
               "--start-timeout", str(o.start_timeout),
               *(["--hz", str(o.world_hz), "--time-scale", str(o.time_scale)]
                 if o.mode == "realtime" else []),
               "--log-level", o.log_level,
               *self._key_args("w"), *self._zenoh_args("world"), *self._router_timeout_args(),
               *robot_cli_args(o.robot, role="world")]
        if o.steps is not None:
            cmd += ["--steps", str(o.steps)]
        if o.join_grace is not None:
            cmd += ["--join-grace", repr(float(o.join_grace))]
        if o.record:
            cmd += ["--record", str(o.record)]
        if not o.foxglove:
            cmd.append("--no-foxglove")
        if o.controller != "vlvc":
            cmd.append("--no-safety")  # baselines' collisions are measured, not prevented
        for tick, x, y in o.spawn:
            cmd += ["--spawn", f"{tick}:{x!r},{y!r}"]
        if o.density_schedule:
            cmd += ["--density-schedule", o.density_schedule]
        if o.map_mode == "sensed":
            cmd += ["--sensor", o.sensor, "--beams", str(o.beams)]
            if o.sensor_range is not None:
                cmd += ["--sensor-range", str(o.sensor_range)]
        return cmd + list(o.world_args)

    def _spawn(self, cmd) -> subprocess.Popen:
        # its own session: a Ctrl-C on the terminal reaches the launcher only, which stops
        # the children in order (worldsim first, so the MCAP is finished); a child that got
        # it while still importing would print a KeyboardInterrupt traceback
        return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, start_new_session=True)

    def start_agent(self, i: int) -> subprocess.Popen:
        cmd = self.agent_command(i)
        with _held_sigint(reraise=True):  # not between the fork and knowing the child
            proc = self.agents[i] = self._spawn(cmd)
        return proc

    def __enter__(self):
        try:
            return self._start()
        except BaseException:  # Ctrl-C or a failure half way: stop what was started
            self.__exit__(None, None, None)
            raise

    def _start(self):
        if self.opts.connect:
            self.endpoint = self.opts.connect[0]
            self.router_session = None
        else:
            self._router_cm = open_router(config_file=self.opts.router_config,
                                          scheme=self.opts.listen_scheme)
            try:
                with _held_sigint(reraise=True):
                    self.endpoint, self.router_session = self._router_cm.__enter__()
            except zenoh.ZError as exc:  # a config zenoh parsed but cannot run with
                self._router_cm = None
                raise LaunchError(f"the embedded zenoh router did not start: "
                                  f"{' '.join(str(exc).split())[:300]}") from None
        cmd = self.world_command()
        with _held_sigint(reraise=True):
            self.world = self._spawn(cmd)
        for i in (self.opts.agent_ids if self.opts.agent_ids is not None else range(self.n)):
            self.start_agent(i)
        return self

    def observer(self) -> zenoh.Session:
        """A session to watch the run: the embedded router's, or a new client."""
        if self.router_session is not None:
            return self.router_session
        if not hasattr(self, "_observer"):
            args = self._zenoh_args("observer")
            cfg = args[args.index("--zenoh-config") + 1] if "--zenoh-config" in args else None
            self._observer = open_client(client_config([self.endpoint], config_file=cfg),
                                         [self.endpoint])
        return self._observer

    def stop(self, grace: float = 10.0) -> None:
        """SIGTERM worldsim (finishes the MCAP), then the agents; kill what lingers."""
        procs = ([self.world] if self.world else []) + list(self.agents.values())
        if self.world and self.world.poll() is None:
            self.world.send_signal(signal.SIGTERM)
            try:
                self.world.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                self.world.kill()
        for p in self.agents.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for p in procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)

    def __exit__(self, *exc):
        with _held_sigint(reraise=False):  # a Ctrl-C now must not leave children running
            try:
                self.stop()
            finally:
                if hasattr(self, "_observer"):
                    self._observer.close()
                if self._router_cm is not None:
                    cm, self._router_cm = self._router_cm, None
                    cm.__exit__(None, None, None)
        return False

    def wait_world(self, timeout: float | None = None) -> int:
        return self.world.wait(timeout=timeout)

    def wait_agents(self, timeout: float = 15.0, *, stop_after: float | None = None) -> None:
        """Wait for the agents to exit, at most ``timeout`` seconds in all.

        With ``stop_after`` (worldsim has exited, so the run is over), agents still up
        after that many seconds are sent SIGTERM, which stops one cleanly (status 0),
        and listed in ``stopped_after_run``: one spawned near the end of a run starts
        after worldsim's "done" and its last token, never hears of worldsim, and so
        never starts its world timeout; it used to wait for the launcher's own
        ``timeout`` (10 s) and the SIGTERM of :meth:`stop`."""
        deadline = time.monotonic() + timeout
        if stop_after is not None:
            soon = time.monotonic() + min(stop_after, timeout)
            for p in self.agents.values():
                try:
                    p.wait(timeout=max(0.0, soon - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
            for i, p in self.agents.items():
                if p.poll() is None:
                    log.info("agent %d still up after the run: stopping it", i)
                    p.send_signal(signal.SIGTERM)
                    self.stopped_after_run.append(i)
        for p in self.agents.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass

    def summary(self) -> dict | None:
        try:
            return json.loads(self.summary_path.read_text())
        except (OSError, ValueError):
            return None

    def cleanup(self):
        self._tmp.cleanup()


@contextlib.contextmanager
def _held_sigint(*, reraise: bool):
    """Ctrl-C is held for the block (main thread only; elsewhere a no-op) and acted on
    after it: raised then when ``reraise``, else dropped (the block was the stop it asks
    for). A Python-level handler, not a signal mask: zenoh's threads would take a
    process-wide SIGINT that the main thread blocks, and a mask would be inherited by the
    children forked inside the block. Also around zenoh calls made on the main thread: a
    check of pending signals inside zenoh-python may consume a KeyboardInterrupt (seen
    once under load: a Ctrl-C just after the agents started, and the run went on to the
    end with status 0); a handler that only records it cannot be lost that way."""
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        yield  # (a run started in the background ignores Ctrl-C throughout, as it began)
        return
    got = []
    old = signal.signal(signal.SIGINT, lambda *_: got.append(True))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
    if got and reraise:
        raise KeyboardInterrupt


def run_distributed(opts: RunOptions, *, progress: bool = False, n_agents: int | None = None,
                    on_tick=None, timeout: float | None = None) -> dict:
    """Run a scenario over zenoh to completion; returns worldsim's summary (plus exit codes).

    Raises KeyboardInterrupt after a clean shutdown if interrupted.
    """
    from viscover.control.problem import load_scenario

    pb = load_scenario(opts.scenario)
    n = n_agents or len(pb.scenario.agents)
    steps = opts.steps if opts.steps is not None else pb.scenario.max_steps
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, desc=f"{pb.scenario.name} [{opts.mode}, {opts.comm}, "
                                     f"{opts.transport}]",
                   unit="tick", file=sys.stderr, leave=False)
    lock = threading.Lock()
    bridge = None
    if opts.foxglove_view is not None:
        from viscover.worldsim.foxglove import FoxgloveBridge

        bridge = FoxgloveBridge(pb, *opts.foxglove_view)  # RuntimeError: cannot bind
        print(f"Foxglove: open {bridge.url} (Open connection -> Foxglove WebSocket)",
              file=sys.stderr, flush=True)
    if opts.transport == "memory":
        from viscover.tools.inmemory import run_in_memory

        def _show(msg):
            if bar is not None:
                bar.n = msg.tick
                bar.set_postfix_str(f"max|c-p|={msg.max_error:.2e} live={msg.live}", refresh=False)
                bar.refresh()
            if on_tick is not None:
                on_tick(msg)
        try:
            return run_in_memory(opts, workers=opts.workers, progress=_show,
                                 tap=bridge.on_record if bridge is not None else None)
        finally:
            if bar is not None:
                bar.close()
            if bridge is not None:
                bridge.close()

    launch = Launch(opts, n)
    tick_codec = launch.codec()  # the tick callbacks run on one zenoh thread

    def _tick(sample: zenoh.Sample):
        try:
            msg = tick_codec.decode(sample.payload.to_bytes(), m.TickSummary, key=launch.keys.tick())
        except m.DecodeError:
            return None
        with lock:
            if bar is not None:
                bar.n = msg.tick
                bar.set_postfix_str(f"max|c-p|={msg.max_error:.2e} live={msg.live}", refresh=False)
                bar.refresh()
        if on_tick is not None:
            on_tick(msg)
        return msg

    import queue as _queue

    actions: _queue.Queue = _queue.Queue()
    pending = sorted([(t, "spawn", n + k) for k, (t, _, _) in enumerate(opts.spawn)] +
                     [(t, "retire", i) for t, i in opts.retire])

    def _act(msg):
        while pending and pending[0][0] <= msg.tick:
            actions.put(pending.pop(0))

    def _tick_and_act(sample):
        msg = _tick(sample)
        if msg is not None:
            _act(msg)

    try:
        with launch:
            with _held_sigint(reraise=True):  # see _held_sigint: not inside zenoh's call
                sub = launch.observer().declare_subscriber(launch.keys.tick(), _tick_and_act)
            view = None
            if bridge is not None:
                view_codec = launch.codec()

                def _view(smp):
                    key = str(smp.key_expr)
                    try:  # only the run's messages, as checked bodies
                        body, _ = view_codec.open(smp.payload.to_bytes(), key=key)
                    except m.DecodeError:
                        return
                    bridge.on_record(key, body, time.time_ns())
                view = launch.observer().declare_subscriber(
                    launch.keys.everything(), zenoh.handlers.Callback(_view, indirect=False))
            code = None
            deadline = None if timeout is None else time.monotonic() + timeout
            try:
                while True:
                    try:  # spawning and retiring happen here, never in a zenoh callback
                        _, what, ident = actions.get(timeout=0.05)
                        if what == "spawn":
                            launch.start_agent(ident)
                        elif ident in launch.agents and launch.agents[ident].poll() is None:
                            launch.agents[ident].send_signal(signal.SIGTERM)
                    except _queue.Empty:
                        pass
                    code = launch.world.poll()
                    if code is not None or (deadline and time.monotonic() > deadline):
                        break
            finally:
                sub.undeclare()
                if view is not None:
                    view.undeclare()
            launch.wait_agents(timeout=10.0, stop_after=2.0 if code is not None else None)
        summary = launch.summary() or {}
        summary["worldsim_exit"] = code
        summary["agent_exits"] = {str(i): p.returncode for i, p in launch.agents.items()}
        summary["agents_stopped_after_run"] = [str(i) for i in launch.stopped_after_run]
        summary["run_id"] = launch.run_id
        summary["transport"] = "zenoh"
        return summary
    finally:
        if bar is not None:
            bar.close()
        if bridge is not None:
            bridge.close()
        launch.cleanup()
