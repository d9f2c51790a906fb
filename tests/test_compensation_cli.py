"""`calsvc compensate` end to end: identify on the sim world, compensate a target file, verify on the world."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from calsvc.cli.main import main
from calsvc.core.observations import Observations
from calsvc.io.observations import write_csv
from calsvc.sim.cells import preset
from calsvc.sim.world import World
from tests.simdata import random_q

INSTRUMENT, MARKER = "at960", "smr1"


def _observe(world: World, q: np.ndarray) -> Observations:
    enc, pos = [], []
    for qi in q:
        world.move_joints(qi)
        enc.append(world.encoder_joints())
        pos.append(world.measure(INSTRUMENT, MARKER)[0])
    return Observations.from_arrays(np.array(enc), np.array(pos), [MARKER], sigma=10e-6)


@pytest.fixture(scope="module")
def identified(tmp_path_factory: pytest.TempPathFactory) -> tuple[World, Path]:
    d = tmp_path_factory.mktemp("comp")
    world = World(preset("irb120", seed=6))
    rng = np.random.default_rng(1)
    write_csv(d / "cal.csv", _observe(world, random_q(world.nominal, 80, rng, 0.15)))
    xyz = ",".join(str(v) for v in world.nominal_markers[MARKER][:3, 3])
    assert main(["identify", "--robot", "irb120", "--observations", str(d / "cal.csv"),
                 "--marker", f"{MARKER}={xyz}", "--out", str(d / "model"), "--json"]) == 0
    return world, d


def _read(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(path.read_text().splitlines()))


def test_compensated_joint_targets_reach_the_desired_points(identified: tuple[World, Path],
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    world, d = identified
    capsys.readouterr()
    rng = np.random.default_rng(3)
    q_goal = random_q(world.nominal, 10, rng, 0.2)
    desired = []
    for q in q_goal:
        world.move_joints(q)
        desired.append(world.true_measurement(INSTRUMENT, MARKER)[:3, 3])
    desired_arr = np.array(desired)
    with (d / "targets.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "x", "y", "z", *[f"q{i + 1}" for i in range(6)]])
        for i, (p, q) in enumerate(zip(desired_arr, q_goal, strict=True)):
            w.writerow([f"t{i}", *p, *(q + 0.05)])
    out = d / "joints.csv"
    assert main(["compensate", "--model", str(d / "model"), "--targets", str(d / "targets.csv"),
                 "--frame", "measurement", "--out", str(out)]) == 0
    assert "10 targets" in capsys.readouterr().out
    rows = _read(out)
    assert [r["id"] for r in rows] == [f"t{i}" for i in range(10)]
    assert all(r["converged"] == "1" for r in rows)
    reached = []
    for r in rows:
        world.move_joints(np.array([float(r[f"q{i + 1}"]) for i in range(6)]))
        reached.append(world.true_measurement(INSTRUMENT, MARKER)[:3, 3])
    compensated = np.linalg.norm(np.array(reached) - desired_arr, axis=1)
    assert compensated.max() < 0.1e-3  # uncompensated errors are ~1 mm here (tests/test_compensation.py)
    # Filtered Cartesian targets for a controller that solves with the nominal model.
    out_f = d / "filtered.csv"
    assert main(["compensate", "--model", str(d / "model"), "--targets", str(d / "targets.csv"),
                 "--frame", "measurement", "--mode", "filtered", "--out", str(out_f)]) == 0
    rows_f = _read(out_f)
    assert all(float(r["residual"]) < 1e-6 for r in rows_f)
    sent = np.array([[float(r[c]) for c in ("x", "y", "z")] for r in rows_f])
    assert np.linalg.norm(sent - desired_arr, axis=1).max() > 0  # targets were moved


def test_bad_inputs_are_one_line_errors(identified: tuple[World, Path], tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    _, d = identified
    (tmp_path / "bad.csv").write_text("x,y\n1,2\n")
    code = main(["compensate", "--model", str(d / "model"), "--targets", str(tmp_path / "bad.csv"),
                 "--out", str(tmp_path / "o.csv")])
    err = capsys.readouterr().err
    assert code == 2 and "missing column" in err and len(err.strip().splitlines()) == 1
    code = main(["compensate", "--model", str(tmp_path), "--targets", str(tmp_path / "bad.csv"),
                 "--out", str(tmp_path / "o.csv")])
    assert code == 2 and "not a calsvc identify result" in capsys.readouterr().err
    (tmp_path / "mm.csv").write_text("x,y,z\n1200,300,400\n")
    code = main(["compensate", "--model", str(d / "model"), "--targets", str(tmp_path / "mm.csv"),
                 "--out", str(tmp_path / "o.csv")])
    assert code == 2 and "millimetres" in capsys.readouterr().err
    code = main(["compensate", "--model", str(d / "model"), "--targets", str(tmp_path / "mm.csv"),
                 "--tcp", "1,2", "--out", str(tmp_path / "o.csv")])
    assert code == 2 and "--tcp" in capsys.readouterr().err


def test_a_plain_targets_table_reads_the_same_by_either_reader_and_a_bad_row_is_named(tmp_path: Path) -> None:
    """The common table goes through numpy's parser, anything else field by field: the same columns,
    and a row of another width, a blank field or a non-finite value is still named by its line."""
    from calsvc.cli.compensate import read_numeric_table
    from calsvc.io.observations import InputError

    rng = np.random.default_rng(3)
    values = rng.normal(size=(50, 7))
    plain = "id,x,y,z,q1,q2,q3,q4\n" + "".join(f"t{i}," + ",".join(repr(float(v)) for v in row) + "\n"
                                              for i, row in enumerate(values))
    (tmp_path / "plain.csv").write_text(plain)
    (tmp_path / "quoted.csv").write_text(plain.replace("t7,", '"t7",'))  # quotes: the field-by-field reader
    head_a, a = read_numeric_table(tmp_path / "plain.csv", ["x", "y", "z"], text_columns=("id",))
    head_b, b = read_numeric_table(tmp_path / "quoted.csv", ["x", "y", "z"], text_columns=("id",))
    assert head_a == head_b and a["id"] == b["id"] == [f"t{i}" for i in range(50)]
    for col in head_a[1:]:
        assert np.array_equal(a[col], b[col])
    assert np.array_equal(np.column_stack([a[c] for c in head_a[1:]]), values)
    lines = plain.splitlines()
    for bad, message in ((lines[5] + ",9", ":6: 9 fields, the header has 8"), (lines[5].replace(",", ",,", 1)[:-1],
                         ":6: 9 fields"), ("t4,1,2,,4,5,6,7", ":6: column 'z' is ''"),
                         ("t4,1,2,inf,4,5,6,7", ":6: column 'z' is 'inf', values must be finite")):
        broken = "\n".join(lines[:5] + [bad] + lines[6:]) + "\n"
        (tmp_path / "bad.csv").write_text(broken)
        with pytest.raises(InputError, match=message):
            read_numeric_table(tmp_path / "bad.csv", ["x", "y", "z"], text_columns=("id",))
