"""The sweep: every kind of bad input × every command that reads it, against the contract.

Contract (:func:`kinds.contract_problems`): the exit code the kind expects (2 bad input or
usage, 1 a processing failure, 0 a valid if unusual input); on failure one line on stderr
naming the file and the problem, no traceback, and nothing left in the output directory (no
output, temporary, lock or tile store); the inputs byte for byte as they were, and no code
run from them. ``benchmarks/adversarial.py`` prints the same sweep as a table.
"""
from __future__ import annotations

from pathlib import Path
from types import ModuleType

import pytest

from pcstream.cli import main


@pytest.mark.timeout(120)
def test_the_contract_holds(case: object, adversarial: ModuleType, tmp_path: Path,
                            capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    inputs, out = tmp_path / "in", tmp_path / "out"
    inputs.mkdir()
    out.mkdir()
    monkeypatch.chdir(inputs)
    bad, good = adversarial.prepare(inputs, case.kind)  # type: ignore[attr-defined]
    before = adversarial.snapshot(inputs)
    code = main(adversarial.argv_for(case, bad, good, out))
    _, err = capsys.readouterr()
    left = sorted(p.name for p in out.iterdir())
    assert adversarial.contract_problems(case, code, err, bad, before, adversarial.snapshot(inputs), left) == [], err


def test_the_sweep_covers_the_targets(adversarial: ModuleType) -> None:
    """At least 40 kinds of bad input, each under every command that reads its family."""
    kinds = adversarial.kinds()
    bad = [k for k in kinds if k.default != 0]
    assert len(bad) >= 40 and len({k.name for k in kinds}) == len(kinds)
    assert len(adversarial.cases()) == sum(1 if k.usage else len(adversarial.COMMANDS[k.family]) for k in kinds)
