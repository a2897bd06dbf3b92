"""RS274/NGC line reader: comments, words, `#` parameters and `[...]` expressions.

A line becomes a `Block`: its G and M codes, its other words (one value per letter) and its
parameter assignments. Expressions are evaluated while reading, against the parameter table as it
was before the line (RS274/NGC: assignments on a line take effect only after the whole line is
read). Angles of the trigonometric functions are in degrees, as the standard says.

An O-word line (LinuxCNC's O codes) becomes an `OWord`: its label, keyword and the text of its
expressions, which are evaluated each time the line runs (`read_values`). The parameter table is
scoped as LinuxCNC scopes it (`Parameters`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field


class GcodeError(ValueError):
    """Input that cannot be converted at all; names the line and the offending text."""

    def __init__(self, line: int, text: str, message: str):
        super().__init__(f"line {line}: {message}: {text.strip()!r}")
        self.line = line
        self.text = text
        self.message = message


@dataclass(slots=True)
class Block:
    """One line of G-code, read and evaluated."""

    line: int
    text: str
    gcodes: list[int] = field(default_factory=list)  # code * 10: G5.1 -> 51, G1 -> 10
    mcodes: list[int] = field(default_factory=list)
    words: dict[str, float] = field(default_factory=dict)
    assignments: list[tuple[int | str, float]] = field(default_factory=list)
    block_delete: bool = False
    comments: list[str] = field(default_factory=list)

    @property
    def empty(self) -> bool:
        return not (self.gcodes or self.mcodes or self.words or self.assignments)


class Parameters:
    """The parameter table, scoped as in LinuxCNC: numbered parameters are global, and #1..#30 are
    saved at a subroutine call and restored at its return; named ones beginning with "_" are
    global, the others local to the subroutine call (or to the main program) that sets them."""

    __slots__ = ("numbered", "globals", "frames", "computed")

    LOCALS = range(1, 31)

    def __init__(self) -> None:
        self.numbered: dict[int, float] = {}
        self.globals: dict[str, float] = {"_VALUE": 0.0, "_VALUE_RETURNED": 0.0}  # set by returns
        self.frames: list[dict[str, float]] = [{}]
        # LinuxCNC's predefined read-only names (#<_x>, #<_metric>, ...): name -> value, or None
        self.computed: Callable[[str], float | None] = lambda name: None

    def _table(self, key: int | str) -> dict:
        if isinstance(key, int):
            return self.numbered
        return self.globals if key.startswith("_") else self.frames[-1]

    def __contains__(self, key: int | str) -> bool:
        return key in self._table(key) or self.get(key) is not None

    def __getitem__(self, key: int | str) -> float:
        value = self.get(key)
        if value is None:
            raise KeyError(key)
        return value

    def __setitem__(self, key: int | str, value: float) -> None:
        self._table(key)[key] = value

    def get(self, key: int | str, default: float | None = None) -> float | None:
        table = self._table(key)
        if key in table:
            return table[key]
        value = self.computed(key) if table is self.globals else None
        return default if value is None else value

    def enter(self, args: list[float] | None) -> dict[int, float | None] | None:
        """A subroutine call: #1.. get the arguments, a new scope of named locals begins; returns
        what `leave` restores. args None: an M98 call, whose #1..#30 are the caller's own."""
        saved = None if args is None else {i: self.numbered.get(i) for i in self.LOCALS}
        for i, v in enumerate(args or (), start=1):
            self.numbered[i] = v
        self.frames.append({})
        return saved

    def leave(self, saved: dict[int, float | None] | None) -> None:
        for i, v in (saved or {}).items():
            if v is None:
                self.numbered.pop(i, None)
            else:
                self.numbered[i] = v
        self.frames.pop()


_COMMENT = re.compile(r"\(([^()]*)\)")
_SIMPLE_WORD = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")
_NUMBER = re.compile(r"\d+\.?\d*|\.\d+")
_NAME = re.compile(r"<([^<>]+)>")

