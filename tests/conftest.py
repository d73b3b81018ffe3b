"""Shared fixtures: validation-data location and marker handling."""

from __future__ import annotations

import os
import pathlib

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]


def validation_data_dir() -> pathlib.Path | None:
    """``$FOOTHOLDS_VALIDATION_DATA`` or ``../shared/data`` beside the repository."""
    env = os.environ.get("FOOTHOLDS_VALIDATION_DATA")
    candidates = [pathlib.Path(env)] if env else []
    candidates.append(REPO.parent / "shared" / "data")
    for c in candidates:
        if c.is_dir():
            return c
    return None


@pytest.fixture(scope="session")
def validation_data() -> pathlib.Path:
    """Folder of the shared validation data; skips the test when absent."""
    d = validation_data_dir()
    if d is None:
        pytest.skip(
            "validation data not found: set FOOTHOLDS_VALIDATION_DATA or provide ../shared/data"
        )
    return d


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    try:
        import torch

        has_cuda = torch.cuda.is_available()
    except ImportError:
        has_cuda = False
    skip_gpu = pytest.mark.skip(reason="no CUDA device on this machine")
    for item in items:
        if "gpu" in item.keywords and not has_cuda:
            item.add_marker(skip_gpu)
