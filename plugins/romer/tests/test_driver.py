"""RomerArm against scripted byte exchanges (pymeasure's ``expected_protocol`` shape).

Each test scripts the exact bytes the driver must write and what the arm answers; the fake port
fails on any unexpected write and the test checks every scripted byte was consumed.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest
from calsvc_protocols.romer import ProbeInfo, encode
from calsvc_romer import RomerArm, RomerConfig
from calsvc_romer.link import Link
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from calsvc.errors import DeviceError, DeviceFault, DeviceTimeout, NotConnected, NotSupported, ProtocolError, Unreachable
from calsvc.plugins import Instrument
from calsvc.testing import ScriptedSerial, expected_serial

IDN = b"$IDN*5E\r\n"
PRB = b"$PRB*CB\r\n"
PNT = b"$PNT*02\r\n"
IDENTITY = b"$IDN,ROMER,Absolute Arm 7525,RA7-0042,2.1.0*0E\r\n"
PROBE = b"$PRB,RUBY-6,6.000,0.087,1*FD\r\n"
POINT1 = b"$PNT,1,905.4556,-285.6636,1187.1188,12.500,0,H*B7\r\n"
POINT2 = b"$PNT,2,905.4601,-285.6612,1187.1201,12.750,0,H*38\r\n"
CONNECT = [(IDN, IDENTITY), (PRB, PROBE)]


def ScriptedPort(script: list[tuple[bytes, bytes]]) -> ScriptedSerial:  # noqa: N802
    """A serial port replaying (expected write, reply) pairs, 7 bytes per read (calsvc.testing)."""
    return ScriptedSerial(script, chunk=7)


@contextmanager
def expected_protocol(script: list[tuple[bytes, bytes]], connect: bool = True,
                      **config: Any) -> Iterator[RomerArm]:
    config.setdefault("timeout", 0.1)
    with expected_serial(lambda port: RomerArm(RomerConfig(port="scripted", **config), opener=lambda _cfg: port),
                         (CONNECT if connect else []) + script, chunk=7) as arm:
        if connect:
            arm.connect()
        yield arm


def test_connect_reads_identity_and_probe() -> None:
    with expected_protocol([]) as arm:
        assert arm.info.vendor == "ROMER" and arm.info.model == "Absolute Arm 7525"
        assert (arm.info.serial, arm.info.firmware) == ("RA7-0042", "2.1.0")
        assert arm.probe is not None and arm.probe.diameter_mm == 6.0
        assert arm.sigma == pytest.approx(0.0435e-3)  # 0.087 mm stated accuracy, k = 2
        assert arm.status().state == "ready"
        assert isinstance(arm, Instrument)


def test_measure_gives_metres_in_the_arm_frame() -> None:
    with expected_protocol([(PNT, POINT1)]) as arm:
        before = time.time()
        (m,) = arm.measure()
        assert m.marker == "tcp"
        assert m.position == pytest.approx((0.9054556, -0.2856636, 1.1871188), abs=1e-12)
        assert m.uncertainty == pytest.approx(0.0435e-3)
        assert before <= m.timestamp <= time.time()
        assert arm.last_point is not None and arm.last_point.point_id == 1


def test_one_point_per_requested_marker() -> None:
    with expected_protocol([(PNT, POINT1), (PNT, POINT2)]) as arm:
        first, second = arm.measure(["tcp", "tcp"])
        assert first.position != second.position


def test_marker_name_comes_from_config_and_others_are_refused_before_sending() -> None:
    with expected_protocol([(PNT, POINT1)], marker="sphere") as arm:
        with pytest.raises(NotSupported, match="sphere"):
            arm.measure(["tcp"])
        assert arm.measure(["sphere"])[0].marker == "sphere"


def test_coverage_factor_and_accuracy_override() -> None:
    with expected_protocol([(PNT, POINT1)], coverage_factor=3.0, accuracy_mm=0.03) as arm:
        assert arm.measure()[0].uncertainty == pytest.approx(0.01e-3)


def test_checksum_corrupted_reply_is_rejected_and_requested_again() -> None:
    corrupted = POINT1.replace(b"905.4556", b"905.4557")  # one digit off: the CRC no longer matches
    with expected_protocol([(PNT, corrupted), (PNT, POINT2)]) as arm:
        (m,) = arm.measure()
        assert m.position[0] == pytest.approx(0.9054601)  # the re-requested point, never the corrupt one
        assert arm.status().extra["resends"] == 1.0
        assert arm.status().extra["bad_lines"] == 1.0


def test_truncated_reply_is_rejected_and_requested_again() -> None:
    with expected_protocol([(PNT, POINT1[:20]), (PNT, POINT2)]) as arm:
        assert arm.measure()[0].position[0] == pytest.approx(0.9054601)


def test_reply_cut_short_by_the_next_line_is_skipped_for_the_complete_one() -> None:
    with expected_protocol([(PNT, POINT1[:20] + POINT2)], retries=0) as arm:
        assert arm.measure()[0].position[0] == pytest.approx(0.9054601)
        assert arm.status().extra["bad_lines"] == 1.0


def test_arm_side_checksum_error_makes_the_driver_send_again() -> None:
    with expected_protocol([(PNT, b"$ERR,03,,checksum error*28\r\n"), (PNT, POINT1)]) as arm:
        assert arm.measure()[0].position[2] == pytest.approx(1.1871188)


def test_stale_streamed_and_button_points_are_skipped() -> None:
    stream = b"$PNT,3,1.0000,2.0000,3.0000,13.000,0,S*AE\r\n"
    button = b"$PNT,5,0.0000,0.0000,0.0000,14.000,1,B*A1\r\n"
    with expected_protocol([(PNT, stream + button + POINT1)]) as arm:
        assert arm.measure()[0].position[0] == pytest.approx(0.9054556)


def test_out_of_reach_raises_unreachable_without_retrying() -> None:
    with (
        expected_protocol([(PNT, b"$ERR,01,PNT,out of reach*75\r\n")]) as arm,
        pytest.raises(Unreachable, match="out of reach"),
    ):
        arm.measure()


def test_uncalibrated_probe_is_a_device_fault() -> None:
    uncal = b"$PRB,RUBY-6,6.000,0.087,0*FA\r\n"
    script = [(IDN, IDENTITY), (PRB, uncal), (PNT, b"$ERR,02,PNT,probe not calibrated*43\r\n")]
    with expected_protocol(script, connect=False) as arm:
        arm.connect()
        assert arm.status().state == "fault"
        with pytest.raises(DeviceFault, match="not calibrated"):
            arm.measure()


def test_unknown_command_reply_is_a_protocol_error() -> None:
    with (
        expected_protocol([(PNT, b"$ERR,04,,unknown command XYZ*71\r\n")]) as arm,
        pytest.raises(ProtocolError, match="unknown command"),
    ):
        arm.measure()


def test_silent_arm_times_out_within_the_configured_time() -> None:
    with expected_protocol([(PNT, b"")] * 3, timeout=0.1, retries=2) as arm:
        start = time.monotonic()
        with pytest.raises(DeviceTimeout, match="no reply"):
            arm.measure()
        elapsed = time.monotonic() - start
        assert 0.3 - 0.02 <= elapsed <= 0.3 + 0.25  # timeout x (retries + 1), plus scheduling slack


def test_garbage_only_ends_in_protocol_error_after_the_retries() -> None:
    with (
        expected_protocol([(PNT, b"\x00\xff garbage\r\n")] * 2, retries=1) as arm,
        pytest.raises(ProtocolError, match="2 attempt"),
    ):
        arm.measure()


def test_streaming_exchange() -> None:
    s1 = b"$PNT,3,1.0000,2.0000,3.0000,13.000,0,S*AE\r\n"
    s2 = b"$PNT,4,1.1000,2.0000,3.0000,13.100,0,S*0A\r\n"
    script = [(b"$STR,10.00*D7\r\n", b"$ACK,STR*BE\r\n" + s1 + s2), (b"$STP*76\r\n", b"$ACK,STP*B0\r\n")]
    with expected_protocol(script) as arm:
        arm.start_stream(10)
        assert arm.status().state == "busy"
        assert arm.read_stream().position == pytest.approx((0.001, 0.002, 0.003))
        assert arm.measure()[0].position == pytest.approx((0.0011, 0.002, 0.003))  # streamed
        arm.stop_stream()
        assert arm.status().state == "ready"


def test_connect_failure_closes_the_port() -> None:
    port = ScriptedPort([(IDN, b"")])
    arm = RomerArm(RomerConfig(port="scripted", timeout=0.05, retries=0), opener=lambda _cfg: port)
    with pytest.raises(DeviceTimeout):
        arm.connect()
    assert port.closed and arm.status().state == "disconnected"


def test_verbs_before_connect_raise_not_connected() -> None:
    with (
        expected_protocol([], connect=False) as arm,
        pytest.raises(NotConnected),
    ):
        arm.measure()


def test_close_closes_the_port() -> None:
    with expected_protocol([]) as arm:
        port = arm._link.port if arm._link else None
        arm.close()
        assert isinstance(port, ScriptedSerial) and port.closed
        assert arm.status().state == "disconnected"


def test_config_is_strict_and_documented() -> None:
    with pytest.raises(ValidationError):
        RomerConfig(port="/dev/ttyUSB0", prot="typo")  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        RomerConfig(timeout=0)
    schema = RomerConfig.model_json_schema()
    undocumented = [k for k, v in schema["properties"].items() if k != "driver" and not v.get("description")]
    assert not undocumented
    assert RomerConfig.model_validate({"driver": "romer"}).driver == "romer"


def test_nonexistent_port_is_reported_as_a_device_error() -> None:
    arm = RomerArm(RomerConfig(port="/dev/does-not-exist-romer", timeout=0.05))
    with pytest.raises(NotConnected, match="cannot open"):
        arm.connect()


class FailingPort(ScriptedSerial):
    def read(self, size: int = 1) -> bytes:
        raise OSError(5, "Input/output error")


def test_a_failing_serial_link_is_a_device_fault_not_a_raw_oserror() -> None:
    port = FailingPort([(IDN, b"")])
    arm = RomerArm(RomerConfig(port="scripted"), opener=lambda _cfg: port)
    with pytest.raises(DeviceFault, match="serial link failed"):
        arm.connect()
    assert port.closed


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=120), st.sampled_from([POINT1, b""]))
def test_any_reply_bytes_give_a_value_or_a_typed_error(noise: bytes, then: bytes) -> None:
    port = ScriptedPort([(PNT, noise + then)])
    arm = RomerArm(RomerConfig(port="scripted", timeout=0.02, retries=0), opener=lambda _cfg: port)
    arm._link = Link(port, 0.02, 0)  # connected without the identify exchange
    arm.probe = ProbeInfo("RUBY-6", 6.0, 0.087, True)
    try:
        (m,) = arm.measure()
    except DeviceError:
        return
    # the accepted point is exactly a complete, valid line the arm sent (normally the scripted one)
    assert arm.last_point is not None and encode(arm.last_point) in noise + then
    assert m.position == tuple(v / 1000.0 for v in (arm.last_point.x, arm.last_point.y, arm.last_point.z))
