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

FILES = [
    "51MeanderAve.ngc",
    "Cereal.ngc",
    "Curva_Delfino_G5.ngc",
    "blur_torus.ngc",
    "boat-xyzac.ngc",
    "impeller-7bl-xyzac.ngc",
    "systems.ngc",
    "tort.ngc",
]
G64_P = re.compile(r"G64\s*P\s*[\d.]+(\s*Q\s*[\d.]+)?", re.IGNORECASE)
G6_FILES = {
    "Curva_Chitarra_G6.ngc": "linuxcnc_G6.2_Curva_Chitarra.json",
    "Curva_Scrool_M_G6.ngc": "linuxcnc_G6.2_Curva_Scrool_M.json",
}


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


@pytest.mark.slow
def test_every_shared_file_converts_with_counts_of_COUNTS_psv(test_data):
    table = counts(test_data)
    for name in FILES:
        text = (test_data / "gcode" / name).read_text()
        smooth = convert(text, name=name, rotary="xyzac" in name)
        assert len(smooth.lines) == len(smooth.job["moves"])
        assert (smooth.blended > 0) == bool(re.search(r"G64\s*P", text)), name
        # the program's own moves: under G61 (G64 P fits runs of them into one curve)
        r = convert(G64_P.sub("G61", text), name=name, rotary="xyzac" in name)
        moves = r.job["moves"]
        assert len(r.lines) == len(moves)
        lines = text.splitlines()
        feed_lines = [
            i for i, ln in enumerate(lines, 1) if re.search(r"G0*[123](?![0-9.])", code_of(ln).replace(" ", ""))
        ]
        row = table[name]
        assert len(feed_lines) == sum(int(row[k]) for k in ("G1", "G2", "G3")), name
        dropped = {d.line for d in r.diagnostics if d.message.startswith(("zero-length", "rotary-only"))}
        emitted = set(r.lines)
        # every G1/G2/G3 line with a target gives a move, or is reported as dropped
        targets = [i for i in feed_lines if re.search(r"[XYZACIJKR][-+.\d#\[]", code_of(lines[i - 1]).replace(" ", ""))]
        assert len(targets) > 0.9 * len(feed_lines)
        assert all(i in emitted or i in dropped for i in targets), name
        n_arcs = sum(m["type"] == "arc" for m in moves)
        expected_arcs = int(row["lines_with_IJK"]) + int(row["lines_with_R"]) - int(row["G5.1"])
        assert n_arcs == expected_arcs, name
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
        r = convert(G64_P.sub("G61", text), rotary="xyzac" in name)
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
        prog = (
            "G21 G90 F1200\nG0 "
            + " ".join(f"{k}{v:.6f}" for k, v in zip("XYZ", start))
            + f"\n{plane} {'G3' if ccw else 'G2'} {words} {offs}\n"
        )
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
    # G0 X0 Y0 goes nowhere from the start: dropped
    line, curve, back = r.job["moves"]
    assert line["to"] == [1, 0, 0] and curve["points"][0] == [1, 0, 0]  # a line to its start
    assert any(d.line == 3 and "inserted" in d.message for d in r.diagnostics)
    assert curve["knots"] == [0, 0, 0, 1, 1, 1] and curve["weights"] == [1, 2, 1]
    assert back["to"] == [0, 0, 0] and r.lines == [3, 3, 9]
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
    m = convert(prog).job["moves"][0]  # G0 X0 Y0 is where it starts: dropped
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
    np.testing.assert_allclose(
        [p[:2] for p in first["points"]],
        [[2019 * s, 1098 * s], [2019 * s, (1098 + 45) * s], [2000 * s, 1169 * s]],
        atol=1e-6,
    )
    assert first["points"][0][2] == pytest.approx(-0.01)
    r = convert("G0 X0 Y0\nG5 I0 J3 P0 Q-3 X1 Y1 F60\nG5 P0 Q-3 X2 Y2\n")
    a, b = r.job["moves"]  # G0 X0 Y0 goes nowhere from the start: dropped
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
        (8, "zero-length move dropped"),
    ]
    assert moves[1]["to"] == pytest.approx([100, 4 + 1 + 0 + 1 + 1 + 1 + 1, -45])
    for bad, why in [
        ("G1 X[1+", "line 1"),
        ("G1 X#<nope> F60", "before it was set"),
        ("G1 X[1/0] F60", "undefined"),
        ("G1 X[SQRT[-1]] F60", "undefined"),
        ("G0 X1\n(open comment\n", "line 2"),
        ("G1 X1 X2 F60", "twice"),
        ("G1 X1 F60\nO100 sub", "never closed"),
    ]:
        with pytest.raises(GcodeError, match=re.escape(why)) as exc:
            convert(bad)
        assert exc.value.line >= 1 and exc.value.text


