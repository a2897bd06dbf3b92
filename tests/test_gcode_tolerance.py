"""Path tolerance (G64 P, G64 Q, G61, the printer's `[gcode] tolerance`): the converted path stays
within P of the program's own path, measured independently of the converter: the converted job
is walked by the motion core's own path (`printserver.motion.path`, NURBS through its arc-length
tables) every SAMPLE_D, and each point's distance is taken to the program's exact path (the same
program under G61), densified to DENSE_D so that the nearest vertex is within 0.3 um of the
nearest point at the distances that matter (sqrt(P^2 + (DENSE_D/2)^2) - P)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gcode import convert
from printserver.config import demo_printer
from printserver.jobdoc import parse_job
from printserver.motion.path import build_path
from printserver.motion.pose import Pose
from printserver.simulate import run_job

SAMPLE_D = 0.01
DENSE_D = 0.004
G64 = re.compile(r"G64\s*P\s*[\d.]+(\s*Q\s*[\d.]+)?", re.IGNORECASE)
P_FILES = {"51MeanderAve.ngc": 0.01, "Cereal.ngc": 0.1, "blur_torus.ngc": 0.001 * 25.4}


def _dense_program_path(job: dict) -> np.ndarray:
    """The exact job's path (lines and arcs) as points at most DENSE_D apart."""
    cur = np.zeros(3)
    out = [cur]
    for m in job["moves"]:
        if m["type"] in ("dwell", "pause"):  # no motion: a rest where the path is
            continue
        to = np.array(m["to"], dtype=float)
        if m["type"] == "line":
            n = max(1, math.ceil(float(np.linalg.norm(to - cur)) / DENSE_D))
            out.append(cur + (to - cur) * (np.arange(1, n + 1)[:, None] / n))
        else:
            assert m["type"] == "arc", m
            c, nrm = np.array(m["center"], dtype=float), np.array(m["normal"], dtype=float)
            r0, r1 = cur - c, to - c
            r = float(np.linalg.norm(r0))
            sweep = math.atan2(float(np.cross(r0, r1) @ nrm), float(r0 @ r1)) % (2 * math.pi)
            sweep += 2 * math.pi * m.get("turns", 0)
            rise = float((to - cur) @ nrm)
            n = max(1, math.ceil(r * sweep / DENSE_D))
            phi = sweep * np.arange(1, n + 1) / n
            out.append(
                c
                + np.cos(phi)[:, None] * r0
                + np.sin(phi)[:, None] * np.cross(nrm, r0)
                + (rise * phi / sweep)[:, None] * nrm
            )
        cur = to
    return np.vstack([np.atleast_2d(p) for p in out])


def largest_deviation(job: dict, exact: dict) -> float:
    """The largest distance (mm) from the converted job's path to the exact job's path."""
    path = build_path(parse_job(job), Pose(np.zeros(3)), demo_printer("cartesian").cartesian)
    s = np.linspace(0.0, path.length_d, max(2, math.ceil(path.length_d / SAMPLE_D)))
    pts = np.array([path.position(float(x)) for x in s])
    dist, _ = cKDTree(_dense_program_path(exact)).query(pts)
    return float(dist.max())


@pytest.mark.parametrize("name", sorted(P_FILES))
def test_every_shared_program_that_gives_p_stays_within_p_of_its_own_path(test_data, name):
    """With the printer's limits, as a server converts: the rapids' corners that get blends too."""
    text = (test_data / "gcode" / name).read_text()
    cart = demo_printer("cartesian").cartesian
    smooth = convert(text, feed_max=500.0, accel_a=cart.accel, jerk_j=cart.jerk)
    exact = convert(G64.sub("G61", text), feed_max=500.0)
    assert smooth.blended > 0 and smooth.fitted > 0
    assert all(m["type"] != "nurbs" for m in exact.job["moves"])
    assert largest_deviation(smooth.job, exact.job) <= P_FILES[name] + 1e-3


@pytest.mark.parametrize("name", ["tort.ngc", "51MeanderAve.ngc"])
def test_g61_keeps_the_exact_path_whatever_the_printers_tolerance(test_data, name):
    text = "G61\n" + G64.sub("G61", (test_data / "gcode" / name).read_text())
    assert convert(text, tolerance=0.05).job == convert(text).job


def test_a_program_that_gives_no_tolerance_gets_the_printers(test_data):
    text = (test_data / "gcode" / "tort.ngc").read_text()
    exact = convert(text)
    smooth = convert(text, tolerance=0.05)
    assert exact.blended == 0 and smooth.blended > 0
    assert largest_deviation(smooth.job, exact.job) <= 0.05 + 1e-6


def test_g64_q_merges_nearly_collinear_lines_within_q_and_leaves_the_rest_of_p_to_the_blends():
    # a wobbly line (within 0.004 mm of straight), then a corner
    body = "\n".join(f"G1 X{x} Y{0.004 if x % 2 else 0.0}" for x in range(1, 21)) + "\nG1 X20 Y20\n"
    merged = convert(f"G21 G90 G64 P0.02 Q0.01 F600\nG0 X-1 Y0\nG1 X0 Y0\n{body}")
    exact = convert(f"G21 G90 G61 F600\nG0 X-1 Y0\nG1 X0 Y0\n{body}")
    assert merged.merged == 20
    lines = [m for m in merged.job["moves"] if m["type"] == "line"]
    assert len(lines) == 3 and lines[-1]["to"] == [20.0, 20.0, 0.0]
    assert largest_deviation(merged.job, exact.job) <= 0.02 + 1e-6
    # beyond Q (or P/2) the wobble stays
    assert convert(f"G21 G90 G64 P0.02 Q0.001 F600\nG0 X-1 Y0\nG1 X0 Y0\n{body}").merged == 0


