"""``viscover replay`` and ``viscover commload``: tools over recorded runs (MCAP).

``replay --foxglove [HOST:]PORT`` serves a run to Foxglove (worldsim/foxglove.py)."""

from __future__ import annotations

import json
import sys
import time

__all__ = ["add_commands"]


def _load(path):
    from viscover.tools.analysis import load_run
    from viscover.tools.fileio import CliError
    from viscover.tools.mcap_io import NotAnMcap

    try:
        run = load_run(path)
    except NotAnMcap as exc:
        raise CliError(str(exc)) from None
    for problem in run.log.problems:  # what was found, and where
        print(f"viscover: warning: {path}: {problem}", file=sys.stderr)
    if run.log.problems:
        print(f"viscover: warning: {path}: read {len(run.log.records)} messages of the run"
              + (f", {run.invalid} of them invalid" if run.invalid else ""), file=sys.stderr)
    return run


def _bar(total, desc):
    if not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, leave=False)


def cmd_replay(args) -> int:
    from viscover.tools import analysis
    from viscover.tools.fileio import CliError

    if args.publish and args.foxglove:
        raise CliError("--publish and --foxglove: choose one")
    from viscover.control.cliargs import needless

    why = needless([("--speed", args.speed, args.publish or args.foxglove,
                     "--publish or --foxglove"),
                    ("--wait", args.wait, args.publish, "--publish"),
                    ("--connect", args.connect, args.publish, "--publish")])
    if why:
        raise CliError(why)
    args.speed = 1.0 if args.speed is None else args.speed
    args.wait = 0.0 if args.wait is None else args.wait
    run = _load(args.mcap)
    if args.publish:
        return _publish(run, args)
    if args.foxglove:
        return _foxglove(run, args)
    rep = analysis.summary(run)
    if args.verify:
        rep["verify"] = analysis.verify(run)
    if args.json:
        print(analysis.dumps(rep))
    else:
        _print_summary(rep)
    if (args.plot or args.animate) and not run.ticks:
        raise CliError(f"{args.mcap}: the run has no tick to "
                       + ("plot" if args.plot else "animate"))
    outputs = []
    if args.plot:
        outputs.append((args.plot, _replay_plot(run, rep)))
    bar = None
    if args.animate:
        from viscover.tools.animate import animate_run

        bar = _bar(60, "animating")

        def prog(k, n):
            if bar is not None:
                bar.total = n
                bar.n = k
                bar.refresh()
        outputs.append((args.animate, lambda tmp: animate_run(run, tmp, progress=prog)))
    try:
        _write_all(outputs)
    finally:
        if bar is not None:
            bar.close()
    for path, _ in outputs:
        print(f"wrote {path}")
    return 0


def _write_all(outputs) -> None:
    """Write every ``(path, writer)`` or none: each is rendered to a temporary file beside
    its path and the renames come only after the last one rendered, so a command whose
    animation fails leaves no plot of it behind either."""
    from viscover.tools.fileio import atomic_output

    if not outputs:
        return
    (path, writer), rest = outputs[0], outputs[1:]

    def both(tmp):
        writer(tmp)
        _write_all(rest)
    atomic_output(path, both)


