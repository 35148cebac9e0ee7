"""Shared fixtures. Subsystem-specific fixtures live beside their tests."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"


@pytest.fixture
def artifacts_dir() -> Path:
    """Where tests keep screenshots and plots for a person to look at afterwards."""
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS


def pytest_configure(config):
    # Hypothesis: the issue asks the property tests to pass on 1,000 examples in CI.
    from hypothesis import settings, HealthCheck

    settings.register_profile("ci", max_examples=1000, deadline=None,
                              suppress_health_check=[HealthCheck.too_slow])
    settings.register_profile("dev", max_examples=200, deadline=None,
                              suppress_health_check=[HealthCheck.too_slow])
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci" if os.environ.get("CI") else "dev"))
