"""Bundled robot tables: loaded without pydantic, equal to the validated table's chain."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calsvc import robots
from calsvc.robots.tables import TableError, load_table


@pytest.mark.parametrize("name", robots.available())
def test_bundled_table_loads_the_same_chain_without_validation(name: str) -> None:
    fast, checked = robots.load(name), robots.table(name).chain()
    assert fast.name == checked.name and fast.tip_frame == checked.tip_frame
    assert fast.joint_names == checked.joint_names
    for a, b in zip(fast.joints, checked.joints, strict=True):
        assert a.kind == b.kind and a.velocity == b.velocity
        assert np.array_equal(a.placement, b.placement) and np.array_equal(a.axis, b.axis)
    assert np.array_equal(fast.lower, checked.lower) and np.array_equal(fast.upper, checked.upper)
    assert np.array_equal(fast.tip, checked.tip)


def test_a_bundled_robot_loads_without_importing_pydantic() -> None:
    code = ("import sys; from calsvc import robots; robots.load('irb2000'); "
            "print('pydantic' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_a_user_table_is_still_validated(tmp_path: Path) -> None:
    path = tmp_path / "arm.yaml"
    path.write_text("name: arm\nlinks:\n  - {convention: dh, a: 0.1, lower: -1, upper: 1, velocity: -2}\n")
    with pytest.raises(TableError, match=r"arm.yaml: field links.0.velocity"):
        load_table(path)
    assert robots.RobotTable.__name__ == "RobotTable"


@pytest.mark.parametrize("name", robots.available())
def test_the_flat_reader_reads_every_bundled_table_as_pyyaml_does(name: str) -> None:
    import yaml

    from calsvc.robots.tables import read_flat_yaml

    text = (Path(robots.__file__).parent / f"{name}.yaml").read_text()
    flat = read_flat_yaml(text)
    assert flat is not None  # the bundled files keep to the subset: no PyYAML on the fast path
    assert repr(flat) == repr(yaml.safe_load(text))  # the same values and types (int vs float)


@pytest.mark.parametrize("text", ["a: yes\n", "a: 'x'\n", "a:\n  b: 1\n", "a: 1e3\n", "a:\n", "a: ~\n",
                                  "a: {b: 1, b: 2}\n", "a: 1\na: 2\n", "a: b: c\n", "- 1\n", "---\na: 1\n",
                                  "a: &x 1\n", "a: [1, 2\n"])
def test_the_flat_reader_refuses_what_it_does_not_read_exactly(text: str) -> None:
    from calsvc.robots.tables import read_flat_yaml

    assert read_flat_yaml(text) is None


def test_a_bundled_robot_loads_without_importing_yaml() -> None:
    code = "import sys; from calsvc import robots; robots.load('panda'); print('yaml' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
