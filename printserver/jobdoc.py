"""The job document of contract section 2: what a CAM program hands to the print server.

The document carries native geometry (lines, arcs, NURBS) straight from the CAM program, as the
paper's introduction asks; turning it into a path is `printserver.motion.path`. This module only
checks the document's form: every field, type and number, plus the structure of each NURBS
(point, weight and knot counts, knot order, weight signs), so that a refused job lists every
problem at once, each named by its place in the document (`moves[3].center`).

Our extensions of the contract: top-level `priority` (1..100, default 50), `hold` (submit held)
and `key` (an idempotency key); the `pause` move (a program stop, M0/M1: the job pauses there with
its `message` as the reason); the bounds on numbers, feeds and turns (`MAX_ABS`, `MIN_FEED`,
`MAX_TURNS`) and `motion_time_floor`, what the door checks against a printer's `max_motion_t`.
"""

from __future__ import annotations

import json
import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError, field_validator
from pydantic_core import ErrorDetails

# Bounds that keep the work a document asks for finite: every number within 1e6 (mm, or a
# weight, knot or joint value: no machine is a kilometre long, and 1e308 would overflow the
# geometry), a feed of at least a micrometre per second, at most MAX_TURNS extra turns per arc.
# The motion time as a whole is bounded per printer ([spool] max_motion_t, checked at the door).
MAX_ABS = 1e6
MIN_FEED = 1e-3  # mm/s
MAX_TURNS = 100

# Strict numbers: a JSON string "12.5" where a number belongs is a type error, not a number.
Num = Annotated[float, Strict(), Field(ge=-MAX_ABS, le=MAX_ABS)]
Vec3 = tuple[Num, Num, Num]
Quat = tuple[Num, Num, Num, Num]
Feed = Annotated[float, Strict(), Field(ge=MIN_FEED, le=MAX_ABS)]
# A name is shown by printctl, the monitor and logs: no control characters (NUL, escapes, new lines).
Text = Annotated[str, Field(min_length=1, max_length=200, pattern=r"^[^\x00-\x1f\x7f]+$")]

QUAT_UNIT_TOL = 1e-3  # |norm - 1| accepted for a quaternion written with a few decimals
AXIS_MIN_NORM = 1e-9


class JobError(ValueError):
    """A refused job: `where` names the place in the document, `reason` says why.

    `errors` lists every (where, reason) found; the first is also `where`/`reason`.
    """

    def __init__(self, errors: list[tuple[str, str]]):
        if not errors:
            raise ValueError("JobError needs at least one error")
        self.errors = list(errors)
        self.where, self.reason = self.errors[0]
        super().__init__(f"{self.where}: {self.reason}")

    @classmethod
    def at(cls, where: str, reason: str) -> JobError:
        return cls([(where, reason)])

    def describe(self) -> str:
        """All problems, one per line, for a CLI or an HTTP 422 body."""
        return "\n".join(f"{w}: {r}" for w, r in self.errors)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class _Move(_Strict):
    feed: Feed | None = None
    axis: Vec3 | None = None
    orientation: Quat | None = None

    @field_validator("axis")
    @classmethod
    def _unit_axis(cls, v: Vec3 | None) -> Vec3 | None:
        if v is None:
            return v
        n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        if n < AXIS_MIN_NORM:
            raise ValueError("the tool axis must not be the zero vector")
        return (v[0] / n, v[1] / n, v[2] / n)

    @field_validator("orientation")
    @classmethod
    def _unit_quat(cls, v: Quat | None) -> Quat | None:
        if v is None:
            return v
        n = math.sqrt(sum(x * x for x in v))
        if abs(n - 1.0) > QUAT_UNIT_TOL:
            raise ValueError(f"must be a unit quaternion [w, x, y, z], its norm is {n:.6g}")
        return (v[0] / n, v[1] / n, v[2] / n, v[3] / n)


class LineMove(_Move):
    type: Literal["line"]
    to: Vec3