def test_modal_continuation_incremental_inches_and_feeds():
    r = convert("G21 G90\nG1 X1 Y1 F600\nX2\nY3 Z1\nG91 X1 Y-1\nX1\nG90 G0 X0 Y0 Z0\n")
    assert [m["to"] for m in r.job["moves"]] == [[1, 1, 0], [2, 1, 0], [2, 3, 1], [3, 2, 1], [4, 2, 1], [0, 0, 0]]
    assert r.job["feed"] == pytest.approx(10.0)
    assert r.job["moves"][-1]["feed"] == 1000.0  # rapid at feed_max
    r = convert("G20 G90\nG1 X1 Y0.5 F10\nG91 X-0.5\n", feed_max=500)
    assert r.job["moves"][0]["to"] == pytest.approx([25.4, 12.7, 0])
    assert r.job["moves"][1]["to"] == pytest.approx([12.7, 12.7, 0])
    assert r.job["feed"] == pytest.approx(10 * 25.4 / 60)
    r = convert("G0 X0 Y0 Z0\nG93 G1 X10 F6\nG2 X10 Y10 I0 J5 F3\nG94 G1 X0 F120\n")
    m = [None, *r.job["moves"]]  # line 1 goes nowhere from the start: dropped
    assert m[1].get("feed", r.job["feed"]) == pytest.approx(10 / 10)  # 10 mm in 60/6 = 10 s
    assert m[2]["feed"] == pytest.approx(5 * math.pi / 20)  # half circle in 20 s
    assert m[3]["feed"] == pytest.approx(2.0)
    with pytest.raises(GcodeError, match="inverse-time"):
        convert("G93 G1 X10 F6\nX20\n")
    with pytest.raises(GcodeError, match="no feed rate"):
        convert("G1 X10\n")


def test_offsets_and_coordinate_systems():
    r = convert("G10 L2 P2 X100 Y50\nG55 G0 X1 Y1\nG92 X0 Y0\nG0 X5\nG92.1\nG0 X5\nG54 G0 X1\nG53 G0 X7 Y7\nG28\n")
    assert [m["to"] for m in r.job["moves"]] == [
        [101, 51, 0],
        [106, 51, 0],
        [105, 51, 0],
        [1, 51, 0],
        [7, 7, 0],
        [0, 0, 0],
    ]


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
    assert m[2]["axis"] == pytest.approx([0.0, math.sin(math.radians(45)), math.cos(math.radians(45))])
    assert any(d.line == 2 and "folded" in d.message for d in r.diagnostics)
    r = convert(prog)
    assert all("axis" not in mv for mv in r.job["moves"])
    assert {d.line for d in r.diagnostics if "A/C words ignored" in d.message} == {1, 2, 4}


def test_unknown_words_and_codes_are_reported_by_line():
    prog = "G21\nG1 X1 F60 E5\nM7\nG12 X3\nT2 M6\nG81 X1 Y1 Z-1 R1\n/G1 X9\nS1000 M3\nG43 H1 Z2\nM2\nG1 X50\n"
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
    words = [
        "G0",
        "G1",
        "G2",
        "G3",
        "G5",
        "G5.1",
        "G5.2",
        "G5.3",
        "G6.2",
        "G17",
        "G18",
        "G19",
        "G20",
        "G91",
        "G93",
        "G94",
        "G92",
        "G28",
        "G10 L2 P1",
        "X1",
        "Y-2",
        "Z3",
        "I1",
        "J1",
        "K1",
        "R2",
        "R-2",
        "P2",
        "F100",
        "A30",
        "C45",
        "#1=[2**0.5]",
        "X#1",
        "X[-8**0.3]",
        "Q1",
        "L4",
        "M3",
        "G4 P1",
        "G53",
        "G90.1",
        "(c",
        ")",
        ";",
        "/",
        "%",
        "#<a>",
        "[",
        "O1",
        "\no1 if [#1 GT 1]",
        "\no1 else",
        "\no1 endif",
        "\no2 while [#1 LT 3]",
        "\no2 endwhile",
        "\no3 sub",
        "\no3 endsub",
        "\no3 call [1]",
        "\no4 repeat [3]",
        "\no4 endrepeat",
        "\no5 do",
        "\no5 while [0]",
        "\no2 break",
        "\no<x> call",
        "G10 L2 P1 R30",
        "G52 X1",
        "G80 G1",
        "G95 S100",
        "#1=[#1+1]",
    ]
    for _ in range(500):
        text = "\n".join(
            " ".join(rng.choice(words) for _ in range(rng.randint(0, 5))) for _ in range(rng.randint(1, 12))
        )
        for rotary in (False, True):
            try:
                r = convert(text, rotary=rotary)
            except GcodeError as exc:
                assert 1 <= exc.line <= text.count("\n") + 1
                continue
            json.dumps(r.job, allow_nan=False)
            assert len(r.lines) == len(r.job["moves"])


