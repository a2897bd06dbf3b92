"""Which driver class serves which `[printer] driver` kind.

The built-in drivers are imported by name on demand (as Klipper loads `kinematics/<kind>.py`);
third-party drivers come from the entry point group `partprinter.drivers`, whose entry point name
is the kind and whose value is a `Driver` subclass. A built-in kind cannot be replaced by a plugin.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points

from printserver.config import ConfigError, PrinterConfig

from .base import Driver

ENTRY_POINT_GROUP = "partprinter.drivers"

_BUILTIN = {
    "cartesian": ("printserver.drivers.cartesian", "CartesianDriver"),
    "two-link": ("printserver.drivers.two_link", "TwoLinkDriver"),
    "xyzac": ("printserver.drivers.xyzac", "XyzacDriver"),
    "dh-robot": ("printserver.drivers.dh_robot", "DhRobotDriver"),
}


def _plugins() -> dict[str, object]:
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name not in _BUILTIN}


def driver_kinds() -> list[str]:
    return sorted(set(_BUILTIN) | set(_plugins()))


def driver_class(kind: str) -> type[Driver]:
    if kind in _BUILTIN:
        module, name = _BUILTIN[kind]
        return getattr(importlib.import_module(module), name)
    ep = _plugins().get(kind)
    if ep is None:
        raise ConfigError(f"unknown driver kind {kind!r}; the known kinds are {', '.join(driver_kinds())}")
    try:
        cls = ep.load()  # type: ignore[attr-defined]
    except Exception as e:  # a broken plugin must not take the server down, only its printer
        raise ConfigError(f"driver kind {kind!r}: entry point {ep.value} cannot be loaded: {e}") from None  # type: ignore[attr-defined]
    if not (isinstance(cls, type) and issubclass(cls, Driver)):
        raise ConfigError(f"driver kind {kind!r}: entry point {ep.value} is not a Driver subclass")  # type: ignore[attr-defined]
    if getattr(cls, "kind", None) != kind:
        raise ConfigError(
            f"driver kind {kind!r}: entry point {ep.value} declares kind {getattr(cls, 'kind', None)!r}"  # type: ignore[attr-defined]
        )
    return cls


def make_driver(printer: PrinterConfig) -> Driver:
    return driver_class(printer.printer.driver)(printer)