class ArcMove(_Move):
    type: Literal["arc"]
    to: Vec3
    center: Vec3
    normal: Vec3 = (0.0, 0.0, 1.0)
    turns: Annotated[int, Strict(), Field(ge=0, le=MAX_TURNS)] = 0


class NurbsMove(_Move):
    type: Literal["nurbs"]
    degree: Annotated[int, Strict(), Field(ge=1)]
    points: list[Vec3]
    weights: list[Num] | None = None
    knots: list[Num] | None = None


class DwellMove(_Move):
    type: Literal["dwell"]
    seconds: Annotated[float, Strict(), Field(gt=0.0, le=MAX_ABS)]


class PauseMove(_Move):
    """A program stop (G-code M0/M1): the machine comes to rest here and the job is paused, with
    `message` as its reason, until the operator resumes it."""

    type: Literal["pause"]
    message: str | None = Field(default=None, max_length=200)


Move = Annotated[LineMove | ArcMove | NurbsMove | DwellMove | PauseMove, Field(discriminator="type")]
MOVE_TYPES = ("line", "arc", "nurbs", "dwell", "pause")


class Start(_Strict):
    joints: list[Num] = Field(min_length=1)


class JobDoc(_Strict):
    name: Text
    printer: str | None = None
    feed: Feed
    start: Start | None = None
    moves: list[Move] = Field(min_length=1)
    priority: Annotated[int, Strict(), Field(ge=1, le=100)] = 50
    hold: Annotated[bool, Strict()] = False
    key: Text | None = None  # an idempotency key: a retried submission returns the same job


def _where(loc: tuple[Any, ...]) -> str:
    out = ""
    skip_tag = False
    for i, part in enumerate(loc):
        if skip_tag:
            # the discriminated union puts the move type into the location: moves.3.arc.center
            skip_tag = False
            if part in MOVE_TYPES:
                continue
        if isinstance(part, int):
            out += f"[{part}]"
            skip_tag = i == 1 and loc[0] == "moves"
        else:
            out += f".{part}" if out else str(part)
    return out or "(document)"


def _reason(err: ErrorDetails) -> str:
    kind = err["type"]
    if kind == "extra_forbidden":
        return "unknown field"
    if kind == "missing":
        return "required field is missing"
    if kind == "union_tag_invalid":
        return f"unknown move type {err['input'].get('type')!r}; expected one of {', '.join(MOVE_TYPES)}"
    if kind == "union_tag_not_found":
        return f"a move needs a 'type', one of {', '.join(MOVE_TYPES)}"
    if kind == "finite_number":
        return "must be a finite number (NaN and Infinity are refused)"
    if kind == "string_pattern_mismatch":
        return "must not contain control characters (NUL, tab, new line, escape ...)"
    msg = err["msg"]
    return msg[len("Value error, ") :] if msg.startswith("Value error, ") else msg


def _pydantic_errors(e: ValidationError) -> list[tuple[str, str]]:
    out = []
    for err in e.errors(include_url=False):
        loc = tuple(err["loc"])
        # a vector that is too short reports the first missing element; name the vector instead
        if err["type"] == "missing" and loc and isinstance(loc[-1], int):
            out.append((_where(loc[:-1]), "has too few numbers"))
            continue
        if err["type"] in ("union_tag_invalid", "union_tag_not_found"):
            out.append((_where(loc + ("type",)), _reason(err)))
            continue
        out.append((_where(loc), _reason(err)))
    return out


