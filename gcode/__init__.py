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
G20/G21, G90/G91, G93 inverse time (feed = length x F / 60) and G94 (units/min -> mm/s), G53,
G54-G59.3 with G10 L2/L20, G92/G92.1/G92.2/G92.3, G28/G30 (through parameters 5161/5181),
G80, comments `( )` and `;`, N numbers, `#` parameters (numbered and named) with assignments,
expressions and the RS274/NGC functions, `%` tape markers, M2/M30 (end: later lines reported).

Choices, each reported by a diagnostic on its line:
- Block delete `/`: the switch is taken as on, so the line is skipped (warning).
- Zero-length moves (within 1e-3 mm of where the last emitted move ended) are dropped (info),
  so dropped moves never accumulate an offset between the G-code and the job.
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
- G64 P (path tolerance): the corner between two feed lines becomes an arc that stays within P
  of it (`blend.py`); G61, G61.1 and G64 without P keep the exact path, which stops at corners. Unsupported G codes, canned cycles and probing: error diagnostics, line skipped.
- The program starts at the machine origin for axes it has not programmed (warning).
- A program with no G20/G21 before its first move is read in `units` ("mm" unless told "inch"),
  as LinuxCNC reads it in the machine's units (warning).
`GcodeError` is raised for what cannot be converted at all (syntax, an arc with no centre, an
unclosed G5.2 block, a feed move with no feed rate, O-word control flow ...).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

from .blend import blend_corners
from .interpreter import INCH, Diagnostic, Interpreter, Severity
from .lexer import GcodeError, read_line

_UNITS = {"mm": 1.0, "inch": INCH}
SUFFIXES = (".ngc", ".nc", ".gcode", ".tap", ".cnc")     # a file with one of these names is G-code
_O_WORD = re.compile(r"\s*/?\s*(?:[nN]\s*\d+\s*)?[oO]")

__all__ = ["SUFFIXES", "Conversion", "Diagnostic", "GcodeError", "Severity", "convert", "main_gcode"]


@dataclass(slots=True)
class Conversion:
    job: dict
    diagnostics: list[Diagnostic] = field(default_factory=list)
    lines: list[int] = field(default_factory=list)
    blended: int = 0  # corners replaced by an arc under G64 P

    def bounds(self) -> tuple[list[float], list[float]]:
        """Bounding box (mm) of the path: arcs sampled, NURBS by their control points (hull)."""
        lo, hi = [math.inf] * 3, [-math.inf] * 3
        current = None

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
    c, to, nrm = m["center"], m["to"], m["normal"]
    k = next(i for i in range(3) if nrm[i])
    iu, iv = {0: (1, 2), 1: (2, 0), 2: (0, 1)}[k]
    sign = nrm[k]
    a0 = math.atan2(start[iv] - c[iv], start[iu] - c[iu])
    a1 = math.atan2(to[iv] - c[iv], to[iu] - c[iu])
    sweep = ((a1 - a0) * sign) % (2 * math.pi) + 2 * math.pi * m.get("turns", 0)
    if sweep < 1e-12:
        sweep = 2 * math.pi
    r = math.hypot(start[iu] - c[iu], start[iv] - c[iv])
    out = []
    for j in range(n + 1):
        a = a0 + sign * sweep * j / n
        p = [0.0, 0.0, 0.0]
        p[iu], p[iv] = c[iu] + r * math.cos(a), c[iv] + r * math.sin(a)
        p[k] = start[k] + (to[k] - start[k]) * j / n
        out.append(p)
    return out


def convert(text: str, *, name: str = "gcode", printer: str | None = None,
            feed_max: float = 1000.0, rotary: bool = False,
            origin: tuple[float, float, float] | None = None, units: str = "mm") -> Conversion:
    """Convert a G-code program to a job document; see the module docstring for the rules.

    `origin` (mm) is where the program's machine zero lies in the printer's base frame: every
    position of the job is translated by it, to fit a part into a printer's work envelope.
    `units` ("mm" or "inch") are the machine's default units, in force until a G20/G21.
    """
    if units not in _UNITS:
        raise ValueError(f"units must be one of {sorted(_UNITS)}, not {units!r}")
    if not (feed_max > 0 and math.isfinite(feed_max)):
        raise ValueError(f"feed_max must be a positive number of mm/s, not {feed_max!r}")
    if origin is not None and (len(origin) != 3 or not all(map(math.isfinite, origin))):
        raise ValueError(f"origin must be three finite numbers (mm), not {origin!r}")
    interp = Interpreter(feed_max=feed_max, rotary=rotary, units=_UNITS[units])
    lineno = 0
    for lineno, raw in enumerate(text.splitlines(), start=1):
        if _O_WORD.match(raw):
            raise GcodeError(lineno, raw, "O-word subroutines and control flow are not supported")
        interp.run(read_line(raw, lineno, interp.params))
    interp.finish(lineno)
    blended = blend_corners(interp.moves, interp.lines, interp.tolerances)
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
    return Conversion(job=job, diagnostics=interp.diagnostics, lines=interp.lines, blended=blended)


def main_gcode(argv: list[str] | None = None) -> int:
    """`printctl gcode FILE.ngc [-o JOB.json]`: exit 0, or 2 when the file cannot be converted."""
    ap = argparse.ArgumentParser(prog="printctl gcode", description=__doc__.splitlines()[0])
    ap.add_argument("file", type=Path)
    ap.add_argument("-o", "--output", type=Path, help="job document to write (default: stdout)")
    ap.add_argument("--printer", help="the job's printer field")
    ap.add_argument("--name", help="the job's name (default: the file's stem)")
    ap.add_argument("--feed-max", type=float, default=1000.0, help="rapid (G0) speed, mm/s")
    ap.add_argument("--rotary", action="store_true", help="A/C words give the tool axis (xyzac)")
    ap.add_argument("--origin", type=float, nargs=3, metavar=("DX", "DY", "DZ"),
                    help="translate the job by this vector, mm (to fit a work envelope)")
    ap.add_argument("--units", choices=sorted(_UNITS), default="mm",
                    help="units of a program that has no G20/G21 before its first move (default: mm)")
    ap.add_argument("-q", "--quiet", action="store_true", help="report only warnings and errors")
    args = ap.parse_args(argv)
    try:
        text = args.file.read_text(encoding="utf-8", errors="replace")
        result = convert(text, name=args.name or args.file.stem, printer=args.printer,
                         feed_max=args.feed_max, rotary=args.rotary,
                         origin=tuple(args.origin) if args.origin else None, units=args.units)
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
