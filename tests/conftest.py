import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


def scenario_dict(name: str) -> dict:
    return json.loads((SCENARIOS / f"{name}.json").read_text())


@pytest.fixture
def write_scenario(tmp_path):
    def _write(data, name="s.json"):
        p = tmp_path / name
        p.write_text(data if isinstance(data, str) else json.dumps(data))
        return p
    return _write


#: Fixtures that record a real distributed run, or simulate every shipped scene to
#: convergence (test_simulation's ``converged_runs``): a test using one is an integration test.
_RUN_FIXTURES = {"recorded", "lockstep_runs", "small_mcap", "converged_runs"}


def pytest_collection_modifyitems(config, items):
    """``pytest -m "not integration"`` is the fast subset: no routers, no processes, no
    whole runs of many steps (those carry the marker in their modules)."""
    for item in items:
        if _RUN_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.integration)
