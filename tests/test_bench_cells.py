"""The geometry benchmarks' bookkeeping (their speeds are printed, never asserted)."""

import pytest

from viscover.benchmarks import bench_cells, bench_peer
from viscover.control.problem import load_scenario


def test_swarm_rows_time_both_paths_and_fit_an_exponent():
    rows = bench_cells.swarm_rows((16, 64), layouts=("strip",), ranges=(None, 2.0), repeat=1,
                                  sample=2)
    assert [(r["family"], r["agents"]) for r in rows] == [
        ("strip", 16), ("strip, r = 2", 16), ("strip", 64), ("strip, r = 2", 64)]
    assert all(r["median_ms"] > 0 and r["brute_median_ms"] > 0 and r["samples"] == 2 for r in rows)
    exps = bench_cells.fitted_exponents(rows)
    assert set(exps) == {"strip", "strip, r = 2"}


def test_bench_scenario_keeps_what_the_cli_prints():
    rep = bench_cells.bench_scenario(load_scenario("scene_a"), repeat=1)
    rep["scenario"] = "scene_a"
    assert rep["agents"] == 5 and rep["edges"] > 0
    assert bench_cells.format_report(rep).startswith("scene_a: ")


def test_the_peer_benchmark_reads_coveragecontrols_world():
    try:
        core = bench_peer.import_coverage_control()
    except ImportError:
        pytest.skip("coverage-control is an optional benchmark dependency")
    params = core.Parameters()
    system = core.CoverageSystem(params, 5, 0, 4)
    world = bench_peer._world_of(core, system, 4)
    assert len(world["density"]["components"]) == 5 and len(world["agents"]) == 4
    sigma2 = world["density"]["components"][0]["variance"][0]
    assert params.pMinSigma ** 2 <= sigma2 <= params.pMaxSigma ** 2


@pytest.mark.parametrize("argv", [["--sizes", "abc"], ["--sizes", "1"], ["--sizes", "16,x"],
                                  ["--steps", "0"], ["--repeat", "-3"]])
def test_the_peer_benchmark_refuses_a_bad_option_in_one_line(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        bench_peer.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and argv[0] in err
