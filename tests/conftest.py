"""Fixtures for every test: the MLflow environment of the shell running the tests does not leak in."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _no_mlflow_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """Clear ``MLFLOW_TRACKING_URI`` and ``MLFLOW_EXPERIMENT_NAME``: the config honours them (a layer
    between the defaults and a config file), so a value set in the shell would redirect a test's store."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("MLFLOW_EXPERIMENT_NAME", raising=False)
