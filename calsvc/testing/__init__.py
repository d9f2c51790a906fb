"""Testing helpers for plugin authors (pytest).

- :func:`expected_protocol` / :func:`expected_serial`: replay a scripted byte exchange against a
  driver (:class:`ScriptedTransport`, :class:`ScriptedSerial`) and assert all of it was used;
- :func:`make_world` and the ``sim_world`` fixture: a simulated cell from a preset;
- :class:`InstrumentConformance`, :class:`RobotConformance`: the emulator/driver conformance suites,
  run by subclassing.
"""

from calsvc.testing.conformance import InstrumentConformance, RobotConformance
from calsvc.testing.protocol import (
    Connections,
    Exchange,
    ScriptedSerial,
    ScriptedTransport,
    ScriptError,
    expected_protocol,
    expected_serial,
)
from calsvc.testing.worlds import make_world, sim_world

__all__ = ["Connections", "Exchange", "InstrumentConformance", "RobotConformance", "ScriptError", "ScriptedSerial",
           "ScriptedTransport", "expected_protocol", "expected_serial", "make_world", "sim_world"]