def _replay_plot(run, rep):
    """The writer of the replay's PNG: every agent's path over the ticks it was live (a
    spawned agent from where it appeared, a retired one up to where it left), the final
    cells of the agents live at the end, H_vis of the agents live at each tick."""
    from viscover.tools import analysis
    from viscover.tools.plot import plot_run
    from viscover.worldsim.simulate import step_all
    import numpy as np

    ticks = run.ticks
    stride = max(1, len(ticks) // 150)
    H = analysis.H_series(run, ticks[::stride])
    last = run.positions(ticks[-1])
    ids = sorted(last)
    final = step_all(run.problem, np.array([last[i] for i in ids]), hold_outside=True)
    shown = [(i, c.cell) for i, c in zip(ids, final) if c]
    _, traj = analysis.plot_paths([run.positions(t) for t in ticks], [i for i, _ in shown])
    return lambda tmp: plot_run(run.problem.env, traj, [c for _, c in shown], H, tmp,
                                title=f"{rep['scenario']} (replay)",
                                sensing_range=run.problem.scenario.sensing_range)


def _print_summary(rep):
    spawned = rep.get("spawned") or []
    left = rep.get("left") or []
    print(f"run {rep.get('run_id', '?')}: scenario {rep['scenario']}, {rep['agents']} agents"
          + (f" ({len(spawned)} spawned during the run: {', '.join(map(str, spawned))})"
             if spawned else "")
          + (f"; gone before the end: {', '.join(map(str, left))}" if left else ""))
    print(f"  ticks        {rep['ticks']} in {rep.get('wall_time_s', 0):.1f} s"
          + ("  (TRUNCATED log)" if rep.get("truncated") else "")
          + ("  (DAMAGED file)" if rep.get("damaged") else ""))
    print(f"  invalid      {rep.get('invalid_records', 0)} records failed validation; "
          f"{rep.get('unreadable_chunks', 0)} chunks unreadable, "
          f"{rep.get('missing_messages', 0)} messages unreadable, "
          f"{rep.get('trailing_bytes', 0)} bytes of trailing data")
    if "converged" in rep:
        err = rep["final_max_error"]
        print(f"  converged    {'yes' if rep['converged'] else 'no'} "
              f"(max |c - p| at the end = {err:.3g})" if err is not None else "  converged    ?")
        print(f"  H_vis        {rep['H_vis_first']:.6g} -> {rep['H_vis_last']:.6g}")
        print(f"  violations   {rep['violations']} positions closer than delta to a wall")
        if rep.get("min_separation") is not None:
            print(f"  clearance    least distance between two robots {rep['min_separation']:.4g}; "
                  f"{rep['contacts']} pair-ticks closer than 2R; barrier corrections "
                  f"{rep['barrier_acts']}")
        print("  position messages per agent (sent / received):")
        for i, v in rep["position_messages"].items():
            print(f"    agent {i:>3}: {v['sent']:>7} / {v['received']:>7}")
    rc = rep.get("recorder")
    if rc:
        print(f"  recorder     {rc.get('recorded', 0)} recorded; dropped {rc.get('junk', 0)} on "
              f"unknown channels, {rc.get('oversized', 0)} oversized, "
              f"{rc.get('unauthenticated', 0)} without a valid tag, "
              f"{rc.get('duplicates', 0)} copies")
    if "verify" in rep:
        v = rep["verify"]
        print(f"  verify       {v['checked']} cells recomputed from what each agent knew: "
              f"max centroid deviation {v['max_centroid_deviation']:.3g}"
              + (f"; {len(v['unexplained'])} known peers the records do not place, e.g. "
                 f"{v['unexplained'][0]}" if v.get("unexplained") else ""))


def _publish(run, args) -> int:
    """Re-publish the recorded traffic with its original relative timing."""
    import zenoh

    from viscover.bus import client_config, open_router
    from viscover.bus.config import open_client

    records = sorted(run.log.records, key=lambda r: r.log_time)
    if not records:
        return 0
    speed = args.speed
    if not speed > 0:
        from viscover.tools.fileio import CliError

        raise CliError(f"--speed must be > 0, got {speed}")

    def go(session):
        # declare every topic's publisher first and give them a moment to hear of the
        # subscribers: a fresh publisher drops puts until it does (measured: 33 of 740
        # messages lost under load when they were declared on first use)
        pubs = {topic: session.declare_publisher(
            topic, congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE) for topic in {r.topic for r in records}}
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline and not all(
                p.matching_status.matching for p in pubs.values()):
            time.sleep(0.01)
        t0 = records[0].log_time
        start = time.monotonic()
        bar = _bar(len(records), "publishing")
        for k, r in enumerate(records):
            due = start + (r.log_time - t0) / 1e9 / speed
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            pubs[r.topic].put(r.data)
            if bar is not None and k % 50 == 0:
                bar.n = k
                bar.refresh()
        if bar is not None:
            bar.close()
        print(f"published {len(records)} messages on viscover/{run.log.run_id}/** "
              f"({(records[-1].log_time - t0) / 1e9 / speed:.1f} s at speed {speed})")

    if args.connect:
        with open_client(client_config(args.connect), args.connect) as s:
            go(s)
    else:
        with open_router() as (endpoint, s):
            print(f"embedded router at {endpoint}; connect viewers there", file=sys.stderr)
            if args.wait > 0:
                time.sleep(args.wait)
            go(s)
    return 0


def _foxglove(run, args) -> int:
    """Serve the recording over Foxglove's WebSocket protocol (foxglove-sdk)."""
    from viscover.tools.fileio import CliError

    try:
        from viscover.worldsim.foxglove import parse_hostport, serve_recording
        import foxglove  # noqa: F401
    except ImportError:
        raise CliError("--foxglove needs foxglove-sdk (a dependency of viscover): "
                       "pip install 'foxglove-sdk>=0.30,<0.31'") from None
    try:
        host, port = parse_hostport(args.foxglove)
    except ValueError as exc:
        raise CliError(f"--foxglove: {exc}") from None
    if not args.speed > 0:
        raise CliError(f"--speed must be > 0, got {args.speed}")
    if not run.ticks:
        raise CliError(f"{args.mcap}: the run has no tick to show")
    try:
        serve_recording(run, host, port, speed=args.speed,
                        announce=lambda line: print(line, flush=True))
    except RuntimeError as exc:  # foxglove-sdk: the address is taken or cannot be bound
        raise CliError(f"--foxglove {args.foxglove}: {str(exc).splitlines()[0]}") from None
    except KeyboardInterrupt:
        print("stopped", flush=True)
    return 0


def cmd_commload(args) -> int:
    from viscover.tools import analysis
    from viscover.tools.fileio import atomic_output

    run = _load(args.mcap)
    rep = analysis.commload(run)
    if args.json:
        print(analysis.dumps(rep))
    else:
        print("communication load per agent per tick (position messages), against the "
              "broadcast baseline N-1 (N = the agents live at that tick; "
              f"{rep['broadcast_peers']:.2f} peers on average)")
        print(f"{'agent':>5} {'sent mean/max':>14} {'bytes mean':>10} {'recv mean/max':>14} "
              f"{'peers':>7} {'vs N-1':>7} {'degree':>7} {'queries/tick':>12} {'ticks':>7}")
        for i, a in rep["agents"].items():
            share = a["vs_broadcast"]
            print(f"{i:>5} {a['sent_msgs']['mean']:>8.2f}/{a['sent_msgs']['max']:<5} "
                  f"{a['sent_bytes']['mean']:>10.0f} {a['recv_msgs']['mean']:>8.2f}/"
                  f"{a['recv_msgs']['max']:<5} {a['peers']['mean']:>7.2f} "
                  f"{'-' if share is None else format(share, '.0%'):>7} {a['vlvc_degree']:>7.2f} "
                  f"{a['queries_per_tick']:>12.2f} {_span(a):>7}")
        ratio = rep["ratio_to_degree"]
        print(f"position messages per agent per tick {rep['pos_msgs_per_agent_tick']:.2f}, mean "
              f"VLVC degree {rep['mean_vlvc_degree']:.2f}: "
              + (f"{ratio:.2f}x the degree" if ratio is not None else "no neighbours")
              + f"; discovery queries per agent per tick {rep['queries_per_agent_tick']:.2f}")
        if rep["disagreements"]:
            print(f"WARNING: {len(rep['disagreements'])} disagreements between the raw traffic "
                  f"and the agents' counters, e.g. {rep['disagreements'][0]}")
        else:
            print(f"raw traffic agrees with the counters of {rep['counters_checked']} agents")
    if args.plot:
        atomic_output(args.plot, lambda tmp: _plot_load(run, rep, tmp))
        print(f"wrote {args.plot}")
    return 0


def _span(a) -> str:
    """The ticks an agent was live, first-last (a spawned or retired one: not all)."""
    return "-" if a["first_tick"] is None else f"{a['first_tick']}-{a['last_tick']}"


def _plot_load(run, rep, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from collections import Counter

    ids = list(rep["agents"])
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.5))
    x = np.arange(len(ids))
    a1.bar(x - 0.2, [rep["agents"][i]["sent_msgs"]["mean"] for i in ids], 0.4, label="sent")
    a1.bar(x + 0.2, [rep["agents"][i]["recv_msgs"]["mean"] for i in ids], 0.4, label="received")
    a1.plot(x, [rep["agents"][i]["vlvc_degree"] for i in ids], "k.", label="VLVC degree")
    a1.plot(x, [rep["agents"][i]["broadcast_peers"] for i in ids], "_", color="crimson", ms=20,
            mew=2, label="broadcast (N-1 while live)")
    a1.set_xticks(x, ids)
    a1.set_xlabel("agent")
    a1.set_ylabel("position messages per tick")
    a1.legend()
    per = Counter(t for t, *_ in run.pos)
    ticks = run.ticks
    a2.plot(ticks, [per[t] / max(1, len(run.states[t])) for t in ticks], label="per agent")
    a2.step(ticks, [len(run.states[t]) - 1 for t in ticks], where="mid", color="crimson",
            ls="--", label="broadcast (N-1, N live)")
    a2.set_xlabel("tick")
    a2.set_ylabel("position messages per agent")
    a2.set_title("load over time")
    a2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def add_commands(sub) -> None:
    from viscover.control import cliargs as ca

    mcap = ca.InputFile(what="MCAP")
    r = sub.add_parser("replay", help="summarise, plot, animate, verify or re-publish a recorded run",
                       description="Read a run's MCAP (also one truncated by a crash) and print "
                                   "its summary; optionally plot, animate, verify the agents' "
                                   "cells, re-publish its traffic onto zenoh, or serve it to "
                                   "Foxglove over WebSocket.")
    r.add_argument("mcap", metavar="RUN.mcap", type=mcap)
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    r.add_argument("--plot", metavar="RUN.png", type=ca.OutputFile(suffixes=ca.IMAGE_SUFFIXES),
                   help="environment, trajectories, final cells, H_vis")
    r.add_argument("--animate", metavar="RUN.gif",
                   type=ca.OutputFile(suffixes=ca.ANIMATION_SUFFIXES),
                   help="cells and agents over the ticks (.gif/.mp4)")
    r.add_argument("--verify", action="store_true",
                   help="recompute each agent's cell from what it received; report the deviation")
    r.add_argument("--publish", action="store_true", help="re-publish the recorded traffic")
    r.add_argument("--foxglove", metavar="[HOST:]PORT", type=ca.HostPort(),
                   help="serve the run to Foxglove over WebSocket (foxglove-sdk) on HOST:PORT "
                        "(default host 127.0.0.1; 0.0.0.0 exposes it to the network): waits "
                        "for a client, plays, then holds the last tick until Ctrl-C")
    r.add_argument("--speed", type=ca.Number(minimum=1e-3, maximum=1e6), default=None,
                   help="--publish, --foxglove: time scale, 0.001..1e6 (2 = twice as fast; "
                        "0.001 plays a 1 s run in about 17 minutes)")
    r.add_argument("--connect", action="append", metavar="ENDPOINT", type=ca.Endpoint(),
                   help="--publish: router to publish to (default: an embedded one)")
    r.add_argument("--wait", type=ca.Number(minimum=0, maximum=86400), default=None,
                   help="--publish with the embedded router: seconds to wait for viewers "
                        "(0..86400)")
    r.set_defaults(func=cmd_replay)
    c = sub.add_parser("commload", help="per-agent communication load of a recorded run",
                       description="Messages, bytes, peers and discovery queries per agent per "
                                   "tick, from the raw traffic, against the broadcast baseline; "
                                   "cross-checked with the agents' own counters.")
    c.add_argument("mcap", metavar="RUN.mcap", type=mcap)
    c.add_argument("--json", action="store_true")
    c.add_argument("--plot", metavar="LOAD.png", type=ca.OutputFile(suffixes=ca.IMAGE_SUFFIXES),
                   help="bars per agent and load over time")
    c.set_defaults(func=cmd_commload)
