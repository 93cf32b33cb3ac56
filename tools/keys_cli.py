"""``viscover keys``: the key files of a run whose daemons are started by hand or by compose.

``viscover run`` makes its own keys; a run of ``agentd``/``worldsim`` processes started
elsewhere (compose, several hosts) needs them made once, here, and one file handed to
each process (``--key-file``; in compose a secret): ``world.json`` (worldsim: the master
and its signing key), ``agent<I>.json`` (agent I: its pair keys and its signing key),
``observer.json`` (a viewer that checks every message and writes none). Every file is
mode 0600; the folder is made 0700. Keep the folder out of version control, images and
recordings: whoever reads a file can speak as its owner.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["add_commands", "write_run_keys"]


def write_run_keys(out, run: str, n_agents: int, *, spawned: int = 0,
                   scheme: str = "agent") -> list[Path]:
    """Write a run's key files into ``out`` (made if missing); returns their paths."""
    from viscover.protocol.auth import RunSecrets

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    sec = RunSecrets(run, n_agents + spawned, scheme=scheme)
    paths = [sec.write("w", out / "world.json"), sec.write("o", out / "observer.json")]
    paths += [sec.write(i, out / f"agent{i}.json") for i in range(sec.ids)]
    return paths


def cmd_keys(args) -> int:
    from viscover.control.options import OptionError, check_spawns, parse_spawns
    from viscover.control.problem import load_scenario
    from viscover.protocol.keys import valid_run_id
    from viscover.tools.fileio import CliError

    pb = load_scenario(args.scenario)
    if not valid_run_id(args.run):
        raise CliError(f"--run must match [A-Za-z0-9_-]{{1,64}}, got {args.run!r}")
    try:
        spawns = parse_spawns(args.spawn or [])
        check_spawns(pb.env, spawns, agents=pb.scenario.agents)
    except OptionError as exc:
        raise CliError(str(exc)) from None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"{out}: not a folder")
    paths = write_run_keys(out, args.run, len(pb.scenario.agents), spawned=len(spawns),
                           scheme=args.scheme)
    print(f"wrote {len(paths)} key files for run {args.run} ({args.scheme} keys, "
          f"{len(pb.scenario.agents) + len(spawns)} agents) to {out}/", file=sys.stderr)
    return 0


def add_commands(sub) -> None:
    from viscover.control import cliargs as ca

    k = sub.add_parser(
        "keys", help="make the key files of a run started by hand or by compose",
        description="Write one key file per process of a run (world.json, agent<I>.json, "
                    "observer.json; mode 0600) for agentd/worldsim --key-file. viscover run "
                    "makes its own.")
    k.add_argument("scenario", type=ca.ScenarioFile())
    k.add_argument("--run", required=True, type=ca.RunId(),
                   help="the run id the daemons get with --run")
    k.add_argument("--out", required=True, metavar="DIR", type=ca.OutputDir(),
                   help="folder for the key files")
    k.add_argument("--spawn", action="append", metavar="TICK:X,Y", type=ca.SpawnSpec(),
                   help="an agent worldsim may spawn (as its --spawn; repeatable): keys for it")
    k.add_argument("--scheme", choices=["agent", "run"], default="agent",
                   help="agent: per-agent keys (default); run: one shared run key")
    k.set_defaults(func=cmd_keys)
