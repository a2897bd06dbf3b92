"""G-code import: the shared real files, arcs in every plane, NURBS blocks, expressions, modes."""

from __future__ import annotations

import json
import math
import random
import re

import numpy as np
import pytest
from geomdl import NURBS

from gcode import GcodeError, Severity, convert, main_gcode

FILES = ["51MeanderAve.ngc", "Cereal.ngc", "Curva_Delfino_G5.ngc", "blur_torus.ngc",
         "boat-xyzac.ngc", "impeller-7bl-xyzac.ngc", "systems.ngc", "tort.ngc"]
G6_FILES = {"Curva_Chitarra_G6.ngc": "linuxcnc_G6.2_Curva_Chitarra.json",
            "Curva_Scrool_M_G6.ngc": "linuxcnc_G6.2_Curva_Scrool_M.json"}


def code_of(line: str) -> str:
    return re.sub(r"\([^)]*\)", "", line.split(";")[0]).upper()


def counts(test_data):
    rows = (test_data / "gcode" / "COUNTS.psv").read_text().split("\n")
    head = rows[0].split("|")
    return {r.split("|")[0]: dict(zip(head, r.split("|"))) for r in rows[1:] if r}


def starts(moves):
    """The point each move starts from (the first one: unknown, None)."""
    out, cur = [], None
    for m in moves:
        out.append(cur)
        if m["type"] in ("line", "arc"):
            cur = m["to"]
        elif m["type"] == "nurbs":
            cur = m["points"][-1]
    return out


def arc_sweep(start, m):
    """Swept angle of a job arc by the contract: CCW about `normal` from start to `to`."""
    n = np.array(m["normal"], float)
    c = np.array(m["center"], float)
    a = np.array(start, float) - c
    b = np.array(m["to"], float) - c
    a -= n * (a @ n)
    b -= n * (b @ n)
    ang = math.atan2(np.cross(a, b) @ n, a @ b) % (2 * math.pi)
    if ang < 1e-9:
        ang = 2 * math.pi if m.get("turns", 0) == 0 else 0.0
    return ang + 2 * math.pi * m.get("turns", 0)


def arc_point(start, m, frac):
    """The point a fraction `frac` along a job arc (Rodrigues rotation plus the helix rise)."""
    n = np.array(m["normal"], float)
    c = np.array(m["center"], float)
    a = np.array(start, float) - c
    rise = (np.array(m["to"], float) - np.array(start, float)) @ n
    t = arc_sweep(start, m) * frac
    rot = a * math.cos(t) + np.cross(n, a) * math.sin(t) + n * (n @ a) * (1 - math.cos(t))
    return c + rot + n * rise * frac


def test_every_shared_file_converts_with_counts_of_COUNTS_psv(test_data):
    table = counts(test_data)
    for name in FILES:
        text = (test_data / "gcode" / name).read_text()
        r = convert(text, name=name, rotary="xyzac" in name)
        moves = r.job["moves"]
        assert len(r.lines) == len(moves)
        lines = text.splitlines()
        feed_lines = [i for i, ln in enumerate(lines, 1)
                      if re.search(r"G0*[123](?![0-9.])", code_of(ln).replace(" ", ""))]
        row = table[name]
        assert len(feed_lines) == sum(int(row[k]) for k in ("G1", "G2", "G3")), name
        dropped = {d.line for d in r.diagnostics
                   if d.message.startswith(("zero-length", "rotary-only"))}
        emitted = set(r.lines)
        # every G1/G2/G3 line with a target gives a move, or is reported as dropped
        targets = [i for i in feed_lines if re.search(r"[XYZACIJKR][-+.\d#\[]",
                                                      code_of(lines[i - 1]).replace(" ", ""))]
        assert len(targets) > 0.9 * len(feed_lines)
        assert all(i in emitted or i in dropped for i in targets), name
        n_arcs = sum(m["type"] == "arc" for m in moves)
        expected_arcs = int(row["lines_with_IJK"]) + int(row["lines_with_R"]) - int(row["G5.1"])
        assert n_arcs - r.blended == expected_arcs, name   # G64 P corners became arcs too
        assert (r.blended > 0) == bool(re.search(r"G64\s*P", text)), name
        assert sum(m["type"] == "nurbs" for m in moves) == int(row["G5.1"]) + int(row["G5.2"])
        stops = [i for i, ln in enumerate(lines, 1) if re.search(r"M0*[01](?![0-9.])", code_of(ln).replace(" ", ""))]
        assert [ln for m, ln in zip(moves, r.lines) if m["type"] == "pause"] == stops, name
        for m in moves:
            assert m["type"] in ("line", "arc", "nurbs", "dwell", "pause")
            for key in ("to", "center"):
                assert all(math.isfinite(v) for v in m.get(key, [0]))
            assert m.get("feed", r.job["feed"]) > 0
        json.dumps(r.job)