_FUNCTIONS = {
    "ABS": abs,
    "ACOS": lambda v: math.degrees(math.acos(v)),
    "ASIN": lambda v: math.degrees(math.asin(v)),
    "COS": lambda v: math.cos(math.radians(v)),
    "SIN": lambda v: math.sin(math.radians(v)),
    "TAN": lambda v: math.tan(math.radians(v)),
    "EXP": math.exp,
    "LN": math.log,
    "SQRT": math.sqrt,
    "FIX": lambda v: float(math.floor(v)),
    "FUP": lambda v: float(math.ceil(v)),
    # RS274/NGC rounds half away from zero, unlike Python's round()
    "ROUND": lambda v: float(math.floor(abs(v) + 0.5)) * (1.0 if v >= 0 else -1.0),
}
# Longest names first, so that "ATAN" is not read as "A" followed by "TAN".
_FUNCTION_NAMES = sorted([*_FUNCTIONS, "ATAN", "EXISTS"], key=len, reverse=True)

# Binary operators by precedence, lowest first (RS274/NGC v3 and LinuxCNC).
_LEVELS = (
    ("AND", "OR", "XOR"),
    ("EQ", "NE", "GT", "GE", "LT", "LE"),
    ("+", "-"),
    ("*", "/", "MOD"),
    ("**",),
)


def _apply(op: str, a: float, b: float) -> float:
    if op == "+":
        return a + b
    if op == "-":
        return a - b
    if op == "*":
        return a * b
    if op == "/":
        return a / b
    if op == "MOD":
        r = math.fmod(a, b)  # LinuxCNC: the remainder is never negative
        return r + abs(b) if r < 0 else r
    if op == "**":
        if a < 0 and b != int(b):
            raise ValueError("a negative base needs an integer exponent")
        return float(a**b)
    if op == "EQ":
        return float(a == b)
    if op == "NE":
        return float(a != b)
    if op == "GT":
        return float(a > b)
    if op == "GE":
        return float(a >= b)
    if op == "LT":
        return float(a < b)
    if op == "LE":
        return float(a <= b)
    if op == "AND":
        return float(bool(a) and bool(b))
    if op == "OR":
        return float(bool(a) or bool(b))
    return float(bool(a) != bool(b))  # XOR