def _bezier(points, n_samples: int = 2001):
    """Points along a Bezier curve given by its control points (Bernstein form)."""
    p = np.array(points, dtype=float)
    n = len(p) - 1
    t = np.linspace(0.0, 1.0, n_samples)[:, None]
    return sum(math.comb(n, i) * t**i * (1 - t) ** (n - i) * p[i] for i in range(n + 1))


def _bezier_ends(points):
    """(unit tangent, curvature vector) at both ends of a Bezier curve given by its control points."""
    p = np.array(points, dtype=float)
    n = len(p) - 1
    out = []
    for d1, d2 in (
        (n * (p[1] - p[0]), n * (n - 1) * (p[2] - 2 * p[1] + p[0])),
        (n * (p[-1] - p[-2]), n * (n - 1) * (p[-1] - 2 * p[-2] + p[-3])),
    ):
        speed = np.linalg.norm(d1)
        t = d1 / speed
        out.append((t, (d2 - (d2 @ t) * t) / speed**2))
    return out


def test_g64_p_blends_the_corners_between_feed_lines_within_the_tolerance():
    """Under G64 P0.05 each corner of a zigzag of G1 lines becomes a quintic (a degree-5 NURBS with
    six points) that leaves and joins the lines with their direction and their zero curvature,
    equally far from the corner, and stays within P of them (close to P where the lines allow).
    G61 keeps the corners, and without the printer's limits rapids are never blended. Both run to
    completion with no violation."""
    from printserver.config import demo_printer
    from printserver.jobdoc import parse_job
    from printserver.simulate import run_job

    pts = [(5, 5), (20, 4), (40, -3), (60, 5), (61, 25), (80, 24)]
    body = "\n".join(f"G1 X{x} Y{y}" for x, y in pts[1:])
    blended = convert(f"G21 G90 G64 P0.05 F3000\nG0 X5 Y5\n{body}\nG0 X0 Y0\n")
    exact = convert(f"G21 G90 G61 F3000\nG0 X5 Y5\n{body}\nG0 X0 Y0\n")
    assert exact.blended == 0 and all(m["type"] == "line" for m in exact.job["moves"])
    assert blended.blended == len(pts) - 2 and blended.fitted == 0  # the rapids' corners stay exact
    assert len(blended.lines) == len(blended.job["moves"])
    moves = blended.job["moves"]
    corners = [np.array([x, y, 0.0]) for x, y in pts[1:-1]]
    curves = [(k, m) for k, m in enumerate(moves) if m["type"] == "nurbs"]
    assert len(curves) == len(corners)
    deviations = []
    for (k, curve), corner, before, after in zip(curves, corners, pts[:-2], pts[2:]):
        assert curve["degree"] == 5 and len(curve["points"]) == 6
        p0, p5 = np.array(curve["points"][0]), np.array(curve["points"][-1])
        assert np.allclose(p0, moves[k - 1]["to"])
        u_in = corner - np.array([*before, 0.0])
        u_out = np.array([*after, 0.0]) - corner
        u_in, u_out = u_in / np.linalg.norm(u_in), u_out / np.linalg.norm(u_out)
        # on the lines, equally far from the corner
        assert np.linalg.norm(np.cross(corner - p0, u_in)) < 1e-9
        assert np.linalg.norm(np.cross(p5 - corner, u_out)) < 1e-9
        assert np.linalg.norm(corner - p0) == pytest.approx(np.linalg.norm(p5 - corner), rel=1e-9)
        (t0, k0), (t1, k1) = _bezier_ends(curve["points"])
        assert np.allclose(t0, u_in, atol=1e-12) and np.allclose(t1, u_out, atol=1e-12)
        assert np.linalg.norm(k0) < 1e-9 and np.linalg.norm(k1) < 1e-9
        # the farthest the curve comes from the two lines
        c = _bezier(curve["points"])
        a_in = np.clip((c - corner) @ u_in, None, 0.0)
        a_out = np.clip((c - corner) @ u_out, 0.0, None)
        d_in = np.linalg.norm(c - corner - a_in[:, None] * u_in, axis=1)
        d_out = np.linalg.norm(c - corner - a_out[:, None] * u_out, axis=1)
        deviations.append(float(np.minimum(d_in, d_out).max()))
    assert max(deviations) <= 0.05 + 1e-9
    assert max(deviations) > 0.9 * 0.05  # near P itself where the lines allow it
    pr = demo_printer("cartesian")
    fast = run_job(pr, parse_job(blended.job)).report
    slow = run_job(pr, parse_job(exact.job)).report
    assert fast["completed"] and slow["completed"]
    assert fast["violations"] == slow["violations"] == {"position": 0, "velocity": 0, "acceleration": 0}
    # the blended path is the programmed one with its corners cut: a little shorter
    assert 0.0 < slow["path_length_mm"] - fast["path_length_mm"] < 0.1 * len(curves)


