"""Driver tests against exact scripted byte exchanges (pymeasure's ``expected_protocol`` shape)."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import pytest
from calsvc_leica.driver import UNITS, LaserTracker
from calsvc_protocols.emscon import (
    Command,
    ErrorResponse,
    FindReflector,
    GetReflectors,
    GetSystemStatus,
    GetUnits,
    GoBirdBath,
    GoPosition,
    Initialize,
    Packet,
    Reflector,
    Reply,
    SetCoordinateSystemType,
    SetMeasurementMode,
    SetStatisticMode,
    SetUnits,
    SingleMeasResult,
    StartMeasurement,
    StatusChange,
    SystemStatus,
    Units,
    encode,
)

from calsvc.errors import DeviceFault, DeviceTimeout, NotConnected, NotSupported, Unreachable
from calsvc.testing import Connections, ScriptedTransport

Step = tuple[bytes | None, bytes | None]


def wire(*packets: Packet) -> bytes:
    return b"".join(encode(p) for p in packets)


def Closing(script: Sequence[Step]) -> ScriptedTransport:  # noqa: N802
    """A script that ends with the tracker closing the connection."""
    return ScriptedTransport(script, closes=True)


@contextmanager
def expected_protocol(*scripts: ScriptedTransport, **config: object) -> Iterator[LaserTracker]:
    """A LaserTracker whose successive connections replay ``scripts``; all must be consumed."""
    connections = Connections(*scripts)
    options = {"host": "tracker", "relock_wait": 0.05, "reconnect_delay": 0.0, "timeout": 1.0} | config
    tracker = LaserTracker(LaserTracker.Config(**options), transport_factory=connections)  # type: ignore[arg-type]
    yield tracker
    connections.check_consumed()


def ok(command: int) -> bytes:
    return encode(Reply(command, 0))


STATUS = SystemStatus(0, 5, 3, 2, (3, 8, 1), 1, 0, 391234)
RRR15 = Reflector(2, 1, 5, 0.01905, "RRR 1.5in")
RRR05 = Reflector(2, 2, 6, 0.00635, "RRR 0.5in")


def setup_steps(measure_ms: int = 1000, extended: bool = True) -> list[Step]:
    return [
        (bytes.fromhex("0c000000" "00000000" "07000000"), bytes.fromhex("10000000" "00000000" "07000000" "00000000")),
        # SetUnits: metre, radian, Celsius, mbar, RH -- all zero
        (bytes.fromhex("20000000" "00000000" "05000000") + bytes(20), ok(Command.SET_UNITS) + wire(StatusChange(6))),
        (encode(SetCoordinateSystemType(0)), ok(Command.SET_COORDINATE_SYSTEM_TYPE)),
        (encode(SetMeasurementMode(0)), ok(Command.SET_MEASUREMENT_MODE)),
        (bytes.fromhex("14000000" "00000000" "1c000000") + measure_ms.to_bytes(4, "little") + bytes(4),
         ok(Command.SET_STATIONARY_MODE_PARAMS)),
        (encode(SetStatisticMode(int(extended), 0)), ok(Command.SET_STATISTIC_MODE)),
        (encode(GetUnits()), wire(Reply(Command.GET_UNITS, 0, UNITS))),
        (encode(GetSystemStatus()), wire(Reply(Command.GET_SYSTEM_STATUS, 0, STATUS))),
        (encode(GetReflectors()), wire(Reply(Command.GET_REFLECTORS, 0, RRR15), Reply(Command.GET_REFLECTORS, 0, RRR05))),
    ]


def result(x: float, y: float, z: float, status: int = 0, std: float = 1e-5, try_mode: bool = False,
           apriori: float = 8e-6) -> SingleMeasResult:
    return SingleMeasResult(status, 0, try_mode, x, y, z, std, std, std, std * math.sqrt(3),
                            apriori_std1=apriori, apriori_std2=apriori, apriori_std3=apriori,
                            temperature=20.5, pressure=1012.0, humidity=41.0, extended=True)


def measurement(res: SingleMeasResult, *before: Packet) -> Step:
    """StartMeasurement answered OK, busy, the result, ready."""
    return (encode(StartMeasurement()),
            wire(*before, Reply(Command.START_MEASUREMENT, 0), StatusChange(26), res, StatusChange(27)))


def test_setup_and_one_measurement_exact_bytes() -> None:
    with expected_protocol(ScriptedTransport([*setup_steps(), measurement(result(1.5, -0.25, 0.75))])) as t:
        t.connect()
        assert t.info.serial == "391234" and t.info.firmware == "emScon 3.8.1"
        assert [r.name for r in t.reflectors] == ["RRR 1.5in", "RRR 0.5in"]
        (m,) = t.measure()
        assert m.marker == "smr1" and m.position == (1.5, -0.25, 0.75)
        assert m.uncertainty == pytest.approx(1e-5)  # max(measured 10 um, a-priori 8 um)
        assert t.status().extra == {"temperature": 20.5, "pressure": 1012.0, "humidity": 41.0}


def test_measuring_time_and_standard_statistics_are_sent() -> None:
    script = ScriptedTransport(setup_steps(measure_ms=2500, extended=False))
    with expected_protocol(script, measure_time=2.5, extended_statistics=False) as t:
        t.connect()


def test_result_after_a_not_ready_status_is_discarded() -> None:
    wrong = result(1.6, -0.25, 0.75)  # a clean-looking result, but the beam broke meanwhile
    script = ScriptedTransport([
        *setup_steps(),
        (encode(StartMeasurement()),
         wire(Reply(Command.START_MEASUREMENT, 0), StatusChange(26), StatusChange(25), wrong)),
        (None, wire(StatusChange(0), StatusChange(27))),  # the tracker re-locks by itself
        measurement(result(1.5, -0.25, 0.75)),
    ])
    with expected_protocol(script) as t:
        t.connect()
        (m,) = t.measure()
        assert m.position == (1.5, -0.25, 0.75)
        assert t.events["discarded"] == 1 and t.events["beam_breaks"] == 1


@pytest.mark.parametrize("bad", [result(9.0, 9.0, 9.0, status=37), result(9.0, 9.0, 9.0, try_mode=True)],
                         ids=["failed-status", "try-mode"])
def test_bad_results_are_discarded(bad: SingleMeasResult) -> None:
    script = ScriptedTransport([
        *setup_steps(),
        (encode(StartMeasurement()), wire(Reply(Command.START_MEASUREMENT, 0), bad)),
        (None, wire(StatusChange(27))),
        measurement(result(1.0, 2.0, 3.0)),
    ])
    with expected_protocol(script) as t:
        t.connect()
        assert t.measure()[0].position == (1.0, 2.0, 3.0)


def test_error_packet_then_search_at_the_last_point() -> None:
    p = (1.5, -0.25, 0.75)
    script = ScriptedTransport([
        *setup_steps(),
        measurement(result(*p)),
        (encode(StartMeasurement()),
         wire(Reply(Command.START_MEASUREMENT, 0), StatusChange(26), StatusChange(25),
              ErrorResponse(Command.START_MEASUREMENT, 37))),
        # no automatic re-lock within relock_wait: point the beam at the last point and search
        (bytes.fromhex("28000000" "00000000" "37000000") + GoPosition(*p).FORMAT.pack(*p, 0),
         ok(Command.GO_POSITION)),
        (encode(FindReflector(math.dist(p, (0, 0, 0)))), wire(StatusChange(0), StatusChange(27)) + ok(63)),
        measurement(result(1.5001, -0.25, 0.75)),
    ])
    with expected_protocol(script) as t:
        t.connect()
        t.measure()
        assert t.measure()[0].position == (1.5001, -0.25, 0.75)
        assert t.events["searches"] == 1


def test_failed_search_falls_back_to_the_bird_bath() -> None:
    p = (1.5, -0.25, 0.75)
    script = ScriptedTransport([
        *setup_steps(),
        measurement(result(*p)),
        (None, wire(StatusChange(25))),  # the beam broke while the robot moved
        (encode(GoPosition(*p)), ok(Command.GO_POSITION)),
        (encode(FindReflector(math.dist(p, (0, 0, 0)))), wire(Reply(Command.FIND_REFLECTOR, 37))),
        (encode(GoBirdBath()), wire(StatusChange(0), StatusChange(27), Reply(Command.GO_BIRD_BATH, 0))),
        measurement(result(0.5, 0.5, 0.5)),
    ])
    with expected_protocol(script) as t:
        t.connect()
        t.measure()
        assert t.measure()[0].position == (0.5, 0.5, 0.5)
        assert t.events == {"beam_breaks": 1, "discarded": 0, "relocks": 0, "searches": 1, "birdbaths": 1,
                            "reconnects": 0}


def test_gives_up_after_the_configured_retries() -> None:
    lost = (encode(StartMeasurement()), wire(Reply(Command.START_MEASUREMENT, 37)))
    script = ScriptedTransport([*setup_steps(), lost, lost, lost])
    with expected_protocol(script, retries=2, relock_wait=0.0, find_reflector=False, birdbath=False) as t:
        t.connect()
        with pytest.raises(Unreachable, match="no valid point after 3 attempts"):
            t.measure()


def test_not_initialised_answer_reconnects_and_sets_up_again() -> None:
    first = ScriptedTransport([*setup_steps(), (encode(StartMeasurement()), wire(Reply(49, 39)))])
    second = ScriptedTransport([*setup_steps(), measurement(result(1.0, 1.0, 1.0))])
    with expected_protocol(first, second) as t:
        t.connect()
        assert t.measure()[0].position == (1.0, 1.0, 1.0)
        assert first.closed and t.events["reconnects"] == 1


def test_connection_dropped_mid_measurement_is_reconnected() -> None:
    first = Closing([*setup_steps(), (encode(StartMeasurement()), wire(Reply(49, 0), StatusChange(26)))])
    second = ScriptedTransport([*setup_steps(), measurement(result(2.0, 0.0, 0.0))])
    with expected_protocol(first, second) as t:
        t.connect()
        assert t.measure()[0].position == (2.0, 0.0, 0.0)


def test_corrupt_bytes_drop_the_link_and_the_measurement_is_retried() -> None:
    garbage = bytes.fromhex("03000000" "00000000")  # a size smaller than the header: unframeable
    first = ScriptedTransport([*setup_steps(), (encode(StartMeasurement()), wire(Reply(49, 0)) + garbage)])
    second = ScriptedTransport([*setup_steps(), measurement(result(2.0, 1.0, 0.0))])
    with expected_protocol(first, second) as t:
        t.connect()
        assert t.measure()[0].position == (2.0, 1.0, 0.0)


def test_silent_tracker_times_out_within_the_configured_time() -> None:
    script = ScriptedTransport([(encode(Initialize()), None)])
    with expected_protocol(script, initialize_timeout=0.3) as t:
        start = time.monotonic()
        with pytest.raises(DeviceTimeout):
            t.connect()
        assert time.monotonic() - start < 0.6


def test_silent_measurement_times_out() -> None:
    script = ScriptedTransport([*setup_steps(100), (encode(StartMeasurement()), ok(49))])
    with expected_protocol(script, timeout=0.2, measure_time=0.1) as t:
        t.connect()
        start = time.monotonic()
        with pytest.raises(DeviceTimeout):
            t.measure()
        assert 0.25 <= time.monotonic() - start < 0.6


def test_refused_setup_command_is_a_device_fault() -> None:
    steps = setup_steps()[:2] + [(encode(SetCoordinateSystemType(0)), wire(Reply(26, 2)))]
    with expected_protocol(ScriptedTransport(steps)) as t, \
            pytest.raises(DeviceFault, match="NOT_IMPLEMENTED"):
        t.connect()


def test_units_are_verified_after_setting_them() -> None:
    steps = setup_steps()[:6] + [(encode(GetUnits()), wire(Reply(Command.GET_UNITS, 0, Units())))]
    with expected_protocol(ScriptedTransport(steps)) as t, pytest.raises(DeviceFault, match="units"):
        t.connect()


def test_only_its_own_marker_and_only_when_connected() -> None:
    with expected_protocol() as t:
        with pytest.raises(NotConnected):
            t.measure()
        with pytest.raises(NotSupported):
            t.measure(["smr1", "smr2"])
        assert t.status().state == "disconnected"


def test_setunits_bytes_pin_the_unit_enums() -> None:
    assert encode(SetUnits(UNITS)) == bytes.fromhex("20000000" "00000000" "05000000") + bytes(20)
    assert encode(SetUnits(Units(1, 1, 0, 0, 0)))[12:20] == bytes.fromhex("01000000" "01000000")
