"""The pytest plugin of :mod:`microservo.testing` (registered as ``microservo`` in the ``pytest11`` entry points).

Fixture ``microservo_run``: a function ``microservo_run(scenario, name=None)`` that runs a scenario (file,
built-in name or :class:`~microservo.cosim.scenario.Scenario`) into the test's own temporary folder and
returns its :class:`~microservo.testing.RunOutcome`::

    def test_my_rig(microservo_run):
        out = microservo_run("rigs/my_rig.toml")
        assert out.metrics["settling_time_s"] <= 0.15, out
"""
from __future__ import annotations

import pytest


@pytest.fixture
def microservo_run(tmp_path):
    """Run a scenario into ``tmp_path/<name>``: ``microservo_run(scenario, name=None) -> RunOutcome``."""
    from microservo import testing

    def run(scenario, name: str | None = None):
        src = testing._source(scenario, name)
        return testing.run(src, tmp_path / src.name)

    return run
