"""Fixtures and session set-up; the helpers tests import live in tests/helpers.py."""

from __future__ import annotations

import os

import pytest

from tests.helpers import run_cli


def pytest_configure(config):
    """One run registry per test session (unless the caller chose one), and one per pytest-xdist
    worker: suites or workers running side by side on one machine must not find each other's runs
    by name (two workers' runs of one manifest would make its name ambiguous)."""
    import tempfile

    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if "AOSIM_RUNTIME_DIR" not in os.environ:
        os.environ["AOSIM_RUNTIME_DIR"] = tempfile.mkdtemp(prefix="aosim-test-runs-")
    if worker and os.environ.get("AOSIM_TEST_WORKER_REGISTRY") != worker:
        os.environ["AOSIM_RUNTIME_DIR"] = tempfile.mkdtemp(prefix=f"aosim-test-runs-{worker}-")
        os.environ["AOSIM_TEST_WORKER_REGISTRY"] = worker


@pytest.fixture
def cli():
    return run_cli
