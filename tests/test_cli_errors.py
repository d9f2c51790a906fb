"""Issue 16, errors and output: one line on stderr, exit 2 for bad input and 1 for a runtime failure,
never a traceback, for every case the issue reproduced."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from calsvc.cli.main import main
from calsvc.config import parse_config
from calsvc.daemon import Daemon
from calsvc.faults import ops

REPO = Path(__file__).resolve().parents[1]


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize(("argv", "text"), [
    (["campaign", "start", "--count", "0"], "--count 0"),
    (["campaign", "start", "--count", "-5"], "--count -5"),
    (["campaign", "start", "--validation", "-1"], "--validation -1"),
    (["serve", "--config", "x.toml", "--log-level", "verbose"], "--log-level"),
    (["campaign", "frobnicate"], "invalid choice"),
])
def test_bad_arguments_are_one_line_exit_2(argv: list[str], text: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(argv) == 2
    assert text in one_line(capsys.readouterr().err)


def run(argv: list[str]) -> object:
    """The exit status, whether the command returns it or argparse exits with it."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


def test_python_m_calsvc_and_schema_to_stdout() -> None:
    out = subprocess.run([sys.executable, "-m", "calsvc", "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("calsvc ")
    out = subprocess.run([sys.executable, "-m", "calsvc", "schema"], capture_output=True, text=True, timeout=60,
                         cwd=REPO)
    schemas = json.loads(out.stdout)
    assert out.returncode == 0 and {"CampaignStart", "CellState", "EstopRequest"} <= set(schemas)


def test_status_fails_on_a_faulted_cell_and_an_unknown_cell_is_named(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = ops.free_endpoint()
    cell = {"robot": {"driver": "abb-s3", "port": str(tmp_path / "no-such-port")},
            "instruments": [{"driver": "romer", "port": str(tmp_path / "no-such-arm")}],
            "model": {"robot": "irb2000"}}
    config = parse_config({"service": {"state_dir": str(tmp_path / "state"), "zenoh": {"listen": [endpoint]}},
                           "cells": {"broken": cell}})
    d = Daemon(config).start()
    try:
        assert main(["status", "--connect", endpoint]) == 1  # a cell in fault is not a healthy status
        out = capsys.readouterr().out
        assert "cell broken: fault" in out and "no-such-port" in out
        assert main(["status", "--connect", endpoint, "--cell", "nope"]) == 2
        assert "no cell 'nope' answers (cells: broken)" in one_line(capsys.readouterr().err)
        # A daemon's bad-input reply exits 2 as well: an unknown campaign id.
        assert main(["campaign", "watch", "nope-123", "--connect", endpoint]) == 2
        assert "nope-123" in one_line(capsys.readouterr().err)
    finally:
        d.stop()


def test_emulate_with_its_port_taken_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert main(["emulate", "kuka", "-o", f"kuka.port={port}", "--time-scale", "0"]) == 1
    line = one_line(capsys.readouterr().err)
    assert "cannot start the kuka emulator" in line and f"port {port}" in line


def test_demo_removes_its_temporary_state_dir_unless_keep(capsys: pytest.CaptureFixture[str]) -> None:
    import re

    assert main(["demo", "--sim", "--validation", "10", "--json"]) == 0
    removed = re.search(r"removed the temporary state dir (\S+) \(--keep keeps it\)", capsys.readouterr().err)
    assert removed and not Path(removed.group(1)).exists()
    assert main(["demo", "--sim", "--validation", "10", "--json", "--keep"]) == 0
    kept = re.search(r"state dir kept: (\S+)", capsys.readouterr().err)
    assert kept and (Path(kept.group(1)) / "journal.sqlite").exists()
    import shutil

    shutil.rmtree(kept.group(1))


def test_ctrl_c_early_in_the_demo_is_one_line_and_no_traceback() -> None:
    # Ctrl-C 0.3 s into the demo (its commands and daemon still loading), sent by the process itself so
    # that it always lands inside main() whatever the machine's load. The child first takes Python's own
    # SIGINT handler, as a command typed at a shell has: a process started with SIGINT ignored keeps it
    # ignored (POSIX; Python then installs no handler), and in a pytest-xdist worker that had run other
    # test files this child started with SIGINT ignored (seen: `signal.getsignal` 1 at its start), so
    # the Ctrl-C was a no-op and the demo ran to its end.
    entry = ("import os, signal, sys, threading; signal.signal(signal.SIGINT, signal.default_int_handler); "
             "import calsvc.cli.main as m; "
             "threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT)).start(); "
             "sys.exit(m.main(['demo', '--sim']))")
    proc = subprocess.run([sys.executable, "-c", entry], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 130 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == "calsvc: interrupted"
