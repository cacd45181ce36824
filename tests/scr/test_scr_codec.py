"""The SCR codec: exact bytes, sloppy and hostile input, round trips."""

import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kerb.scr import codec
from kerb.sim.scr_fields import FIELDS, GYM_TORCS_TRACK_ANGLES_DEG, N_SENSORS, SLICES


def simple_row() -> np.ndarray:
    row = np.zeros(N_SENSORS)
    row[SLICES["angle"]] = 0.5
    row[SLICES["curLapTime"]] = 12.34
    row[SLICES["fuel"]] = 94
    row[SLICES["gear"]] = 3
    row[SLICES["opponents"]] = 200
    row[SLICES["racePos"]] = 1
    row[SLICES["rpm"]] = 6543.21
    row[SLICES["speedX"]] = 88.123456789
    row[SLICES["track"]] = np.arange(19) + 0.25
    row[SLICES["trackPos"]] = -0.125
    row[SLICES["wheelSpinVel"]] = [81.5, 81.5, 80.25, 80.25]
    row[SLICES["z"]] = 0.33
    row[SLICES["focus"]] = -1
    return row


def test_format_sensors_exact_bytes() -> None:
    msg = codec.format_sensors(simple_row())
    assert msg.startswith(
        b"(angle 0.5)(curLapTime 12.34)(damage 0)(distFromStart 0)(distRaced 0)(fuel 94)"
        b"(gear 3)(lastLapTime 0)(opponents 200 200 "
    )
    assert b"(racePos 1)(rpm 6543.21)(speedX 88.12346)(speedY 0)(speedZ 0)(track 0.25 1.25 " in msg
    assert msg.endswith(
        b"18.25)(trackPos -0.125)(wheelSpinVel 81.5 81.5 80.25 80.25)(z 0.33)"
        b"(focus -1 -1 -1 -1 -1)\x00"
    )
    names = re.findall(rb"\((\w+)", msg)
    assert [n.decode() for n in names] == [name for name, _ in FIELDS]
    assert len(msg) < codec.MAX_DATAGRAM


def test_tiny_magnitudes_and_negative_zero_are_written_as_zero() -> None:
    """A car at rest in the simulator decays to speeds like 7.39e-176 km/h: written as 0."""
    row = simple_row()
    row[SLICES["speedX"]] = 7.39e-176
    row[SLICES["speedY"]] = -2.5e-310  # a denormal
    row[SLICES["speedZ"]] = -0.0
    row[SLICES["angle"]] = 9.9e-13
    row[SLICES["wheelSpinVel"]] = [1e-12, -1e-12, 1.5e-5, -3e-200]
    msg = codec.format_sensors(row)
    assert b"(angle 0)" in msg
    assert b"(speedX 0)(speedY 0)(speedZ 0)" in msg
    assert b"(wheelSpinVel 1e-12 -1e-12 1.5e-05 0)" in msg  # the limit itself is kept
    assert b"-0)" not in msg and b"-0 " not in msg


def test_sensor_round_trip_keeps_seven_digits() -> None:
    row = simple_row()
    parsed, report = codec.parse_sensors(codec.format_sensors(row))
    assert report.clean and report.groups == len(FIELDS)
    np.testing.assert_allclose(parsed, row, rtol=5e-7, atol=0)
    assert parsed[SLICES["speedX"]][0] == 88.12346


def test_long_rows_drop_digits_to_fit_and_explicit_digits_must_fit() -> None:
    row = np.full(N_SENSORS, -1.2345678901e-5)
    with pytest.raises(codec.SCRError, match="over 1000"):
        codec.format_sensors(row, digits=7)
    msg = codec.format_sensors(row)
    assert len(msg) <= codec.MAX_DATAGRAM
    parsed, report = codec.parse_sensors(msg)
    assert report.malformed == 0 and report.unknown == 0
    free = np.ones(N_SENSORS, bool)
    for name in ("angle", "gear", "opponents", "racePos", "track", "focus"):
        free[SLICES[name]] = False
    np.testing.assert_allclose(parsed[free], row[free], rtol=5e-3)  # 3 digits fit
    with pytest.raises(codec.SCRError, match="79 values"):
        codec.format_sensors(np.zeros(78))


def test_parse_sensors_is_tolerant_and_counts() -> None:
    msg = (
        b"  (angle   0.25 )(speedX 100)(bogus 1 2)(wings 3)(trackPos 0.1 0.2)(rpm abc)"
        b"(track " + b" ".join([b"250"] * 19) + b")()junk(gear 9)\x00\x00 \n"
    )
    row, report = codec.parse_sensors(msg)
    assert row[SLICES["angle"]][0] == 0.25
    assert row[SLICES["speedX"]][0] == 100.0
    assert report.unknown == 2 and report.unknown_names == ("bogus", "wings")
    assert report.malformed == 3  # trackPos with 2 values, rpm non-numeric, an empty group
    assert report.stray == 4  # "junk"
    assert report.clipped == 20  # 19 ranges over 200 m, gear 9
    np.testing.assert_array_equal(row[SLICES["track"]], 200.0)
    assert row[SLICES["gear"]][0] == 6.0
    assert row[SLICES["trackPos"]][0] == 0.0  # malformed: the default
    np.testing.assert_array_equal(row[SLICES["focus"]], -1.0)
    np.testing.assert_array_equal(row[SLICES["opponents"]], 200.0)
    assert "trackPos" in report.missing and "angle" not in report.missing
    assert report.groups == 4


