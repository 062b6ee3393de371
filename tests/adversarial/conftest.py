"""The adversarial suite's table of bad inputs (``kinds.py``), loaded by path, and its parametrisation."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest


def _load(name: str) -> ModuleType:
    path = Path(__file__).with_name(f"{name}.py")
    spec = importlib.util.spec_from_file_location(f"pcstream_adversarial_{name}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


kinds = _load("kinds")


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """A test taking ``case`` runs once per case of the sweep (kind × command)."""
    if "case" in metafunc.fixturenames:
        cases = kinds.cases()
        metafunc.parametrize("case", cases, ids=[c.id for c in cases])


@pytest.fixture(scope="session")
def adversarial() -> ModuleType:
    """The table of bad inputs (``tests/adversarial/kinds.py``)."""
    if not kinds.DATA.exists():
        pytest.skip(f"shared test data missing: {kinds.DATA}")
    return kinds
