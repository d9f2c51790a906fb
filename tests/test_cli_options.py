"""Options engineers need on real files: units, joint columns by name, --base/--fix/--free, --sigma, --json."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from calsvc import robots
from calsvc.cli.main import main
from calsvc.core import se3
from calsvc.core.chain import Joint, SerialChain
from calsvc.io.observations import InputError, read_csv, write_csv
from calsvc.io.units import Units, parse_units
from tests.simdata import Truth

ROBOT = "irb2000"


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Truth]:
    d = tmp_path_factory.mktemp("opts")
    truth = Truth(robots.load(ROBOT), seed=5)
    write_csv(d / "cal.csv", truth.observe(50, sigma=20e-6))
    return d, truth


def _rewrite(src: Path, dst: Path, names: dict[str, str] | None = None, length: float = 1.0, angle: float = 1.0,
             extra: str | None = None, order: list[str] | None = None) -> None:
    """Copy an observation CSV with renamed / reordered columns and values in other units."""
    rows = list(csv.DictReader(src.read_text().splitlines()))
    head = list(rows[0])
    out_head = order or head
    renamed = [names.get(c, c) if names else c for c in out_head] + ([extra] if extra else [])
    with dst.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(renamed)
        for r in rows:
            vals = []
            for c in out_head:
                v = r[c]
                if c in ("x", "y", "z"):
                    v = repr(float(v) * length)
                elif c.startswith("q") and c[1:].isdigit():
                    v = repr(float(v) * angle)
                vals.append(v)
            w.writerow(vals + (["21.5"] if extra else []))


def test_units_parse() -> None:
    assert parse_units("mm,deg") == Units("mm", "deg") == parse_units("length=mm,angle=deg")
    assert parse_units("mm") == Units("mm", None) and parse_units(None) == Units()
    with pytest.raises(ValueError, match="'inch' is not one of"):
        parse_units("inch")
    with pytest.raises(ValueError):
        parse_units("length=deg")


def test_joint_columns_by_name_in_any_order_and_unknown_columns_warned(data: tuple[Path, Truth], tmp_path: Path) -> None:
    d, truth = data
    chain = truth.nominal
    names = {f"q{i + 1}": j for i, j in enumerate(chain.joint_names)}
    rows = list(csv.DictReader((d / "cal.csv").read_text().splitlines()))
    order = ["pose", "marker", "q3", "q1", "x", "q6", "y", "q2", "z", "q5", "q4"]
    assert set(order) == set(rows[0])
    _rewrite(d / "cal.csv", tmp_path / "named.csv", names=names, order=order, extra="temperature")
    warnings: list[str] = []
    named = read_csv(tmp_path / "named.csv", chain=chain, warn=warnings.append)
    plain = read_csv(d / "cal.csv", chain=chain)
    assert np.array_equal(named.q, plain.q) and np.array_equal(named.position, plain.position)
    assert len(warnings) == 1 and "'temperature'" in warnings[0]
    # q1..qN stays valid, in any order too; mixing the two spellings is refused.
    _rewrite(d / "cal.csv", tmp_path / "shuffled.csv", order=order)
    assert np.array_equal(read_csv(tmp_path / "shuffled.csv", chain=chain).q, plain.q)
    _rewrite(d / "cal.csv", tmp_path / "mixed.csv", names={"q1": chain.joint_names[0]})
    with pytest.raises(InputError, match="mix q1..qN"):
        read_csv(tmp_path / "mixed.csv", chain=chain)


def test_mm_and_degrees_named_in_one_message_and_read_with_units(data: tuple[Path, Truth], tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    d, truth = data
    _rewrite(d / "cal.csv", tmp_path / "mmdeg.csv", length=1000.0, angle=180.0 / np.pi)
    code = main(["identify", "--robot", ROBOT, "--model", "geometric", "--observations", str(tmp_path / "mmdeg.csv"),
                 "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "millimetres" in err and "degrees" in err and "--units" in err and not (tmp_path / "r").exists()
    converted = read_csv(tmp_path / "mmdeg.csv", chain=truth.nominal, units=Units("mm", "deg"))
    plain = read_csv(d / "cal.csv", chain=truth.nominal)
    assert np.allclose(converted.q, plain.q, atol=1e-12) and np.allclose(converted.position, plain.position, atol=1e-12)


def _prismatic_chain() -> SerialChain:
    lift = Joint("torso_lift", se3.transform(), np.array([0.0, 0.0, 1.0]), kind="prismatic", lower=0.0, upper=0.4)
    turn = Joint("turn", se3.transform(translation=np.array([0.0, 0.0, 0.5])), np.array([0.0, 0.0, 1.0]))
    return SerialChain("lift", (lift, turn), tip=se3.transform(translation=np.array([0.3, 0.0, 0.0])))


def test_a_prismatic_joint_is_a_length(tmp_path: Path) -> None:
    chain = _prismatic_chain()
    head = "pose,torso_lift,turn,marker,x,y,z\n"
    (tmp_path / "m.csv").write_text(head + "".join(f"{i},0.35,{0.1 * i},m,0.3,0.0,0.85\n" for i in range(5)))
    obs = read_csv(tmp_path / "m.csv", chain=chain)  # 0.35 m of torso is not "degrees"
    assert np.allclose(obs.q[:, 0], 0.35)
    (tmp_path / "mm.csv").write_text(head + "".join(f"{i},350,{6 * i},m,300,0,850\n" for i in range(5)))
    with pytest.raises(InputError) as exc:
        read_csv(tmp_path / "mm.csv", chain=chain)
    message = str(exc.value)
    assert "prismatic joint values look like millimetres (torso_lift" in message and "positions x,y,z" in message
    assert "revolute joint values look like degrees (turn up to 24, beyond" in message and "torso_lift" not in \
        message.split("degrees")[1].split(")")[0]
    obs = read_csv(tmp_path / "mm.csv", chain=chain, units=Units("mm", "deg"))
    assert np.allclose(obs.q[:, 0], 0.35) and np.allclose(obs.q[4, 1], np.radians(24)) and np.allclose(obs.position[0],
                                                                                                     [0.3, 0, 0.85])


def test_sigma_and_max_iterations_and_fix_names_are_checked(data: tuple[Path, Truth], tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    d, _ = data
    base = ["identify", "--robot", ROBOT, "--observations", str(d / "cal.csv"), "--out", str(tmp_path / "r")]
    for extra, message in ((["--sigma", "0"], "--sigma 0: must be a positive"),
                           (["--sigma=-1e-5"], "must be a positive"),
                           (["--max-iterations", "0"], "--max-iterations 0"),
                           (["--fix", "elbow"], "--fix 'elbow': no such parameter or group"),
                           (["--base", "1,2,3"], "--base '1,2,3': expected X,Y,Z,QX,QY,QZ,QW"),
                           (["--units", "inch"], "'inch' is not one of")):
        assert main(base + extra) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "r").exists()


def test_base_held_fixed_and_free_joint_offsets(data: tuple[Path, Truth], tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    d, truth = data
    quat = se3.matrix_to_quat(truth.base[:3, :3])
    spec = ",".join(repr(float(v)) for v in [*truth.base[:3, 3], *quat])
    assert main(["identify", "--robot", ROBOT, "--model", "geometric", "--observations", str(d / "cal.csv"),
                 "--base", spec, "--out", str(tmp_path / "fixed"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert np.allclose(report["base_in_measurement"]["xyz"], truth.base[:3, 3], atol=1e-12)
    assert not any(p["name"].startswith("base.") for p in report["parameters"])
    assert report["options"]["base_fixed"] is True
    # With the true base known, the fit is at least as good as registering it (same data).
    assert report["statistics"]["calibration"]["after"]["rms"] < 40e-6
    assert main(["identify", "--robot", ROBOT, "--model", "geometric", "--observations", str(d / "cal.csv"),
                 "--free", "joint-offsets", "--out", str(tmp_path / "offsets"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    robot_params = [p["name"] for p in report["parameters"] if not p["name"].startswith(("base.", "marker."))]
    assert robot_params and all(n.endswith(".q0") for n in robot_params)
    assert any(p["name"].startswith("marker.") for p in report["parameters"])
    assert main(["identify", "--robot", ROBOT, "--model", "geometric", "--observations", str(d / "cal.csv"),
                 "--fix", "joint-offsets,markers", "--out", str(tmp_path / "nooff"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert not any(p["name"].endswith(".q0") or p["name"].startswith("marker.") for p in report["parameters"])


def test_sphere_fit_units_and_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(3)
    d = rng.normal(size=(20, 3))
    pts = (np.array([0.5, 0.2, 0.9]) + 0.05 * d / np.linalg.norm(d, axis=1, keepdims=True)) * 1000.0
    path = tmp_path / "pts.csv"
    path.write_text("x,y,z,quality\n" + "".join(f"{a},{b},{c},1\n" for a, b, c in pts))
    assert main(["sphere-fit", str(path)]) == 2
    assert "look like millimetres" in capsys.readouterr().err
    assert main(["sphere-fit", str(path), "--units", "mm", "--json"]) == 0
    out = capsys.readouterr()
    res = json.loads(out.out)
    assert np.allclose(res["centre"], [0.5, 0.2, 0.9], atol=1e-9) and abs(res["radius"] - 0.05) < 1e-9
    assert "'quality'" in out.err


def test_robots_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["robots", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)
    by_name = {r["name"]: r for r in listing}
    assert set(by_name) == set(robots.available())
    chain = robots.load("panda")
    assert by_name["panda"]["axes"] == 7
    assert [j["lower"] for j in by_name["panda"]["joints"]] == list(chain.lower)


def test_pose_file_plan_in_degrees_is_refused_naming_every_joint(tmp_path: Path) -> None:
    from calsvc.campaign.plans import FilePlan, PlanError, expand
    from calsvc.campaign.safety import Safety
    from tests.test_campaign import cell_config

    chain = robots.load("irb2000")
    safety = Safety.for_cell(chain, cell_config())
    path = tmp_path / "poses.csv"
    header = ",".join(reversed(chain.joint_names))  # by name, in any order
    path.write_text(header + "\n0,20,30,0,40,-90\n0,10,10,0,5,45\n")
    with pytest.raises(PlanError) as exc:
        list(expand(FilePlan(path=str(path)), safety, "calibration"))
    message = str(exc.value)
    assert "look like degrees" in message and chain.joint_names[0] in message and chain.joint_names[1] in message
    path.write_text(header + "\n0,0.2,0.3,0,0.4,-0.9\n")
    (pose,) = list(expand(FilePlan(path=str(path)), safety, "calibration"))
    assert np.allclose(pose.q, [-0.9, 0.4, 0, 0.3, 0.2, 0])


def test_cell_config_marker_offsets_in_millimetres_are_named() -> None:
    from calsvc.config import ConfigError, parse_config

    cell = {"robot": {"driver": "sim"}, "instruments": [{"driver": "sim"}], "model": {"robot": "irb2000"},
            "markers": {"smr1": [30.0, -20.0, 80.0], "smr2": [0.0, 0.0, 120.0], "tcp": [0.0, 0.0, 0.1]}}
    with pytest.raises(ConfigError) as exc:
        parse_config({"cells": {"a": cell}}, "calsvc.toml")
    message = str(exc.value)
    assert "\n" not in message and "cells.a.markers" in message and "look like millimetres" in message
    assert "smr1 (30, -20, 80)" in message and "smr2 (0, 0, 120)" in message and "tcp" not in message


def test_an_early_stop_that_meets_the_tolerance_is_not_a_failure(data: tuple[Path, Truth]) -> None:
    from calsvc.core.identify import IdentifyOptions, calibrate

    d, truth = data
    cal = read_csv(d / "cal.csv", chain=truth.nominal)
    marker = {"smr": np.array([0.03, -0.02, 0.08])}
    full = calibrate(truth.nominal, cal, marker0=marker)
    assert full.iterations >= 3 and not any("stopped early" in w for w in full.warnings)
    std = np.array([p.std for p in full.parameters])
    kept = full.identifiability.kept
    short = calibrate(truth.nominal, cal, marker0=marker, options=IdentifyOptions(max_iterations=full.iterations - 1))
    assert not any("stopped early" in w for w in short.warnings)
    assert np.all(np.abs(short.x[kept] - full.x[kept]) < 0.05 * std)
    one = calibrate(truth.nominal, cal, marker0=marker, options=IdentifyOptions(max_iterations=1))
    assert any("stopped early: iteration limit reached" in w for w in one.warnings)


def test_design_box_in_millimetres_is_refused_or_converted(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = ["design", "--robot", "irb120", "--poses", "12", "--candidates", "400", "--out", str(tmp_path / "p.csv")]
    assert main([*base, "--box", "200,-300,200,600,300,700"]) == 2
    err = capsys.readouterr().err
    assert "--box: values up to 700 look like millimetres" in err and len(err.strip().splitlines()) == 1
    assert main([*base, "--box", "200,-300,200,600,300,700", "--units", "mm", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["poses"] == 12
    rows = list(csv.DictReader((tmp_path / "p.csv").read_text().splitlines()))
    chain = robots.load("irb120")
    q = np.array([[float(r[f"q{i + 1}"]) for i in range(6)] for r in rows])
    tips = chain.fk(q)[:, :3, 3]
    assert np.all(tips >= np.array([0.2, -0.3, 0.2]) - 1e-9) and np.all(tips <= np.array([0.6, 0.3, 0.7]) + 1e-9)
