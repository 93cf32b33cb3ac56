"""Every command and every option, with bad values: exit 2, one line, nothing started.

The cases are derived from the parsers themselves: each option's argparse ``type`` (the
value types of ``control.cliargs``) says what it accepts, so the bad values follow from it
(below a bound, not a number, a folder where a file goes, a file where a folder goes, a
missing folder, a wrong extension, a file that is not UTF-8 or not JSON5, ...). A new
option gets its bad values without a new test; an option with no checking type fails
``test_every_valued_option_has_a_checking_type``.

Each case runs in this process (``main(argv)``) with everything that would start a run
replaced by a trap (a zenoh session, the launcher, the simulator): a case that starts
something fails. It asserts exit status 2, exactly one line on stderr naming the option,
nothing on stdout, no traceback and no file left behind. A sample also runs as real
subprocesses under a timeout (no hang). Hypothesis draws numbers for every numeric option:
accepted exactly when inside its bounds.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import ROOT

from viscover.control import cliargs as ca

SCEN = str(ROOT / "scenarios" / "scene_b.json")

#: every command is swept (paper and sweep took the typed options once their branch landed)
SKIP_COMMANDS: set[str] = set()


# -- the commands and a valid command line for each ----------------------------------------

def _bases(files) -> dict[str, tuple[list[str], dict[str, str]]]:
    """command -> (argv prefix, {positional dest: a valid value}), valid as they stand."""
    mcap = str(files["mcap"])
    return {
        "validate": (["validate"], {"scenario": SCEN}),
        "cells": (["cells"], {"scenario": SCEN}),
        "simulate": (["simulate"], {"scenario": SCEN}),
        "bench": (["bench"], {"what": "cells", "scenario": SCEN}),
        "router": (["router"], {}),
        "compose": (["compose"], {"scenario": SCEN}),
        "run": (["run"], {"scenario": SCEN}),
        "demo": (["demo"], {}),
        "keys": (["keys", "--run", "r1", "--out", str(files["keydir"])], {"scenario": SCEN}),
        "replay": (["replay"], {"mcap": mcap}),
        "commload": (["commload"], {"mcap": mcap}),
        "grad": (["grad"], {"scenario": SCEN}),
        "export": (["export"], {"mcap": mcap}),
        "sweep": (["sweep"], {"scenario": SCEN}),
        "paper": (["paper", "--quick"], {}),
    }


def _argv(prefix, positionals, *, replace=None, extra=()):
    pos = dict(positionals)
    if replace:
        pos.update(replace)
    return [*prefix[:1], *pos.values(), *prefix[1:], *extra]


DAEMON_BASES = {
    "agentd": ["--id", "0", "--scenario", SCEN, "--insecure"],
    "worldsim": ["--scenario", SCEN, "--insecure"],
}


def _daemon(name):
    if name == "agentd":
        from viscover.agentd import daemon
    else:
        from viscover.worldsim import daemon
    return daemon


def _subparsers(parser):
    for act in parser._actions:
        if isinstance(act, argparse._SubParsersAction):
            return act.choices
    return {}


# -- bad values from an option's type ----------------------------------------------------

def _bad_values(action, files) -> list[tuple[str, str]]:
    """(what, value) pairs that ``action`` must refuse."""
    t = action.type
    f = files
    if action.choices is not None and not isinstance(action, argparse._SubParsersAction):
        return [("not a choice", "no-such-choice")]
    if isinstance(t, ca.Number):
        out = [("not a number", "abc"), ("NaN", "nan"), ("infinite", "inf")]
        if t.minimum is not None:
            low = t.minimum if t.strict else t.minimum - 1
            out.append(("below the bound", str(int(low)) if t.integer else repr(float(low))))
            out.append(("negative", "-1"))
        if t.maximum is not None:
            out.append(("above the bound", str(int(t.maximum) + 1)))
        if t.integer:
            out.append(("not an integer", "1.5"))
        return out
    if isinstance(t, ca.IntList):
        return [("not integers", "abc"), ("a zero count", "0"), ("an empty item", "4,,8"),
                ("negative", "-4")]
    if isinstance(t, ca.ChoiceList):
        return [("unknown name", "no_such_scene"), ("a name twice", f"{t.choices[0]},{t.choices[0]}")]
    if isinstance(t, ca.OutputFile):
        suffix = t.suffixes[0] if t.suffixes else ".json"
        out = [("a folder", str(f["dir"])), ("in a missing folder", str(f["missing"] / f"x{suffix}")),
               ("under a regular file", str(f["file"] / f"x{suffix}")),
               ("a device", os.devnull)]
        if t.suffixes:
            out.append(("an unknown extension", str(f["root"] / "out.xyz")))
        if os.geteuid() != 0:  # root writes anywhere: the probe file decides, not the mode
            out.append(("in a read-only folder", str(f["readonly"] / f"x{suffix}")))
        return out
    if isinstance(t, ca.OutputDir):
        out = [("a regular file", str(f["file"])), ("under a regular file", str(f["file"] / "d"))]
        if not t.parents:
            out.append(("in a missing folder", str(f["missing"] / "d")))
        if t.empty:
            out.append(("a folder that is not empty", str(f["dir"])))
        return out
    if isinstance(t, ca.Json5File):
        return [("not JSON5", str(f["bad_json5"])), ("missing", str(f["missing"] / "z.json5")),
                ("a folder", str(f["dir"])), ("nested 1,000 deep", str(f["deep"]))]
    if isinstance(t, ca.InputFile):
        out = [("missing", str(f["missing"] / "in.json")), ("a folder", str(f["dir"]))]
        if t.text:
            out.append(("not UTF-8", str(f["not_utf8"])))
        return out
    if isinstance(t, ca.ScenarioFile):
        return [("missing", str(f["missing"] / "s.json")), ("a folder", str(f["dir"])),
                ("not UTF-8", str(f["not_utf8"])), ("nested 1,000 deep", str(f["deep"])),
                ("not JSON", str(f["bad_json5"]))]
    if isinstance(t, ca.Endpoint):
        return [("not an endpoint", "foo"), ("no port", "tcp/127.0.0.1"),
                ("port out of range", "tcp/127.0.0.1:99999"),
                ("unknown protocol", "bogus/127.0.0.1:7447"), ("a blank", "tcp/a b:7447")]
    if isinstance(t, ca.RunId):
        return [("a slash", "a/b"), ("a wildcard", "run*"), ("empty", ""), ("too long", "r" * 65),
                ("a dollar", "r$1")]
    if isinstance(t, ca.HostPort):
        return [("not a port", "abc"), ("port out of range", "70000")]
    if isinstance(t, ca.SpawnSpec):
        return [("not TICK:X,Y", "abc"), ("no position", "3"), ("one coordinate", "3:1")]
    if isinstance(t, ca.RetireSpec):
        return [("not TICK:ID", "abc"), ("no id", "3"), ("a name for an id", "3:x")]
    if t is None or t is str:
        return []
    if getattr(t, "__name__", "") == "_delay":
        return [("no unit", "150"), ("not a time", "soon"), ("negative", "-5ms")]
    # another checking callable (the robot options' floats): what no number option takes
    return [("not a number", "abc"), ("NaN", "nan")]


def _valued(action) -> bool:
    return (action.nargs != 0 and action.option_strings != [] or not action.option_strings) \
        and not isinstance(action, (argparse._HelpAction, argparse._VersionAction,
                                    argparse._SubParsersAction)) and action.dest != "help"


# -- the files the cases point at ---------------------------------------------------------

@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    f = {"root": root, "dir": root / "adir", "file": root / "afile.txt",
         "missing": root / "no" / "such", "not_utf8": root / "latin1.json",
         "deep": root / "deep.json", "bad_json5": root / "bad.json5",
         "readonly": root / "ro", "keydir": root / "keys", "mcap": root / "run.mcap"}
    f["dir"].mkdir()
    (f["dir"] / "inside.txt").write_text("x\n")
    f["file"].write_text("a regular file\n")
    f["not_utf8"].write_bytes(b'{"name": "caf\xe9"}\n')
    f["deep"].write_text("[" * 1000 + "]" * 1000)
    f["bad_json5"].write_text("{bad: [\n")
    f["readonly"].mkdir()
    os.chmod(f["readonly"], 0o555)
    from viscover.cli import main

    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert main(["run", "scene_b", "--transport", "memory", "--steps", "3", "--record",
                     str(f["mcap"]), "--quiet"]) == 0
    yield f
    os.chmod(f["readonly"], 0o755)


def _tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


@pytest.fixture
def traps(monkeypatch):
    """Whatever would start a run raises: a case that reaches it fails (exit 1, not 2)."""
    import zenoh

    def trap(*a, **k):
        raise AssertionError("a bad argument got as far as starting something")

    monkeypatch.setattr(zenoh, "open", trap)
    from viscover.tools import launcher
    from viscover.worldsim import simulate

    monkeypatch.setattr(launcher, "run_distributed", trap)
    monkeypatch.setattr(simulate, "simulate", trap)
    from viscover.benchmarks import bench_cells

    monkeypatch.setattr(bench_cells, "bench_scenario", trap)


def _check(rc, out, err, *, names=None, what=""):
    lines = err.splitlines()
    assert rc == 2, f"{what}: exit {rc}, stderr {err!r}"
    assert len(lines) == 1, f"{what}: {len(lines)} lines on stderr: {err!r}"
    assert "Traceback" not in err and out == "", f"{what}: {out!r} {err!r}"
    if names:
        assert names in lines[0], f"{what}: the line does not name {names}: {lines[0]!r}"


def _run_main(fn, argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = fn(argv)
        except SystemExit as exc:  # an exit that skipped the error path is a failure too
            rc = ("SystemExit", exc.code)
    return rc, out.getvalue(), err.getvalue()


def _all_cases(files):
    """(label, entry point, argv, the text the error line must contain)."""
    from viscover.cli import build_parser, main

    parser = build_parser()
    cases = []
    bases = _bases(files)
    subs = _subparsers(parser)
    assert set(subs) - SKIP_COMMANDS == set(bases), "a command without a base command line"
    for name, (prefix, positionals) in bases.items():
        for act in subs[name]._actions:
            if not _valued(act):
                continue
            for what, value in _bad_values(act, files):
                if act.option_strings:
                    opt = act.option_strings[-1]
                    argv = _argv(prefix, positionals, extra=[opt, value])
                    names = opt
                else:
                    if act.dest not in positionals:
                        continue
                    argv = _argv(prefix, positionals, replace={act.dest: value})
                    names = None  # argparse names it by metavar; content errors by the file
                cases.append((f"viscover {name} {act.dest}: {what}", main, argv, names))
    # the options before the command
    for act in parser._actions:
        if _valued(act) and act.option_strings:
            for what, value in _bad_values(act, files):
                cases.append((f"viscover {act.dest}: {what}", main,
                              [act.option_strings[-1], value, "validate", SCEN],
                              act.option_strings[-1]))
    for dname, base in DAEMON_BASES.items():
        mod = _daemon(dname)
        for act in mod.build_parser()._actions:
            if not _valued(act):
                continue
            for what, value in _bad_values(act, files):
                opt = act.option_strings[-1]
                cases.append((f"{dname} {act.dest}: {what}", mod.main, [*base, opt, value], opt))
    return cases


def test_every_valued_option_has_a_checking_type(files):
    """An option that takes a value is checked when it is parsed: a type from cliargs (or
    another checking callable), or a fixed set of choices. Free text is named here."""
    from viscover.cli import build_parser

    free_text: set = set()  # (command, dest) of an option that takes any text
    parsers = [(n, p) for n, p in _subparsers(build_parser()).items() if n not in SKIP_COMMANDS]
    parsers += [(d, _daemon(d).build_parser()) for d in DAEMON_BASES]
    missing = []
    for name, p in parsers:
        for act in p._actions:
            if _valued(act) and act.choices is None and act.type in (None, str, int, float) \
                    and (name, act.dest) not in free_text:
                missing.append(f"{name} {act.dest}")
    assert missing == []


@pytest.mark.timeout(120)
def test_sweep_every_option_with_bad_values(files, traps):
    cases = _all_cases(files)
    assert len(cases) > 300  # the derivation found the options (it is not vacuous)
    before = _tree(files["root"])
    failures = []
    for label, fn, argv, names in cases:
        rc, out, err = _run_main(fn, argv)
        try:
            _check(rc, out, err, names=names, what=label)
        except AssertionError as exc:
            failures.append(f"{exc} [argv {argv}]")
        now = _tree(files["root"])
        if now != before:
            failures.append(f"{label}: left {sorted(now - before)} behind")
            before = now
    assert failures == [], "\n".join(failures[:20]) + f"\n({len(failures)} failures)"


# -- what the types cannot see: checks against the scenario and the other options ------------

SEMANTIC = [
    ("--positions with 5 agents for scene_b's 4", ["cells", SCEN, "--positions", "{p5}"], "5 positions"),
    ("--positions with 5 agents, grad", ["grad", SCEN, "--positions", "{p5}"], "5 positions"),
    ("--retire an unknown agent", ["run", SCEN, "--retire", "3:99"], "--retire"),
    ("--retire after the run's last tick", ["run", SCEN, "--steps", "6", "--retire", "7:0"],
     "never retire"),
    ("--delay of 3 'tticks'", ["run", SCEN, "--loss", "0.1", "--delay", "3tticks"], "--delay"),
    ("--delay of 1e300 ticks", ["run", SCEN, "--loss", "0.1", "--delay", "1e300t"], "--delay"),
    ("--delta-margin past an agent's start", ["simulate", SCEN, "--delta-margin", "3"],
     "--delta-margin"),
    ("--delta-margin past an agent's start, run", ["run", SCEN, "--transport", "memory",
                                                   "--delta-margin", "3"], "--delta-margin"),
    ("--position-noise the size of the map", ["simulate", SCEN, "--position-noise", "5"],
     "--position-noise"),
    ("--vmax 1e308", ["simulate", SCEN, "--vmax", "1e308"], "--vmax"),
    ("--retire a spawned agent before it joins", ["run", SCEN, "--spawn", "5:1,1", "--retire",
                                                  "2:4"], "--retire"),
    ("--spawn outside Q_delta", ["run", SCEN, "--spawn", "3:1000,1000"], "--spawn"),
    ("--spawn at tick 0 on an agent's start", ["run", SCEN, "--spawn", "0:6,4"],
     "agent 2's start"),
    ("two --spawn at tick 0 on one point", ["run", SCEN, "--spawn", "0:8,5", "--spawn", "0:8,5"],
     "another spawn"),
    ("--spawn after the run's last tick", ["run", SCEN, "--steps", "3", "--spawn", "4:8,5"],
     "never join"),
    ("keys --spawn on an agent's start", ["keys", SCEN, "--run", "r", "--out", "{root}/k",
                                          "--spawn", "0:1,1"], "agent 0's start"),
    ("compose a scenario from outside scenarios/", ["compose", "{scen_copy}"], "scenarios/"),
    # an option given where it does nothing is refused, not ignored
    ("--lookahead without the unicycle", ["simulate", SCEN, "--lookahead", "0.1"],
     "--dynamics unicycle"),
    ("--barrier-gain without the barrier", ["run", SCEN, "--barrier-gain", "0.3"],
     "--safety barrier"),
    ("--noise-seed without noise", ["simulate", SCEN, "--noise-seed", "3"], "--position-noise"),
    ("--hz in lockstep", ["run", SCEN, "--hz", "5"], "--mode realtime"),
    ("--time-scale in lockstep", ["run", SCEN, "--time-scale", "2"], "--mode realtime"),
    ("--beams without the lidar", ["run", SCEN, "--beams", "90"], "--sensor lidar"),
    ("--workers over zenoh", ["run", SCEN, "--workers", "2"], "--transport memory"),
    ("--insecure with --keys", ["run", SCEN, "--insecure", "--keys", "run"], "choose one"),
    ("--listen tls without the router's keys", ["run", SCEN, "--listen", "tls"],
     "--router-config"),
    ("--record onto the scenario", ["run", "{scen_copy}", "--record", "{scen_copy}"], "--record"),
    ("--json-out onto the scenario", ["run", "{scen_copy}", "--json-out", "{scen_copy}"],
     "never overwritten"),
    ("--out onto the scenario", ["simulate", "{scen_copy}", "--out", "{scen_copy}"], "--out"),
    ("two outputs on one path", ["simulate", SCEN, "--out", "{root}/o.png", "--plot",
                                 "{root}/o.png"], "share a path"),
    ("--plot onto the MCAP it reads", ["replay", "{mcap_copy}.png", "--plot",
                                       "{mcap_copy}.png"], "never overwritten"),
    ("--memory with realtime", ["run", SCEN, "--transport", "memory", "--mode", "realtime"],
     "--transport memory"),
    ("--loss of 2", ["run", SCEN, "--loss", "2"], "--loss"),
    ("--delay not a time", ["run", SCEN, "--delay", "soon"], "--delay"),
    ("--map sensed with a non-uniform density", ["run", "{gauss}", "--map", "sensed"],
     "--map sensed"),
    ("demo --out-dir with a folder where RUN.mcap goes", ["demo", "--out-dir", "{demo_dir}"],
     "RUN.mcap"),
    ("keys --run with a blank", ["keys", SCEN, "--run", "a b", "--out", "{root}/k2"], "--run"),
    ("replay a file that is no MCAP", ["replay", "{file}"], "not an MCAP"),
    ("replay --publish and --foxglove", ["replay", "{mcap}", "--publish", "--foxglove", "0"],
     "choose one"),
]


@pytest.fixture(scope="module")
def semantic_files(files):
    root = files["root"]
    sub = root / "semantic"
    sub.mkdir()
    (sub / "p5.json").write_text(json.dumps([[1, 1], [1.5, 8.5], [6, 4], [14, 1], [10, 9]]))
    (sub / "scen.json").write_text(Path(SCEN).read_text())
    (sub / "run.mcap.png").write_bytes(files["mcap"].read_bytes())
    (sub / "demo" / "RUN.mcap").mkdir(parents=True)
    gauss = json.loads(Path(SCEN).read_text())
    gauss["density"] = {"kind": "gaussian_mixture", "base": 0.05, "components": [
        {"mean": [3.0, 1.5], "variance": [0.05, 0.08], "peak": 2.0}]}
    (sub / "gauss.json").write_text(json.dumps(gauss))
    return {"gauss": sub / "gauss.json", "p5": sub / "p5.json", "scen_copy": sub / "scen.json", "root": sub,
            "mcap_copy": sub / "run.mcap", "demo_dir": sub / "demo", "file": files["file"],
            "mcap": files["mcap"]}


@pytest.mark.parametrize("label,argv,names", SEMANTIC, ids=[c[0] for c in SEMANTIC])
def test_checks_against_the_scenario_and_the_other_options(label, argv, names, semantic_files,
                                                           traps):
    from viscover.cli import main

    argv = [a.format(**semantic_files) for a in argv]
    root = semantic_files["root"]
    def files_now():  # a folder's own mtime moves with the probe of its writability
        return {p: p.stat().st_mtime_ns for p in root.rglob("*") if not p.is_dir()} | \
            {p: None for p in root.rglob("*") if p.is_dir()}

    before = files_now()
    rc, out, err = _run_main(main, argv)
    _check(rc, out, err, names=names, what=label)
    assert files_now() == before  # nothing written, nothing replaced, nothing left


# -- hypothesis: every numeric option accepts exactly the numbers within its bounds ---------

def _numeric_options():
    from viscover.cli import build_parser

    out = []
    parser = build_parser()
    for name, sp in _subparsers(parser).items():
        if name in SKIP_COMMANDS:
            continue
        for act in sp._actions:
            if isinstance(act.type, ca.Number) and act.option_strings:
                out.append((("viscover", name), sp, act))
    for d in DAEMON_BASES:
        p = _daemon(d).build_parser()
        for act in p._actions:
            if isinstance(act.type, ca.Number):
                out.append(((d,), p, act))
    return out


_NUMERIC = _numeric_options()


def _inside(t: ca.Number, v) -> bool:
    if t.minimum is not None and (v <= t.minimum if t.strict else v < t.minimum):
        return False
    return t.maximum is None or v <= t.maximum


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(which=st.integers(0, len(_NUMERIC) - 1),
       number=st.one_of(st.integers(-10**6, 10**6),
                        st.floats(allow_nan=True, allow_infinity=True, width=64)))
def test_numeric_options_accept_exactly_their_bounds(which, number):
    where, parser, act = _NUMERIC[which]
    t = act.type
    text = str(number) if isinstance(number, int) else repr(number)
    opt = act.option_strings[-1]
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            got = t(text)
        except argparse.ArgumentTypeError:
            got = None
    is_int = isinstance(number, int) or (isinstance(number, float) and number.is_integer()
                                         and "e" not in text and "." not in text)
    ok = (isinstance(number, int) or not t.integer) and \
        (number == number and abs(number) != float("inf")) and _inside(t, number)
    if t.integer and isinstance(number, float):
        ok = False  # "1.0" is not an integer on the command line
    assert (got is not None) == ok, (where, opt, text, t.describe())
    if ok:
        assert got == number
        return
    # and through the parser: one line naming the option, status 2
    with contextlib.redirect_stderr(err):
        with pytest.raises(SystemExit) as exc:
            parser.parse_args([opt, text])
    assert exc.value.code == 2
    line = err.getvalue().splitlines()
    assert len(line) == 1 and opt in line[0] and "Traceback" not in line[0]
    del is_int


# -- a sample as real processes: no hang, the same one line --------------------------------

def _subprocess_sample(files):
    py = [sys.executable, "-m"]
    return [
        ("steps -1", [*py, "viscover", "simulate", SCEN, "--steps", "-1"], "--steps"),
        ("repeat 0", [*py, "viscover", "bench", "cells", SCEN, "--repeat", "0"], "--repeat"),
        ("hz 0", [*py, "viscover", "run", SCEN, "--hz", "0"], "--hz"),
        ("time-scale negative", [*py, "viscover", "run", SCEN, "--time-scale", "-2"],
         "--time-scale"),
        ("agents abc", [*py, "viscover", "bench", "run", "--agents", "abc"], "--agents"),
        ("connect foo", [*py, "viscover", "run", SCEN, "--connect", "foo"], "--connect"),
        ("router-config bad", [*py, "viscover", "router", "--router-config",
                               str(files["bad_json5"])], "--router-config"),
        ("scenario nested", [*py, "viscover", "validate", str(files["deep"])], "nested"),
        ("scenario latin-1", [*py, "viscover", "validate", str(files["not_utf8"])], "UTF-8"),
        ("record a folder", [*py, "viscover", "run", SCEN, "--record", str(files["dir"])],
         "--record"),
        ("plot extension", [*py, "viscover", "simulate", SCEN, "--plot",
                            str(files["root"] / "x.bmpx")], "--plot"),
        ("agentd id abc", [*py, "viscover.agentd.daemon", "--id", "abc", "--scenario", SCEN],
         "--id"),
        ("agentd zenoh-config", [*py, "viscover.agentd.daemon", "--id", "0", "--scenario", SCEN,
                                 "--zenoh-config", str(files["bad_json5"]), "--insecure"],
         "--zenoh-config"),
        ("worldsim run id", [*py, "viscover.worldsim.daemon", "--scenario", SCEN, "--run",
                             "a/b", "--insecure"], "--run"),
        ("agentd --hz in lockstep", [*py, "viscover.agentd.daemon", "--id", "0", "--scenario",
                                     SCEN, "--insecure", "--hz", "5"], "--mode realtime"),
        ("worldsim --time-scale in lockstep", [*py, "viscover.worldsim.daemon", "--scenario",
                                               SCEN, "--insecure", "--time-scale", "2"],
         "--mode realtime"),
        ("zenoh config nested", [*py, "viscover", "router", "--router-config",
                                 str(files["deep"])], "nested"),
        ("worldsim record onto the scenario", [*py, "viscover.worldsim.daemon", "--scenario",
                                               SCEN, "--record", SCEN, "--insecure"],
         "never overwritten"),
    ]


def test_a_sample_as_processes(files):
    before = _tree(files["root"])
    scen = Path(SCEN).read_bytes()
    for label, cmd, names in _subprocess_sample(files):
        r = subprocess.run(cmd, cwd=files["root"], capture_output=True, text=True, timeout=60)
        _check(r.returncode, r.stdout, r.stderr, names=names, what=label)
    assert _tree(files["root"]) == before
    assert Path(SCEN).read_bytes() == scen


def test_unexpected_errors_are_one_line_and_debug_shows_the_traceback(monkeypatch, files):
    from viscover import cli

    def boom(args):
        raise RuntimeError("something nobody expected\nsecond line")

    real = cli.build_parser

    def parser():
        p = real()
        _subparsers(p)["validate"].set_defaults(func=boom)
        return p

    monkeypatch.setattr(cli, "build_parser", parser)
    rc, out, err = _run_main(cli.main, ["validate", SCEN])
    assert rc == 1 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert "internal error: RuntimeError: something nobody expected; second line" in err
    assert "--debug" in err
    rc, out, err = _run_main(cli.main, ["--debug", "validate", SCEN])
    assert rc == 1 and "Traceback" in err and "something nobody expected" in err


# -- MCAP damage, named for what it is ----------------------------------------------------

def _records(raw: bytes):
    import struct

    o = 8
    while o + 9 <= len(raw):
        op = raw[o]
        (n,) = struct.unpack_from("<Q", raw, o + 1)
        yield o, op, n
        if op == 0x02:
            return
        o += 9 + n


def test_a_flipped_length_byte_is_damage_not_truncation(files, tmp_path):
    from viscover.tools.mcap_io import read_run

    raw = files["mcap"].read_bytes()
    good = read_run(files["mcap"])
    chunks = [o for o, op, _ in _records(raw) if op == 0x06]
    assert len(chunks) >= 3
    bad = bytearray(raw)
    bad[chunks[1] + 1 + 6] ^= 0x40  # the chunk's length now runs far past the end
    p = tmp_path / "len.mcap"
    p.write_bytes(bad)
    got = read_run(p)
    assert not got.truncated and got.damaged
    assert any(f"record error at offset {chunks[1]}" in x and "not cut short" in x
               for x in got.problems), got.problems
    assert not any("did not finish" in x for x in got.problems)
    # only that chunk is lost: reading goes on at the next one
    assert len(good.records) > len(got.records) > 0
    assert len(got.records) + got.missing_messages >= len(good.records)


def test_one_bad_chunk_costs_its_messages_only(files, tmp_path):
    from viscover.tools.mcap_io import read_run

    raw = files["mcap"].read_bytes()
    good = read_run(files["mcap"])
    first = next(o for o, op, _ in _records(raw) if op == 0x06)
    bad = bytearray(raw)
    bad[first + 200] ^= 0x01  # inside the first chunk, where the channels are declared
    p = tmp_path / "first.mcap"
    p.write_bytes(bad)
    got = read_run(p)
    assert got.unreadable_chunks == 1 and not got.truncated
    assert any(x.startswith(f"checksum error at offset {first}") or
               x.startswith(f"record error at offset {first}") for x in got.problems)
    # the summary's channel records stand in for the lost declarations
    later = {r.topic for r in good.records[-20:]}
    assert later <= {r.topic for r in got.records}
    assert any(x.endswith("messages unreadable") for x in got.problems)


def test_two_mcaps_concatenated_warn_about_the_second(files, tmp_path, capsys):
    from viscover.cli import main
    from viscover.tools.mcap_io import read_run

    raw = files["mcap"].read_bytes()
    p = tmp_path / "two.mcap"
    p.write_bytes(raw + raw)
    got = read_run(p)
    assert got.trailing_bytes == len(raw) and not got.damaged and not got.truncated
    assert len(got.records) == len(read_run(files["mcap"]).records)
    assert main(["replay", str(p)]) == 0
    cap = capsys.readouterr()
    assert "trailing data after the footer" in cap.err
    assert f"{len(raw)} bytes of trailing data" in cap.out
    assert "summary section checksum" not in cap.err


def test_replay_text_shows_invalid_records(files, capsys):
    from viscover.cli import main

    assert main(["replay", str(files["mcap"])]) == 0
    out = capsys.readouterr().out
    assert "invalid      0 records failed validation" in out


def test_damaged_scenario_metadata_is_one_line(files, tmp_path):
    from viscover.cli import main

    raw = files["mcap"].read_bytes()
    at = raw.index(b'"boundary"')
    bad = bytearray(raw)
    bad[at] = ord("{")  # no checksum covers metadata: the JSON is broken
    p = tmp_path / "meta.mcap"
    p.write_bytes(bad)
    rc, out, err = _run_main(main, ["replay", str(p)])
    _check(rc, out, err, names="scenario metadata is damaged", what="damaged metadata")


# -- Ctrl-C in the first seconds of viscover run --------------------------------------------

def _children(pid):
    out = subprocess.run(["pgrep", "-a", "-P", str(pid)], capture_output=True, text=True).stdout
    return [ln for ln in out.splitlines() if "--run " in ln]


@pytest.mark.integration
@pytest.mark.parametrize("when", ["worldsim started", "all started"])
def test_ctrl_c_while_the_run_starts(tmp_path, when):
    """SIGINT to the terminal's process group while the children are still starting: no
    traceback, no process left, and "MCAP finished" only when it is."""
    from viscover.tools.mcap_io import MAGIC

    mcap = tmp_path / "r.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "viscover", "run", SCEN, "--record", str(mcap),
                             "--quiet"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    want = 1 if when == "worldsim started" else 5  # scene_b: worldsim and 4 agents
    deadline = time.monotonic() + 60
    kids = []
    while time.monotonic() < deadline and proc.poll() is None:
        kids = _children(proc.pid)
        if len(kids) >= want:
            break
        time.sleep(0.02)
    assert len(kids) >= want, "the run did not start its children"
    run_ids = {ln.split("--run ")[1].split()[0] for ln in kids}
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    assert len(err.splitlines()) == 1, err
    for rid in run_ids:
        left = subprocess.run(["pgrep", "-f", rid], capture_output=True, text=True).stdout
        assert left == "", f"processes of run {rid} left behind: {left}"
    finished = mcap.exists() and mcap.read_bytes().endswith(MAGIC)
    assert ("MCAP finished" in err) == finished, err
    if not mcap.exists():
        assert "no MCAP was written" in err