class _Reader:
    """Recursive-descent reader over one line with comments and blanks already removed."""

    __slots__ = ("s", "i", "params", "line", "raw")

    def __init__(self, s: str, params: Parameters, line: int, raw: str):
        self.s = s
        self.i = 0
        self.params = params
        self.line = line
        self.raw = raw

    def fail(self, message: str) -> GcodeError:
        return GcodeError(self.line, self.raw, f"{message} at column {self.i + 1} of {self.s!r}")

    def peek(self, text: str) -> bool:
        return self.s.startswith(text, self.i)

    def expect(self, text: str) -> None:
        if not self.peek(text):
            raise self.fail(f"expected {text!r}")
        self.i += len(text)

    def real(self) -> float:
        """A real value: number, [expression], parameter, function, or a signed real value."""
        s, i = self.s, self.i
        if i >= len(s):
            raise self.fail("missing value")
        c = s[i]
        if c == "[":
            self.i += 1
            v = self.expression(0)
            self.expect("]")
            return v
        if c == "#":
            return self.parameter_value()
        if c == "-":
            self.i += 1
            return -self.real()
        if c == "+":
            self.i += 1
            return self.real()
        m = _NUMBER.match(s, i)
        if m:
            self.i = m.end()
            return float(m.group())
        for name in _FUNCTION_NAMES:
            if s.startswith(name, i):
                self.i += len(name)
                return self.function(name)
        raise self.fail("expected a number, [expression], #parameter or function")

    def function(self, name: str) -> float:
        if name == "EXISTS":
            self.expect("[")
            self.expect("#")
            m = _NAME.match(self.s, self.i)
            if not m:
                raise self.fail("EXISTS needs a named parameter #<name>")
            self.i = m.end()
            self.expect("]")
            return float(m.group(1) in self.params)
        self.expect("[")
        arg = self.expression(0)
        self.expect("]")
        try:
            if name == "ATAN":
                self.expect("/")
                self.expect("[")
                x = self.expression(0)
                self.expect("]")
                return math.degrees(math.atan2(arg, x))
            return _FUNCTIONS[name](arg)
        except (ValueError, OverflowError) as exc:
            raise self.fail(f"{name}[{arg:g}] is undefined ({exc})") from None

    def parameter_key(self) -> int | str:
        self.expect("#")
        m = _NAME.match(self.s, self.i)
        if m:
            self.i = m.end()
            return m.group(1)
        v = self.real()
        if v != int(v) or not 0 <= v <= 99999:
            raise self.fail(f"parameter number {v:g} is not an integer 0..99999")
        return int(v)

    def parameter_value(self) -> float:
        key = self.parameter_key()
        if isinstance(key, str) and key not in self.params:
            raise self.fail(f"named parameter #<{key}> used before it was set")
        return self.params.get(key, 0.0)  # numbered parameters start at 0, as in RS274/NGC

    def expression(self, level: int) -> float:
        if level == len(_LEVELS):
            return self.real()
        value = self.expression(level + 1)
        ops = _LEVELS[level]
        while True:
            for op in ops:
                # "*" must not swallow the first half of "**"
                if self.peek(op) and not (op == "*" and self.peek("**")):
                    self.i += len(op)
                    rhs = self.expression(level + 1)
                    try:
                        value = _apply(op, value, rhs)
                    except (ZeroDivisionError, OverflowError, ValueError) as exc:
                        raise self.fail(f"{value:g} {op} {rhs:g} is undefined ({exc})") from None
                    break
            else:
                return value


def strip_comments(raw: str, line: int) -> tuple[str, list[str]]:
    """Remove `( ... )` and `; ...` comments; returns the code and the comment texts."""
    code, _, tail = raw.partition(";")
    comments = _COMMENT.findall(code)
    code = _COMMENT.sub("", code)
    if "(" in code or ")" in code:
        raise GcodeError(line, raw, "unbalanced or nested parenthesis comment")
    if tail:
        comments.append(tail)
    return code, comments


O_KEYWORDS = (
    "sub",
    "endsub",
    "call",
    "return",
    "if",
    "elseif",
    "else",
    "endif",
    "while",
    "endwhile",
    "do",
    "repeat",
    "endrepeat",
    "break",
    "continue",
)
# Longest first, so that "ENDSUB" is not read as "END..." of another, nor "ELSEIF" as "ELSE".
_O_KEYWORDS = sorted(O_KEYWORDS, key=len, reverse=True)
_O_LINE = re.compile(r"\s*/?\s*(?:[nN]\s*\d+\s*)?[oO]")
_LINE_NUMBER = re.compile(r"N\d+")
_DIGITS = re.compile(r"\d+")


@dataclass(frozen=True, slots=True)
class OWord:
    """One O-word line: `o100 while [#1 LT 3]` -> label "100", keyword "while", rest "[#1LT3]"."""

    line: int
    text: str
    label: str | None  # "100" or a lower-case name; None when given by an expression (`label_expr`)
    keyword: str  # one of O_KEYWORDS, or "" for a bare program number (`O1000`)
    rest: str  # the expressions after the keyword, read when the line runs
    label_expr: str = ""


