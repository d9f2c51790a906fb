"""`calsvc` start-up: only the chosen command's module is imported; the command table is complete."""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

from calsvc.cli import main as cli

HEAVY = ("scipy", "pinocchio", "zenoh", "rich", "pydantic", "matplotlib")

PROBE = """
import sys
from calsvc.cli.main import main
try:
    main({argv!r})
except SystemExit:
    pass
print("IMPORTED:" + ",".join(m for m in {heavy!r} if m in sys.modules))
"""


def _imported(argv: list[str]) -> list[str]:
    proc = subprocess.run([sys.executable, "-c", PROBE.format(argv=argv, heavy=HEAVY)], capture_output=True,
                          text=True, check=True)
    line = next(x for x in proc.stdout.splitlines() if x.startswith("IMPORTED:"))
    return [m for m in line.removeprefix("IMPORTED:").split(",") if m]


@pytest.mark.parametrize("argv", [["--version"], ["--help"], ["identify", "--help"], ["compensate", "--help"],
                                  ["design", "--help"], ["robots", "--help"]])
def test_version_and_help_import_no_heavy_module(argv: list[str]) -> None:
    assert _imported(argv) == []


def _subparsers(parser: argparse.ArgumentParser) -> argparse._SubParsersAction:  # type: ignore[type-arg]
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))


def test_command_table_matches_the_modules() -> None:
    registered: dict[str, tuple[str, str]] = {}
    for name in cli.COMMAND_MODULES:
        parser = argparse.ArgumentParser()
        sub = parser.add_subparsers()
        importlib.import_module(name).register(sub)
        helps = {a.dest: a.help for a in sub._choices_actions}
        for command in sub.choices:
            registered[command] = (name, str(helps[command]))
    assert registered == cli.COMMANDS