def test_no_emitted_move_has_zero_length(test_data):
    for name in FILES:
        r = convert((test_data / "gcode" / name).read_text(), rotary="xyzac" in name)
        for s, m in zip(starts(r.job["moves"]), r.job["moves"]):
            if s is not None and m["type"] == "line":
                assert math.dist(s, m["to"]) >= 1e-3, (name, m)


def test_arcs_of_the_shared_files_are_exact(test_data):
    for name in ("51MeanderAve.ngc", "Cereal.ngc", "blur_torus.ngc", "tort.ngc", "boat-xyzac.ngc"):
        text = (test_data / "gcode" / name).read_text()
        lines = text.splitlines()
        r = convert(text, rotary="xyzac" in name)
        inch = 25.4 if "G20" in text else 1.0
        checked = 0
        for s, m, ln in zip(starts(r.job["moves"]), r.job["moves"], r.lines):
            if m["type"] != "arc":
                continue
            n = np.array(m["normal"], float)
            c = np.array(m["center"], float)
            a, b = np.array(s) - c, np.array(m["to"]) - c
            ra, rb = np.linalg.norm(a - n * (a @ n)), np.linalg.norm(b - n * (b @ n))
            assert abs(ra - rb) <= 1e-3 * ra, (name, ln)
            assert abs((np.array(s) - c) @ n) < 1e-9  # centre in the plane of the start
            code = code_of(lines[ln - 1]).replace(" ", "")
            if not re.search(r"[IJKR]-?[\d.]", code):
                continue  # a G64 P corner blend on a G1 line: checked in its own test
            mr = re.search(r"R(-?[\d.]+)", code)
            if mr:  # R format: the radius, and the candidate centre on the correct side
                radius = float(mr.group(1)) * inch
                assert abs(ra - abs(radius)) <= max(1e-3 * abs(radius), 2e-3), (name, ln)
                sweep = arc_sweep(s, m)
                assert (sweep <= math.pi + 1e-6) == (radius > 0), (name, ln, sweep)
            else:  # centre format: the centre is the start plus the offsets
                axes = {0: "I", 1: "J", 2: "K"}
                for i, letter in axes.items():
                    if abs(n[i]) > 0:
                        continue
                    mo = re.search(letter + r"(-?[\d.]+)", code)
                    off = float(mo.group(1)) * inch if mo else 0.0
                    # moved onto the chord's bisector by at most LinuxCNC's radius tolerance
                    assert abs(c[i] - (s[i] + off)) < 0.01 + 1e-3 * ra, (name, ln)
            checked += 1
        assert checked > 0


def test_g18_g19_quarter_arc_midpoints():
    cases = [  # plane, code, end, offsets, expected midpoint
        ("G18", "G3", "X0 Z-1", "I-1 K0", (math.sqrt(0.5), 0, -math.sqrt(0.5))),
        ("G18", "G2", "X0 Z1", "I-1 K0", (math.sqrt(0.5), 0, math.sqrt(0.5))),
        ("G19", "G3", "Y0 Z1", "J-1 K0", (0, math.sqrt(0.5), math.sqrt(0.5))),
        ("G19", "G2", "Y0 Z-1", "J-1 K0", (0, math.sqrt(0.5), -math.sqrt(0.5))),
        ("G17", "G3", "X0 Y1", "I-1 J0", (math.sqrt(0.5), math.sqrt(0.5), 0)),
        ("G17", "G2", "X0 Y-1", "I-1 J0", (math.sqrt(0.5), -math.sqrt(0.5), 0)),
    ]
    for plane, code, end, offsets, mid in cases:
        start = {"G17": "X1 Y0 Z0", "G18": "X1 Y0 Z0", "G19": "X0 Y1 Z0"}[plane]
        r = convert(f"G21 G90 F600\nG0 {start}\n{plane} {code} {end} {offsets}\n")
        s, arc = r.job["moves"][0]["to"], r.job["moves"][1]
        assert arc_sweep(s, arc) == pytest.approx(math.pi / 2), (plane, code)
        assert arc_point(s, arc, 0.5) == pytest.approx(mid, abs=1e-9), (plane, code)
        # the same arc in R format picks the same centre
        r2 = convert(f"G21 G90 F600\nG0 {start}\n{plane} {code} {end} R1\n")
        assert r2.job["moves"][1]["center"] == pytest.approx(arc["center"], abs=1e-9)
    g18 = convert("G0 X1 Y0 Z0\nG18 G3 X0 Z-1 I-1 F60\n").job["moves"][1]
    assert g18["normal"] == [0, 1, 0]