def test_g64_p_blends_line_arc_and_arc_arc_corners_with_their_curvature():
    """A blend leaves an arc with the arc's tangent and curvature vector (1/r towards the centre)
    and joins a line with zero curvature: curvature continuous (G2) across both of its ends."""
    text = (
        "G21 G90 G17 G64 P0.02 F1200\nG0 X0 Y0\nG1 X10 Y0\n"
        "G3 X15 Y-5 I5 J0\n"  # line -> arc: a corner of 90 deg
        "G2 X25 Y-5 I5 J0\n"  # arc -> arc: 90 deg, the curvature changing side
        "G1 X35 Y-5\n"
    )  # arc -> line: 90 deg
    r = convert(text)
    moves = r.job["moves"]
    curves = [(k, m) for k, m in enumerate(moves) if m["type"] == "nurbs"]
    assert r.blended == len(curves) == 3 and r.fitted == 0
    kinds = [(moves[k - 1]["type"], moves[k + 1]["type"]) for k, _ in curves]
    assert kinds == [("line", "arc"), ("arc", "arc"), ("arc", "line")]
    for k, curve in curves:
        ends = _bezier_ends(curve["points"])
        for move, (t, kv), p in (
            (moves[k - 1], ends[0], curve["points"][0]),
            (moves[k + 1], ends[1], curve["points"][-1]),
        ):
            p = np.array(p)
            if move["type"] == "line":
                assert np.linalg.norm(kv) < 1e-9
                continue
            c = np.array(move["center"])
            radius = np.linalg.norm(p - c)
            assert radius == pytest.approx(5.0, rel=1e-6)  # the blend ends on the arc
            assert np.allclose(kv, (c - p) / radius**2, atol=1e-6)
            assert abs(t @ (p - c)) < 1e-9 * radius  # tangent to it


# ---- zero-length moves, O words, G80 with a motion, rotated and local coordinate systems -------


def path_length(r) -> float:
    """Length of a job's lines and arcs, from where the conversion says it starts."""
    total, cur = 0.0, r.start
    for m in r.job["moves"]:
        if m["type"] == "line":
            total += math.dist(cur, m["to"])
        elif m["type"] == "arc":
            n = np.array(m["normal"], float)
            rad = np.array(cur, float) - np.array(m["center"], float)
            rise = (np.array(m["to"], float) - np.array(cur, float)) @ n
            radius = np.linalg.norm(rad - (rad @ n) * n)
            total += math.hypot(radius * arc_sweep(cur, m), rise)
        if m["type"] in ("line", "arc"):
            cur = m["to"]
    return total


def test_a_move_to_where_the_machine_already_is_is_dropped_anywhere():
    r = convert("G21 G90\nG0 X0 Y0 Z0\nG1 X10 F600\nG1 X10\nG2 X10 Y0 I0 J0.0001\nG1 Y10\n")
    assert [m["to"] for m in r.job["moves"]] == [[10, 0, 0], [10, 10, 0]]
    drops = [(d.line, d.severity) for d in r.diagnostics if d.message.startswith("zero-length")]
    assert drops == [(2, Severity.INFO), (4, Severity.INFO), (5, Severity.INFO)]
    assert path_length(r) == pytest.approx(20.0)
    # the machine stands elsewhere: the move to the origin is a move, the one to `start` is not
    r = convert("G0 X0 Y0 Z0\nG0 X5 Y5\nG3 X5 Y5 I-5 F600\n", start=(5.0, 5.0, 0.0))
    assert [m["type"] for m in r.job["moves"]] == ["line", "line", "arc"]
    r = convert("G0 X5 Y5\nG3 I-5 F600\n", start=(5.0, 5.0, 0.0))
    (arc,) = r.job["moves"]  # the program's first curve starts at `start`, no approach needed
    assert arc["center"] == [0, 5, 0] and arc["turns"] == 1
    assert path_length(r) == pytest.approx(10 * math.pi)
    assert any("taken as the start position X5 Y5 Z0" in d.message for d in r.diagnostics)
    # a helix of no radius still goes down: a line
    r = convert("G21 G0 X1 Y1 Z0\nG2 I0.0001 Z-2 F60\n")
    assert [m["to"] for m in r.job["moves"]] == [[1, 1, 0], [1, 1, -2]]
    with pytest.raises(ValueError, match="start"):
        convert("G1 X1 F60", start=(0, math.nan, 0))
    # a program whose moves all go nowhere gives no job (the door would refuse it)
    for prog in ("G21\nG0 X0 Y0 Z0\nM2\n", "G4 P1\n", ""):
        with pytest.raises(GcodeError, match="no move that goes anywhere") as exc:
            convert(prog)
        assert exc.value.line == max(1, prog.count("\n"))


def test_g80_beside_another_motion_code_yields_to_it():
    r = convert("G90 G17 G40 G80 G00 G21 X1 Y2 Z0\nX3\nG01 G80 X4 F60\nG80\nG0 X5\n")
    assert [m["to"] for m in r.job["moves"]] == [[1, 2, 0], [3, 2, 0], [4, 2, 0], [5, 2, 0]]
    assert [m.get("feed") for m in r.job["moves"]] == [1000.0, 1000.0, None, 1000.0]
    assert not [d for d in r.diagnostics if d.severity is Severity.ERROR]
    with pytest.raises(GcodeError, match="two motion codes"):
        convert("G0 G1 X1 F60")