def test_oversized_datagram_is_an_scr_error() -> None:
    with pytest.raises(codec.SCRError, match="1001 bytes exceeds the protocol's 1000"):
        codec.parse_sensors(b"(" + b"a" * 999 + b")")
    with pytest.raises(codec.SCRError):
        codec.parse_actions("x" * 1500)
    assert isinstance(codec.SCRError("x"), ValueError)


def test_parse_actions_of_the_python_client() -> None:
    msg = (
        b"(accel 0.500)(brake 0.000)(gear 2.000)(steer -0.250)(clutch 0.000)(focus 0.000)"
        b"(meta 0.000)"
    )
    assert codec.parse_actions(msg) == codec.Actions(0.5, 0.0, 2, -0.25, 0.0, 0.0, 0)
    assert codec.parse_actions(b"(meta 1.000)").meta == 1
    assert codec.parse_actions(b"(meta 1)\x00").meta == 1
    assert codec.parse_actions(b"") == codec.Actions()
    assert codec.Actions() == codec.Actions(0.0, 0.0, 1, 0.0, 0.0, 0.0, 0)


@pytest.mark.parametrize(
    ("text", "meta"),
    [
        (b"(meta 1)", 1), (b"(meta 1.000)", 1), (b"(meta 1.0000000)", 1), (b"(meta 1e0)", 1),
        (b"(meta 0.000)", 0), (b"(meta 0.500)", 0), (b"(meta 0.700)", 0), (b"(meta 0.999)", 0),
        (b"(meta 1.001)", 0), (b"(meta 2.000)", 0), (b"(meta -1)", 0), (b"", 0),
    ],
)  # fmt: skip
def test_meta_restarts_only_when_it_equals_1(text: bytes, meta: int) -> None:
    """TORCS's scr_server restarts the race on meta == 1 only (not on any value >= 0.5)."""
    assert codec.parse_actions(b"(accel 0.500)" + text).meta == meta


def test_focus_with_several_values_reads_the_first_as_torcs() -> None:
    """snakeoil3 sends ``(focus -90 -45 0 45 90)``; TORCS's parser reads the first value."""
    acts, report = codec.parse_actions_with_report(
        b"(accel 0.100)(focus -90 -45 0 45 90)(meta 0.000)"
    )
    assert acts.focus == -90.0 and acts.accel == 0.1
    assert report.malformed == 0 and report.groups == 3
    acts, report = codec.parse_actions_with_report(b"(focus 30.000 x)(steer 0.5)")
    assert acts.focus == 30.0 and report.malformed == 0
    acts, report = codec.parse_actions_with_report(b"(focus)(focus abc 1)")
    assert acts.focus == codec.Actions().focus and report.malformed == 2


def test_parse_actions_clips_and_skips() -> None:
    acts, report = codec.parse_actions_with_report(
        b"( accel  1.5 )(steer -3)(gear 7.4)(brake nan)(clutch 0.1 0.2)(focus 120)(turbo 1)"
    )
    assert acts == codec.Actions(accel=1.0, brake=0.0, gear=6, steer=-1.0, focus=120.0)
    assert report.clipped == 3 and report.malformed == 2 and report.unknown == 1
    assert report.missing == ("brake", "clutch", "meta")
    assert codec.parse_actions(b"(gear -1.000)(steer 1e-3)") == codec.Actions(gear=-1, steer=0.001)


def test_format_actions_exact_bytes() -> None:
    acts = codec.Actions(accel=0.25, brake=0.0, gear=3, steer=-0.1234, clutch=0.0, focus=-90)
    assert codec.format_actions(acts) == (
        b"(accel 0.250)(brake 0.000)(gear 3.000)(steer -0.123)(clutch 0.000)(focus -90.000)"
        b"(meta 0.000)"
    )


