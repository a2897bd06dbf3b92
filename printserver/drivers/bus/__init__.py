"""The drive bus: simulated EtherCAT master, CiA 402 drives and servo models, and the facade the worker uses."""

from printserver.drivers.bus.drive_bus import BusConfig, BusError, BusFault, BusFeedback, BusState, DriveBus
from printserver.drivers.bus.faults import FaultInjector, FaultKind, FaultSpecError, parse_fault_spec

__all__ = [
    "BusConfig",
    "BusError",
    "BusFault",
    "BusFeedback",
    "BusState",
    "DriveBus",
    "FaultInjector",
    "FaultKind",
    "FaultSpecError",
    "parse_fault_spec",
]