def test_randomized_arcs_reproduce_their_geometry():
    rng = random.Random(402)
    planes = {"G17": (0, 1, 2), "G18": (2, 0, 1), "G19": (1, 2, 0)}
    for trial in range(300):
        plane = rng.choice(list(planes))
        iu, iv, inn = planes[plane]
        ccw = rng.random() < 0.5
        radius = rng.uniform(0.5, 80)
        centre = [rng.uniform(-50, 50) for _ in range(3)]
        a0 = rng.uniform(0, 2 * math.pi)
        sweep = rng.uniform(0.05, 2 * math.pi - 0.05)
        a1 = a0 + (sweep if ccw else -sweep)
        start, end = centre[:], centre[:]
        start[iu] = centre[iu] + radius * math.cos(a0)
        start[iv] = centre[iv] + radius * math.sin(a0)
        end[iu], end[iv] = centre[iu] + radius * math.cos(a1), centre[iv] + radius * math.sin(a1)
        rise = rng.choice([0.0, rng.uniform(-5, 5)])
        end[inn] += rise
        words = " ".join(f"{k}{v:.6f}" for k, v in zip("XYZ", end))
        if rng.random() < 0.5:
            offs = " ".join(f"{'IJK'[i]}{centre[i] - start[i]:.6f}" for i in (iu, iv))
        else:
            offs = f"R{radius if sweep <= math.pi else -radius:.6f}"
        prog = (f"G21 G90 F1200\nG0 " + " ".join(f"{k}{v:.6f}" for k, v in zip("XYZ", start))
                + f"\n{plane} {'G3' if ccw else 'G2'} {words} {offs}\n")
        r = convert(prog)
        s, arc = r.job["moves"][0]["to"], r.job["moves"][1]
        want_c = centre[:]
        want_c[inn] = start[inn]
        assert arc["center"] == pytest.approx(want_c, abs=2e-4), (trial, prog)
        assert arc_sweep(s, arc) == pytest.approx(sweep, abs=1e-4), (trial, prog)
        assert arc["to"] == pytest.approx(end, abs=1e-6)
        assert arc.get("feed", r.job["feed"]) == pytest.approx(20.0)


def test_g6_2_blocks_reproduce_the_json_references(test_data):
    for ngc, ref_name in G6_FILES.items():
        ref = json.loads((test_data / "nurbs" / ref_name).read_text())
        r = convert((test_data / "nurbs" / ngc).read_text())
        (m,) = [m for m in r.job["moves"] if m["type"] == "nurbs"]
        assert m["degree"] == ref["degree"]
        np.testing.assert_allclose([p[:2] for p in m["points"]], ref["control_points"])
        assert all(p[2] == -1.0 for p in m["points"])  # at the plunge depth Z-1
        assert m["weights"] == pytest.approx(ref["weights"])
        assert m["knots"] == pytest.approx(ref["knots"])
        curve = NURBS.Curve()
        curve.degree = m["degree"]
        curve.ctrlpts = m["points"]
        curve.weights = m["weights"]
        curve.knotvector = m["knots"]
        for sample in ref["reference_evaluation"]["samples"]:
            p = curve.evaluate_single(sample["u_normalized"])
            assert p[:2] == pytest.approx(sample["point"], abs=1e-6)


