"""O-word control flow, as LinuxCNC defines its O codes: a program runs line by line into the
`Interpreter`, with subroutines, conditionals and loops.

- `o<name> sub` ... `o<name> endsub [value]` define a subroutine (skipped where it stands);
  `o<name> call [a1] [a2] ...` runs it with #1, #2, ... set to the arguments (up to 30; #1..#30 are
  restored on return, named parameters without a leading "_" are local to the call);
  `o<name> return [value]` returns early. A value sets #<_value> and #<_value_returned> (both
  cleared at each call). A subroutine may be called before or after its definition; one not in
  the program is read from `name.ngc` in the first directory of `subroutine_path` that has it
  (lower-case letters, digits, "-" and "_" only, as LinuxCNC asks), a file holding its definition.
- `if` / `elseif` / `else` / `endif`; `while` / `endwhile`; `do` / `while`; `repeat [n]` /
  `endrepeat`; `break` and `continue` leave or restart the innermost loop of their label.
- `o[expression] call` calls by computed number.
- Fanuc-style numbered programs (on by default in LinuxCNC): `M98 P100 [L n]` runs the lines
  after the block `O100` up to its `M99`, n times (L0: not at all), with #1..#30 shared with the
  caller. A bare `O1000` met in the flow of the program (a program number) is ignored; `M99` in
  the main program (LinuxCNC: start again, forever) is refused.

A runaway program is refused (`GcodeError` naming the line), never run forever: calls nest at most
`MAX_CALL_DEPTH` deep (LinuxCNC's limit), one loop runs at most `max_iterations` times per entry,
and the whole run executes at most `max_blocks` blocks beyond the program's own lines.
Lines of a subroutine file are reported at the line of the main program's call, their text
prefixed by the file name and its line (`probe.ngc:3: G1 X1`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from .interpreter import Interpreter, Severity
from .lexer import Block, GcodeError, OWord, read_line, read_o_word, read_values

MAX_CALL_DEPTH = 10  # LinuxCNC's INTERP_SUB_ROUTINE_LEVELS
MAX_ITERATIONS = 10_000
MAX_BLOCKS = 250_000  # about 5 s of converting on a busy machine: never a hang of the server
_FILE_NAME = re.compile(r"[a-z0-9_-]+")
_LOOPS = ("while", "do", "repeat")
_CLOSES = {"endsub": "sub", "endif": "if", "endwhile": "while", "endrepeat": "repeat"}


def _o(label: str) -> str:
    """An O word as written: o100, o<name>."""
    return f"o{label}" if label.isdigit() else f"o<{label}>"


@dataclass(slots=True)
class Unit:
    """One file's lines and the structure of its O words, matched once before the run."""

    name: str  # "" for the main program, else the subroutine file's name
    lines: list[str]
    owords: dict[int, OWord] = field(default_factory=dict)  # by line index
    end: dict[int, int] = field(default_factory=dict)  # opening <-> closing line (both ways)
    branches: dict[int, list[int]] = field(default_factory=dict)  # if -> its elseif/else/endif
    endif: dict[int, int] = field(default_factory=dict)  # elseif/else -> the endif of its if
    loop: dict[int, int] = field(default_factory=dict)  # break/continue -> its loop's opening
    do_end: set = field(default_factory=set)  # `while` lines that close a `do`
    subs: dict[str, int] = field(default_factory=dict)  # label -> index of its `sub` line
    numbered: dict[str, int] = field(default_factory=dict)  # label -> index of its bare `O` line

    @classmethod
    def read(cls, name: str, text: str) -> Unit:
        unit = cls(name, text.splitlines())
        stack: list[tuple[str, str, int]] = []  # (keyword, label, index) of the open blocks
        for i, raw in enumerate(unit.lines):
            ow = read_o_word(raw, i + 1)
            if ow is None:
                continue
            unit.owords[i] = ow
            k, label = ow.keyword, ow.label
            if label is None and k != "call":
                raise GcodeError(ow.line, raw, "an O-word number given by an expression is supported with call only")

            def fail(why: str, ow: OWord = ow) -> GcodeError:
                return GcodeError(ow.line, ow.text, why)

            top = stack[-1] if stack else None
            if k == "":
                unit.numbered.setdefault(label, i)
            elif k == "sub":
                if stack:
                    raise fail(f"a subroutine defined inside {_o(top[1])} {top[0]}")
                if label in unit.subs:
                    raise fail(f"subroutine o<{label}> defined twice (first at line {unit.subs[label] + 1})")
                unit.subs[label] = i
                stack.append((k, label, i))
            elif k in ("if", "do", "repeat") or (k == "while" and not (top and top[:2] == ("do", label))):
                stack.append((k, label, i))
            elif k == "while":  # closes its do
                stack.pop()
                unit.end[top[2]], unit.end[i] = i, top[2]
                unit.do_end.add(i)
            elif k in _CLOSES or k in ("elseif", "else"):
                opener = _CLOSES.get(k, "if")
                if not (top and top[:2] == (opener, label)):
                    inner = f": {_o(top[1])} {top[0]} (line {top[2] + 1}) is still open" if top else ""
                    raise fail(f"{k} without its {_o(label)} {opener}{inner}")
                if opener == "if":
                    branches = unit.branches.setdefault(top[2], [])
                    if branches and unit.owords[branches[-1]].keyword == "else" and k != "endif":
                        raise fail(f"{k} after the else of {_o(label)}")
                    branches.append(i)
                if k not in ("elseif", "else"):
                    stack.pop()
                    unit.end[top[2]], unit.end[i] = i, top[2]
            elif k in ("break", "continue", "return"):
                wanted = ("sub",) if k == "return" else _LOOPS
                # the innermost open block of that label, within the subroutine being defined
                inner = next(
                    ((kw, j) for kw, lb, j in reversed(stack) if (lb == label and kw in wanted) or kw == "sub"), None
                )
                if inner is None or inner[0] not in wanted or unit.owords[inner[1]].label != label:
                    raise fail(f"{k} outside its {_o(label)} " + ("sub" if k == "return" else "loop"))
                unit.loop[i] = inner[1]
        if stack:
            k, label, j = stack[-1]
            raise GcodeError(j + 1, unit.lines[j], f"{_o(label)} {k} is never closed")
        for j in unit.branches:
            for b in unit.branches[j][:-1]:
                unit.endif[b] = unit.end[j]
        return unit

    def where(self, i: int, call_line: int) -> tuple[int, str]:
        """The line number and text a block of this unit is reported with."""
        if not self.name:
            return i + 1, self.lines[i]
        return call_line, f"{self.name}:{i + 1}: {self.lines[i]}"


