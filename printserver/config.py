"""Printer configuration: the TOML of contract section 1, validated, plus the built-in demo printers.

Every section is a pydantic model with unknown keys forbidden, so a typo in a printer file is an
error that names the key rather than a silently ignored setting.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

DEMO_PRINTERS = ("cartesian", "two-link", "xyzac", "ur5")
NAME_PATTERN = r"^[A-Za-z0-9_.-]+$"  # printer, pool and site names: safe in URLs and topics


class ConfigError(ValueError):
    """A printer file that cannot be used; the message names the file and the key."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError("must be a finite number")
    return v


class PrinterSection(_Strict):
    name: str = Field(min_length=1, max_length=64, pattern=NAME_PATTERN)
    driver: str = Field(min_length=1)
    step: float = Field(default=0.001, gt=0.0, le=0.1)
    home: tuple[float, ...]

    @field_validator("home")
    @classmethod
    def _home_finite(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        for x in v:
            _finite(x)
        return v


class CartesianLimits(_Strict):
    """Limits of the tool control frame: feed cap, S-curve rise/fall acceleration, jerk."""

    feed_max: float = Field(gt=0.0, description="mm/s")
    accel: float = Field(gt=0.0, description="mm/s^2, the S-curve's rise and fall acceleration")
    jerk: float = Field(gt=0.0, description="mm/s^3")

    @field_validator("feed_max", "accel", "jerk")
    @classmethod
    def _fin(cls, v: float) -> float:
        return _finite(v)


class JointConfig(_Strict):
    name: str = Field(min_length=1)
    lower: float | None = None
    upper: float | None = None
    velocity: float = Field(gt=0.0)
    acceleration: float = Field(gt=0.0)

    @model_validator(mode="after")
    def _check(self) -> JointConfig:
        for v in (self.lower, self.upper, self.velocity, self.acceleration):
            if v is not None:
                _finite(v)
        if (self.lower is None) != (self.upper is None):
            raise ValueError("give both lower and upper, or neither for an unlimited axis")
        if self.lower is not None and self.upper is not None and self.lower >= self.upper:
            raise ValueError("lower must be below upper")
        return self

    @property
    def limited(self) -> bool:
        return self.lower is not None


class LimiterConfig(_Strict):
    enabled: bool = True
    mode: Literal["predictive", "paper"] = "predictive"
    soft_buffer: float = Field(default=0.0, ge=0.0)


class SpoolConfig(_Strict):
    """Queue policy of one printer (our extension of the contract)."""

    confirm_between_jobs: bool = False
    # A job whose path takes a joint past its position limit (the door's reachability scan):
    # refuse it (422), queue it held with the reason, or run it as it is (its motion ends before the limit).
    position_limits: Literal["refuse", "hold", "run"] = "refuse"
    refuse_position_stops: bool = False
    max_moves: int = Field(default=200_000, gt=0)
    # s: the longest motion a job may ask for; bounds the door's planning and every dry run
    max_motion_t: float = Field(default=4 * 3600.0, gt=0.0, le=1e7)
    # The fleet pools the printer takes dispatched jobs for (printserver.fleet); each name is one
    # MQTT topic level, so the characters that mean something to MQTT (/ + # $) are not allowed.
    pools: tuple[Annotated[str, Field(min_length=1, max_length=64, pattern=NAME_PATTERN)], ...] = ()


class GcodeConfig(_Strict):
    """How G-code for this printer is converted (our extension of the contract)."""

    tolerance: float = Field(
        default=0.0,
        ge=0.0,
        allow_inf_nan=False,
        description=(
            "mm: the path tolerance of G-code programs that give no G64 P (nor G61): corners blended and "
            "runs of short moves fitted within it; 0 keeps their exact path, stopping at every corner"
        ),
    )


class PrinterConfig(_Strict):
    printer: PrinterSection
    driver: dict[str, Any] = Field(default_factory=dict)
    cartesian: CartesianLimits
    joints: tuple[JointConfig, ...] = Field(min_length=1)
    limiter: LimiterConfig = Field(default_factory=LimiterConfig)
    spool: SpoolConfig = Field(default_factory=SpoolConfig)
    gcode: GcodeConfig = Field(default_factory=GcodeConfig)
    bus: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _check(self) -> PrinterConfig:
        if len(self.printer.home) != len(self.joints):
            raise ValueError(f"printer.home has {len(self.printer.home)} values for {len(self.joints)} joints")
        names = [j.name for j in self.joints]
        if len(set(names)) != len(names):
            raise ValueError(f"joint names must be unique, got {names}")
        for j, h in zip(self.joints, self.printer.home):
            if j.limited and not (j.lower <= h <= j.upper):  # type: ignore[operator]
                raise ValueError(f"home of joint {j.name} ({h}) is outside [{j.lower}, {j.upper}]")
        return self

    @property
    def name(self) -> str:
        return self.printer.name

    @property
    def step_t(self) -> float:
        return self.printer.step


def _format_errors(source: str, err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"]) or "(top level)"
        parts.append(f"{loc}: {e['msg']}")
    return f"{source}: " + "; ".join(parts)


def parse_printer(text: str, source: str = "<printer>") -> PrinterConfig:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from None
    try:
        return PrinterConfig.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_format_errors(source, e)) from None


def demo_printer(name: str) -> PrinterConfig:
    if name not in DEMO_PRINTERS:
        raise ConfigError(f"no demo printer named {name!r}; the demo printers are {', '.join(DEMO_PRINTERS)}")
    text = resources.files("printserver").joinpath("demo_printers", f"{name}.toml").read_text()
    return parse_printer(text, source=f"demo printer {name}")


def demo_printers() -> list[PrinterConfig]:
    return [demo_printer(n) for n in DEMO_PRINTERS]


def load_printer(file_or_name: str | Path) -> PrinterConfig:
    """A printer from a TOML file, or a demo printer by its name."""
    p = Path(file_or_name)
    if p.suffix == ".toml" or p.exists():
        try:
            text = p.read_text()
        except OSError as e:
            raise ConfigError(f"{p}: cannot read: {e.strerror}") from None
        return parse_printer(text, source=str(p))
    return demo_printer(str(file_or_name))
