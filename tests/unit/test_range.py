"""DISTANCE_SENSOR: a rangefinder's readings, as the autopilot layer keeps them."""

from __future__ import annotations

from typing import Any

import pytest

from companion.link.autopilot import RANGE_LOOKS_DOWN, MavlinkAutopilot, range_sample
from companion.link.mavlink import MavlinkConnection, dialect


def _fields(**over: Any) -> dict[str, Any]:
    # as pymavlink's to_dict() and MAVSDK's fields_json give them: distances in cm
    msg = dialect.MAVLink_distance_sensor_message(
        1000, 20, 4000, 523, dialect.MAV_DISTANCE_SENSOR_LASER, 0, RANGE_LOOKS_DOWN, 0
    )
    return {**msg.to_dict(), **over}


def test_a_reading_in_metres_inside_its_sensor_range() -> None:
    r = range_sample(12.5, _fields())
    assert r is not None
    assert (r.t_s, r.distance_m, r.min_distance_m, r.max_distance_m) == (12.5, 5.23, 0.2, 40.0)
    assert r.orientation == RANGE_LOOKS_DOWN and r.sensor_id == 0
    assert r.variance_m2 is None  # 0: unknown
    assert range_sample(0.0, _fields(covariance=255)).variance_m2 is None  # type: ignore[union-attr]
    assert range_sample(0.0, _fields(covariance=4)).variance_m2 == pytest.approx(4e-4)  # type: ignore[union-attr]


@pytest.mark.parametrize(
    "over",
    [
        {"current_distance": 19},  # under its minimum: nothing in range (0 on the ground)
        {"current_distance": 4001},  # over its maximum
        {"signal_quality": 1},  # the sensor says the reading is invalid
    ],
)
def test_a_message_that_holds_no_measurement_is_none(over: dict[str, Any]) -> None:
    assert range_sample(0.0, _fields(**over)) is None


def test_the_backend_keeps_the_latest_reading_of_its_downward_rangefinder() -> None:
    ap = MavlinkAutopilot(MavlinkConnection("udpin:127.0.0.1:0"))
    ap._add_range(1.0, _fields())
    assert ap.range is not None and ap.range.distance_m == 5.23
    # an obstacle sensor looking forward is not the height: not kept, not counted
    ap._add_range(1.1, _fields(orientation=dialect.MAV_SENSOR_ROTATION_NONE, current_distance=90))
    assert ap.range.t_s == 1.0 and ap.health.range_samples == 1
    # out of range: counted, the last reading kept (its time says how old it is)
    ap._add_range(1.2, _fields(current_distance=0))
    assert ap.range.t_s == 1.0 and ap.health.ranges_out_of_range == 1
    # a second downward sensor: counted apart, not merged into the first one's readings
    ap._add_range(1.25, _fields(id=1, current_distance=700))
    assert ap.range.distance_m == 5.23 and ap.health.ranges_other_sensors == 1
    # an older reading, however much older, is out of order: counted apart from the
    # attitude's and position's (after a reboot the clock mapping starts again from our time,
    # so a new boot's readings are not older)
    for t_s in (0.9, 0.1):
        ap._add_range(t_s, _fields(current_distance=300))
    assert ap.range.distance_m == 5.23 and ap.health.ranges_out_of_order == 2
    assert ap.health.samples_out_of_order == 0
    ap._add_range(1.3, _fields(current_distance=300))
    assert ap.range.distance_m == 3.0 and ap.health.range_samples == 2