def _check_move(i: int, m: Any, kind_seen: dict[str, int]) -> list[tuple[str, str]]:
    """Checks pydantic's per-field rules cannot express; cheap for the common line/arc moves."""
    errs: list[tuple[str, str]] = []
    here = f"moves[{i}]"
    if m.axis is not None and m.orientation is not None:
        errs.append((f"{here}.orientation", "give either axis or orientation, not both"))
    for field in ("axis", "orientation"):
        if getattr(m, field) is not None:
            if m.type in ("dwell", "pause"):
                errs.append((f"{here}.{field}", f"a {m.type} stays in place and cannot change the orientation"))
            kind_seen.setdefault(field, i)
    if m.type != "nurbs":
        return errs
    n = len(m.points)
    if n < m.degree + 1:
        errs.append((f"{here}.points", f"a degree {m.degree} curve needs at least {m.degree + 1} points, got {n}"))
    if m.weights is not None:
        if len(m.weights) != n:
            errs.append((f"{here}.weights", f"needs one weight per point ({n}), got {len(m.weights)}"))
        for j, w in enumerate(m.weights):
            if w <= 0.0:
                errs.append((f"{here}.weights[{j}]", f"weights must be positive, got {w}"))
                break
    if m.knots is not None:
        k = m.knots
        if len(k) != n + m.degree + 1:
            errs.append((f"{here}.knots", f"needs points + degree + 1 = {n + m.degree + 1} knots, got {len(k)}"))
        for j in range(1, len(k)):
            if k[j] < k[j - 1]:
                errs.append((f"{here}.knots[{j}]", f"knots must not decrease ({k[j - 1]} then {k[j]})"))
                break
        if len(k) == n + m.degree + 1 and n >= m.degree + 1 and not k[n] > k[m.degree]:
            errs.append((f"{here}.knots", "the curve's parameter range is empty"))
    return errs


def parse_job(raw: bytes | str | dict, *, max_moves: int | None = None) -> JobDoc:
    """Validate a job document given as JSON text or as already-decoded JSON; raise JobError."""
    if isinstance(raw, (bytes, bytearray, str)):
        try:
            data = json.loads(raw)
        except json.JSONDecodeError as e:
            raise JobError.at("(document)", f"malformed JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
        except UnicodeDecodeError as e:
            raise JobError.at("(document)", f"not UTF-8 text: {e.reason} at byte {e.start}") from None
    else:
        data = raw
    if not isinstance(data, dict):
        raise JobError.at("(document)", f"a job document is a JSON object, got {type(data).__name__}")
    moves = data.get("moves")
    if max_moves is not None and isinstance(moves, list) and len(moves) > max_moves:
        # refused before validating, so an oversized document costs no more than its decoding
        raise JobError.at("moves", f"{len(moves)} moves is more than this printer's maximum of {max_moves}")
    try:
        job = JobDoc.model_validate(data)
    except ValidationError as e:
        raise JobError(_pydantic_errors(e)) from None
    errs: list[tuple[str, str]] = []
    kinds: dict[str, int] = {}
    for i, m in enumerate(job.moves):
        if m.type == "nurbs" or m.axis is not None or m.orientation is not None:
            errs.extend(_check_move(i, m, kinds))
    if len(kinds) == 2:
        later = max(kinds.values())
        field = "axis" if kinds["axis"] == later else "orientation"
        errs.append((f"moves[{later}].{field}", "a job gives either tool axes or quaternions, not both"))
    if errs:
        raise JobError(errs)
    return job


def motion_time_floor(job: JobDoc, feed_max_v: float) -> float:
    """A lower bound of the job's motion time in s, cheap enough for any document: each move's
    straight distance (an arc's full turns added) at its feed capped by `feed_max_v`, plus the
    dwells. The first move is counted from its own start only (where the machine stands is not
    known here), a NURBS not at all: it is a floor, never more than the motion takes."""
    total_t = 0.0
    prev = None
    for m in job.moves:
        v = min(m.feed if m.feed is not None else job.feed, feed_max_v)
        if m.type == "dwell":
            total_t += m.seconds
            continue
        if m.type == "pause":  # waits for the operator: no motion time of its own
            continue
        if m.type == "nurbs":
            prev = None
            continue
        d = math.dist(prev, m.to) if prev is not None else 0.0
        if m.type == "arc" and m.turns:
            d += 2.0 * math.pi * math.dist(m.to, m.center) * m.turns
        total_t += d / v
        prev = m.to
    return total_t