def read_o_word(raw: str, line: int) -> OWord | None:
    """The O-word of a line, or None for an ordinary line."""
    if not _O_LINE.match(raw):
        return None
    code, _ = strip_comments(raw, line)
    code = "".join(code.split()).upper()
    if code.startswith("/"):
        raise GcodeError(line, raw, "block delete '/' on an O-word line is not supported")
    m = _LINE_NUMBER.match(code)
    if m:
        code = code[m.end() :]
    if not code.startswith("O"):
        return None
    i = 1
    label, label_expr = None, ""
    if code.startswith("<", i):
        end = code.find(">", i)
        if end < 0:
            raise GcodeError(line, raw, "O-word name without its closing '>'")
        label = code[i + 1 : end].lower()
        if not label:
            raise GcodeError(line, raw, "empty O-word name")
        i = end + 1
    elif code.startswith("[", i):
        depth, j = 0, i
        while j < len(code):
            depth += {"[": 1, "]": -1}.get(code[j], 0)
            j += 1
            if depth == 0:
                break
        if depth:
            raise GcodeError(line, raw, "unbalanced brackets in the O-word number")
        label_expr, i = code[i:j], j
    else:
        m = _DIGITS.match(code, i)
        if not m:
            raise GcodeError(line, raw, "an O word needs a number, a <name> or an [expression]")
        label, i = str(int(m.group())), m.end()
    tail = code[i:]
    keyword = next((k for k in _O_KEYWORDS if tail.startswith(k.upper())), None)
    if keyword is None:
        if tail:
            raise GcodeError(line, raw, f"unknown O-word keyword in {tail!r}; expected one of {', '.join(O_KEYWORDS)}")
        keyword = ""
    return OWord(line, raw, label, keyword, tail[len(keyword) :], label_expr)


def read_values(text: str, params: Parameters, line: int, raw: str) -> list[float]:
    """The real values written one after another in `text` (`[1][2+#3]`), evaluated now."""
    r = _Reader(text, params, line, raw)
    out = []
    while r.i < len(text):
        out.append(r.real())
        if not math.isfinite(out[-1]):
            raise r.fail("the value is not finite")
    return out


def read_line(raw: str, line: int, params: Parameters) -> Block:
    """Read one line of G-code into a `Block`, evaluating its expressions against `params`."""
    code, comments = strip_comments(raw, line)
    code = "".join(code.split()).upper()
    block = Block(line=line, text=raw, comments=comments)
    if code.startswith("/"):
        block.block_delete = True
        code = code[1:]
    if code.startswith("%") and code.strip("%") == "":
        return block  # tape start/end marker
    if "#" not in code and "[" not in code:
        _read_simple(code, block, raw)
        return block
    r = _Reader(code, params, line, raw)
    while r.i < len(code):
        c = code[r.i]
        if c == "#":
            key = r.parameter_key()
            r.expect("=")
            block.assignments.append((key, r.real()))
            continue
        if not ("A" <= c <= "Z"):
            raise r.fail(f"unexpected character {c!r}")
        r.i += 1
        _store(block, c, r.real(), raw)
    return block


def _read_simple(code: str, block: Block, raw: str) -> None:
    """Fast path for the common line made only of letters and plain numbers."""
    pos = 0
    for m in _SIMPLE_WORD.finditer(code):
        if m.start() != pos:
            break
        _store(block, m.group(1), float(m.group(2)), raw)
        pos = m.end()
    if pos != len(code):
        bad = code[pos:]
        raise GcodeError(block.line, raw, f"cannot read {bad!r} (a word is a letter and a number)")


def _store(block: Block, letter: str, value: float, raw: str) -> None:
    if not math.isfinite(value):
        raise GcodeError(block.line, raw, f"{letter} value is not finite")
    if letter == "G":
        code = round(value * 10)
        if abs(code - value * 10) > 1e-6:
            raise GcodeError(block.line, raw, f"G{value:g} is not a G code")
        block.gcodes.append(code)
    elif letter == "M":
        if value != int(value):
            raise GcodeError(block.line, raw, f"M{value:g} is not an M code")
        block.mcodes.append(int(value))
    elif letter in block.words:
        raise GcodeError(block.line, raw, f"word {letter} appears twice")
    else:
        block.words[letter] = value
