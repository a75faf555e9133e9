"""The import contracts of ``[tool.importlinter]`` in pyproject.toml hold (docs/DISPATCHER.md).

One test per contract, each a run of the venv's ``lint-imports`` on that contract
alone, so a failure names the broken contract and shows import-linter's report
(the offending imports, with line numbers). ``make lint`` runs all of them at once.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = REPO / "pyproject.toml"
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _contract_ids() -> list[str]:
    config = tomllib.loads(PYPROJECT.read_text())["tool"]["importlinter"]
    return [c["id"] for c in config["contracts"]]


def test_contracts_are_configured() -> None:
    assert _contract_ids(), f"no [[tool.importlinter.contracts]] in {PYPROJECT}"


@pytest.mark.parametrize("contract", _contract_ids())
def test_import_contract_holds(contract: str) -> None:
    assert LINT_IMPORTS.exists(), f"{LINT_IMPORTS} missing: install the dev extras"
    # --no-cache: no .import_linter_cache directory left in the work tree
    proc = subprocess.run(
        [str(LINT_IMPORTS), "--no-cache", "--no-logo", "--contract", contract, str(PYPROJECT)],
        cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, f"contract {contract!r} broken:\n{proc.stdout}{proc.stderr}"
