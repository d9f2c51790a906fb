"""A conformance suite for an instrument plugin: driver and emulator over the real transport.

One import and a subclass run it::

    from calsvc.testing import InstrumentConformance

    class TestGauge(InstrumentConformance):
        emulator_class = GaugeEmulator
        driver_class = Gauge
        preset = "irb120"

        def driver_config(self, address: str) -> dict[str, Any]:
            return {"driver": "gauge", "address": address, "timeout": 0.2, "retries": 1}

It checks what every instrument plugin owes the campaign engine: both classes satisfy the plugin
protocols; a verb before ``connect()`` is ``NotConnected``; measurements are within noise of the
world's truth, in metres, with a stated 1-sigma close to the world's; a silent or dropping device
is ``DeviceTimeout``, corrupted answers never give a value (``ProtocolError`` or
``DeviceTimeout``), a marker out of range is ``Unreachable``; the driver measures again once the
faults stop and after the emulator reset the link. Fault tests need the emulator's fault knobs
(``silent``, ``drop_rate``, ``corrupt_rate``, ``reset_connections()``); a missing knob skips its
test, saying so. Keep the driver's timeouts short in ``driver_config``: each fault test waits out
the driver's whole retry budget, which must stay under ``fault_deadline`` seconds.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any, ClassVar

import numpy as np
import pytest

from calsvc.errors import DeviceError, DeviceTimeout, NotConnected, ProtocolError, Unreachable
from calsvc.plugins import Emulator, Instrument, Measurement
from calsvc.sim.world import World
from calsvc.testing.worlds import make_world


class InstrumentConformance:
    emulator_class: ClassVar[type]
    driver_class: ClassVar[type]
    preset: ClassVar[str] = "motta"
    seed: ClassVar[int] = 0
    instrument: ClassVar[str | None] = None
    """The world instrument the emulator serves (None: the emulator's ``instrument`` attribute)."""
    marker: ClassVar[str | None] = None
    """The world marker the driver measures (None: the emulator's ``marker`` attribute, else "tcp")."""
    emulator_options: ClassVar[dict[str, Any]] = {}
    noise_factor: ClassVar[float] = 6.0
    """A measurement may be off the truth by this many stated sigmas (per axis)."""
    poses: ClassVar[int] = 3
    fault_deadline: ClassVar[float] = 10.0

    def driver_config(self, address: str) -> dict[str, Any]:
        """The driver's config table (``driver`` key included) for an emulator serving at ``address``."""
        raise NotImplementedError("set driver_config(address) in your conformance test class")

    # --- fixtures -----------------------------------------------------------------------------
    @pytest.fixture
    def world(self) -> World:
        return make_world(self.preset, self.seed)

    @pytest.fixture
    def emulator(self, world: World) -> Iterator[Any]:
        emu = self.emulator_class(world, **self.emulator_options)
        self.address = emu.start()
        try:
            yield emu
        finally:
            emu.stop()

    @pytest.fixture
    def device(self, emulator: Any) -> Iterator[Any]:
        dev = self._build()
        dev.connect()
        try:
            yield dev
        finally:
            dev.close()

    def _build(self) -> Any:
        cls = self.driver_class
        return cls(cls.Config.model_validate(self.driver_config(self.address)))

    def _names(self, emulator: Any) -> tuple[str, str]:
        inst = self.instrument or getattr(emulator, "instrument", None)
        marker = self.marker or getattr(emulator, "marker", None) or "tcp"
        assert isinstance(inst, str), "set `instrument` (the emulator has no `instrument` attribute)"
        return inst, marker

    def _measure(self, device: Any, marker: str) -> Measurement:
        got = [m for m in device.measure([marker]) if m.marker == marker]
        assert len(got) == 1, f"measure([{marker!r}]) returned {got}"
        return got[0]

    def _knob(self, emulator: Any, name: str) -> None:
        if not hasattr(emulator, name):
            pytest.skip(f"{type(emulator).__name__} has no fault knob {name!r}")

    def _fails(self, device: Any, marker: str, *expected: type[DeviceError]) -> DeviceError:
        start = time.monotonic()
        with pytest.raises(DeviceError) as info:
            device.measure([marker])
        elapsed = time.monotonic() - start
        assert isinstance(info.value, expected), f"raised {type(info.value).__name__}: {info.value}; " \
                                                 f"expected one of {[e.__name__ for e in expected]}"
        assert elapsed < self.fault_deadline, f"took {elapsed:.1f} s to fail (fault_deadline {self.fault_deadline} s)"
        return info.value

    # --- the suite ----------------------------------------------------------------------------
    def test_plugin_protocols(self, emulator: Any, device: Any) -> None:
        assert isinstance(emulator, Emulator), "the emulator lacks name / start() / stop()"
        assert isinstance(device, Instrument), "the driver lacks a verb or attribute of calsvc.plugins.Instrument"
        assert isinstance(self.address, str) and self.address

    def test_a_verb_before_connect_is_not_connected(self, emulator: Any) -> None:
        _, marker = self._names(emulator)
        with pytest.raises(NotConnected):
            self._build().measure([marker])

    def test_measures_within_noise_of_the_truth(self, world: World, emulator: Any, device: Any) -> None:
        inst, marker = self._names(emulator)
        rng = np.random.default_rng(self.seed)
        chain = world.nominal
        mid, half = (chain.lower + chain.upper) / 2, (chain.upper - chain.lower) / 2
        measured = 0
        for _ in range(20 * self.poses):
            if measured == self.poses:
                break
            world.move_joints(mid + 0.25 * half * rng.uniform(-1, 1, chain.dof))
            if not world.in_range(inst, marker) or (world.instruments[inst].line_of_sight
                                                    and not world.visible(inst, marker)):
                continue
            m = self._measure(device, marker)
            truth = world.true_measurement(inst, marker)[:3, 3]
            stated = world.instruments[inst].noise.sigma_at(float(np.linalg.norm(truth)))
            error = np.abs(np.array(m.position) - truth)
            assert np.all(error <= self.noise_factor * max(m.uncertainty, stated)), (
                f"measured {m.position}, truth {tuple(truth)} (m): off by {error} m, "
                f"stated sigma {m.uncertainty:g} m")
            assert 0.2 * stated <= m.uncertainty <= 5 * stated + 1e-6, (
                f"stated 1-sigma {m.uncertainty:g} m, the world's instrument has {stated:g} m (units?)")
            measured += 1
        assert measured == self.poses, f"only {measured} of {self.poses} random poses were in range"

    def test_a_silent_device_is_a_timeout(self, emulator: Any, device: Any) -> None:
        self._knob(emulator, "silent")
        _, marker = self._names(emulator)
        emulator.silent = True
        self._fails(device, marker, DeviceTimeout)
        emulator.silent = False
        self._measure(device, marker)

    def test_dropped_answers_are_a_timeout(self, emulator: Any, device: Any) -> None:
        self._knob(emulator, "drop_rate")
        _, marker = self._names(emulator)
        emulator.drop_rate = 1.0
        self._fails(device, marker, DeviceTimeout)
        emulator.drop_rate = 0.0
        self._measure(device, marker)

    def test_corrupted_answers_never_give_a_value(self, emulator: Any, device: Any) -> None:
        self._knob(emulator, "corrupt_rate")
        _, marker = self._names(emulator)
        emulator.corrupt_rate = 1.0
        self._fails(device, marker, ProtocolError, DeviceTimeout)
        emulator.corrupt_rate = 0.0
        self._measure(device, marker)

    def test_out_of_range_is_unreachable(self, world: World, emulator: Any, device: Any) -> None:
        inst, marker = self._names(emulator)
        spec = world.instruments[inst]
        world.instruments[inst] = spec.model_copy(update={"noise": spec.noise.model_copy(update={"max_range": 1e-3})})
        self._fails(device, marker, Unreachable)
        world.instruments[inst] = spec
        self._measure(device, marker)

    def test_measures_again_after_the_link_dropped(self, emulator: Any, device: Any) -> None:
        self._knob(emulator, "reset_connections")
        _, marker = self._names(emulator)
        self._measure(device, marker)
        emulator.reset_connections()
        try:
            self._measure(device, marker)
        except DeviceError as exc:  # the campaign retries a retryable error: the retry must work
            assert exc.retryable, f"a dropped link gave {type(exc).__name__}, which the campaign never retries"
            self._measure(device, marker)
