"""Hostile requests of issue 14, shared by its tests and the soak benchmark (tests/bench/soak.py)."""

from __future__ import annotations

DEEP = 1000  # nesting depth: Python's recursion limit, where the 500s came from


def hostile_requests():
    """(method, url, httpx request keywords): requests that once answered 500; each must get a 4xx."""
    nested = "[" * DEEP + "]" * DEEP
    json_ = {"Content-Type": "application/json"}
    return [
        ("POST", "/jobs", {"content": nested, "headers": json_}),
        ("POST", "/jobs", {"content": '{"name": "x", "feed": 1, "moves": ' + nested + "}", "headers": json_}),
        ("POST", "/jobs?validate=true", {"content": nested, "headers": json_}),
        ("POST", "/jobs?validate=true", {"content": '{"name": ' + nested + "}", "headers": json_}),
        ("PUT", "/printers/cartesian/override", {"content": '{"feed": ' + nested + "}", "headers": json_}),
        ("POST", "/gcode", {"content": "G1 X" + "[" * DEEP + "1" + "]" * DEEP + "\n"}),
        ("GET", "/monitor/%00", {}),
        ("GET", "/monitor/a%00b.js", {}),
        ("GET", "/monitor/" + "a" * 5000 + ".js", {}),
    ]


def empty_moves(size: int) -> bytes:
    """A document of `size` bytes: nothing but empty moves (the issue's `{"moves":[{},{},...]}`)."""
    n = (size - len(b'{"moves":[]}') + 1) // 3
    return b'{"moves":[' + b",".join([b"{}"] * n) + b"]}"