SQUARE = """G21 G90 F600
o<square> sub
  (#1: side, #2 #3: corner)
  G0 X#2 Y#3
  G1 X[#2 + #1]
  G1 Y[#3 + #1]
  G1 X#2
  G1 Y#3
  o<square> return [4 * #1]
o<square> endsub
"""


def test_subroutines_with_arguments_and_return_values():
    r = convert(
        SQUARE + "G0 Z1\no<square> call [10] [0] [0]\n#<a> = #<_value>\n"
        "o<square> call [5] [20] [0]\nG1 Z[#<a> + #<_value> + #<_value_returned>]\nM2\n"
    )
    ends = [m["to"] for m in r.job["moves"]]
    assert ends == [
        [0, 0, 1],
        [10, 0, 1],
        [10, 10, 1],
        [0, 10, 1],
        [0, 0, 1],
        [20, 0, 1],
        [25, 0, 1],
        [25, 5, 1],
        [20, 5, 1],
        [20, 0, 1],
        [20, 0, 61],
    ]
    # 1 + 40 + 20 (the rapid between the squares) + 20 + 60
    assert path_length(r) == pytest.approx(141.0)
    # every move of a call is reported at the line of its subroutine's block
    assert r.lines[1:5] == [5, 6, 7, 8] and r.lines[6:10] == [5, 6, 7, 8]
    # a call gets its own #1..#30 and named locals; globals and #31.. are shared
    prog = (
        "#1 = 7\n#31 = 0\n#<x> = 1\no1 sub\n  #<x> = 2\n  #<_seen> = #1\n  #31 = [#31 + #2]\n"
        "  #1 = 99\no1 endsub\no1 call [3] [4]\nG1 X#1 Y#31 Z[#<x> + #<_seen>] F60\n"
    )
    assert convert(prog).job["moves"][0]["to"] == [7, 4, 4]
    with pytest.raises(GcodeError, match="before it was set"):
        convert("#<x> = 1\no1 sub\n  G1 X#<x> F60\no1 endsub\no1 call\n")
    # recursion: a countdown of nested calls, within LinuxCNC's ten levels
    rec = "o<down> sub\n  G91 G1 X1 F60\n  o9 if [#1 GT 1]\n    o<down> call [#1 - 1]\n  o9 endif\no<down> endsub\n"
    assert len(convert(rec + "o<down> call [10]\n").job["moves"]) == 10
    with pytest.raises(GcodeError, match="nested more than 10 deep"):
        convert(rec + "o<down> call [11]\n")
    # before any call #<_value> is 0; called by a computed number; the return value of the
    # last call is what #<_value> holds
    r = convert(
        "G1 Y[#<_value> + 1] F60\no101 sub\n  o101 endsub [#1 * 2]\n#5 = 100\no[#5 + 1] call [21]\nG1 X#<_value>\n"
    )
    assert [m["to"] for m in r.job["moves"]] == [[0, 1, 0], [42, 1, 0]]


def test_conditionals_and_loops_with_break_and_continue():
    prog = """G21 G90 F600
(a sawtooth, as LinuxCNC's documentation draws it)
G0 X1 Y0
#1 = 0
o101 while [#1 LT 10]
  G1 X0
  G1 Y[#1 / 10] X1
  #1 = [#1 + 1]
o101 endwhile
"""
    r = convert(prog)
    assert len(r.job["moves"]) == 1 + 20
    assert r.job["moves"][-1]["to"] == pytest.approx([1, 0.9, 0])
    # 1 to (1,0); back 1 ten times; the diagonals: the first is 1 long, the others sqrt(1 + 0.1^2)
    assert path_length(r) == pytest.approx(1 + 10 + 1 + 9 * math.hypot(1, 0.1))
    prog = """G21 G90 F600
#1 = 0
o100 do
  #1 = [#1 + 1]
  o110 if [#1 EQ 2]
    o100 continue
  o110 elseif [#1 EQ 5]
    G1 Z1
  o110 else
    G1 Y[#1 * 10]
  o110 endif
  o120 if [#1 GE 6]
    o100 break
  o120 endif
o100 while [#1 LT 100]
G91
o130 repeat [3]
  G1 X1 Y1
o130 endrepeat
o140 repeat [0]
  G1 X1000
o140 endrepeat
"""
    r = convert(prog)
    ends = [m["to"] for m in r.job["moves"]]
    assert ends[:5] == [[0, 10, 0], [0, 30, 0], [0, 40, 0], [0, 40, 1], [0, 60, 1]]
    assert np.allclose(ends[5:], [[1, 61, 1], [2, 62, 1], [3, 63, 1]])
    assert path_length(r) == pytest.approx(60 + 1 + 3 * math.sqrt(2))
    # a repeat inside a loop starts afresh each time round, even when a break left it early
    prog = (
        "F600\n#2 = 0\no1 while [#2 LT 3]\n  #2 = [#2 + 1]\n  o2 repeat [4]\n    G91 G1 X1\n"
        "    o3 if [#2 EQ 2]\n      o2 break\n    o3 endif\n  o2 endrepeat\no1 endwhile\n"
    )
    assert convert(prog).job["moves"][-1]["to"] == [9, 0, 0]  # 4 + 1 + 4


