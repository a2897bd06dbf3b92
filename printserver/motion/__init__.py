"""The pure motion core: no I/O, no clock, no globals. The dry run, the tests and the real-time
worker all run this same code."""

from printserver.motion.scurve import PathState, SCurveProfile, SpeedZone
from printserver.motion.time_to_stop import EntryPhase, StopProfile, distance_to_stop, stop_profile, time_to_stop

__all__ = [
    "EntryPhase",
    "PathState",
    "SCurveProfile",
    "SpeedZone",
    "StopProfile",
    "distance_to_stop",
    "stop_profile",
    "time_to_stop",
]
