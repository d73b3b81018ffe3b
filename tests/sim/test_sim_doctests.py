"""The examples in the simulator modules' docstrings run and give what they show."""

from __future__ import annotations

import doctest
import importlib

import pytest


@pytest.mark.parametrize("name", ["sim.biped", "sim.world", "sim.camera", "sim.trajectory"])
def test_module_examples(name: str, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("FOOTHOLDS_CACHE", str(tmp_path))
    res = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert res.attempted > 0 and res.failed == 0