def test_a_runaway_program_is_refused_with_a_clear_message():
    from gcode.interpreter import Interpreter
    from gcode.program import MAX_ITERATIONS, Program

    with pytest.raises(GcodeError, match=f"runs more than {MAX_ITERATIONS:,} times") as exc:
        convert("G1 X1 F60\no1 while [1]\no1 endwhile\n")
    assert exc.value.line == 2
    with pytest.raises(GcodeError, match="repeat 1,000,000 is more than"):
        convert("o1 repeat [1000000]\no1 endrepeat\n")
    with pytest.raises(GcodeError, match="nested more than 10 deep"):
        convert("o1 sub\no1 call\no1 endsub\no1 call\n")
    # nested loops, each within its bound, still end: the whole run has a budget of blocks
    nested = "o1 repeat [100]\no2 repeat [100]\n#1 = 1\no2 endrepeat\no1 endrepeat\n"
    with pytest.raises(GcodeError, match="more blocks than its lines plus 1,000") as exc:
        Program(Interpreter(feed_max=100.0, rotary=False), nested, max_blocks=1000).run()
    assert exc.value.line in (2, 3, 4)


def refused_at(cases) -> None:
    """Each (program, line, reason): convert refuses it with a GcodeError naming that line."""
    for prog, line, why in cases:
        with pytest.raises(GcodeError, match=re.escape(why)) as exc:
            convert(prog)
        assert exc.value.line == line, prog


def test_o_word_structure_errors_name_the_line():
    refused_at(
        [
            ("o1 if [1]\nG1 X1 F60\n", 1, "o1 if is never closed"),
            ("o1 while [1]\no2 endwhile\n", 2, "endwhile without its o2 while"),
            ("o1 if [1]\no1 else\no1 elseif [1]\no1 endif\n", 3, "elseif after the else"),
            ("o1 break\n", 1, "break outside its o1 loop"),
            ("o1 sub\no2 return\no1 endsub\n", 2, "return outside its o2 sub"),
            ("o1 sub\no2 sub\no2 endsub\no1 endsub\n", 2, "defined inside o1 sub"),
            ("o1 sub\no1 endsub\no1 sub\no1 endsub\n", 3, "defined twice"),
            ("o<nope> call\n", 1, "no subroutine o<nope> in the program and no subroutine path"),
            ("o1 frobnicate\n", 1, "unknown O-word keyword"),
            ("o1 if [1] [2]\no1 endif\n", 1, "takes 1 values, got 2"),
            ("o[1] if [1]\no1 endif\n", 1, "supported with call only"),
            ("/o1 if [1]\no1 endif\n", 1, "block delete"),
        ]
    )
    r = convert("O1000 (a program number)\nG1 X1 F60\nM2\no1 if [1]\no1 endif\n")
    assert [(d.line, d.severity) for d in r.diagnostics if d.line in (1, 4)] == [
        (1, Severity.INFO),
        (4, Severity.WARNING),
    ]