def test_g6_2_block_checks():
    prog = "G0 X0 Y0\nF60\nG6.2 X1 Y0 R1 K0 P3\nX2 Y1 R2 K0\nX3 Y0 R1 K0\nG6.2 K1\nG6.2 K1\nG6.2 K1\n"
    r = convert(prog + "G1 X0\n")
    line, curve, back = r.job["moves"][1:]
    assert line["to"] == [1, 0, 0] and curve["points"][0] == [1, 0, 0]  # a line to its start
    assert any(d.line == 3 and "inserted" in d.message for d in r.diagnostics)
    assert curve["knots"] == [0, 0, 0, 1, 1, 1] and curve["weights"] == [1, 2, 1]
    assert back["to"] == [0, 0, 0] and r.lines == [1, 3, 3, 9]
    with pytest.raises(GcodeError, match="line 3.*5 knots"):
        convert(prog.replace("G6.2 K1\n", "", 1))
    with pytest.raises(GcodeError, match="decrease"):
        convert(prog.replace("X3 Y0 R1 K0", "X3 Y0 R1 K2"))


def test_g5_2_block_follows_linuxcnc(test_data):
    r = convert((test_data / "gcode" / "Curva_Delfino_G5.ngc").read_text())
    (m,) = [m for m in r.job["moves"] if m["type"] == "nurbs"]
    i = r.job["moves"].index(m)
    assert m["points"][0] == starts(r.job["moves"])[i]  # the current point comes first
    assert len(m["points"]) == 1 + 33 and m["degree"] == 2
    assert m["points"][-1][:2] == [60.851, 97.918]
    n, k = len(m["points"]) - 1, 3
    assert m["knots"] == [0.0] * 3 + [float(v) for v in range(1, n - k + 2)] + [n - k + 2.0] * 3
    prog = "G0 X0 Y0\nF60\nG5.2 P2 L4\nX0 Y1 P1\nX2 Y2 P1\nX2 Y0 P3\nX0 Y0 P2\nG5.3\n"
    m = convert(prog).job["moves"][1]
    assert m["degree"] == 3 and m["weights"] == [2, 1, 1, 3, 2]
    assert m["knots"] == [0, 0, 0, 0, 1, 2, 2, 2, 2]
    with pytest.raises(GcodeError, match="line 3"):
        convert("G0 X0 Y0\nF60\nG5.2 X1 Y1\nX2 Y0\nG1 X5\n")


def test_g5_1_and_g5_with_expressions(test_data):
    text = (test_data / "gcode" / "systems.ngc").read_text()
    r = convert(text)
    first = next(m for m in r.job["moves"] if m["type"] == "nurbs")
    s = 0.000120
    # G00 X[2019*#3] Y[1098*#3] then G5.1 X[2000*#3] Y[1169*#3] I[0*#3] J[45*#3]
    assert first["degree"] == 2 and first["knots"] == [0, 0, 0, 1, 1, 1]
    np.testing.assert_allclose([p[:2] for p in first["points"]],
                               [[2019 * s, 1098 * s], [2019 * s, (1098 + 45) * s],
                                [2000 * s, 1169 * s]], atol=1e-6)
    assert first["points"][0][2] == pytest.approx(-0.01)
    r = convert("G0 X0 Y0\nG5 I0 J3 P0 Q-3 X1 Y1 F60\nG5 P0 Q-3 X2 Y2\n")
    a, b = r.job["moves"][1], r.job["moves"][2]
    assert a["points"] == [[0, 0, 0], [0, 3, 0], [1, -2, 0], [1, 1, 0]]
    assert b["points"] == [[1, 1, 0], [1, 4, 0], [2, -1, 0], [2, 2, 0]]  # I J = -previous P Q


def test_expressions_and_parameters():
    prog = """#2 = 2
#1 = [#2 * 3 + SIN[30]]
#<depth> = [2 + 3 * 4 ** 2 - 10 MOD 4]
#3 = ATAN[1]/[1]
#4 = [[[1 LT 2] AND [3 GE 3]] + [2 EQ 3] + ABS[-1.5] + FIX[-1.5] + FUP[1.2] + ROUND[2.5]]
#5 = [1 AND 0 + 2]
G1 X#1 Y#<depth> Z-#3 F[#4 * 60 * #5]
#1 = 100 G1 X#1
G1 X#1 Y[SQRT[16] + EXP[0] + LN[1] + COS[60]*2 + TAN[45] + ACOS[0]/90 + ASIN[1]/90]
"""
    r = convert(prog)
    moves = r.job["moves"]
    assert moves[0]["to"] == pytest.approx([6.5, 48.0, -45.0])
    # 1 + 0 + 1.5 - 2 + 2 + 3, times 60 mm/min -> mm/s
    assert r.job["feed"] == pytest.approx(5.5)
    # the assignment takes effect after its line: X#1 there is still 6.5, a zero-length move
    assert [(d.line, d.message) for d in r.diagnostics] == [
        (7, "no units word (G20/G21) before the first move: read as mm, the default units"),
        (8, "zero-length move dropped")]
    assert moves[1]["to"] == pytest.approx([100, 4 + 1 + 0 + 1 + 1 + 1 + 1, -45])
    for bad, why in [("G1 X[1+", "line 1"), ("G1 X#<nope> F60", "before it was set"),
                     ("G1 X[1/0] F60", "undefined"), ("G1 X[SQRT[-1]] F60", "undefined"),
                     ("G0 X1\n(open comment\n", "line 2"), ("G1 X1 X2 F60", "twice"),
                     ("G1 X1 F60\nO100 sub", "O-word")]:
        with pytest.raises(GcodeError, match=re.escape(why)) as exc:
            convert(bad)
        assert exc.value.line >= 1 and exc.value.text