def test_on_5_axis_moves_the_tool_axis_is_blended_with_the_position():
    """The trimmed line ends with the axis it has there on its great circle, the blend ends with
    the next line's axis where it joins it: A and C change without a jump across the blend, and
    the xyzac printer runs it within its limits."""
    text = (
        "G21 G90 G94 F600\nG0 X-5 Y0 Z0 A0 C0\nG1 X0\nG1 X10 Y0 Z0 A10 C30\n"
        "G1 X20 Y5 Z0 A20 C40\nG1 X30 Y5 Z0 A20 C40\n"
    )
    r = convert(text, rotary=True, tolerance=0.05)
    moves = r.job["moves"]
    assert r.blended == 2 and [m["type"] for m in moves[2:]] == ["line", "nurbs", "line", "nurbs", "line"]

    def axis(a_deg, c_deg):
        a, c = math.radians(a_deg), math.radians(c_deg)
        return np.array([math.sin(a) * math.sin(c), math.sin(a) * math.cos(c), math.cos(a)])

    # the first corner: on the way from A10 C30 to A20 C40, by the share of the second line used
    trim, blend = moves[2], moves[3]
    f_in = np.linalg.norm(np.array(trim["to"]) - [0, 0, 0]) / 10.0
    a0, a1, a2 = axis(0, 0), axis(10, 30), axis(20, 40)
    ang = math.acos(a0 @ a1)
    on_circle = (math.sin((1 - f_in) * ang) * a0 + math.sin(f_in * ang) * a1) / math.sin(ang)
    assert np.allclose(trim["axis"], on_circle, atol=1e-9)
    f_out = np.linalg.norm(np.array(blend["points"][-1]) - [10, 0, 0]) / math.hypot(10, 5)
    ang = math.acos(a1 @ a2)
    on_circle = (math.sin((1 - f_out) * ang) * a1 + math.sin(f_out * ang) * a2) / math.sin(ang)
    assert np.allclose(blend["axis"], on_circle, atol=1e-9)
    pr = demo_printer("xyzac")
    rep = run_job(pr, parse_job(r.job)).report
    assert rep["completed"] and rep["violations"] == {"position": 0, "velocity": 0, "acceleration": 0}


def test_a_rapids_corner_is_blended_where_the_blend_passes_at_the_slower_moves_feed():
    """Retract, traverse, a slow plunge and a cut under G64 P0.1, with the cartesian printer's
    limits: the traverse's corner with the plunge (at 6.67 mm/s, which the blend lets through)
    becomes a blend in two halves, each at its own move's feed, and so does the plunge's corner
    with the cut; the corners between the rapids, where the blend would pass far below their
    feed, keep their stop. Within P of the program's path, and run without a violation. Without
    the limits no rapid's corner is blended."""
    cart = demo_printer("cartesian").cartesian
    prog = "G21 G90 G64 P0.1\nG1 X10 Y0 Z-2 F1200\nG0 Z20\nG0 X40 Y10\nG1 Z-2 F400\nG1 X60 F1200\n"
    exact = convert(prog.replace("G64 P0.1", "G61"), feed_max=500.0)
    plain = convert(prog, feed_max=500.0)
    r = convert(prog, feed_max=500.0, accel_a=cart.accel, jerk_j=cart.jerk)
    assert plain.blended == 1 and r.blended == 2  # the plunge's corner with the cut; and the traverse's
    moves = r.job["moves"]
    kinds = [(m["type"], m.get("feed", r.job["feed"])) for m in moves]
    rapid, plunge, cut = 500.0, round(400 / 60, 6), 20.0
    assert kinds == [
        ("line", cut),
        ("line", rapid),
        ("line", rapid),
        ("nurbs", rapid),
        ("nurbs", plunge),
        ("line", plunge),
        ("nurbs", plunge),
        ("nurbs", cut),
        ("line", cut),
    ]
    # the halves meet with one tangent: one curve, split
    for a, b in ((moves[3], moves[4]), (moves[6], moves[7])):
        pa, pb = np.array(a["points"]), np.array(b["points"])
        assert np.allclose(pa[-1], pb[0])
        ta, tb = pa[-1] - pa[-2], pb[1] - pb[0]
        assert np.allclose(ta / np.linalg.norm(ta), tb / np.linalg.norm(tb), atol=1e-9)
    assert largest_deviation(r.job, exact.job) <= 0.1 + 1e-6
    rep = run_job(demo_printer("cartesian"), parse_job(r.job)).report
    assert rep["completed"] and rep["violations"] == {"position": 0, "velocity": 0, "acceleration": 0}
    with pytest.raises(ValueError, match="accel_a and jerk_j"):
        convert(prog, accel_a=3000.0)