@dataclass(slots=True)
class _Frame:
    unit: Unit
    pc: int
    call_line: int  # the main program's line this frame runs for (its own line in the main unit)
    saved: dict | None = None  # #1..#30 of the caller, restored at return (o-call frames)
    kind: str = "main"  # "main", "sub" (o-call) or "m98"
    again: int = 0  # M98 L: runs left after this one
    entry: int = 0  # the first line of an M98 subprogram
    repeats: dict = field(default_factory=dict)  # repeat line -> runs left
    counts: dict = field(default_factory=dict)  # loop opening -> iterations since its entry


class Program:
    """Runs a program's lines into an `Interpreter`, following its O words."""

    def __init__(
        self,
        interp: Interpreter,
        text: str,
        *,
        subroutine_path=(),
        max_iterations: int = MAX_ITERATIONS,
        max_blocks: int = MAX_BLOCKS,
    ):
        self.interp = interp
        self.main = Unit.read("", text)
        self.path = [Path(p) for p in subroutine_path]
        self.max_iterations = max_iterations
        self.max_blocks = max_blocks
        self.budget = len(self.main.lines) + max_blocks
        self.subs: dict[str, tuple[Unit, int]] = {k: (self.main, i) for k, i in self.main.subs.items()}
        self.frames = [_Frame(self.main, 0, 0)]

    def run(self) -> None:
        interp = self.interp
        while not interp.ended:
            f = self.frames[-1]
            if f.pc >= len(f.unit.lines):
                if len(self.frames) == 1:
                    break
                raise GcodeError(
                    *f.unit.where(len(f.unit.lines) - 1, f.call_line), "the subroutine file ends inside its subroutine"
                )
            self.budget -= 1
            line, text = f.unit.where(f.pc, f.call_line)
            if self.budget < 0:
                raise GcodeError(
                    line,
                    text,
                    "the program runs more blocks than its lines plus "
                    f"{self.max_blocks:,}: a runaway program is refused",
                )
            ow = f.unit.owords.get(f.pc)
            if ow is not None:
                self._oword(f, ow, line, text)
                continue
            b = (
                read_line(f.unit.lines[f.pc], line, interp.params)
                if not f.unit.name
                else self._read_sub_line(f, line, text)
            )
            if 98 in b.mcodes or 99 in b.mcodes:
                self._m98(f, b)
            else:
                interp.run(b)
                f.pc += 1
        if interp.ended and len(self.frames) == 1:
            self._after_the_end(self.frames[0].pc)
        interp.finish(len(self.main.lines))

    def _after_the_end(self, i: int) -> None:
        """Lines after M2/M30 are read and reported by the interpreter, as before; subroutines
        defined there (o-word ones, and numbered ones up to their M99) are not reported."""
        lines, owords = self.main.lines, self.main.owords
        numbered = False
        while i < len(lines):
            ow = owords.get(i)
            if ow is not None and ow.keyword == "sub":
                i = self.main.end[i] + 1
                continue
            if ow is not None and ow.keyword == "":
                numbered = True
            elif numbered:
                numbered = 99 not in read_line(lines[i], i + 1, self.interp.params).mcodes
            elif ow is not None:
                self.interp.note(Block(i + 1, lines[i]), Severity.WARNING, "after the program end (M2/M30): ignored")
            else:
                self.interp.run(read_line(lines[i], i + 1, self.interp.params))
            i += 1

    def _read_sub_line(self, f: _Frame, line: int, text: str) -> Block:
        try:
            b = read_line(f.unit.lines[f.pc], line, self.interp.params)
        except GcodeError as exc:
            raise GcodeError(line, text, exc.message) from None
        b.text = text
        return b

    # ---- O words ------------------------------------------------------------------------------
    def _values(self, ow: OWord, line: int, text: str, count: range) -> list[float]:
        values = read_values(ow.rest, self.interp.params, line, text)
        if len(values) not in count:
            want = f"{count.start}" if len(count) == 1 else f"{count.start} to {count.stop - 1}"
            raise GcodeError(line, text, f"{_o(ow.label)} {ow.keyword} takes {want} values, got {len(values)}")
        return values

    def _test(self, ow: OWord, line: int, text: str) -> bool:
        return self._values(ow, line, text, range(1, 2))[0] != 0.0

    def _count(self, f: _Frame, opening: int, line: int, text: str) -> None:
        n = f.counts.get(opening, 0) + 1
        if n > self.max_iterations:
            raise GcodeError(
                line,
                text,
                f"the loop {_o(f.unit.owords[opening].label)} runs more than "
                f"{self.max_iterations:,} times: a runaway program is refused",
            )
        f.counts[opening] = n

    def _leave_loop(self, f: _Frame, opening: int) -> None:
        """Out of the loop, and out of every loop within it: each starts afresh when entered again."""
        end = f.unit.end[opening]
        for state in (f.counts, f.repeats):
            for j in [j for j in state if opening <= j <= end]:
                del state[j]
        f.pc = end + 1

    def _oword(self, f: _Frame, ow: OWord, line: int, text: str) -> None:
        u, i, k = f.unit, f.pc, ow.keyword
        params = self.interp.params
        if k == "sub":  # a definition, met in the flow of the program: skipped
            f.pc = u.end[i] + 1
        elif k in ("endsub", "return"):
            if f.kind != "sub":
                raise GcodeError(line, text, f"{k} in an M98 subprogram (it ends with M99)")
            values = self._values(ow, line, text, range(0, 2))
            params.leave(f.saved)
            if values:
                params["_VALUE"], params["_VALUE_RETURNED"] = values[0], 1.0
            self.frames.pop()
        elif k == "call":
            self._call(f, ow, line, text)
        elif k == "if":
            f.pc = u.end[i] + 1
            if self._test(ow, line, text):
                f.pc = i + 1
            else:
                for b in u.branches[i][:-1]:
                    bw = u.owords[b]
                    bline, btext = u.where(b, f.call_line)
                    if bw.keyword == "else" or self._test(bw, bline, btext):
                        f.pc = b + 1
                        break
        elif k in ("elseif", "else"):  # the branch taken before it is done
            f.pc = u.endif[i] + 1
        elif k == "while" and i in u.do_end:
            if self._test(ow, line, text):
                f.pc = u.end[i]
            else:
                self._leave_loop(f, u.end[i])
        elif k == "while":
            if self._test(ow, line, text):
                self._count(f, i, line, text)
                f.pc = i + 1
            else:
                self._leave_loop(f, i)
        elif k == "do":
            self._count(f, i, line, text)
            f.pc = i + 1
        elif k == "repeat":
            if i not in f.repeats:
                n = self._values(ow, line, text, range(1, 2))[0]
                f.repeats[i] = int(n + 0.5) if n >= 0 else 0  # LinuxCNC rounds to an integer
                if f.repeats[i] > self.max_iterations:
                    raise GcodeError(
                        line,
                        text,
                        f"repeat {f.repeats[i]:,} is more than "
                        f"{self.max_iterations:,} times: a runaway program is refused",
                    )
            if f.repeats[i] > 0:
                f.repeats[i] -= 1
                f.pc = i + 1
            else:
                self._leave_loop(f, i)
        elif k in ("endwhile", "endrepeat"):
            f.pc = u.end[i]
        elif k == "break":
            self._leave_loop(f, u.loop[i])
        elif k == "continue":
            opening = u.loop[i]
            f.pc = opening if u.owords[opening].keyword == "while" else u.end[opening]
        elif k == "endif":
            f.pc = i + 1
        else:  # a bare program number
            self.interp.note(Block(line, text), Severity.INFO, f"O{ow.label}: a program number: ignored")
            f.pc = i + 1

    def _call(self, f: _Frame, ow: OWord, line: int, text: str) -> None:
        label = ow.label
        if label is None:
            (n,) = read_values(ow.label_expr, self.interp.params, line, text)
            if n != int(n) or n < 0:
                raise GcodeError(line, text, f"O-word number {n:g} is not a whole number")
            label = str(int(n))
        args = self._values(ow, line, text, range(0, 31))
        unit, start = self._find(label, line, text)
        if len(self.frames) > MAX_CALL_DEPTH:
            raise GcodeError(
                line, text, f"subroutine calls nested more than {MAX_CALL_DEPTH} deep: a runaway program is refused"
            )
        params = self.interp.params
        params["_VALUE"], params["_VALUE_RETURNED"] = 0.0, 0.0
        f.pc += 1
        saved = params.enter(args)
        self.frames.append(_Frame(unit, start + 1, line if not f.unit.name else f.call_line, saved, kind="sub"))

    def _m98(self, f: _Frame, b: Block) -> None:
        """M98 P- L-: a call of a numbered subprogram; M99: its return."""
        if set(b.mcodes) == {98, 99} or b.gcodes or set(b.words) - {"N", "P", "L"}:
            raise GcodeError(b.line, b.text, "M98/M99 share their block only with P, L and N")
        if 99 in b.mcodes:
            if f.kind == "main":
                raise GcodeError(
                    b.line, b.text, "M99 in the main program repeats it forever: a runaway program is refused"
                )
            if f.kind != "m98":
                raise GcodeError(b.line, b.text, "M99 in an o-word subroutine (it ends with endsub)")
            if f.again:
                f.again, f.pc = f.again - 1, f.entry
                return
            self.interp.params.leave(None)
            self.frames.pop()
            return
        p, n = b.words.get("P"), b.words.get("L", 1.0)
        if p is None or p != int(p) or p < 0 or n != int(n) or n < 0:
            raise GcodeError(b.line, b.text, "M98 needs P, a program number, and L, a whole count")
        if n > self.max_iterations:
            raise GcodeError(
                b.line, b.text, f"M98 L{n:g} is more than {self.max_iterations:,} times: a runaway program is refused"
            )
        label = str(int(p))
        unit = f.unit if label in f.unit.numbered else self.main
        if label not in unit.numbered:
            raise GcodeError(b.line, b.text, f"M98 P{label}: no block O{label} in the program")
        f.pc += 1
        if n == 0:
            return
        if len(self.frames) > MAX_CALL_DEPTH:
            raise GcodeError(
                b.line, b.text, f"subroutine calls nested more than {MAX_CALL_DEPTH} deep: a runaway program is refused"
            )
        self.interp.params.enter(None)
        entry = unit.numbered[label] + 1
        self.frames.append(
            _Frame(unit, entry, b.line if not f.unit.name else f.call_line, kind="m98", again=int(n) - 1, entry=entry)
        )

    def _find(self, label: str, line: int, text: str) -> tuple[Unit, int]:
        if label in self.subs:
            return self.subs[label]
        if not _FILE_NAME.fullmatch(label):
            raise GcodeError(
                line,
                text,
                f"no subroutine o<{label}> in the program (a subroutine "
                "file's name has lower-case letters, digits, '-' and '_' only)",
            )
        for d in self.path:
            p = d / f"{label}.ngc"
            if p.is_file():
                try:
                    unit = Unit.read(p.name, p.read_text(encoding="utf-8", errors="replace"))
                except OSError as exc:
                    raise GcodeError(line, text, f"cannot read {p}: {exc.strerror}") from None
                except GcodeError as exc:
                    raise GcodeError(
                        line, text, f"{p.name} line {exc.line}: {exc.message}: {exc.text.strip()!r}"
                    ) from None
                if label not in unit.subs:
                    raise GcodeError(line, text, f"{p} does not define o<{label}> sub")
                for name, i in unit.subs.items():
                    self.subs.setdefault(name, (unit, i))
                return self.subs[label]
        where = (
            (" nor in the subroutine path " + ", ".join(map(str, self.path)))
            if self.path
            else " and no subroutine path is given"
        )
        raise GcodeError(line, text, f"no subroutine o<{label}> in the program{where}")