def test_help_lists_every_command_and_a_chosen_one_gets_its_real_parser(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    listing = capsys.readouterr().out
    assert all(command in listing for command in cli.COMMANDS)
    parser = cli.build_parser(["identify"])
    identify = _subparsers(parser).choices["identify"]
    assert any("--observations" in a.option_strings for a in identify._actions)
    # Other commands are placeholders until chosen.
    assert not _subparsers(parser).choices["serve"]._actions


def test_help_shows_defaults_and_the_csv_columns(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        cli.main(["identify", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: 5e-05)" in text and "(default: 100)" in text and "(default: linear)" in text
    assert "pose,q1,...,qN,marker,x,y,z" in text and "metres" in text and "radians" in text
    with pytest.raises(SystemExit):
        cli.main(["compensate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "x,y,z" in text and "(default: joints)" in text and "(default: base)" in text


def test_design_criteria_repeat_the_core() -> None:
    from calsvc.cli.design import CRITERIA
    from calsvc.core.design import CRITERIA as CORE

    assert CRITERIA == CORE


IDENTIFY_PROBE = """
import sys
from calsvc.cli.main import main
code = main({argv!r})
from threadpoolctl import threadpool_info
blas = [p["num_threads"] for p in threadpool_info() if p["internal_api"] == "openblas"]
print("IMPORTED:" + ",".join(m for m in {heavy!r} if m in sys.modules))
print("BLAS:" + ",".join(str(n) for n in blas), "CODE:" + str(code))
"""


@pytest.mark.parametrize("json_flag", [["--json"], []])
def test_identify_imports_no_pinocchio_yaml_scipy_rich_or_numpy_ma_and_starts_blas_single_threaded(
        tmp_path: Path, json_flag: list[str]) -> None:
    from calsvc import robots
    from calsvc.io.observations import write_csv
    from tests.simdata import Truth

    write_csv(tmp_path / "cal.csv", Truth(robots.load("irb2000"), seed=3).observe(30, sigma=20e-6))
    argv = ["identify", "--robot", "irb2000", "--observations", str(tmp_path / "cal.csv"), "--sigma", "2e-5",
            "--out", str(tmp_path / "out"), *json_flag]
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    proc = subprocess.run([sys.executable, "-c", IDENTIFY_PROBE.format(argv=argv, heavy=(*HEAVY, "yaml", "numpy.ma"))],
                          capture_output=True, text=True, env=env, cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    imported = next(x for x in lines if x.startswith("IMPORTED:")).removeprefix("IMPORTED:").split(",")
    # The compliance levels' gravity torques come from calsvc.core.gravity, the bundled table from the
    # flat reader, the terminal tables from calsvc.cli.textable.
    assert [m for m in imported if m] == []
    blas = next(x for x in lines if x.startswith("BLAS:"))
    assert blas.split() == ["BLAS:1", "CODE:0"]
    assert (tmp_path / "out" / "model.json").exists()


def test_identify_as_the_process_exits_quickly_with_its_whole_output_and_status(tmp_path: Path) -> None:
    """Run as the process itself, identify ends with os._exit after flushing: stdout complete, the
    status kept (0, or 2 for bad input with its one line)."""
    import json

    from calsvc import robots
    from calsvc.io.observations import write_csv
    from tests.simdata import Truth

    write_csv(tmp_path / "cal.csv", Truth(robots.load("irb2000"), seed=4).observe(30, sigma=20e-6))
    cmd = [sys.executable, "-m", "calsvc.cli.main", "identify", "--robot", "irb2000", "--observations",
           str(tmp_path / "cal.csv"), "--sigma", "2e-5", "--out", str(tmp_path / "out"), "--json"]
    root = Path(__file__).resolve().parents[1]
    ok = subprocess.run(cmd, capture_output=True, text=True, cwd=root)
    assert ok.returncode == 0, ok.stderr
    report = json.loads(ok.stdout)  # the whole document: the exit did not cut it short
    assert report["results"] == str(tmp_path / "out") and (tmp_path / "out" / "report.json").exists()
    bad = subprocess.run([*cmd[:-1], "--sigma", "-1"], capture_output=True, text=True, cwd=root)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--sigma" in bad.stderr


@pytest.mark.parametrize("title", ["irb2000: position error (mm)", "model levels: 5-fold cross-validation by pose (mm)",
                                   "x", "ab"])
def test_the_plain_tables_draw_what_rich_draws(title: str) -> None:
    import io

    from rich.console import Console
    from rich.table import Table

    from calsvc.cli.textable import render

    columns = [("set", "left"), ("", "left"), ("mean", "right"), ("± s.e.", "right"), ("n", "right")]
    rows = [["calibration", "before", "1.2718", "+0.0021 ± 0.0014", "99"],
            ["validation (mrad)", "after", "0.0433", "-", "1000"]]
    table = Table(title=title)
    for head, justify in columns:
        table.add_column(head, justify=justify)  # type: ignore[arg-type]
    for row in rows:
        table.add_row(*row)
    buf = io.StringIO()
    Console(file=buf, width=200, color_system=None).print(table)
    assert render(title, columns, rows) == "\n".join(line.rstrip() for line in buf.getvalue().rstrip("\n").split("\n"))


def test_the_status_line_shows_on_a_terminal_only_and_is_erased() -> None:
    import io

    from calsvc.cli.main import status_line

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    term, pipe = Terminal(), io.StringIO()
    for stream in (term, pipe):
        with status_line("identifying irb2000 from 30 poses", stream=stream):
            pass
    assert term.getvalue() == "identifying irb2000 from 30 poses ...\r\033[K" and pipe.getvalue() == ""
    with status_line("quiet", quiet=True, stream=term):
        pass
    assert "quiet" not in term.getvalue()


PAGE_FAULT_PROBE = """
import contextlib, io, resource, sys
from calsvc.cli.batch import keep_freed_memory
from calsvc.cli.main import main
kept = keep_freed_memory() if sys.argv[1] == "keep" else None
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
with contextlib.redirect_stdout(io.StringIO()):
    main(["identify", "--robot", "irb2000", "--observations", sys.argv[2], "--sigma", "2e-5", "--out", sys.argv[3],
          "--json"])
print(kept, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def test_a_batch_process_keeps_freed_memory_instead_of_faulting_it_in_again(tmp_path: Path) -> None:
    """Counted page faults, not time: with the heap pad, identify's megabyte-sized temporaries reuse
    the pages freed before them; without it glibc returns them and each new one faults its pages in."""
    from calsvc import robots
    from calsvc.io.observations import write_csv
    from tests.simdata import Truth

    write_csv(tmp_path / "cal.csv", Truth(robots.load("irb2000"), seed=6).observe(1000, sigma=20e-6))
    root = Path(__file__).resolve().parents[1]
    out = {}
    for mode in ("keep", "default"):
        proc = subprocess.run([sys.executable, "-c", PAGE_FAULT_PROBE, mode, str(tmp_path / "cal.csv"),
                               str(tmp_path / mode)], capture_output=True, text=True, check=True, cwd=root)
        kept, faults = proc.stdout.split()
        out[mode] = (kept, int(faults))
    if out["keep"][0] != "True":
        pytest.skip("no glibc mallopt here: nothing to keep")
    assert out["keep"][1] < 0.6 * out["default"][1], out  # measured: 6,460 against 17,930