def test_modal_continuation_incremental_inches_and_feeds():
    r = convert("G21 G90\nG1 X1 Y1 F600\nX2\nY3 Z1\nG91 X1 Y-1\nX1\nG90 G0 X0 Y0 Z0\n")
    assert [m["to"] for m in r.job["moves"]] == [[1, 1, 0], [2, 1, 0], [2, 3, 1], [3, 2, 1],
                                                 [4, 2, 1], [0, 0, 0]]
    assert r.job["feed"] == pytest.approx(10.0)
    assert r.job["moves"][-1]["feed"] == 1000.0  # rapid at feed_max
    r = convert("G20 G90\nG1 X1 Y0.5 F10\nG91 X-0.5\n", feed_max=500)
    assert r.job["moves"][0]["to"] == pytest.approx([25.4, 12.7, 0])
    assert r.job["moves"][1]["to"] == pytest.approx([12.7, 12.7, 0])
    assert r.job["feed"] == pytest.approx(10 * 25.4 / 60)
    r = convert("G0 X0 Y0 Z0\nG93 G1 X10 F6\nG2 X10 Y10 I0 J5 F3\nG94 G1 X0 F120\n")
    m = r.job["moves"]
    assert m[1].get("feed", r.job["feed"]) == pytest.approx(10 / 10)  # 10 mm in 60/6 = 10 s
    assert m[2]["feed"] == pytest.approx(5 * math.pi / 20)  # half circle in 20 s
    assert m[3]["feed"] == pytest.approx(2.0)
    with pytest.raises(GcodeError, match="inverse-time"):
        convert("G93 G1 X10 F6\nX20\n")
    with pytest.raises(GcodeError, match="no feed rate"):
        convert("G1 X10\n")


def test_offsets_and_coordinate_systems():
    r = convert("G10 L2 P2 X100 Y50\nG55 G0 X1 Y1\nG92 X0 Y0\nG0 X5\nG92.1\nG0 X5\n"
                "G54 G0 X1\nG53 G0 X7 Y7\nG28\n")
    assert [m["to"] for m in r.job["moves"]] == [[101, 51, 0], [106, 51, 0], [105, 51, 0],
                                                 [1, 51, 0], [7, 7, 0], [0, 0, 0]]


def test_full_circles_turns_and_helix():
    r = convert("G0 X10 Y0 Z0\nG3 I-10 F600\nG2 X-10 Y0 Z-5 I-10 P3\n")
    full, helix = r.job["moves"][1], r.job["moves"][2]
    assert full["to"] == [10, 0, 0] and full["turns"] == 1 and full["center"] == [0, 0, 0]
    assert helix["normal"] == [0, 0, -1] and helix["turns"] == 2
    assert helix["to"] == [-10, 0, -5] and helix["center"] == [0, 0, 0]
    s = [10, 0, 0]
    assert arc_sweep(s, helix) == pytest.approx(5 * math.pi)
    assert arc_point(s, helix, 0.1) == pytest.approx([0, -10, -0.5])  # clockwise from +Z
    lo, hi = r.bounds()
    assert lo == pytest.approx([-10, -10, -5]) and hi == pytest.approx([10, 10, 0])
    moved = convert("G0 X10 Y0 Z0\nG3 I-10 F600\nG2 X-10 Y0 Z-5 I-10 P3\n", origin=(1, 2, 3))
    assert moved.job["moves"][2]["center"] == [1, 2, 3]
    assert moved.job["moves"][2]["to"] == [-9, 2, -2]
    lo2, hi2 = moved.bounds()
    assert np.allclose(np.subtract(lo2, lo), [1, 2, 3])
    assert np.allclose(np.subtract(hi2, hi), [1, 2, 3])


