"""What the joint motion limiter's two policies share (paper sections 4.3-4.7 and 6).

`PredictiveLimiter` (predictive_limiter.py) is handed the Cartesian motion state and the joint
values every step and returns the set speed of the next one; the rule that decides it is a
`LimiterPolicy`: the predictive one (predictive_limiter.py) or the paper's rule taken literally
(paper_limiter.py). Both plan against the joints' `JointLimits`, are tuned by `LimiterSettings`
and say which limit holds the speed back in the `Binding` they are given.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Protocol

from printserver.config import JointConfig
from printserver.motion.soft_limits import soft_range


class LimiterMode(str, Enum):
    PREDICTIVE = "predictive"
    PAPER = "paper"


class LimitKind(str, Enum):
    POSITION = "position"
    VELOCITY = "velocity"
    ACCELERATION = "acceleration"


@dataclass(frozen=True, slots=True)
class JointLimits:
    """One joint's limits as the limiter plans against them: position range already narrowed."""

    name: str
    lower: float  # -inf for an unlimited axis
    upper: float  # +inf for an unlimited axis
    velocity: float
    acceleration: float

    @classmethod
    def from_config(cls, joint: JointConfig, soft_buffer: float = 0.0) -> JointLimits:
        lo, hi = soft_range(joint.lower, joint.upper, soft_buffer, joint.name)
        return cls(joint.name, lo, hi, joint.velocity, joint.acceleration)


@dataclass(frozen=True, slots=True)
class LimiterSettings:
    """Tuning of both policies; the defaults are the ones the tests and the benchmark use."""

    spacing_d: float = 1.0  # mm of path between the stored samples of the s-fit ...
    first_spacing_d: float = 1e-3  # ... and between the first two, for a fit from the start
    speed_margin: float = 0.99  # fraction of each joint speed limit planned for
    accel_margin: float = 0.92  # fraction of each joint acceleration limit planned for
    curvature_share: float = 0.8  # of the acceleration limit, the part q'' v^2 may take
    brake_share: float = 0.6  # of the Cartesian acceleration, the braking assumed in plans
    react_steps: float = 2.0  # steps of delay before the S-curve follows a new set speed
    horizon_points: int = 5  # predicted points over the stopping distance
    horizon_max_d: float = 400.0  # mm; beyond this a quadratic extrapolation means nothing
    stop_margin_d: float = 0.3  # mm of path kept before a predicted position crossing
    stop_margin_t: float = 0.002  # s of travel at the present speed kept before it, too
    stop_trust: float = 1.0  # share of the predicted distance to a crossing planned with
    stop_accel_share: float = 0.9  # of the deceleration the joints allow, what a position stop plans with
    release_share: float = 0.5  # a latched stop is released when it needs less than this share of the room
    trend_pull: float = 0.3  # the most the curvature trend may pull a predicted crossing in (share)
    final_share: float = 0.5  # of the headroom at a path cap, what the S-curve's final slowdown may take
    fall_share: float = 0.5  # of the tangential headroom, the least deceleration planned coming down
    hysteresis: float = 0.02  # relative release band before a new pulse is counted ...
    release_band: float = 1e-3  # ... and how close to the desired speed counts as released
    preview_merge: float = 1.05  # neighbouring preview intervals whose caps differ less share one
    accel_floor: float = 0.01  # of the Cartesian acceleration, the least planned with ...
    tangential_floor: float = 0.5  # ... unless the joints' tangential headroom, this share of it, is less
    # Paper mode (sections 4.5, 4.7): time-to-limit scale factors.
    paper_speed_scale: float = 1.5
    paper_accel_scale: float = 3.0


@dataclass(slots=True)
class Binding:
    """The limit holding the set speed back on the last step: its kind (None: none, or the path's
    own cap) and the joint's index."""

    kind: LimitKind | None = None
    joint: int = -1


class LimiterPolicy(Protocol):
    """The rule that decides each step's set speed; it writes what binds into its `Binding`."""

    position_hold: bool  # the speed is held at zero before a position limit

    def decide(self, s: float, v: float, a: float, q: Sequence[float], v_desired: float) -> float:
        """The set speed for the next step, from the state reached this step (s mm, v mm/s,
        a mm/s^2) and the joint values there."""
        ...

    def forget(self) -> None:
        """Drop the history: after a standstill the path may leave in a new direction."""
        ...
