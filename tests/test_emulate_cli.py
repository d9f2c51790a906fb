"""``calsvc emulate``: the emulators' own default cell, refused worlds, typed options."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from calsvc_kuka.emulator import KukaEmulator
from calsvc_leica.emulator import EmsconEmulator
from calsvc_romer.emulator import RomerEmulator

from calsvc.cli.emulate import default_cell, option_value
from calsvc.cli.main import UsageError

REPO = Path(__file__).resolve().parents[1]


def test_the_default_cell_is_the_emulators_own() -> None:
    assert default_cell({"leica": EmsconEmulator}) == "irb120"
    assert default_cell({"kuka": KukaEmulator}) == "kr240"

    class Plain:
        name = "plain"

    assert default_cell({"plain": Plain}) == "motta"  # none declared
    with pytest.raises(UsageError, match=r"kuka on kr240, romer on motta\): choose one with --cell"):
        default_cell({"kuka": KukaEmulator, "romer": RomerEmulator})


def test_options_are_typed_int_float_bool_then_string() -> None:
    assert [option_value(v) for v in ("7000", "0.25", "1e-3", "true", "False", "0.0.0.0", "at960")] == \
        [7000, 0.25, 1e-3, True, False, "0.0.0.0", "at960"]
    assert isinstance(option_value("7000"), int) and isinstance(option_value("2.0"), float)


def _emulate(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "calsvc.cli.main", "emulate", *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_emulate_an_external_style_emulator_on_its_default_cell() -> None:
    proc = _emulate("kuka", "-o", "kuka.port=0")
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        second = proc.stdout.readline()
        assert first.startswith("kuka: 127.0.0.1:") and int(first.rsplit(":", 1)[1]) > 0, first
        assert second.startswith("cell kr240 (seed 0)"), second
    finally:
        os.kill(proc.pid, signal.SIGTERM)
        proc.wait(timeout=20)
    assert proc.returncode == 0


def test_a_world_the_emulator_refuses_is_a_one_line_error_naming_the_reason() -> None:
    proc = _emulate("romer", "--cell", "irb120")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, (out, err)
    assert err.strip() == ("calsvc emulate: error: emulator romer on cell irb120: the world has no instrument "
                           "'romer' (it has at960)"), err