def test_handshake_messages() -> None:
    assert codec.format_init(GYM_TORCS_TRACK_ANGLES_DEG) == (
        b"SCR(init -45 -19 -12 -7 -4 -2.5 -1.7 -1 -0.5 0 0.5 1 1.7 2.5 4 7 12 19 45)"
    )
    python_client = b"SCR(init -45 -19 -12 -7 -4 -2.5 -1.7 -1 -.5 0 .5 1 1.7 2.5 4 7 12 19 45)"
    assert codec.parse_init(python_client) == ("SCR", tuple(map(float, GYM_TORCS_TRACK_ANGLES_DEG)))
    default = tuple(float(a) for a in range(-90, 91, 10))
    assert codec.parse_init(b"SCR") == ("SCR", default)
    assert codec.parse_init(b"SCR(init 1 2 3)") == ("SCR", default)
    assert codec.parse_init(b"bot7(init " + b"x " * 19 + b")") == ("bot7", default)
    assert codec.is_init(python_client) and not codec.is_init(b"(accel 1)")
    assert codec.is_init(b"championship(init 0)", "championship")
    with pytest.raises(codec.SCRError, match="19 finite"):
        codec.format_init([0.0] * 18)
    with pytest.raises(codec.SCRError, match="client id"):
        codec.format_init(GYM_TORCS_TRACK_ANGLES_DEG, id="a b")


def test_control_messages() -> None:
    assert codec.control_message(codec.IDENTIFIED + b"\x00") == "identified"
    assert codec.control_message(b"***restart***  \n") == "restart"
    assert codec.control_message("***shutdown***") == "shutdown"
    assert codec.control_message(b"(angle 0)") is None


# --- properties ----------------------------------------------------------------------------

RANGES = {
    "angle": (-math.pi, math.pi),
    "gear": (-1, 6),
    "opponents": (0.0, 200.0),
    "racePos": (1, 10),
    "track": (-1.0, 200.0),
    "focus": (-1.0, 200.0),
    "trackPos": (-3.0, 3.0),
}


@st.composite
def sensor_rows(draw: st.DrawFn) -> np.ndarray:
    row = np.zeros(N_SENSORS)
    for name, size in FIELDS:
        lo, hi = RANGES.get(name, (-2e4, 2e4))
        if name in ("gear", "racePos"):
            values = [float(draw(st.integers(lo, hi)))]
        else:
            elem = st.floats(lo, hi, allow_nan=False, allow_infinity=False)
            values = draw(st.lists(elem, min_size=size, max_size=size))
        row[SLICES[name]] = values
    return row


@settings(max_examples=150, deadline=None)
@given(sensor_rows())
def test_sensor_rows_round_trip(row: np.ndarray) -> None:
    msg = codec.format_sensors(row)
    assert len(msg) <= codec.MAX_DATAGRAM and msg.endswith(b")\x00")
    parsed, report = codec.parse_sensors(msg)
    assert report.malformed == 0 and report.unknown == 0 and not report.missing
    try:
        codec.format_sensors(row, digits=7)
        rtol = 5e-7
    except codec.SCRError:
        rtol = 5e-6
    np.testing.assert_allclose(parsed, row, rtol=rtol, atol=codec.SENSOR_ZERO_BELOW)
    tiny = (row != 0) & (np.abs(row) < codec.SENSOR_ZERO_BELOW)
    assert np.all(parsed[tiny] == 0.0)


unit = st.floats(0.0, 1.0)


@settings(max_examples=150, deadline=None)
@given(
    unit, unit, st.integers(-1, 6), st.floats(-1.0, 1.0), unit, st.floats(-90.0, 90.0),
    st.integers(0, 1),
)  # fmt: skip
def test_actions_round_trip(accel, brake, gear, steer, clutch, focus, meta) -> None:  # noqa: ANN001
    acts = codec.Actions(accel, brake, gear, steer, clutch, focus, meta)
    back = codec.parse_actions(codec.format_actions(acts))
    assert (back.gear, back.meta) == (gear, meta)
    for name in ("accel", "brake", "steer", "clutch", "focus"):
        assert abs(getattr(back, name) - getattr(acts, name)) <= 5e-4 + 1e-12


NAMES = [name for name, _ in FIELDS] + ["accel", "steer", "gear", "meta", "init", "SCR"]
tokens = st.one_of(
    st.sampled_from(NAMES),
    st.sampled_from(["(", ")", " ", "\x00", "-", ".", "e", "1e999", "nan", "-.5", "3.000"]),
    st.text(max_size=6),
    st.floats().map(repr),
)
messages = st.one_of(
    st.binary(max_size=1100),
    st.lists(tokens, max_size=60).map("".join),
)


@settings(max_examples=300, deadline=None)
@given(messages)
def test_parsers_never_raise_anything_but_scr_error(data: bytes | str) -> None:
    raw = data.encode("utf-8", "replace") if isinstance(data, str) else data
    for parse in (
        codec.parse_sensors,
        codec.parse_actions,
        codec.parse_init,
        codec.control_message,
        codec.is_init,
    ):
        try:
            parse(data)
        except codec.SCRError:
            assert len(raw) > codec.MAX_DATAGRAM
    if len(raw) <= codec.MAX_DATAGRAM:
        row, _ = codec.parse_sensors(data)
        assert row.shape == (N_SENSORS,) and np.all(np.isfinite(row))
        acts = codec.parse_actions(data)
        assert 0 <= acts.accel <= 1 and -1 <= acts.steer <= 1 and -1 <= acts.gear <= 6
