"""RS274/NGC interpreter state: modal groups, coordinate systems, and the moves it emits.

Positions are kept in machine coordinates, mm and degrees: the G5x offset plus, turned by the
system's G10 L2 R rotation about Z, program value x units + G52/G92 offset. The program starts where the machine stands, `start` (the machine origin X0 Y0 Z0
unless told, as LinuxCNC's simulator does; A0 C0); a diagnostic says so when the first move leaves
an axis unprogrammed. A move that ends where the last one did, or at `start` before any move, goes
nowhere and is dropped: the job's first move never repeats the start pose.

What it does with the parts of a program that have no counterpart in a job document is written in
`gcode/__init__.py`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from enum import Enum

from .lexer import Block, GcodeError, Parameters
from .splines import (
    NurbsBlock,
    bezier,
    check_nurbs,
    clamped_uniform_knots,
    nurbs_move,
    polyline_length,
)
from .tolerance import EXACT, PathMode

EQUAL_D = 1e-3  # the contract's "equal points", mm
INCH = 25.4
AXES = "XYZABC"
LINEAR = 3  # X Y Z are lengths; A B C are degrees
PLANES = {170: (0, 1, 2), 180: (2, 0, 1), 190: (1, 2, 0)}  # (u, v, normal) with u x v = normal
OFFSET_WORD = {0: "I", 1: "J", 2: "K"}
MOTION = {0, 10, 20, 30, 50, 51, 52, 62}
CANNED = {330, 331, 382, 383, 384, 385, 730, 740, 760, 810, 820, 830, 840, 850, 860, 870, 880, 890}


class Severity(str, Enum):
    INFO = "info"  # understood; has no effect on the job (spindle, coolant, ...)
    WARNING = "warning"  # changes or leaves out something the program meant
    ERROR = "error"  # a part of the program was not converted


@dataclass(frozen=True, slots=True)
class Diagnostic:
    line: int
    text: str
    message: str
    severity: Severity

    def __str__(self) -> str:
        return f"line {self.line}: {self.severity.value}: {self.message}: {self.text.strip()!r}"


_M_INFO = {
    3: "spindle on (clockwise)",
    4: "spindle on (counter-clockwise)",
    5: "spindle stop",
    6: "tool change",
    7: "mist coolant on",
    8: "flood coolant on",
    9: "coolant off",
    48: "feed/speed overrides on",
    49: "feed/speed overrides off",
}


@dataclass(slots=True)
class Interpreter:
    feed_max: float
    rotary: bool
    diagnostics: list[Diagnostic] = field(default_factory=list)
    moves: list[dict] = field(default_factory=list)
    lines: list[int] = field(default_factory=list)
    tolerances: list[PathMode] = field(default_factory=list)  # per move: the mode of a feed move, else EXACT
    path_mode: PathMode = PathMode(None)  # G61/G61.1: EXACT; G64: its P (None without) and Q
    params: Parameters = field(default_factory=Parameters)
    pos: list[float] = field(default_factory=lambda: [0.0] * 6)
    known: set = field(default_factory=set)
    start: tuple = (0.0, 0.0, 0.0)  # machine coordinates (mm) of the tool when the program starts
    emitted: tuple = ()  # where the last emitted move ended; `start` before the first
    moved: bool = False  # a motion command has been seen
    units: float = 1.0  # mm per program unit; the start value is the machine's default units
    units_set: bool = False  # a G20/G21 was seen
    absolute: bool = True
    arc_absolute: bool = False
    plane: int = 170
    inverse_time: bool = False
    per_rev: bool = False  # G95: F is units per spindle revolution
    speed: float = 0.0  # S, spindle revolutions per minute
    feed: float | None = None  # programmed F, units/min (G94) or 1/min (G93)
    motion: int | None = None
    g5x: int = 1
    g5x_offsets: dict = field(default_factory=lambda: {i: [0.0] * 6 for i in range(1, 10)})
    rotations: dict = field(default_factory=lambda: {i: 0.0 for i in range(1, 10)})  # G10 L2 R, deg
    g92: list[float] = field(default_factory=lambda: [0.0] * 6)  # G52/G92 offsets (mm, deg)
    axis_pending: bool = False
    nurbs: NurbsBlock | None = None
    last_g5_pq: tuple | None = None
    ended: bool = False
    stop: str | None = None  # an M0/M1 of the current block: the message of its pause move
    said: set = field(default_factory=set)  # diagnostics given: a line run again in a loop says each once

    def __post_init__(self) -> None:
        self.pos[:3] = self.start
        self.emitted = tuple(self.start)
        self.params.computed = self._predefined

    def _predefined(self, name: str) -> float | None:
        """LinuxCNC's predefined named parameters that a program may read (program units)."""
        machine, axis = name.startswith("_ABS_"), name.removeprefix("_ABS_").removeprefix("_")
        if len(axis) == 1 and axis in AXES:
            i = AXES.index(axis)
            at = self.pos if machine else self.to_program(self.pos)
            return at[i] / (self.units if i < LINEAR else 1.0)
        flags = {
            "_METRIC": self.units == 1.0,
            "_IMPERIAL": self.units == INCH,
            "_ABSOLUTE": self.absolute,
            "_INCREMENTAL": not self.absolute,
        }
        if name in flags:
            return float(flags[name])
        codes = {
            "_FEED": self.feed or 0.0,
            "_RPM": self.speed,
            "_PLANE": float(self.plane),
            "_COORD_SYSTEM": float((540, 550, 560, 570, 580, 590, 591, 592, 593)[self.g5x - 1]),
            "_MOTION_MODE": float(800 if self.motion is None else self.motion),
        }
        return codes.get(name)

    # ---- reporting -----------------------------------------------------------------------
    def note(self, b: Block, severity: Severity, message: str) -> None:
        d = Diagnostic(b.line, b.text, message, severity)
        if d not in self.said:
            self.said.add(d)
            self.diagnostics.append(d)

    # ---- coordinate systems: machine = G5x offset + rotation about Z (p + G52/G92 offset) ------
    def _turn(self, system: int, x: float, y: float, sign: float = 1.0) -> tuple[float, float]:
        r = self.rotations[system]
        if not r:
            return x, y
        c, s = math.cos(math.radians(r)), sign * math.sin(math.radians(r))
        return c * x - s * y, s * x + c * y

    def to_machine(self, p: list[float], system: int | None = None) -> list[float]:
        """Machine coordinates of program coordinates `p` (mm, deg) in a G54..G59.3 system."""
        system = system or self.g5x
        o = self.g5x_offsets[system]
        m = [p[i] + self.g92[i] + o[i] for i in range(6)]
        m[0], m[1] = self._turn(system, p[0] + self.g92[0], p[1] + self.g92[1])
        m[0], m[1] = m[0] + o[0], m[1] + o[1]
        return m

    def to_program(self, m: list[float], system: int | None = None) -> list[float]:
        system = system or self.g5x
        o = self.g5x_offsets[system]
        p = [m[i] - o[i] - self.g92[i] for i in range(6)]
        x, y = self._turn(system, m[0] - o[0], m[1] - o[1], -1.0)
        p[0], p[1] = x - self.g92[0], y - self.g92[1]
        return p

    # ---- one line ------------------------------------------------------------------------
    def run(self, b: Block) -> None:
        if self.ended:
            if not b.empty:
                self.note(b, Severity.WARNING, "after the program end (M2/M30): ignored")
            return
        if b.block_delete:
            self.note(b, Severity.WARNING, "block delete '/': line skipped")
            return
        for key, value in b.assignments:
            self.params[key] = value
        if not (b.gcodes or b.mcodes or b.words):
            return
        g = set(b.gcodes)
        if self.nurbs is not None and (53 in g or not self._continues_nurbs(b)):
            self._close_nurbs(b)
        elif 53 in g:
            self.note(b, Severity.WARNING, "G5.3 without an open G5.2 block: ignored")
        w = dict(b.words)
        w.pop("N", None)
        motion_codes = g & (MOTION | CANNED | {800})
        if 800 in motion_codes and len(motion_codes) > 1:
            motion_codes.discard(800)  # LinuxCNC's read_g: G80 beside another motion code yields to it
        if len(motion_codes) > 1:
            raise GcodeError(b.line, b.text, "two motion codes on one line")
        geo_codes = g & {100, 280, 300, 520, 920, 921, 922, 923, 281, 301}
        if len(geo_codes) > 1 or (geo_codes and motion_codes and geo_codes != {100}):
            raise GcodeError(b.line, b.text, "G10/G28/G30/G92 and a motion on one line")

        # feed mode, F, S, T, M (in RS274/NGC order of execution)
        for code, mode in ((930, (True, False)), (940, (False, False)), (950, (False, True))):
            if code in g and (self.inverse_time, self.per_rev) != mode:
                (self.inverse_time, self.per_rev), self.feed = mode, None
        if self.inverse_time:
            self.feed = None  # G93: an F holds for the move on its own line only
        if "F" in w:
            self.feed = w.pop("F")
            if self.feed <= 0 and not self.inverse_time:
                self.note(b, Severity.WARNING, f"F{self.feed:g}: no feed rate")
        if "S" in w:
            self.speed = w.pop("S")
            self.note(
                b,
                Severity.INFO,
                f"S{self.speed:g}: spindle speed not applied"
                + ("; G95 feeds are F x S per minute" if self.per_rev else ""),
            )
        if "T" in w:
            self.note(b, Severity.INFO, f"T{w.pop('T'):g}: tool selection not applied")
        for m in b.mcodes:
            self._mcode(b, m)
        # dwell, plane, units, compensation, coordinate system, path and distance modes
        if 40 in g:
            seconds = w.pop("P", None)
            if seconds is None or seconds < 0:
                raise GcodeError(b.line, b.text, "G4 needs P >= 0 (seconds)")
            if seconds > 0:
                self.moves.append({"type": "dwell", "seconds": seconds})
                self.lines.append(b.line)
                self.tolerances.append(EXACT)
        for code in g:
            if code in PLANES:
                self.plane = code
        if 200 in g:
            self.units, self.units_set = INCH, True
        if 210 in g:
            self.units, self.units_set = 1.0, True
        if g & {410, 420, 411, 421}:
            w.pop("D", None)
            self.note(
                b, Severity.WARNING, "cutter radius compensation not applied (the path is the programmed tool centre)"
            )
        if g & {430, 431, 432}:
            w.pop("H", None)
            self.note(b, Severity.WARNING, "tool length offset not applied")
        for i, code in enumerate((540, 550, 560, 570, 580, 590, 591, 592, 593)):
            if code in g:
                self.g5x = i + 1
        if g & {610, 611, 640}:
            p = w.pop("P", None) if 640 in g else None
            q = w.pop("Q", None)
            if 640 not in g:
                self.path_mode = EXACT
                self.note(b, Severity.INFO, "exact path: corners are stopped at")
            elif p is not None and p > 0.0:
                # As in LinuxCNC, Q (the naive CAM tolerance) defaults to P.
                self.path_mode = PathMode(p * self.units, (p if q is None else max(q, 0.0)) * self.units)
                self.note(
                    b,
                    Severity.INFO,
                    f"corners blended within {self.path_mode.p:g} mm, collinear "
                    f"moves merged within {self.path_mode.q:g} mm",
                )
            else:
                self.path_mode = PathMode(None)
                self.note(b, Severity.INFO, "G64 without P: corners blended within the printer's tolerance")
        if 900 in g:
            self.absolute = True
        if 910 in g:
            self.absolute = False
        if 901 in g:
            self.arc_absolute = True
        if 911 in g:
            self.arc_absolute = False
        if g & {980, 990}:
            self.note(b, Severity.INFO, "canned-cycle retract mode: no canned cycles are converted")
        if g & {960, 970}:
            self.note(b, Severity.INFO, "spindle speed mode not applied")
        known = (
            MOTION
            | CANNED
            | {
                40,
                53,
                100,
                520,
                950,
                170,
                180,
                190,
                200,
                210,
                280,
                281,
                300,
                301,
                400,
                410,
                411,
                420,
                421,
                430,
                431,
                432,
                490,
                530,
                540,
                550,
                560,
                570,
                580,
                590,
                591,
                592,
                593,
                610,
                611,
                640,
                800,
                900,
                901,
                910,
                911,
                920,
                921,
                922,
                923,
                930,
                940,
                960,
                970,
                980,
                990,
            }
        )
        for code in sorted(g - known):
            self.note(b, Severity.ERROR, f"G{code / 10:g} is not supported: ignored")

        # non-modal geometry: G10, G28/G30, G92
        if 100 in g:
            self._g10(b, w)
        elif 920 in g or 520 in g:
            self._g92(b, w, local=520 in g)
        elif 921 in g or 922 in g:
            self.g92 = [0.0] * 6
            if 921 in g:  # G92.2 keeps the parameters, for G92.3
                for i in range(7):
                    self.params[5210 + i] = 0.0
        elif 923 in g:
            self.g92 = [self.params.get(5211 + i, 0.0) for i in range(6)]
        elif 281 in g or 301 in g:
            base = 5161 if 281 in g else 5181
            for i in range(6):
                self.params[base + i] = self.pos[i] / (self.units if i < LINEAR else 1.0)
        elif 280 in g or 300 in g:
            self._home(b, w, 5161 if 280 in g else 5181)

        # motion
        if motion_codes & CANNED:
            self.motion = None
            self.note(
                b,
                Severity.ERROR,
                "canned cycles, probing and spindle-synchronised moves are not converted: line skipped",
            )
            return
        if 800 in motion_codes:
            self.motion = None
        elif motion_codes:
            self.motion = next(iter(motion_codes))
        # G10, G28/G30 and G92 have consumed their axis words above
        if any(k in w for k in AXES) or (self.motion in (20, 30) and ({"I", "J", "K"} & w.keys()) and motion_codes):
            if self.motion is None:
                self.note(b, Severity.ERROR, "axis words without a motion mode: ignored")
                for k in AXES:
                    w.pop(k, None)
            else:
                self._motion(b, w, machine=530 in g)
        elif self.motion == 52 and ("P" in w or "L" in w) and motion_codes or self.motion == 62 and "K" in w:
            self._motion(b, w, machine=False)
        if 530 in g and not (any(k in b.words for k in AXES)):
            self.note(b, Severity.WARNING, "G53 without a move")
        for k in sorted(w):
            self.note(b, Severity.WARNING, f"word {k}{w[k]:g} is not used here: ignored")
        if self.stop is not None:
            self.moves.append({"type": "pause", "message": self.stop[:200]})
            self.lines.append(b.line)
            self.tolerances.append(EXACT)
            self.stop = None

    def finish(self, text_line: int) -> None:
        if self.nurbs is not None:
            nb = self.nurbs
            if nb.kind == 52:
                raise GcodeError(nb.line, nb.text, "G5.2 NURBS block never closed by G5.3")
            self._close_nurbs(Block(line=text_line, text=""))
        if self.axis_pending:
            self.diagnostics.append(
                Diagnostic(
                    text_line,
                    "",
                    "the last rotary-axis move has no following move to carry it: left out",
                    Severity.WARNING,
                )
            )

    # ---- M codes ---------------------------------------------------------------------------
    def _mcode(self, b: Block, m: int) -> None:
        if m in _M_INFO:
            self.note(b, Severity.INFO, f"M{m}: {_M_INFO[m]}: not applied")
        elif m in (0, 1):
            # A program stop, after the block's motion (RS274/NGC's order): a `pause` move whose
            # message is the block's comment. M1 is taken as with the optional-stop switch on.
            what = "program stop" if m == 0 else "optional program stop"
            text = "; ".join(c.strip() for c in b.comments if c.strip())
            self.stop = f"M{m} {what} (line {b.line})" + (f": {text}" if text else "")
        elif m == 60:
            self.note(b, Severity.WARNING, "M60: pallet shuttle and pause not applied")
        elif m in (2, 30):
            self.ended = True
        elif m == 428:
            self.note(
                b,
                Severity.INFO if self.rotary else Severity.WARNING,
                "M428 tool-centre-point kinematics on: the job's positions are the tool "
                "tip already" + ("" if self.rotary else " (rotary=False: A/C are ignored)"),
            )
        elif m in (429, 430):
            self.note(b, Severity.INFO, f"M{m} kinematics switch: not applied")
        else:
            self.note(b, Severity.WARNING, f"M{m} is not supported: ignored")

    # ---- coordinate systems -------------------------------------------------------------------
    def _g92(self, b: Block, w: dict, local: bool) -> None:
        """G92: offsets that make the current point have the given coordinates; G52: the offsets
        themselves (a local coordinate system). Both are LinuxCNC's one G92 offset (#5211..)."""
        axes = {AXES.index(k): w.pop(k) * (self.units if AXES.index(k) < LINEAR else 1.0) for k in AXES if k in w}
        if not axes:
            raise GcodeError(b.line, b.text, f"G{'52' if local else '92'} needs an axis word")
        here = self.to_program(self.pos)
        for i, value in axes.items():
            self.g92[i] = value if local else here[i] + self.g92[i] - value
        self.params[5210] = 1.0
        for i in range(6):
            self.params[5211 + i] = self.g92[i]

    def _g10(self, b: Block, w: dict) -> None:
        level = w.pop("L", None)
        p = w.pop("P", None)
        if level not in (2, 20):
            self.note(b, Severity.WARNING, f"G10 L{level} (tool table) not applied")
            for k in (*AXES, "R", "I", "J", "Q"):
                w.pop(k, None)
            return
        if p is None or p != int(p) or not 0 <= p <= 9:
            raise GcodeError(b.line, b.text, "G10 L2/L20 needs P0..P9")
        system = self.g5x if p == 0 else int(p)
        if "R" in w:
            if level == 20:
                raise GcodeError(b.line, b.text, "R is not allowed in G10 L20 (as in LinuxCNC)")
            self.rotations[system] = w.pop("R")
        given = {AXES.index(k): w.pop(k) * (self.units if AXES.index(k) < LINEAR else 1.0) for k in AXES if k in w}
        offsets = self.g5x_offsets[system]
        if level == 2:
            for i, value in given.items():
                offsets[i] = value
            return
        # L20: the offsets that put the current point at the given coordinates of that system
        want = self.to_program(self.pos, system)
        for i, value in given.items():
            want[i] = value
        moved = self.to_machine(want, system)
        for i in given.keys() | ({0, 1} if given.keys() & {0, 1} else set()):
            offsets[i] += self.pos[i] - moved[i]

    def _home(self, b: Block, w: dict, base: int) -> None:
        """G28/G30: rapid through the given point to the stored one (parameters 5161/5181)."""
        target = self._target(b, w, machine=False, consume=True)
        if target != self.pos:
            self._line(b, target, rapid=True, has_rotary=False)
        stored = [self.params.get(base + i, 0.0) * (self.units if i < LINEAR else 1.0) for i in range(6)]
        axes = [i for i, k in enumerate(AXES) if k in b.words] or range(6)
        final = self.pos[:]
        for i in axes:
            final[i] = stored[i]
        self._line(b, final, rapid=True, has_rotary=False)

    # ---- motion ---------------------------------------------------------------------------
    def _target(self, b: Block, w: dict, machine: bool, consume: bool = True) -> list[float]:
        given = {}
        for i, k in enumerate(AXES):
            if k in w:
                given[i] = (w.pop(k) if consume else w[k]) * (self.units if i < LINEAR else 1.0)
                self.known.add(i)
        target = self.pos[:]
        if machine:
            for i, v in given.items():
                target[i] = v
            return target
        if not self.rotations[self.g5x]:  # the common case, axis by axis
            o = self.g5x_offsets[self.g5x]
            for i, v in given.items():
                target[i] = v + o[i] + self.g92[i] if self.absolute else self.pos[i] + v
            return target
        p = self.to_program(self.pos)
        for i, v in given.items():
            p[i] = v if self.absolute else p[i] + v
        moved = self.to_machine(p)
        # axes not given keep their exact position (the rotation couples X and Y)
        for i in given.keys() | ({0, 1} if given.keys() & {0, 1} else set()):
            target[i] = moved[i]
        return target

    def _motion(self, b: Block, w: dict, machine: bool) -> None:
        if machine and not self.absolute:
            raise GcodeError(b.line, b.text, "G53 in incremental distance mode (G91)")
        has_rotary = any(k in w for k in "AC")
        if "B" in w:
            self.note(b, Severity.WARNING, "B axis is not supported: ignored")
            w.pop("B")
        if has_rotary and not self.rotary:
            self.note(b, Severity.WARNING, "A/C words ignored (convert with rotary=True for a 5-axis machine)")
            w.pop("A", None)
            w.pop("C", None)
            has_rotary = False
        if not self.moved and not self.units_set:
            self.units_set = True  # said once
            name = "inches" if self.units == INCH else "mm"
            self.note(
                b, Severity.WARNING, f"no units word (G20/G21) before the first move: read as {name}, the default units"
            )
        if not self.moved:
            self.moved = True
            missing = [AXES[i] for i in range(3) if i not in self.known and AXES[i] not in w]
            if missing:
                where = (
                    "0"
                    if not any(self.start)
                    else "the start position " + " ".join(f"{AXES[i]}{self.start[i]:g}" for i in range(3))
                )
                self.note(
                    b, Severity.WARNING, f"{' '.join(missing)} not programmed before the first move: taken as {where}"
                )
        target = self._target(b, w, machine)
        mode = self.motion
        if mode in (0, 10):
            self._line(b, target, rapid=mode == 0, has_rotary=has_rotary)
        elif mode in (20, 30):
            self._arc(b, w, target, has_rotary)
        elif mode in (50, 51):
            self._bezier(b, w, target, has_rotary)
        else:
            self._nurbs_point(b, w, target)

    def _feed(self, b: Block, length: float, rapid: bool) -> float:
        if rapid:
            return self.feed_max
        if self.feed is None or self.feed <= 0:
            raise GcodeError(
                b.line,
                b.text,
                "no feed rate set (F)" + (" for this inverse-time (G93) move" if self.inverse_time else ""),
            )
        if self.inverse_time:
            feed = length * self.feed / 60.0  # F = 1 / minutes for this move
        elif self.per_rev:
            if self.speed <= 0:
                raise GcodeError(b.line, b.text, "G95 feed per revolution with no spindle speed (S)")
            feed = self.feed * self.units * self.speed / 60.0
        else:
            feed = self.feed * self.units / 60.0
        if feed > self.feed_max:
            self.note(b, Severity.INFO, f"feed {feed:.1f} mm/s capped at {self.feed_max:g}")
            feed = self.feed_max
        return feed

    def _emit(self, b: Block, move: dict, end: list[float], feed: float, has_rotary: bool) -> None:
        move["feed"] = round(feed, 6)
        if self.rotary and (has_rotary or self.axis_pending):
            a, c = math.radians(end[3]), math.radians(end[5])
            move["axis"] = [
                round(math.sin(a) * math.sin(c), 12),
                round(math.sin(a) * math.cos(c), 12),
                round(math.cos(a), 12),
            ]
            self.axis_pending = False
        self.moves.append(move)
        self.lines.append(b.line)
        self.tolerances.append(EXACT)
        self.emitted = (end[0], end[1], end[2])

    def _skip(self, b: Block, end: list[float], has_rotary: bool, what: str) -> None:
        rotated = has_rotary and (end[3] != self.pos[3] or end[5] != self.pos[5])
        if rotated:
            self.axis_pending = True
            self.note(b, Severity.INFO, "rotary-only move: its orientation is folded into the next move")
        else:
            self.note(b, Severity.INFO, f"zero-length {what} dropped")
        self.pos = end

    def _line(self, b: Block, end: list[float], rapid: bool, has_rotary: bool) -> None:
        xyz = end[:3]
        if math.dist(xyz, self.emitted) < EQUAL_D:
            self._skip(b, end, has_rotary, "move")
            return
        feed = self._feed(b, math.dist(xyz, self.emitted), rapid)
        self._emit(b, {"type": "line", "to": [round(v, 6) for v in xyz]}, end, feed, has_rotary)
        self.tolerances[-1] = dataclasses.replace(self.path_mode, rapid=True) if rapid else self.path_mode
        self.pos = end

    def _aligned(self, m, sign: float = -1.0) -> list[float]:
        """xyz of machine coordinates `m` turned by minus the rotation of the coordinate system in
        use (sign +1: back), so that its planes G17/G18/G19 lie along the axes."""
        x, y = self._turn(self.g5x, m[0], m[1], sign)
        return [x, y, m[2]]

    def _arc(self, b: Block, w: dict, end_m: list[float], has_rotary: bool) -> None:
        # worked in the frame of the program's axes (aligned), emitted in machine coordinates
        iu, iv, inormal = PLANES[self.plane]
        start, end, here = self._aligned(self.emitted), self._aligned(end_m), self._aligned(self.pos)
        p = w.pop("P", 1.0)
        if p != int(p) or p < 1:
            raise GcodeError(b.line, b.text, "arc P (turns) must be an integer >= 1")
        su, sv, eu, ev = start[iu], start[iv], end[iu], end[iv]
        chord = math.hypot(eu - su, ev - sv)
        ccw = self.motion == 30
        if "R" in w:
            for k in "IJK":
                if k in w:
                    self.note(b, Severity.WARNING, f"{k} ignored: the arc is given by R")
                    w.pop(k)
            radius_word = w.pop("R") * self.units
            r = abs(radius_word)
            if chord < EQUAL_D:
                raise GcodeError(b.line, b.text, "a radius-format arc cannot end where it starts")
            half = chord / 2
            if half > r:
                if half - r > max(1e-3 * r, 5e-3):
                    raise GcodeError(b.line, b.text, f"radius {r:g} mm is shorter than half the chord ({half:g} mm)")
                r = half
            h = math.sqrt(max(r * r - half * half, 0.0))
            # the left of the chord (seen along the normal) holds the centre of a short CCW arc
            lu, lv = -(ev - sv) / chord, (eu - su) / chord
            side = (1.0 if ccw else -1.0) * (1.0 if radius_word > 0 else -1.0)
            cu, cv = (su + eu) / 2 + side * h * lu, (sv + ev) / 2 + side * h * lv
        else:
            words = {i: OFFSET_WORD[i] for i in (iu, iv)}
            normal_word = OFFSET_WORD[inormal]
            if normal_word in w:
                self.note(b, Severity.WARNING, f"{normal_word} is not an offset in this plane: ignored")
                w.pop(normal_word)
            if not any(k in w for k in words.values()):
                raise GcodeError(b.line, b.text, "arc without a centre (I/J/K) or radius (R)")
            offsets = {i: w.pop(words[i], None) for i in (iu, iv)}
            if self.arc_absolute:
                at = self.to_program(self.pos)
                for i, v in offsets.items():
                    if v is not None:
                        at[i] = v * self.units
                centre = self._aligned(self.to_machine(at))
            else:
                centre = [here[i] + (offsets.get(i) or 0.0) * self.units for i in range(3)]
            cu, cv = centre[iu], centre[iv]
            r1, r2 = math.hypot(su - cu, sv - cv), math.hypot(eu - cu, ev - cv)
            diff = abs(r1 - r2)
            # LinuxCNC's tolerance: 0.5 mm, or 0.005 mm and 0.1 % of the radius
            if diff > 0.5 or (diff > 0.005 and diff > 1e-3 * max(r1, r2)):
                raise GcodeError(
                    b.line, b.text, f"radius to end of arc differs from radius to start: {r1:.4f} vs {r2:.4f} mm"
                )
            if chord >= EQUAL_D:
                # the centre moves onto the chord's bisector, so both radii agree exactly
                mu, mv = (su + eu) / 2, (sv + ev) / 2
                lu, lv = -(ev - sv) / chord, (eu - su) / chord
                t = (cu - mu) * lu + (cv - mv) * lv
                cu, cv = mu + t * lu, mv + t * lv
                if diff > 1e-3 * max(r1, r2):
                    self.note(
                        b,
                        Severity.WARNING,
                        f"radii differ by {diff:.4f} mm: centre moved onto the bisector of the chord",
                    )
        r = math.hypot(su - cu, sv - cv)
        if chord < EQUAL_D:
            sweep, turns = 2 * math.pi * p, int(p)
        else:
            a0 = math.atan2(sv - cv, su - cu)
            a1 = math.atan2(ev - cv, eu - cu)
            sweep = (a1 - a0) % (2 * math.pi) if ccw else (a0 - a1) % (2 * math.pi)
            sweep += 2 * math.pi * (p - 1)
            turns = int(p) - 1
        rise = end[inormal] - start[inormal]
        length = math.hypot(r * sweep, rise)
        if r < EQUAL_D / 2 and abs(rise) >= EQUAL_D:
            self.note(b, Severity.INFO, f"helix of radius {r:.2g} mm: converted as a line")
            self._line(b, end_m, rapid=False, has_rotary=has_rotary)
            return
        if r < EQUAL_D / 2 or length < EQUAL_D:
            self._skip(b, end_m, has_rotary, "arc")
            return
        centre3 = [0.0, 0.0, 0.0]
        centre3[iu], centre3[iv], centre3[inormal] = cu, cv, start[inormal]
        normal = [0, 0, 0]
        normal[inormal] = 1 if ccw else -1
        if self.rotations[self.g5x]:
            centre3 = self._aligned(centre3, 1.0)
            normal = [round(v, 12) for v in self._aligned(normal, 1.0)]
        move = {
            "type": "arc",
            "to": [round(v, 6) for v in end_m[:3]],
            "center": [round(v, 6) for v in centre3],
            "normal": normal,
        }
        if turns:
            move["turns"] = turns
        self._emit(b, move, end_m, self._feed(b, length, rapid=False), has_rotary)
        self.tolerances[-1] = self.path_mode
        self.pos = end_m

    def _bezier(self, b: Block, w: dict, end: list[float], has_rotary: bool) -> None:
        if self.plane != 170:
            raise GcodeError(b.line, b.text, "G5/G5.1 splines need the XY plane (G17)")
        if abs(end[2] - self.pos[2]) > 1e-9 or has_rotary:
            raise GcodeError(b.line, b.text, "G5/G5.1 splines move X and Y only")
        start = self.emitted
        s = list(start)
        e = [end[0], end[1], start[2]]
        if self.motion == 51:
            i, j = self._turn(self.g5x, w.pop("I", 0.0) * self.units, w.pop("J", 0.0) * self.units)
            if i == 0 and j == 0:
                self.note(b, Severity.WARNING, "G5.1 without I/J offset: converted as a line")
                self._line(b, end, rapid=False, has_rotary=False)
                return
            points = [s, [self.pos[0] + i, self.pos[1] + j, s[2]], e]
        else:
            if "P" not in w or "Q" not in w:
                raise GcodeError(b.line, b.text, "G5 needs both P and Q")
            if ("I" in w) != ("J" in w):
                raise GcodeError(b.line, b.text, "G5 needs both I and J, or neither")
            if "I" in w:
                i, j = self._turn(self.g5x, w.pop("I") * self.units, w.pop("J") * self.units)
            elif self.last_g5_pq is not None:
                i, j = -self.last_g5_pq[0], -self.last_g5_pq[1]
            else:
                raise GcodeError(b.line, b.text, "the first G5 of a series needs I and J")
            pp, qq = self._turn(self.g5x, w.pop("P") * self.units, w.pop("Q") * self.units)
            self.last_g5_pq = (pp, qq)
            points = [s, [self.pos[0] + i, self.pos[1] + j, s[2]], [end[0] + pp, end[1] + qq, s[2]], e]
        if max(math.dist(s, q) for q in points) < EQUAL_D:
            self._skip(b, end, False, "spline")
            return
        move = bezier([[round(v, 6) for v in q] for q in points])
        length = polyline_length(move, 32) if self.inverse_time else 0.0
        self._emit(b, move, end, self._feed(b, length, rapid=False), False)
        self.pos = end

    # ---- NURBS blocks ------------------------------------------------------------------------
    def _continues_nurbs(self, b: Block) -> bool:
        nb = self.nurbs
        words = set(b.words) - {"N"}
        if nb.kind == 52:
            return not b.mcodes and set(b.gcodes) <= {52} and words <= {"X", "Y", "P", "L"}
        return not b.mcodes and set(b.gcodes) <= {62} and words <= {"X", "Y", "Z", "R", "K", "P", "Q", "F"}

    def _nurbs_point(self, b: Block, w: dict, target: list[float]) -> None:
        kind = self.motion
        if self.plane != 170:
            raise GcodeError(b.line, b.text, "NURBS blocks need the XY plane (G17)")
        opening = self.nurbs is None
        if opening:
            start = self.emitted
            order = 3
            self.nurbs = NurbsBlock(kind=kind, line=b.line, text=b.text, order=order)
            if kind == 52:
                # LinuxCNC: the current point is the first control point; a G5.2 P without
                # X Y gives its weight
                first_w = w["P"] if ("X" not in b.words and "Y" not in b.words and "P" in w) else 1.0
                self.nurbs.points.append(list(start))
                self.nurbs.weights.append(first_w)
                if "X" not in b.words and "Y" not in b.words:
                    w.pop("P", None)
        nb = self.nurbs
        if kind == 52:
            if "L" in w:
                level = w.pop("L")
                if level != int(level):
                    raise GcodeError(b.line, b.text, "G5.2 L (order) must be an integer")
                nb.order = max(int(level), 3)
            if "X" in b.words and "Y" in b.words:
                nb.points.append([target[0], target[1], nb.points[0][2]])
                nb.weights.append(w.pop("P", 1.0))
            elif "X" in b.words or "Y" in b.words:
                raise GcodeError(b.line, b.text, "a G5.2 control point needs both X and Y")
        else:
            if opening:
                if "P" not in w:
                    raise GcodeError(b.line, b.text, "the first G6.2 line needs P (order)")
                nb.order = int(w.pop("P"))
                if "Q" in w:
                    w.pop("Q")  # interpolation mode of LinuxCNC's NICU planner; ours plans itself
            if "X" in b.words or "Y" in b.words or "Z" in b.words:
                nb.points.append(target[:3])
                nb.weights.append(w.pop("R", 1.0))
            if "K" in w:
                nb.knots.append(w.pop("K"))
        self.pos = target

    def _close_nurbs(self, b: Block) -> None:
        nb, self.nurbs = self.nurbs, None
        opened = Block(line=nb.line, text=nb.text)
        if nb.kind == 52:
            if 53 not in b.gcodes:
                raise GcodeError(nb.line, nb.text, f"G5.2 NURBS block interrupted at line {b.line} before its G5.3")
            knots = clamped_uniform_knots(len(nb.points), nb.order)
        else:
            knots = nb.knots
        why = check_nurbs(nb.points, nb.weights, knots, nb.order)
        if why:
            raise GcodeError(nb.line, nb.text, f"NURBS block: {why}")
        start = self.emitted
        first = nb.points[0]
        if math.dist(first, start) >= EQUAL_D:
            self.note(
                opened,
                Severity.WARNING,
                "NURBS does not start at the current point: a line to its first control point is inserted",
            )
            feed = self._feed(opened, math.dist(first, start), False)
            self._emit(opened, {"type": "line", "to": [round(v, 6) for v in first]}, first + self.pos[3:], feed, False)
        move = nurbs_move([[round(v, 6) for v in q] for q in nb.points], nb.weights, knots, nb.order)
        end = nb.points[-1] + self.pos[3:]
        if max(math.dist(first, q) for q in nb.points) < EQUAL_D:
            self._skip(opened, end, False, "NURBS")
            return
        length = polyline_length(move) if self.inverse_time else 0.0
        self._emit(opened, move, end, self._feed(opened, length, False), False)
        self.pos = end
