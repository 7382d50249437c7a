"""Fixtures and session set-up; the helpers tests import live in tests/helpers.py."""

from __future__ import annotations

import os

import pytest

from tests.helpers import run_cli


def pytest_configure(config):
    """One run registry per test session (unless the caller chose one): suites running side by side
    on one machine must not find each other's runs by name."""
    if "AOSIM_RUNTIME_DIR" not in os.environ:
        import tempfile

        os.environ["AOSIM_RUNTIME_DIR"] = tempfile.mkdtemp(prefix="aosim-test-runs-")


@pytest.fixture
def cli():
    return run_cli
