"""The servo model of one simulated drive: a cascaded position / velocity loop on a rigid axis.

Everything is in encoder counts and seconds, as inside a real drive. Per bus cycle the loop runs
`substeps` times on a demand interpolated linearly between the cycle's targets (a CSP drive does
the same between sync events):

    v_cmd = clamp(v_ff + Kp * (demand - encoder), ±v_max)     position loop with velocity feed-forward
    a     = clamp(Kv * (v_cmd - v), ±a_max) + a_load           velocity loop, saturated (torque limit)
    v    += a h;  x += v h                                      rigid axis, semi-implicit Euler

The encoder reads floor(x), so the loop sees quantisation like a real one. A coasting (unpowered)
axis decays with a viscous time constant, until static friction holds it. `a_load` is an external load, used by the fault injector
to push an axis off its demand.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from printserver.drivers.bus.segment import AMAX, DEMAND, DEMAND_V, DT, KP, KV, LOAD_A, VMAX, H, V, X, slot

# counts/s: static friction holds an unpowered axis that crawls slower than this. Without it the
# viscous decay would run on through ever smaller speeds for minutes, and a machine left
# stopped after a fault would take that long to be exactly at rest (what an idle bus needs to
# stop computing its cycles one by one); the axis moves less than a millionth of a count meanwhile.
_STICTION_V = 1e-6


@dataclass(frozen=True, slots=True)
class ServoParams:
    position_gain: float  # Kp, 1/s
    velocity_gain: float  # Kv, 1/s
    velocity_limit: float  # counts/s
    accel_limit: float  # counts/s^2
    substeps: int = 2
    coast_time: float = 0.2  # s, viscous decay of an unpowered axis
    standstill_velocity: float = 100.0  # counts/s: below it (with no demand motion) the axis is at rest

    def __post_init__(self) -> None:
        for name in (
            "position_gain",
            "velocity_gain",
            "velocity_limit",
            "accel_limit",
            "coast_time",
            "standstill_velocity",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"servo {name} must be a positive finite number, got {v!r}")
        if self.substeps < 1:
            raise ValueError(f"servo substeps must be at least 1, got {self.substeps!r}")


class Servo:
    """One axis. `x`, `v` are the true position (counts) and speed; `demand` the position demand.

    They live in `store`, the axis's `DRIVE_F` slots of its segment (see `segment`), so that
    a compiled cycle of the whole segment can run the same loop as `track`."""

    __slots__ = ("_st", "_loop", "_kp", "_kv", "_vmax", "_amax", "_n", "_h", "_dt", "_coast", "_rest_v")

    def __init__(self, params: ServoParams, cycle_t: float, store: memoryview) -> None:
        self._st = store
        self._kp = params.position_gain
        self._kv = params.velocity_gain
        self._vmax = params.velocity_limit
        self._amax = params.accel_limit
        self._n = params.substeps
        self._dt = cycle_t
        self._h = cycle_t / params.substeps
        self._coast = params.coast_time
        self._rest_v = params.standstill_velocity
        # what `track` reads every cycle, in one load
        self._loop = (self._h, self._kp, self._kv, self._vmax, -self._vmax, self._amax, -self._amax, range(self._n))
        store[H], store[KP], store[KV], store[VMAX], store[AMAX], store[DT] = (
            self._h,
            self._kp,
            self._kv,
            self._vmax,
            self._amax,
            self._dt,
        )
        self.x = 0.0
        self.v = 0.0
        self.demand = 0.0
        self.demand_v = 0.0
        self.load_a = 0.0

    x = slot("_st", X)
    v = slot("_st", V)
    demand = slot("_st", DEMAND)
    demand_v = slot("_st", DEMAND_V)
    load_a = slot("_st", LOAD_A)

    def key(self) -> tuple[float, ...]:
        """The axis's state (its store's values), comparable with ==."""
        return tuple(self._st)

    @property
    def accel_limit(self) -> float:
        return self._amax

    @property
    def encoder(self) -> int:
        return math.floor(self.x)

    def align_demand(self) -> None:
        """Demand := actual position, standing still (what a drive does when it enables)."""
        self.demand = float(math.floor(self.x))
        self.demand_v = 0.0

    def track(self, target: float) -> bool:
        """One cycle following a new target position (counts). True when a limit saturated."""
        h, kp, kv, vmax, vmin, amax, amin, substeps = self._loop
        st = self._st
        load, x, v, d = st[LOAD_A], st[X], st[V], st[DEMAND]
        vff = (target - d) / self._dt
        saturated = False
        floor = math.floor
        for _ in substeps:
            d += vff * h
            vc = vff + kp * (d - floor(x))
            if vc > vmax:
                vc, saturated = vmax, True
            elif vc < vmin:
                vc, saturated = vmin, True
            a = kv * (vc - v)
            if a > amax:
                a, saturated = amax, True
            elif a < amin:
                a, saturated = amin, True
            v += (a + load) * h
            x += v * h
        st[X], st[V], st[DEMAND], st[DEMAND_V] = x, v, target, vff
        return saturated

    def ramp(self, decel: float) -> bool:
        """One cycle braking the demand to standstill at `decel` counts/s^2 (quick stop, fault reaction)."""
        vd = self.demand_v
        dv = decel * self._dt
        vd = vd - dv if vd > dv else vd + dv if vd < -dv else 0.0
        saturated = self.track(self.demand + 0.5 * (self.demand_v + vd) * self._dt)
        self.demand_v = vd
        return saturated

    def coast(self) -> None:
        """One cycle with the power stage off: the axis slows down by friction alone."""
        h, v, x, k, load = self._h, self.v, self.x, 1.0 / self._coast, self.load_a
        for _ in range(self._n):
            v += (load - k * v) * h
            x += v * h
        if -_STICTION_V < v < _STICTION_V:
            v = 0.0
        self.v, self.x = v, x
        self.demand = float(math.floor(x))
        self.demand_v = v

    @property
    def at_rest(self) -> bool:
        return self.demand_v == 0.0 and abs(self.v) < self._rest_v
