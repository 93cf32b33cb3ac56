#!/usr/bin/env python3
"""`make test-containers`: build the image, run docker-compose.yml, check the MCAP it leaves.

Docker where an engine answers (`docker info`), else podman with podman-compose. The run is
the repo's docker-compose.yml (scene_b: router, worldsim, one container per agent on the
compose network) with three settings from the environment: the MCAP lands in a temporary
folder (VISCOVER_OUT), the router's host port is a free one (VISCOVER_ROUTER_PORT), and
the key files (`viscover keys`, one compose secret per service) are made in a temporary
folder (VISCOVER_KEYS).

Where no image registry is reachable (the official python and eclipse/zenoh images cannot
be pulled), the image is built FROM a local stand-in base (Debian bookworm minbase by
debootstrap, python3 + python3-venv, `pip` from /opt/venv, this host's CA bundle) that is
kept in the engine's image store between runs, and compose.own-router.yml makes the
project's image the router. Where the machine cannot run containers at all (no engine, or
no base image can be had), this says so in one line and exits 0.

Every wait is bounded; the compose project is torn down on every exit path (also Ctrl-C
and SIGTERM). Exit status: 0 passed or skipped, 1 failed.

Environment: VISCOVER_CONTAINER_ENGINE=docker|podman forces an engine; VISCOVER_BASE names a
base image to use as it is.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OFFICIAL_BASE = "python:3.11-slim"
STANDIN_BASE = "localhost/viscover-base:bookworm-1"  # bump the suffix when the recipe changes
OWN_ROUTER_FILE = "compose.own-router.yml"
PULL_TIMEOUT = 120
BUILD_TIMEOUT = 900
RUN_TIMEOUT = 240
T0 = time.monotonic()


class Skip(Exception):
    """This machine cannot run containers: say why, exit 0."""


class Failed(Exception):
    """The containers ran and something is wrong: exit 1."""


def say(msg: str) -> None:
    print(f"[containers {time.monotonic() - T0:6.1f}s] {msg}", flush=True)


def run(cmd, *, timeout: float, check: bool = True, capture: bool = True, env=None,
        input_bytes: bytes | None = None, cwd=ROOT) -> subprocess.CompletedProcess:
    """Run a command in its own process group; kill the group when the timeout passes."""
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, start_new_session=True,
                            stdin=subprocess.PIPE if input_bytes is not None else subprocess.DEVNULL,
                            stdout=subprocess.PIPE if capture else None,
                            stderr=subprocess.STDOUT if capture else None)
    try:
        out, _ = proc.communicate(input=input_bytes, timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise Failed(f"timed out after {timeout:.0f} s: {' '.join(map(str, cmd))}") from None
    except BaseException:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise
    res = subprocess.CompletedProcess(cmd, proc.returncode, out.decode(errors="replace") if out else "")
    if check and res.returncode != 0:
        tail = "\n".join(res.stdout.splitlines()[-30:]) if res.stdout else ""
        raise Failed(f"exit {res.returncode}: {' '.join(map(str, cmd))}\n{tail}")
    return res


def ok(cmd, timeout: float = 30, env=None) -> bool:
    try:
        return run(cmd, timeout=timeout, check=False, env=env).returncode == 0
    except (Failed, OSError):
        return False


class Engine:
    def __init__(self, name: str, compose: list[str], env: dict[str, str]):
        self.name, self.compose, self.env = name, compose, env

    def __call__(self, *args, **kw):
        return run([self.name, *args], env=self.env, **kw)

    def has_image(self, ref: str) -> bool:
        return ok([self.name, "image", "inspect", ref], env=self.env)

    def pull(self, ref: str) -> bool:
        try:
            return run([self.name, "pull", ref], timeout=PULL_TIMEOUT, check=False,
                       env=self.env).returncode == 0
        except Failed:
            return False


def podman_env(workdir: Path) -> dict[str, str]:
    """podman's settings for this kind of machine, in a file of our own (CONTAINERS_CONF):
    runc (crun refuses cgroups in hybrid mode) and no default ulimits (setrlimit is not
    permitted in a sandbox)."""
    conf = workdir / "containers.conf"
    lines = ["[containers]", "default_ulimits = []", "[engine]"]
    if shutil.which("runc"):
        lines.append('runtime = "runc"')
    conf.write_text("\n".join(lines) + "\n")
    return {**os.environ, "CONTAINERS_CONF": str(conf)}


def find_engine(workdir: Path) -> Engine:
    forced = os.environ.get("VISCOVER_CONTAINER_ENGINE")
    if forced not in (None, "", "docker", "podman"):
        raise Failed(f"VISCOVER_CONTAINER_ENGINE must be docker or podman, got {forced!r}")
    if forced in (None, "", "docker") and shutil.which("docker") and ok(["docker", "info"], 30):
        if ok(["docker", "compose", "version"]):
            return Engine("docker", ["docker", "compose"], dict(os.environ))
        if shutil.which("docker-compose"):
            return Engine("docker", ["docker-compose"], dict(os.environ))
        raise Skip("docker engine found, but neither `docker compose` nor docker-compose")
    if forced in (None, "", "podman") and shutil.which("podman"):
        env = podman_env(workdir)
        if not ok(["podman", "info"], 60, env=env):
            raise Skip("podman is installed but `podman info` fails")
        compose = shutil.which("podman-compose") or str(Path(sys.executable).parent / "podman-compose")
        if not Path(compose).exists():
            say("podman-compose not found: installing it from PyPI into this Python")
            run([sys.executable, "-m", "pip", "install", "-q", "podman-compose>=1.2"], timeout=300)
        return Engine("podman", [compose], env)
    raise Skip("no container engine (neither a docker daemon nor podman)")


def standin_base(engine: Engine) -> str:
    """Debian bookworm minbase + python3-venv as a local image, built once and cached."""
    if engine.has_image(STANDIN_BASE):
        say(f"base image: {STANDIN_BASE} (cached)")
        return STANDIN_BASE
    if not shutil.which("debootstrap") or os.geteuid() != 0:
        raise Skip(f"no image registry reachable and no way to build a stand-in for "
                   f"{OFFICIAL_BASE} (needs root and debootstrap)")
    say(f"base image: building {STANDIN_BASE} with debootstrap (once; cached afterwards)")
    tmp = Path(tempfile.mkdtemp(prefix="viscover-base-"))
    try:
        rootfs = tmp / "rootfs"
        run(["debootstrap", "--variant=minbase", "--include=python3,python3-venv,ca-certificates",
             "bookworm", str(rootfs), "http://deb.debian.org/debian"], timeout=600)
        run(["chroot", str(rootfs), "python3", "-m", "venv", "/opt/venv"], timeout=120)
        # the host's CA bundle: pip inside the build reaches PyPI the way the host does
        host_ca = Path("/etc/ssl/certs/ca-certificates.crt")
        if host_ca.exists():
            shutil.copyfile(host_ca, rootfs / "etc/ssl/certs/ca-certificates.crt")
        for junk in ("var/cache/apt/archives", "var/lib/apt/lists"):
            for p in (rootfs / junk).glob("*"):
                if p.is_file():
                    p.unlink()
        tar = run(["tar", "-C", str(rootfs), "-c", "-f", str(tmp / "rootfs.tar"), "."],
                  timeout=300)
        del tar
        run([engine.name, "import",
             "--change", "ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
             "--change", 'CMD ["/bin/bash"]', str(tmp / "rootfs.tar"), STANDIN_BASE],
            timeout=300, env=engine.env)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return STANDIN_BASE


def choose_images(engine: Engine) -> tuple[str | None, list[str]]:
    """(BASE build argument or None for the Dockerfile's default, compose files)."""
    files = ["docker-compose.yml"]
    base = os.environ.get("VISCOVER_BASE") or None
    if base:
        say(f"base image: {base} (VISCOVER_BASE)")
    elif engine.has_image(OFFICIAL_BASE) or engine.pull(OFFICIAL_BASE):
        say(f"base image: {OFFICIAL_BASE}")
    else:
        say(f"base image: {OFFICIAL_BASE} cannot be pulled (no registry reachable)")
        base = standin_base(engine)
    router = _router_image()
    if engine.has_image(router) or engine.pull(router):
        say(f"router: {router}")
    else:
        say(f"router: {router} cannot be pulled; the project's image runs it ({OWN_ROUTER_FILE})")
        files.append(OWN_ROUTER_FILE)
    return base, files


def _router_image() -> str:
    import yaml  # the test extra has pyyaml

    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]["router"]["image"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def containers(engine: Engine, project: str) -> dict[str, dict]:
    """service -> {"id", "status", "exit"} for the project's containers (compose labels)."""
    res = engine("ps", "-a", "--filter", f"label=com.docker.compose.project={project}",
                 "--format", "{{.ID}}", timeout=30)
    ids = res.stdout.split()
    out = {}
    if not ids:
        return out
    res = engine("inspect", "--format",
                 '{{index .Config.Labels "com.docker.compose.service"}} {{.State.Status}} '
                 '{{.State.ExitCode}} {{.Id}}', *ids, timeout=30)
    for line in res.stdout.splitlines():
        parts = line.split()
        if len(parts) == 4:
            out[parts[0]] = {"status": parts[1], "exit": int(parts[2]), "id": parts[3]}
    return out


def show_logs(engine: Engine, project: str) -> None:
    try:
        for name, c in sorted(containers(engine, project).items()):
            res = engine("logs", c["id"], timeout=30, check=False)
            lines = res.stdout.splitlines()[-15:]
            say(f"--- {name}: {c['status']} (exit {c['exit']}), last {len(lines)} log lines")
            for line in lines:
                print(f"    {line}", flush=True)
    except Failed as exc:
        say(f"could not read the logs: {exc}")


def check_run(out: Path, n_agents: int) -> dict:
    mcap = out / "RUN.mcap"
    if not mcap.exists():
        raise Failed(f"no {mcap} after the run")
    viscover = Path(sys.executable).parent / "viscover"
    cmd = [str(viscover)] if viscover.exists() else [sys.executable, "-m", "viscover.cli"]
    res = run([*cmd, "replay", str(mcap), "--json"], timeout=120)
    rep = json.loads(res.stdout)
    problems = []
    if not rep.get("converged"):
        problems.append(f"not converged (final max |c - p| = {rep.get('final_max_error')})")
    if rep.get("violations") != 0:
        problems.append(f"{rep.get('violations')} violations")
    if rep.get("truncated"):
        problems.append("the MCAP is truncated (worldsim did not finish it)")
    want = {str(i) for i in range(n_agents)}
    got = set(rep.get("final_positions", {}))
    if got != want:
        problems.append(f"agents in the last tick {sorted(got)}, expected {sorted(want)}")
    silent = [i for i, v in rep.get("position_messages", {}).items() if v["sent"] == 0]
    if silent:
        problems.append(f"agents {silent} sent no position message")
    if problems:
        raise Failed("the run's MCAP: " + "; ".join(problems))
    return rep


def main() -> int:
    def _term(signum, frame):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, _term)
    workdir = Path(tempfile.mkdtemp(prefix="viscover-containers-"))
    engine = None
    project = f"viscoverci{os.getpid()}"
    files: list[str] = []
    try:
        engine = find_engine(workdir)
        say(f"engine: {engine.name}, compose: {' '.join(engine.compose)}")
        base, files = choose_images(engine)
        fargs = [a for f in files for a in ("-f", f)]
        out = workdir / "out"
        out.mkdir()
        # the run's key files, one compose secret per service (never in the image)
        keys = workdir / "keys"
        run([sys.executable, "-m", "viscover", "keys", "scenarios/scene_b.json", "--run", "compose",
             "--out", str(keys)], timeout=120)
        env = {**engine.env, "VISCOVER_OUT": str(out), "VISCOVER_ROUTER_PORT": str(free_port()),
               "VISCOVER_KEYS": str(keys)}
        build_args = ["--build-arg", f"BASE={base}"] if base else []
        # one service is enough: every service but the router shares the image by name, and
        # podman-compose would build each one at once (five pip installs on two cores)
        say("building the image from the Dockerfile")
        t = time.monotonic()
        run([*engine.compose, "-p", project, *fargs, "build", *build_args, "worldsim"],
            timeout=BUILD_TIMEOUT, env=env)
        say(f"built in {time.monotonic() - t:.1f} s")
        import yaml

        services = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
        agents = sorted(s for s in services if s.startswith("agent"))
        say(f"starting router, worldsim and {len(agents)} agents (project {project})")
        t = time.monotonic()
        run([*engine.compose, "-p", project, *fargs, "up", "-d", "--no-build"], timeout=180, env=env)
        deadline = time.monotonic() + RUN_TIMEOUT
        last = None
        while True:
            cs = containers(engine, project)
            done = [s for s in ["worldsim", *agents] if cs.get(s, {}).get("status") == "exited"]
            state = f"{len(done)} of {1 + len(agents)} exited"
            if state != last:
                say(f"  {state}")
                last = state
            if len(done) == 1 + len(agents):
                break
            missing = [s for s in ["router", "worldsim", *agents] if s not in cs]
            if missing:
                raise Failed(f"containers missing: {missing}")
            if time.monotonic() > deadline:
                raise Failed(f"the run did not finish within {RUN_TIMEOUT} s ({state})")
            time.sleep(0.5)
        say(f"run finished in {time.monotonic() - t:.1f} s")
        bad = {s: c["exit"] for s, c in cs.items() if s != "router" and c["exit"] != 0}
        if bad:
            raise Failed(f"containers exited with errors: {bad}")
        rep = check_run(out, len(agents))
        say(f"MCAP: {rep['ticks']} ticks, converged, {rep['violations']} violations, "
            f"agents {sorted(rep['final_positions'], key=int)} all present")
        say("passed")
        return 0
    except Skip as exc:
        print(f"test-containers: skipped: {exc}", flush=True)
        return 0
    except Failed as exc:
        say(f"FAILED: {exc}")
        if engine is not None:
            show_logs(engine, project)
        return 1
    except KeyboardInterrupt:
        say("interrupted")
        return 130
    finally:
        if engine is not None and files:
            say("tearing down")
            fargs = [a for f in files for a in ("-f", f)]
            try:
                run([*engine.compose, "-p", project, *fargs, "down", "-t", "5"], timeout=120,
                    check=False, env={**engine.env, "VISCOVER_OUT": str(workdir / "out")})
            except (Failed, KeyboardInterrupt) as exc:
                say(f"compose down: {exc}")
            try:  # whatever compose left behind
                left = containers(engine, project)
                if left:
                    engine("rm", "-f", *[c["id"] for c in left.values()], timeout=60, check=False)
            except Failed:
                pass
        shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
