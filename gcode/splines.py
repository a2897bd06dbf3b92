"""Spline blocks of G-code as job `nurbs` moves.

- G5 (cubic) and G5.1 (quadratic) are single Bezier spans: clamped knots, unit weights.
- G5.2 ... G5.3 (LinuxCNC): the current point is the first control point, then one per `X Y`
  line with weight `P`; order `L` (3 unless L > 3); knots clamped uniform, integers
  0 .. n - k + 2 as LinuxCNC's knot_vector_creator makes them.
- G6.2 (LinuxCNC 2.10): every `X Y` line is a control point with weight `R` and one knot `K`;
  `P` is the order; lines with only `K` append knots. len(knots) = points + order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(slots=True)
class NurbsBlock:
    """Control points gathered by a G5.2 or G6.2 block until it closes."""

    kind: int  # 52 or 62
    line: int  # where it opened
    text: str
    order: int
    points: list[list[float]] = field(default_factory=list)
    weights: list[float] = field(default_factory=list)
    knots: list[float] = field(default_factory=list)


def bezier(points: list[list[float]]) -> dict:
    """One Bezier span of degree len(points) - 1 as a nurbs move."""
    degree = len(points) - 1
    return {
        "type": "nurbs",
        "degree": degree,
        "points": points,
        "weights": [1.0] * len(points),
        "knots": [0.0] * (degree + 1) + [1.0] * (degree + 1),
    }


def clamped_uniform_knots(n_points: int, order: int) -> list[float]:
    """LinuxCNC's G5.2 knot vector: `order` zeros, 1, 2, ..., then `order` times n - k + 2."""
    n = n_points - 1
    return [float(0 if i < order else (i - order + 1 if i <= n else n - order + 2)) for i in range(n + order + 1)]


def check_nurbs(points: list, weights: list, knots: list, order: int) -> str | None:
    """Why these data do not make a NURBS curve, or None if they do."""
    if order < 2:
        return f"order {order} is below 2"
    if len(points) < order:
        return f"{len(points)} control points are too few for order {order}"
    if len(knots) != len(points) + order:
        return f"{len(knots)} knots for {len(points)} control points of order {order}; need {len(points) + order}"
    if any(b < a for a, b in zip(knots, knots[1:])):
        return "knots decrease"
    if knots[order - 1] >= knots[len(points)]:
        return "the knot vector spans no parameter range"
    if any(not (w > 0 and math.isfinite(w)) for w in weights):
        return "a weight is not positive"
    return None


def nurbs_move(points: list, weights: list, knots: list, order: int) -> dict:
    return {"type": "nurbs", "degree": order - 1, "points": points, "weights": weights, "knots": knots}


def polyline_length(move: dict, samples: int = 200) -> float:
    """Length of a nurbs move (for G93 inverse-time feeds), from geomdl samples."""
    from geomdl import NURBS

    curve = NURBS.Curve()
    curve.degree = move["degree"]
    curve.ctrlpts = move["points"]
    curve.weights = move["weights"]
    curve.knotvector = move["knots"]
    curve.sample_size = samples
    pts = curve.evalpts
    return sum(math.dist(a, b) for a, b in zip(pts, pts[1:]))
