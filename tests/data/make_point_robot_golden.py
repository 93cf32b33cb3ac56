"""Regenerate point_robot_golden.json: trajectories of default runs, as of the commit
before robots (speed limits, unicycles, barrier, noise, faults) were added.

A default run must stay equal to these bit for bit (tests/test_robots.py). Only run this
again when the point robot's physics change on purpose.

    python tests/data/make_point_robot_golden.py
"""

import json
from pathlib import Path

from viscover.control.problem import load_scenario
from viscover.tools.inmemory import run_in_memory
from viscover.worldsim.simulate import simulate

HERE = Path(__file__).resolve().parent
STEPS = 60


def memory_opts(scene, steps):
    from viscover.tools.launcher import RunOptions

    return RunOptions(scenario=scene, steps=steps, transport="memory", run_id="golden")


def main():
    out = {"steps": STEPS, "simulate": {}, "memory": {}}
    for scene in ("scene_a", "scene_b_range"):
        res = simulate(load_scenario(scene), steps=STEPS)
        out["simulate"][scene] = [p.tolist() for p in res.positions]
    for scene in ("scene_a", "scene_c"):
        s = run_in_memory(memory_opts(scene, STEPS), workers=1)
        out["memory"][scene] = {"trajectory": s["trajectory"], "ticks": s["ticks"],
                                "final_positions": s["final_positions"]}
    (HERE / "point_robot_golden.json").write_text(json.dumps(out) + "\n")


if __name__ == "__main__":
    main()
