"""G-code (RS274/NGC, LinuxCNC dialect) to a job document of native moves (contract section 2).

    from gcode import convert
    result = convert(open("part.ngc").read(), name="part", printer="cartesian")
    result.job          # {"name", "printer", "feed", "moves": [...]}, mm and mm/s
    result.diagnostics  # [Diagnostic(line, text, message, severity)], by line
    result.lines        # source line of every move, parallel to result.job["moves"]

Converted: G0 (a line at `feed_max`), G1, G2/G3 (I/J/K centre, incremental by default, G90.1/G91.1;
or R, negative R the long way; P turns; helical: the arc's `to` is offset along the normal and
its `center` lies in the plane of the start), planes G17/G18/G19 (normal +Z, +Y, +X for G3 and
the opposite for G2: G18's arcs are seen from +Y, so its in-plane axes are (Z, X)), G4 dwell,
G5 cubic and G5.1 quadratic splines, G5.2/G5.3 and G6.2 NURBS blocks (see `splines.py`),
G20/G21, G90/G91, G93 inverse time (feed = length x F / 60), G94 (units/min -> mm/s) and G95
(units/rev: F x S per minute), G53, G54-G59.3 with G10 L2/L20 (L2 R turns a system about Z: lines,
arcs in every plane with their normal, spline offsets and increments turn with it; R with L20 is
refused, as LinuxCNC does), G52 and G92/G92.1/G92.2/G92.3 (one offset, kept in #5210-#5216 as
LinuxCNC keeps it), G28/G30 (through parameters 5161/5181), G80 (beside another motion code in
one block it yields to it, as LinuxCNC's `read_g`), comments `( )` and `;`, N numbers, `#`
parameters (numbered, named local `#<name>` and global `#<_name>`; LinuxCNC's predefined
`#<_x>`..`#<_c>`, `#<_abs_x>`.., `#<_metric>`, `#<_imperial>`, `#<_absolute>`, `#<_incremental>`,
`#<_feed>`, `#<_rpm>`, `#<_plane>`, `#<_coord_system>`, `#<_motion_mode>`) with assignments,
expressions and the RS274/NGC functions, `%` tape markers, M2/M30 (end: later lines reported).
O words, as LinuxCNC defines them (`program.py`): `sub`/`endsub`/`call` with up to 30 arguments
(#1..#30 restored on return), `return` and return values (#<_value>, #<_value_returned>),
`if`/`elseif`/`else`/`endif`, `while`/`endwhile`, `do`/`while`, `repeat`/`endrepeat`,
`break`/`continue`, `o[expression] call`, subroutine files `name.ngc` found in
`subroutine_path`, and Fanuc-style numbered subprograms (`M98 P- L-` ... `O-` ... `M99`). A runaway program is refused: calls nest 10 deep at most, a loop runs at most
10,000 times per entry, and a run executes at most 250,000 blocks beyond the program's lines.

Choices, each reported by a diagnostic on its line:
- Block delete `/`: the switch is taken as on, so the line is skipped (warning).
- Zero-length moves (within 1e-3 mm of where the last emitted move ended, or of `start` before
  the first: lines, arcs, splines, anywhere in the program) are dropped (info), so dropped moves
  never accumulate an offset between the G-code and the job, and the job never begins with a
  move to where the machine already stands (which our own door would refuse).
- With `rotary=True`, A and C give `"axis": [sin A sin C, sin A cos C, cos A]` on the moves that
  carry them. A move of A/C alone has no tool-path length: its orientation is folded into the
  next emitted move, which carries the axis (info); its G93 time is lost with it.
  With `rotary=False`, A/C words are ignored (warning).
- IJK arcs whose radii differ within LinuxCNC's tolerance get their centre moved onto the
  chord's bisector, so both radii agree exactly; beyond that tolerance: `GcodeError`.
- G5.2: the current point is the first control point, as in LinuxCNC, even when the first
  `X Y` repeats it (the curve then starts with a zero tangent).
- M0 and M1 (program stops; M1 as with the optional-stop switch on) become a `pause` move after
  the block's motion, its message naming the code and line, with the block's comment.
- Feeds above `feed_max` are capped (info). Other M codes, S, T, tool length and cutter
  compensation, kinematics switches (M428/M429/M430): not applied (info or warning).
- G64 P (path tolerance, see `tolerance.py`): runs of short, gently turning feed moves become one
  fitted NURBS move and the other corners between feed lines and arcs curvature-continuous blends,
  all within P of the programmed path; G64 Q (LinuxCNC's naive CAM tolerance, P when not given)
  merges nearly collinear feed lines first. G64 without P, and a program that gives no path mode,
  take `tolerance` (the printer's `[gcode] tolerance`); G61 and G61.1 keep the exact path, which
  stops at corners. Given the printer's `accel_a` and `jerk_j`, the corners of G0 moves are
  blended too, within the same tolerance, where the blend passes at the slower move's feed (a
  slow plunge's; see `blend.py`); elsewhere they keep their stop.
- Unsupported G codes, canned cycles and probing: error diagnostics, line skipped.
- The program starts at `start` (the machine origin unless told) for axes it has not
  programmed (warning); its first curve starts there too.
- A program with no G20/G21 before its first move is read in `units` ("mm" unless told "inch"),
  as LinuxCNC reads it in the machine's units (warning).
`GcodeError` is raised for what cannot be converted at all (syntax, an arc with no centre, an
unclosed G5.2 block, a feed move with no feed rate, an O word without its match, a call of a
subroutine that is nowhere, a runaway program, a program with no move that goes anywhere ...).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from .interpreter import INCH, Diagnostic, Interpreter, Severity
from .lexer import GcodeError
from .program import Program
from .tolerance import smooth_path

_UNITS = {"mm": 1.0, "inch": INCH}
SUFFIXES = (".ngc", ".nc", ".gcode", ".tap", ".cnc")  # a file with one of these names is G-code

__all__ = ["SUFFIXES", "Conversion", "Diagnostic", "GcodeError", "Severity", "convert", "main_gcode"]


@dataclass(slots=True)
class Conversion:
    job: dict
    diagnostics: list[Diagnostic] = field(default_factory=list)
    lines: list[int] = field(default_factory=list)
    blended: int = 0  # corners blended within the tolerance
    fitted: int = 0  # runs of short moves fitted by one curve
    merged: int = 0  # nearly collinear feed lines merged into the one before (G64 Q)
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)  # where the first move starts (mm)

    def bounds(self) -> tuple[list[float], list[float]]:
        """Bounding box (mm) of the path: arcs sampled, NURBS by their control points (hull)."""
        lo, hi = [math.inf] * 3, [-math.inf] * 3
        current = self.start

        def add(p):
            for i in range(3):
                lo[i], hi[i] = min(lo[i], p[i]), max(hi[i], p[i])

        for m in self.job["moves"]:
            if m["type"] == "line":
                add(m["to"])
                current = m["to"]
            elif m["type"] == "arc":
                for p in _arc_points(current, m, 64):
                    add(p)
                current = m["to"]
            elif m["type"] == "nurbs":
                for p in m["points"]:
                    add(p)
                current = m["points"][-1]
        return lo, hi


def _arc_points(start, m, n):
    """n + 1 points along a job arc: counter-clockwise about its (unit) normal, any direction."""
    c, nrm = m["center"], m["normal"]
    u = [s - q for s, q in zip(start, c)]
    off = sum(a * b for a, b in zip(u, nrm))
    u = [a - off * b for a, b in zip(u, nrm)]
    v = [nrm[1] * u[2] - nrm[2] * u[1], nrm[2] * u[0] - nrm[0] * u[2], nrm[0] * u[1] - nrm[1] * u[0]]
    e = [t - q for t, q in zip(m["to"], c)]
    rise = sum(a * b for a, b in zip(e, nrm)) - off
    sweep = math.atan2(sum(a * b for a, b in zip(e, v)), sum(a * b for a, b in zip(e, u))) % (2 * math.pi)
    sweep += 2 * math.pi * m.get("turns", 0)
    if sweep < 1e-12:
        sweep = 2 * math.pi
    out = []
    for j in range(n + 1):
        a, f = sweep * j / n, j / n
        out.append([q + off * d + math.cos(a) * x + math.sin(a) * y + rise * f * d for q, d, x, y in zip(c, nrm, u, v)])
    return out


def convert(
    text: str,
    *,
    name: str = "gcode",
    printer: str | None = None,
    feed_max: float = 1000.0,
    rotary: bool = False,
    origin: tuple[float, float, float] | None = None,
    units: str = "mm",
    start: tuple[float, float, float] | None = None,
    subroutine_path: Sequence[str | Path] = (),
    tolerance: float = 0.0,
    accel_a: float | None = None,
    jerk_j: float | None = None,
) -> Conversion:
    """Convert a G-code program to a job document; see the module docstring for the rules.

    `origin` (mm) is where the program's machine zero lies in the printer's base frame: every
    position of the job is translated by it, to fit a part into a printer's work envelope.
    `units` ("mm" or "inch") are the machine's default units, in force until a G20/G21.
    `start` (mm, the printer's base frame) is where the tool stands when the job starts, its home
    say; by default the program's machine zero (`origin`).
    `subroutine_path`: the directories where `o<name> call` finds `name.ngc`, in order.
    `tolerance` (mm, the printer's `[gcode] tolerance`) blends the corners of a program that gives
    no G64 P (nor G61); 0 keeps its exact path.
    `accel_a` (mm/s^2) and `jerk_j` (mm/s^3), the printer's `[cartesian]` accel and jerk, let the corners of G0
    moves be blended within the tolerance too, where the blend passes at the slower move's feed.
    """
    if units not in _UNITS:
        raise ValueError(f"units must be one of {sorted(_UNITS)}, not {units!r}")
    if not (feed_max > 0 and math.isfinite(feed_max)):
        raise ValueError(f"feed_max must be a positive number of mm/s, not {feed_max!r}")
    if origin is not None and (len(origin) != 3 or not all(map(math.isfinite, origin))):
        raise ValueError(f"origin must be three finite numbers (mm), not {origin!r}")
    if not (tolerance >= 0.0 and math.isfinite(tolerance)):
        raise ValueError(f"tolerance must be a finite number of mm >= 0, not {tolerance!r}")
    limits = None
    if accel_a is not None or jerk_j is not None:
        if not all(isinstance(x, (int, float)) and x > 0 and math.isfinite(x) for x in (accel_a, jerk_j)):
            raise ValueError(
                f"accel_a and jerk_j must both be positive numbers (mm/s^2, mm/s^3), not {accel_a!r}, {jerk_j!r}"
            )
        limits = (float(accel_a), float(jerk_j))
    if start is not None and (len(start) != 3 or not all(map(math.isfinite, start))):
        raise ValueError(f"start must be three finite numbers (mm), not {start!r}")
    shift = tuple(origin) if origin is not None else (0.0, 0.0, 0.0)
    begin = tuple(start) if start is not None else shift
    interp = Interpreter(
        feed_max=feed_max, rotary=rotary, units=_UNITS[units], start=tuple(b - d for b, d in zip(begin, shift))
    )
    Program(interp, text, subroutine_path=subroutine_path).run()
    if all(m["type"] in ("dwell", "pause") for m in interp.moves):
        # a job that goes nowhere is refused at the door: say so here, at the program's end
        lines = text.splitlines() or [""]
        raise GcodeError(
            len(lines),
            lines[-1],
            "the program has no move that goes anywhere (every move ends where the machine already is)",
        )
    smoothing = smooth_path(interp.moves, interp.lines, interp.tolerances, tolerance, interp.start, limits)
    feeds = [m["feed"] for m in interp.moves if "feed" in m and m["feed"] != feed_max]
    default_feed = feeds[0] if feeds else feed_max
    for m in interp.moves:
        if m.get("feed") == default_feed:
            del m["feed"]
    job = {"name": name}
    if printer is not None:
        job["printer"] = printer
    job["feed"] = default_feed
    if origin is not None and any(origin):
        for m in interp.moves:
            for key in ("to", "center"):
                if key in m:
                    m[key] = [round(v + d, 6) for v, d in zip(m[key], origin)]
            if "points" in m:
                m["points"] = [[round(v + d, 6) for v, d in zip(p, origin)] for p in m["points"]]
    job["moves"] = interp.moves
    return Conversion(
        job=job,
        diagnostics=interp.diagnostics,
        lines=interp.lines,
        blended=smoothing.corners,
        fitted=smoothing.runs,
        merged=smoothing.merged,
        start=begin,
    )


def main_gcode(argv: list[str] | None = None) -> int:
    """`printctl gcode FILE.ngc [-o JOB.json]`: exit 0, or 2 when the file cannot be converted."""
    ap = argparse.ArgumentParser(prog="printctl gcode", description=__doc__.splitlines()[0])
    ap.add_argument("file", type=Path)
    ap.add_argument("-o", "--output", type=Path, help="job document to write (default: stdout)")
    ap.add_argument("--printer", help="the job's printer field")
    ap.add_argument("--name", help="the job's name (default: the file's stem)")
    ap.add_argument("--feed-max", type=float, default=1000.0, help="rapid (G0) speed, mm/s")
    ap.add_argument("--rotary", action="store_true", help="A/C words give the tool axis (xyzac)")
    ap.add_argument(
        "--origin",
        type=float,
        nargs=3,
        metavar=("DX", "DY", "DZ"),
        help="translate the job by this vector, mm (to fit a work envelope)",
    )
    ap.add_argument(
        "--start",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="where the tool stands when the job starts, mm (default: the origin)",
    )
    ap.add_argument(
        "--units",
        choices=sorted(_UNITS),
        default="mm",
        help="units of a program that has no G20/G21 before its first move (default: mm)",
    )
    ap.add_argument(
        "--subroutine-path",
        type=Path,
        action="append",
        metavar="DIR",
        help="where `o<name> call` finds name.ngc (repeatable; default: the file's folder)",
    )
    ap.add_argument(
        "--tolerance",
        type=float,
        default=0.0,
        metavar="MM",
        help="path tolerance of a program that gives no G64 P (default 0: its exact path)",
    )
    ap.add_argument("--accel", type=float, metavar="MM_S2", help="the printer's path acceleration (with --jerk)")
    ap.add_argument(
        "--jerk",
        type=float,
        metavar="MM_S3",
        help="the printer's path jerk: with --accel, G0 corners are blended too where that costs no time",
    )
    ap.add_argument("-q", "--quiet", action="store_true", help="report only warnings and errors")
    args = ap.parse_args(argv)
    try:
        text = args.file.read_text(encoding="utf-8", errors="replace")
        result = convert(
            text,
            name=args.name or args.file.stem,
            printer=args.printer,
            feed_max=args.feed_max,
            rotary=args.rotary,
            origin=tuple(args.origin) if args.origin else None,
            units=args.units,
            start=tuple(args.start) if args.start else None,
            subroutine_path=args.subroutine_path or [args.file.parent],
            tolerance=args.tolerance,
            accel_a=args.accel,
            jerk_j=args.jerk,
        )
    except (OSError, ValueError) as exc:
        print(f"{args.file}: {exc}", file=sys.stderr)
        return 2
    for d in result.diagnostics:
        if not (args.quiet and d.severity is Severity.INFO):
            print(f"{args.file}:{d}", file=sys.stderr)
    out = json.dumps(result.job, indent=1)
    if args.output:
        args.output.write_text(out + "\n", encoding="utf-8")
    else:
        print(out)
    return 0