def test_subroutine_files_from_the_search_path(tmp_path, capsys):
    lib, other = tmp_path / "lib", tmp_path / "other"
    lib.mkdir()
    other.mkdir()
    (lib / "square.ngc").write_text(SQUARE.split("\n", 1)[1] + "M2\n")
    (other / "square.ngc").write_text("o<square> sub\nG1 X1000\no<square> endsub\n")
    (lib / "bad.ngc").write_text("o<bad> sub\nG1 X[1+\no<bad> endsub\n")
    (lib / "wrong.ngc").write_text("o<other> sub\no<other> endsub\n")
    prog = "G21 F600\nG0 Z2\no<square> call [2] [1] [1]\nG0 Z3\n"
    r = convert(prog, subroutine_path=[lib, other])  # the first folder that has it
    assert [m["to"] for m in r.job["moves"]][1:6] == [[1, 1, 2], [3, 1, 2], [3, 3, 2], [1, 3, 2], [1, 1, 2]]
    assert r.job["moves"][-1]["to"] == [1, 1, 3]  # the file's M2 is outside its subroutine
    assert path_length(r) == pytest.approx(2 + math.sqrt(2) + 8 + 1)
    assert set(r.lines[1:6]) == {3}  # reported at the line of the call
    with pytest.raises(GcodeError, match="square") as exc:
        convert(prog)
    assert exc.value.line == 3
    with pytest.raises(GcodeError, match=r"line 1: missing value .*'bad.ngc:2: G1 X\[1\+'"):
        convert("o<bad> call\n", subroutine_path=[lib])
    (lib / "open.ngc").write_text("o<open> sub\no9 if [1]\no<open> endsub\n")
    with pytest.raises(
        GcodeError, match=r"line 1: open.ngc line 3: endsub without its o<open> sub: o9 if \(line 2\) is still open"
    ):
        convert("o<open> call\n", subroutine_path=[lib])
    with pytest.raises(GcodeError, match="does not define o<wrong> sub"):
        convert("o<wrong> call\n", subroutine_path=[lib])
    with pytest.raises(GcodeError, match="lower-case letters"):
        convert("o<../lib/square> call\n", subroutine_path=[lib])
    # the command line looks beside the program unless told
    src = lib / "part.ngc"
    src.write_text(prog)
    out = tmp_path / "part.json"
    assert main_gcode([str(src), "-o", str(out), "-q"]) == 0
    assert json.loads(out.read_text())["moves"][1]["to"] == [1, 1, 2]
    assert main_gcode([str(src), "--subroutine-path", str(other), "-o", str(out), "-q"]) == 0
    assert json.loads(out.read_text())["moves"][1]["to"] == [1000, 0, 2]
    # standing at Z2 already, the program's first move goes nowhere
    assert main_gcode([str(src), "--start", "0", "0", "2", "-o", str(out), "-q"]) == 0
    assert json.loads(out.read_text())["moves"][0]["to"] == [1, 1, 2]


def test_rotated_coordinate_systems_g10_l2_r_and_l20():
    # G54 at X10, turned 90 deg: program (5, 0) is machine (10, 5)
    r = convert("G21 F600\nG10 L2 P1 X10 Y0 R90\nG0 X5 Y0\nG1 Y5\nG3 X0 Y5 I-2.5 J0\nG91 G1 X1\nG90 G53 G0 X0 Y0\n")
    m = r.job["moves"]
    assert [mv["to"] for mv in m] == [[10, 5, 0], [5, 5, 0], [5, 0, 0], [5, 1, 0], [0, 0, 0]]
    assert m[2]["center"] == [5, 2.5, 0] and m[2]["normal"] == [0, 0, 1]
    assert path_length(r) == pytest.approx(math.hypot(10, 5) + 5 + 2.5 * math.pi + 1 + math.hypot(5, 1))
    # an arc of G18 (Z, X) in a system turned 30 deg: its normal turns too; a quarter of r = 4
    r = convert("G21 F600\nG10 L2 P2 R30\nG55 G18\nG0 X4 Y0 Z0\nG2 X0 Z4 I-4 K0\n")
    (line, arc) = r.job["moves"]
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    assert line["to"] == pytest.approx([4 * c, 4 * s, 0])
    assert arc["to"] == pytest.approx([0, 0, 4]) and arc["center"] == pytest.approx([0, 0, 0])
    assert arc["normal"] == pytest.approx([s, -c, 0])  # G2 in G18: about -Y, turned by 30 deg
    assert arc_sweep(line["to"], arc) == pytest.approx(math.pi / 2)
    assert arc_point(line["to"], arc, 0.5) == pytest.approx(
        [2 * math.sqrt(2) * c, 2 * math.sqrt(2) * s, 2 * math.sqrt(2)]
    )
    # L20: the offset that puts the current point at the given coordinates, turned
    r = convert("G21 F600\nG0 X3 Y4\nG10 L2 P1 R90\nG10 L20 P1 X0 Y0\nG1 X1\nG1 Y1\n")
    assert np.allclose([mv["to"] for mv in r.job["moves"]], [[3, 4, 0], [3, 5, 0], [2, 5, 0]])
    with pytest.raises(GcodeError, match="R is not allowed in G10 L20"):
        convert("G10 L20 P1 X0 R45\n")


def test_g52_and_g92_offsets_as_linuxcnc_keeps_them():
    prog = """G21 F600
G0 X3 Y4
G92 X0 Y0
G1 X1
G52 X10
G1 X1
G92.2
G1 X1
G92.3
G1 X2
G92.1
G92.3
G1 X2 Y2
G10 L2 P1 X100 R90
G52 X1 Y0
G1 X0 Y0
G92 X5 Y5
G1 X5 Y6
"""
    r = convert(prog)
    # G92 X0 Y0 at (3, 4): offsets 3 4; G52 X10 sets the X offset itself; G92.2 clears the
    # offsets and G92.3 brings them back from #5211..; G92.1 clears both
    assert [m["to"] for m in r.job["moves"]][:5] == [[3, 4, 0], [4, 4, 0], [11, 4, 0], [1, 4, 0], [12, 4, 0]]
    assert r.job["moves"][5]["to"] == [2, 2, 0]
    # in G54 turned 90 deg about X100: the G52 offset is along the program's X, turned
    assert r.job["moves"][6]["to"] == pytest.approx([100, 1, 0])
    assert r.job["moves"][7]["to"] == pytest.approx([99, 1, 0])  # G92: here is (5, 5); Y+1 -> -X
    # #5211 = -1 (here, 0, is X1); X-1 is then machine -2
    assert convert("G92 X1\nG1 X#5211 Y#5210 F60\n").job["moves"][0]["to"] == [-2, 1, 0]
    with pytest.raises(GcodeError, match="G52 needs an axis word"):
        convert("G52\n")