def test_zero_length_and_rotary_moves():
    r = convert("G0 X1 Y1 Z1\nG1 X1 Y1 Z1 F60\nX1.0004\nX2\n")
    assert len(r.job["moves"]) == 2
    drops = [d for d in r.diagnostics if d.message.startswith("zero-length")]
    assert [d.line for d in drops] == [2, 3] and all(d.severity is Severity.INFO for d in drops)
    prog = "G0 X0 Y0 Z10 A0 C0\nG1 A30 C90 F600\nG1 X10 Z10\nG1 X20 A45 C0\n"
    r = convert(prog, rotary=True)
    m = r.job["moves"]
    assert len(m) == 3
    assert m[0]["axis"] == pytest.approx([0, 0, 1])
    # the rotary-only move of line 2 is carried by the move of line 3
    assert m[1]["axis"] == pytest.approx([0.5, 0.0, math.cos(math.radians(30))], abs=1e-12)
    assert m[2]["axis"] == pytest.approx([0.0, math.sin(math.radians(45)),
                                          math.cos(math.radians(45))])
    assert any(d.line == 2 and "folded" in d.message for d in r.diagnostics)
    r = convert(prog)
    assert all("axis" not in mv for mv in r.job["moves"])
    assert {d.line for d in r.diagnostics if "A/C words ignored" in d.message} == {1, 2, 4}


def test_unknown_words_and_codes_are_reported_by_line():
    prog = ("G21\nG1 X1 F60 E5\nM7\nG12 X3\nT2 M6\nG81 X1 Y1 Z-1 R1\n/G1 X9\nS1000 M3\n"
            "G43 H1 Z2\nM2\nG1 X50\n")
    r = convert(prog)
    by_line = {}
    for d in r.diagnostics:
        by_line.setdefault(d.line, []).append(d)
    assert any("E5" in d.message and d.severity is Severity.WARNING for d in by_line[2])
    assert by_line[3][0].severity is Severity.INFO and "M7" in by_line[3][0].message
    assert any("G12" in d.message and d.severity is Severity.ERROR for d in by_line[4])
    assert {d.message.split(":")[0] for d in by_line[5]} == {"T2", "M6"}
    assert any(d.severity is Severity.ERROR for d in by_line[6])
    assert "block delete" in by_line[7][0].message
    assert any("tool length" in d.message for d in by_line[9])
    assert any("without a motion mode" in d.message for d in by_line[9])  # G81 ended G1
    assert "after the program end" in by_line[11][0].message
    assert [m["to"][0] for m in r.job["moves"]] == [1, 3]  # G12 X3 keeps the G1 mode


def test_bad_arcs_raise():
    with pytest.raises(GcodeError, match="differs"):
        convert("G0 X0 Y0\nG2 X10 Y0 I3 J0 F60\n")
    with pytest.raises(GcodeError, match="line 2"):
        convert("G0 X0 Y0\nG2 X10 Y0 R2 F60\n")
    with pytest.raises(GcodeError, match="centre"):
        convert("G0 X0 Y0\nG2 X10 Y0 F60\n")


def test_main_gcode_writes_a_job(tmp_path, test_data, capsys):
    out = tmp_path / "job.json"
    src = test_data / "gcode" / "tort.ngc"
    assert main_gcode([str(src), "-o", str(out), "--printer", "cartesian", "-q"]) == 0
    job = json.loads(out.read_text())
    assert job["name"] == "tort" and job["printer"] == "cartesian" and job["moves"]
    bad = tmp_path / "bad.ngc"
    bad.write_text("G1 X[1+\n")
    assert main_gcode([str(bad)]) == 2
    assert "line 1" in capsys.readouterr().err


