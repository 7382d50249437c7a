"""Fixtures and session set-up; the helpers tests import live in tests/helpers.py."""

from __future__ import annotations

import os

import pytest

from tests.helpers import run_cli


def pytest_configure(config):
    """One run registry per test session (unless the caller chose one), and within it a folder per
    pytest-xdist worker: suites or workers running side by side on one machine must not find each
    other's runs by name (two workers' runs of one manifest would make its name ambiguous)."""
    import tempfile

    registry = os.environ.get("AOSIM_RUNTIME_DIR") or tempfile.mkdtemp(prefix="aosim-test-runs-")
    worker = os.environ.get("PYTEST_XDIST_WORKER")  # set in a worker, which inherits the session's registry
    if worker:
        registry = os.path.join(registry, worker)
        os.makedirs(registry, mode=0o700, exist_ok=True)
    os.environ["AOSIM_RUNTIME_DIR"] = registry


@pytest.fixture
def cli():
    return run_cli
