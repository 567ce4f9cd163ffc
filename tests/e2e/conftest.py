"""Fixtures of the end-to-end tests."""

from tests.e2e.sim_faults_helpers import make_sim  # noqa: F401 - a fixture, found here by pytest