def test_random_programs_raise_only_gcode_errors():
    rng = random.Random(7)
    words = ["G0", "G1", "G2", "G3", "G5", "G5.1", "G5.2", "G5.3", "G6.2", "G17", "G18", "G19",
             "G20", "G91", "G93", "G94", "G92", "G28", "G10 L2 P1", "X1", "Y-2", "Z3", "I1", "J1",
             "K1", "R2", "R-2", "P2", "F100", "A30", "C45", "#1=[2**0.5]", "X#1", "X[-8**0.3]",
             "Q1", "L4", "M3", "G4 P1", "G53", "G90.1", "(c", ")", ";", "/", "%", "#<a>", "[", "O1"]
    for _ in range(500):
        text = "\n".join(" ".join(rng.choice(words) for _ in range(rng.randint(0, 5)))
                         for _ in range(rng.randint(1, 12)))
        for rotary in (False, True):
            try:
                r = convert(text, rotary=rotary)
            except GcodeError as exc:
                assert 1 <= exc.line <= text.count("\n") + 1
                continue
            json.dumps(r.job, allow_nan=False)
            assert len(r.lines) == len(r.job["moves"])


def test_g64_p_blends_the_corners_between_feed_lines_within_the_tolerance():
    """Under G64 P0.05 each corner of a zigzag of G1 lines becomes an arc tangent to both lines:
    its ends lie on the programmed lines and its farthest point from the corner is P (or less,
    where the setback is kept to 45 % of a short line). G61 keeps the corners, and rapids are
    never blended. Both run to completion with no violation."""
    from printserver.config import demo_printer
    from printserver.jobdoc import parse_job
    from printserver.simulate import run_job

    pts = [(5, 5), (20, 4), (40, -3), (60, 5), (61, 25), (80, 24)]
    body = "\n".join(f"G1 X{x} Y{y}" for x, y in pts[1:])
    blended = convert(f"G21 G90 G64 P0.05 F3000\nG0 X5 Y5\n{body}\nG0 X0 Y0\n")
    exact = convert(f"G21 G90 G61 F3000\nG0 X5 Y5\n{body}\nG0 X0 Y0\n")
    assert exact.blended == 0 and all(m["type"] == "line" for m in exact.job["moves"])
    assert blended.blended == len(pts) - 2       # the rapids' corners stay exact
    assert len(blended.lines) == len(blended.job["moves"])
    moves = blended.job["moves"]
    corners = [np.array([x, y, 0.0]) for x, y in pts[1:-1]]
    arcs = [(k, m) for k, m in enumerate(moves) if m["type"] == "arc"]
    deviations = []
    for (k, arc), corner in zip(arcs, corners):
        p1, p2 = np.array(moves[k - 1]["to"]), np.array(arc["to"])
        c, n = np.array(arc["center"]), np.array(arc["normal"])
        r = np.linalg.norm(p1 - c)
        assert np.linalg.norm(p2 - c) == pytest.approx(r, rel=1e-9)
        # tangent to both lines: the radius at each end is perpendicular to its line
        a_in = corner - p1
        a_out = p2 - corner
        assert abs((p1 - c) @ a_in) < 1e-9 * r * np.linalg.norm(a_in)
        assert abs((p2 - c) @ a_out) < 1e-9 * r * np.linalg.norm(a_out)
        # the ends lie on the programmed lines, equally far from the corner
        assert np.linalg.norm(a_in) == pytest.approx(np.linalg.norm(a_out), rel=1e-9)
        deviations.append(np.linalg.norm(corner - c) - r)
        assert np.linalg.norm(n) == pytest.approx(1.0)
    assert max(deviations) <= 0.05 + 1e-9
    assert max(deviations) == pytest.approx(0.05, rel=1e-6)   # P itself where the lines allow it
    pr = demo_printer("cartesian")
    fast = run_job(pr, parse_job(blended.job)).report
    slow = run_job(pr, parse_job(exact.job)).report
    assert fast["completed"] and slow["completed"]
    assert fast["violations"] == slow["violations"] == {"position": 0, "velocity": 0, "acceleration": 0}
    # the blended path is the programmed one with its corners cut by arcs: a little shorter
    assert 0.0 < slow["path_length_mm"] - fast["path_length_mm"] < 0.05 * len(arcs)


def test_m0_and_m1_become_pause_moves_after_the_blocks_motion_with_the_comment():
    r = convert("G21 G90\nG1 X10 F600\nG1 X20 M0 (check the clamp)\nM1\nG1 X0\nM2\n", name="stops")
    moves = r.job["moves"]
    assert [m["type"] for m in moves] == ["line", "line", "pause", "pause", "line"]
    assert moves[2] == {"type": "pause", "message": "M0 program stop (line 3): check the clamp"}
    assert moves[3] == {"type": "pause", "message": "M1 optional program stop (line 4)"}
    assert r.lines[2:4] == [3, 4]
    assert not [d for d in r.diagnostics if "pause" in d.message]
