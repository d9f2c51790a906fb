"""A simulated world for plugin tests: ``make_world(preset, seed)`` and the ``sim_world`` fixture.

``sim_world`` is the ``motta`` preset by default; parametrise it indirectly for another cell::

    from calsvc.testing import sim_world  # noqa: F401  (pytest finds the fixture by name)

    @pytest.mark.parametrize("sim_world", ["kr240"], indirect=True)
    def test_tracks_the_drill(sim_world): ...

Worlds are instantaneous (``time_scale = 0``) unless asked otherwise, so tests stay fast.
"""

from __future__ import annotations

from typing import Any

import pytest

from calsvc.sim.cells import preset as _preset
from calsvc.sim.world import InstrumentSpec, World


def make_world(preset: str = "motta", seed: int = 0, *, instruments: dict[str, dict[str, Any]] | None = None,
               **overrides: Any) -> World:
    """A World from a ``calsvc.sim.cells`` preset, with instruments placed as in
    ``[cells.X.sim.instruments.NAME]`` (pose, noise, line_of_sight) and top-level overrides."""
    config = _preset(preset, seed=seed, **overrides)
    for name, spec in (instruments or {}).items():
        config.instruments[name] = InstrumentSpec.model_validate(spec)
    return World(config)


@pytest.fixture
def sim_world(request: pytest.FixtureRequest) -> World:
    """A fresh World of the preset given by indirect parametrisation (default ``motta``), seed 0."""
    return make_world(getattr(request, "param", "motta"))
