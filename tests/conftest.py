"""Shared fixtures: the real data in ../shared/data, skipped with a reason when absent."""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def shared_path(*parts: str) -> Path:
    """Path under ../shared/data, or skip the test naming what is missing."""
    path = DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"shared test data missing: {path}")
    return path


@pytest.fixture
def shared() -> Callable[..., Path]:
    """``shared("las", "simple.las")`` → the path, or the test is skipped with a reason."""
    return shared_path


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    """Say plainly when tests skipped for want of the real data, and where it comes from."""
    missing = [r for r in terminalreporter.stats.get("skipped", [])
               if "shared test data missing" in str(getattr(r, "longrepr", ""))]
    if missing:
        terminalreporter.write_line(
            f"{len(missing)} tests skipped: they need the real scans and meshes in {DATA} (public LAS/LAZ "
            "files, sensor PCDs and the PU-GAN test meshes; see that folder's README.md). Put the data there "
            "to run them.", yellow=True, bold=True)
