"""Typed, frozen messages that flow between the stages (README, "Layout").

Times are seconds on the companion's monotonic clock. Samples (`AttitudeSample`,
`PositionSample`, `RangeSample`) carry their measurement time; a `Detection` or `TargetFix`
is part of one frame's result and carries no time itself: the frame's capture time travels
with it (as `TargetObservation.t_capture_s` on the way to the autopilot). Quaternions are
scalar-first (w, x, y, z). Vectors are numpy arrays of shape (3,), covariances (3, 3), in the
frame their name gives.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """Vehicle attitude at time `t_s`: the rotation from body FRD axes to local NED axes."""

    t_s: float
    q_body_to_ned: tuple[float, float, float, float]

    @property
    def rotation(self) -> Rotation:
        """The attitude as a scipy `Rotation` (body FRD -> NED)."""
        return Rotation.from_quat(self.q_body_to_ned, scalar_first=True)


@dataclass(frozen=True, slots=True)
class PositionSample:
    """Vehicle position (and velocity) at time `t_s` in the EKF's local NED frame."""

    t_s: float
    p_ned_m: tuple[float, float, float]
    v_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class RangeSample:
    """A rangefinder's reading at time `t_s` (MAVLink DISTANCE_SENSOR): `distance_m` along the
    sensor's axis, which `orientation` gives (MAV_SENSOR_ORIENTATION; 25, PITCH_270, looks
    down), inside the sensor's `min_distance_m` .. `max_distance_m`; `variance_m2` None where
    the sensor gives none (0 or 255 cm^2 in the message: PX4 clamps larger variances to
    255, so None may also mean a sigma of 16 cm or more)."""

    t_s: float
    distance_m: float
    min_distance_m: float
    max_distance_m: float
    orientation: int
    sensor_id: int = 0
    variance_m2: float | None = None


@dataclass(frozen=True, slots=True, eq=False)
class TargetFix:
    """One localization of the pad from one frame.

    `p_ned` is the vector from the camera's optical centre to the pad centre, in NED axes,
    metres; `cov_ned` its covariance (m^2) propagated from the configured pixel noise.
    `residual` is the solver's residual: for `tangent` the misfit of its edge planes, metres;
    for `paper` the norm of its five dimensionless equations (about 1e-15 where it converged);
    0 for `corners` (closed form); for `outline` the fitted ellipse's radii in the pad plane
    as `|r1 - r2| / (r1 + r2)` (0 for a circle under the given attitude). `edges_used` names
    the box edges that entered the solve.
    """

    p_ned: FloatArray
    cov_ned: FloatArray
    residual: float
    method: str
    edges_used: tuple[str, ...] = field(default=())

    @property
    def range_m(self) -> float:
        """Distance from the camera to the pad centre, metres."""
        return float(np.linalg.norm(self.p_ned))


@dataclass(frozen=True, slots=True)
class Detection:
    """One helipad found by the detector in one frame.

    `bbox` is `(x1, y1, x2, y2)` in the input image's pixels (clipped to the image), `score`
    the detector's confidence in [0, 1] (objectness times class probability; where the box
    refiner verifies, the geometric mean of that and its pad probability), `class_id` and
    `label` the class. A detection is part of its frame's result and carries no time itself:
    the frame's capture time travels with the list it belongs to.
    """

    bbox: tuple[float, float, float, float]
    score: float
    class_id: int = 0
    label: str = "helipad"

    @property
    def width_px(self) -> float:
        """Box width, pixels."""
        return self.bbox[2] - self.bbox[0]

    @property
    def height_px(self) -> float:
        """Box height, pixels."""
        return self.bbox[3] - self.bbox[1]

    @property
    def centre_px(self) -> tuple[float, float]:
        """Box centre, pixels."""
        return ((self.bbox[0] + self.bbox[2]) / 2.0, (self.bbox[1] + self.bbox[3]) / 2.0)
