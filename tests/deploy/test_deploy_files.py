"""The service files in ``deploy/``: the settings example loads, the systemd units verify
and their command lines are ones ``pitdispatch`` accepts.

(``deploy/zenoh/`` is tested at work in tests/integration/test_zenoh_mtls.py, the Grafana
board against the real /metrics in tests/dashboard.)
"""

from __future__ import annotations

import configparser
import os
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
from cli_child import PITDISPATCH

from dispatcher.cli import build_parser
from dispatcher.settings import ServiceSettings

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))
INSTALLED = "/opt/pitdispatch/.venv/bin/pitdispatch"


def test_the_settings_example_loads_as_a_tls_client(tmp_path: Path) -> None:
    zenoh_file = tmp_path / "client.json5"
    zenoh_file.write_text((DEPLOY / "zenoh" / "client.json5").read_text())
    text = (DEPLOY / "pitdispatch.toml").read_text()
    assert "/etc/pitdispatch/zenoh/client.json5" in text
    path = tmp_path / "pitdispatch.toml"
    path.write_text(text.replace("/etc/pitdispatch/zenoh/client.json5", str(zenoh_file)))
    s = ServiceSettings(settings_file=path)
    assert (s.zenoh_mode, s.listen, s.connect) == ("client", [],
                                                   ["tls/router.pit.example:7447"])
    assert s.zenoh_config == zenoh_file
    assert (s.workers, s.metrics_port, s.dispatcher_id) == (0, 9464, "dispatcher-1")


def exec_start(unit: Path) -> list[str]:
    cp = configparser.ConfigParser(interpolation=None, strict=False)
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read(unit)
    return shlex.split(cp["Service"]["ExecStart"])


@pytest.mark.parametrize("unit", UNITS, ids=[u.name for u in UNITS])
def test_each_unit_runs_a_command_pitdispatch_accepts(unit: Path) -> None:
    argv = exec_start(unit)
    assert argv[0] == INSTALLED
    args = build_parser().parse_args(argv[1:])  # exits (SystemExit) on a bad option
    assert args.handler.__name__ == f"_cmd_{argv[1]}"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None and not os.environ.get("CI"),
                    reason="systemd-analyze is not installed")
def test_the_units_verify_without_a_warning(tmp_path: Path) -> None:
    """``systemd-analyze verify`` on the units with the command pointed at this venv's."""
    assert len(UNITS) == 2
    copies = []
    for unit in UNITS:
        copy = tmp_path / unit.name
        copy.write_text(unit.read_text().replace(INSTALLED, str(PITDISPATCH)))
        copies.append(str(copy))
    done = subprocess.run(["systemd-analyze", "verify", "--man=no", *copies],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stderr == "", done.stderr