def test_g95_feeds_per_revolution_of_the_spindle_speed():
    # 0.06 mm/rev at 1000 rev/min: 60 mm/min, 1 mm/s; inches per rev at 500 rev/min
    r = convert("G21 G95 S1000 M3\nG1 X10 F0.06\nG20 S500\nG1 X1 F0.002\nG21 G94 G1 X0 F600\n")
    assert [m.get("feed", r.job["feed"]) for m in r.job["moves"]] == pytest.approx([1.0, 0.002 * 25.4 * 500 / 60, 10.0])
    with pytest.raises(GcodeError, match="no spindle speed"):
        convert("G95 G1 X1 F0.1\n")
    with pytest.raises(GcodeError, match="no feed rate"):  # a change of feed mode forgets F
        convert("G21 S100 F600\nG95 G1 X1\n")


def test_predefined_named_parameters_read_the_interpreter_state():
    # G54 at X10 turned 90 deg: program (1, 0) is machine (10, 1)
    prog = (
        "G21 G90 G10 L2 P1 X10 R90\nG0 X1 Y0\n"
        "G53 G1 X[#<_abs_x> * 2] Y[#<_x> + #<_abs_y>] Z[#<_metric> * 100 + #<_absolute> * 10"
        " + #<_imperial> + EXISTS[#<_y>] + EXISTS[#<_abs_>]] F60\n"
        "G20 G91 G1 X[#<_coord_system> / 540 + #<_incremental> + #<_feed> / 60 + #<_plane> / 170]\n"
    )
    moves = convert(prog).job["moves"]
    assert moves[1]["to"] == pytest.approx([20, 2, 111])
    # in inches, incremental along the program's X (machine +Y): 1 + 0 + 1 + 1 = 3 inches (the
    # line is read before its G91 takes effect: #<_incremental> is still 0)
    assert moves[2]["to"] == pytest.approx([20, 2 + 3 * 25.4, 111])


def test_fanuc_style_numbered_subprograms_m98_m99():
    prog = """O1 (main)
G21 G90 F600
#1 = 0
M98 P100 L3
M98 P200 L0
G1 Y10
M30
O100
#1 = [#1 + 1]
G1 X[#1 * 10]
M98 P200 L2
M99
O200
G91 G1 Z1
G90
M99
"""
    r = convert(prog)
    ends = [m["to"] for m in r.job["moves"]]
    # #1 is shared with the caller (1, 2, 3); O200 runs twice in each of the three runs of O100
    assert ends == [
        [10, 0, 0],
        [10, 0, 1],
        [10, 0, 2],
        [20, 0, 2],
        [20, 0, 3],
        [20, 0, 4],
        [30, 0, 4],
        [30, 0, 5],
        [30, 0, 6],
        [30, 10, 6],
    ]
    assert path_length(r) == pytest.approx(4 * 10 + 3 * 2)
    assert r.lines[:3] == [10, 14, 14]
    # the subprograms after M30 are not reported as lines after the end
    assert not [d for d in r.diagnostics if "after the program end" in d.message]
    refused_at(
        [
            ("G1 X1 F60\nM99\n", 2, "M99 in the main program repeats it forever"),
            ("M98 P7\nM30\n", 1, "no block O7"),
            ("M98 P7 G1 X1\nM30\nO7\nM99\n", 1, "share their block only"),
            ("o9 sub\nO7\nG1 X1 F60\no9 endsub\nM98 P7\n", 4, "endsub in an M98 subprogram"),
            ("o1 sub\nM99\no1 endsub\no1 call\n", 2, "M99 in an o-word subroutine"),
            ("M98 P7 L1000000\nM30\nO7\nM99\n", 1, "a runaway program"),
        ]
    )


def test_m0_and_m1_become_pause_moves_after_the_blocks_motion_with_the_comment():
    r = convert("G21 G90\nG1 X10 F600\nG1 X20 M0 (check the clamp)\nM1\nG1 X0\nM2\n", name="stops")
    moves = r.job["moves"]
    assert [m["type"] for m in moves] == ["line", "line", "pause", "pause", "line"]
    assert moves[2] == {"type": "pause", "message": "M0 program stop (line 3): check the clamp"}
    assert moves[3] == {"type": "pause", "message": "M1 optional program stop (line 4)"}
    assert r.lines[2:4] == [3, 4]
    assert not [d for d in r.diagnostics if "pause" in d.message]
