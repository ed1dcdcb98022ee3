"""Typed, frozen messages that flow between the stages (see DESIGN.md, "Data flow").

Every message carries the capture time of the frame (or the measurement time of the sample) it
came from, in seconds on the companion's monotonic clock. Quaternions are scalar-first
(w, x, y, z). Vectors are numpy arrays of shape (3,), covariances (3, 3), in the frame their
name gives.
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


@dataclass(frozen=True, slots=True, eq=False)
class TargetFix:
    """One localization of the pad from one frame.

    `p_ned` is the vector from the camera's optical centre to the pad centre, in NED axes,
    metres; `cov_ned` its covariance (m^2) propagated from the configured pixel noise.
    `residual` is the solver's residual (metres for box methods, the conic's normalised
    algebraic residual for `outline`). `edges_used` names the box edges that entered the solve.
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
