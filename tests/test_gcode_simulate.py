"""The shared CAM programs end to end: G-code -> job document -> `printserver simulate`.

Every file of tests/data/gcode and tests/data/nurbs converts, is accepted on its
demo printer, and runs whole, from the printer's home, to completion with zero violations (about
eight minutes of the test run here: the 5-axis programs are 14 and 24 minutes of motion). Slices
of the 5-axis programs, started where the program has the machine there, pin down the places that
once went wrong, in seconds; `tests/bench/gcode_sim.py` prints the table of the whole runs.

From home (A = C = 0) the tool axis is along C's axis, where C is undetermined; where the path
leaves that pole the run rests and turns C to the departure azimuth first (reorientation at rest,
`printserver.motion.job_run`): the impeller's first slice starts at home and does that at s = 0.
"""

import json
import math
import random

import numpy as np
import pytest
from experiments import planned_run
from geomdl import NURBS as GeomdlNurbs

from gcode import convert
from printserver.cli import main
from printserver.config import demo_printer
from printserver.drivers.registry import make_driver
from printserver.jobdoc import parse_job
from printserver.motion.nurbs import build_table
from printserver.motion.path import build_path
from printserver.motion.pose import Pose

from conftest import TEST_DATA

NO_VIOLATIONS = {"position": 0, "velocity": 0, "acceleration": 0}
EVERY_FILE = sorted(str(p.relative_to(TEST_DATA)) for p in TEST_DATA.rglob("*.ngc"))  # the property's files
GCODE = [
    "51MeanderAve.ngc",
    "Cereal.ngc",
    "Curva_Delfino_G5.ngc",
    "blur_torus.ngc",
    "boat-xyzac.ngc",
    "impeller-7bl-xyzac.ngc",
    "systems.ngc",
    "tort.ngc",
]
NURBS = ["Curva_Chitarra_G6.ngc", "Curva_Scrool_M_G6.ngc"]
# (file, first move, number of moves, units): the dry-run slices; each is a few seconds of motion
SLICES = [
    ("gcode/boat-xyzac.ngc", 305, 30, "mm"),  # after the first tilt of the tool (A-5.546 C-25.602)
    ("gcode/boat-xyzac.ngc", 300, 8, "mm"),  # from A = 0: C turns at rest where the tool first tilts
    ("gcode/boat-xyzac.ngc", 390, 20, "mm"),  # line 433: 0.5 mm turning the tool axis 40 deg (C at 0.08 mm/s)
    ("gcode/boat-xyzac.ngc", 615, 20, "mm"),  # line 662: leaving a stop onto a steep A (12 deg/mm)
    ("gcode/boat-xyzac.ngc", 1808, 10, "mm"),  # line 1877: A's slope steps 0 -> 16 deg/mm at a junction (a stop)
    ("gcode/impeller-7bl-xyzac.ngc", 0, 60, "mm"),  # from home: C turns to -35.93 at rest first
    ("gcode/impeller-7bl-xyzac.ngc", 1, 60, "mm"),  # from the program's first point, A-71.841 C-35.93
]


def _printer(name: str):
    return demo_printer("xyzac" if "xyzac" in name else "cartesian")


def _convert(test_data, rel: str, units: str = "mm"):
    pr = _printer(rel)
    return convert(
        (test_data / rel).read_text(),
        name=rel.split("/")[-1],
        feed_max=pr.cartesian.feed_max,
        rotary="xyzac" in rel,
        units=units,
        tolerance=pr.gcode.tolerance,
        accel_a=pr.cartesian.accel,
        jerk_j=pr.cartesian.jerk,
    )


def _end(m) -> list[float]:
    return m["points"][-1] if m["type"] == "nurbs" else m["to"]


def _slice(job: dict, first: int, n: int, printer) -> dict:
    """moves[first:first + n]; after the first move, started with the machine where moves[first - 1]
    left it (the tool axis as last programmed, on the A/C branch the driver takes from A = C = 0)."""
    moves = job["moves"]
    doc = dict(job, moves=moves[first : first + n])
    if first > 0:
        axis = next((m["axis"] for m in reversed(moves[:first]) if "axis" in m), None)
        pose = Pose(np.array(_end(moves[first - 1]), dtype=float), axis=None if axis is None else np.array(axis))
        q = make_driver(printer).inverse(pose, np.array(printer.printer.home, dtype=float))
        doc["start"] = {"joints": [float(x) for x in q]}
    return doc


def _accepted_from_home(pr, doc: dict):
    """What the server's door does with a job document: `parse_job`, then the plan from the
    printer's home, which builds the path and scans every pose of it (an unreachable target, a
    zero-length move: JobError). The one call of the motion core's entry point in these checks."""
    return planned_run(pr, parse_job(doc, max_moves=pr.spool.max_moves))


@pytest.mark.parametrize("rel", EVERY_FILE)
def test_every_file_converts_and_its_whole_program_is_accepted(test_data, rel):
    """The property, over every G-code file the tests have: it converts, and our own door
    accepts the job from the printer's home."""
    conv = _convert(test_data, rel, "inch" if "systems" in rel else "mm")
    assert not [d for d in conv.diagnostics if d.severity.value == "error"]
    run = _accepted_from_home(_printer(rel), conv.job)
    assert run.path.length_d > 0
    assert len(conv.lines) == len(conv.job["moves"])


def _random_program(rng: random.Random) -> str:
    """A program of the kinds of blocks real controllers' test programs have: a first move to where
    the machine stands, repeated points, G80 beside a motion, zero-radius and full circles, offsets
    and rotated systems, subroutines and loops. Within +-130 mm of home: inside the envelope."""

    def xy() -> str:
        return f"X{rng.uniform(-40, 40):.3f} Y{rng.uniform(-40, 40):.3f}"

    out = [
        rng.choice(["G21 G90 G17 G40 G80 G00", "G21 G90", "G90 G80 G0 G21 X0 Y0 Z0"]),
        "o<hop> sub",
        "G1 X[#1] Y[#2] F[#3]",
        "G1 X[#1] Y[#2]",
        "o<hop> endsub",
    ]
    if rng.random() < 0.7:
        out.append("G0 X0 Y0 Z0")
    last, g92 = "G0 X0 Y0 Z0", False
    for k in range(rng.randint(3, 20)):
        kind = rng.randrange(12)
        if kind == 0:
            block = f"G0 {xy()} Z{rng.uniform(-20, 20):.3f}"
        elif kind == 1:
            block = f"G1 {xy()} F{rng.choice([60, 600, 3000])}"
        elif kind == 2:
            block = last  # the same point again: zero length
        elif kind == 3:
            block = f"G91 G1 X{rng.choice([0, 0.0004, 1.5])} Y{rng.choice([0, -2])} F600\nG90"
        elif kind == 4:
            block = f"G3 I{rng.uniform(1, 10):.3f} J0 F600"  # a full circle from here
        elif kind == 5:
            block = "G2 I0.0001 J0 F600"  # a circle of no size
        elif kind == 6:
            block = f"G10 L2 P1 X{rng.uniform(-20, 20):.3f} Y{rng.uniform(-20, 20):.3f} R{rng.uniform(-180, 180):.3f}"
        elif kind == 7 and not g92:
            block, g92 = rng.choice(["G92 X0 Y0", f"G52 {xy()}"]), True
        elif kind == 8:
            block = f"G80 G1 {xy()} F600"
        elif kind == 9:
            block = f"o<hop> call [{rng.uniform(-40, 40):.3f}] [{rng.uniform(-40, 40):.3f}] [900]"
        elif kind == 10:
            block = f"o{k} repeat [{rng.randint(0, 4)}]\nG91 G1 X{rng.uniform(-5, 5):.3f} F600\nG90\no{k} endrepeat"
        else:
            block = (
                f"#1 = {rng.randint(0, 3)}\no{k} if [#1 GT 1]\nG1 {xy()} F600\no{k} elseif [#1 EQ 1]\n"
                f"G4 P0.1\no{k} else\nG0 {xy()}\no{k} endif"
            )
        out.append(block)
        last = block
    out.append("G1 X123.457 Y-67.891 Z3.21 F600\nM2")
    return "\n".join(out)


def test_random_programs_convert_to_jobs_our_door_accepts():
    """The property over seeded random programs: each converts, and its job passes `parse_job` and
    the plan from the printer's home (no zero-length move, every pose reachable)."""
    pr = demo_printer("cartesian")
    rng = random.Random(18)
    for _ in range(60):
        text = _random_program(rng)
        conv = convert(text, name="random", feed_max=pr.cartesian.feed_max)
        assert len(conv.lines) == len(conv.job["moves"])
        run = _accepted_from_home(pr, conv.job)
        assert run.path.length_d > 0, text


def _simulate_completes(tmp_path, capsys, pr, doc: dict) -> None:
    """`printserver simulate --json` on the document: completed, whole, with zero violations and
    every joint's peaks within its limits (the contract's 2 % and 5 %)."""
    path = tmp_path / "job.json"
    path.write_text(json.dumps(doc))
    code = main(["simulate", str(path), "--printer", pr.name, "--json"])
    out, err = capsys.readouterr()
    rep = json.loads(out.strip().splitlines()[-1])
    assert code == 0, (rep["stop_reason"], err)
    assert rep["completed"] is True and rep["stop_reason"] is None
    assert rep["violations"] == NO_VIOLATIONS
    assert rep["distance_mm"] == pytest.approx(rep["path_length_mm"], abs=1e-6)
    for j in rep["joints"]:
        assert j["peak_velocity"] <= j["velocity"] * 1.02 and j["peak_acceleration"] <= j["acceleration"] * 1.05


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("rel", [f"gcode/{n}" for n in GCODE] + [f"nurbs/{n}" for n in NURBS])
def test_whole_program_runs_to_completion_in_printserver_simulate(test_data, tmp_path, capsys, rel):
    """The issue's acceptance: each real program, whole, from home (the 5-axis ones on xyzac:
    A = C = 0, where C turns at rest where the tool first tilts), completes with zero violations.
    systems.ngc has no G20/G21 and is read as inches (truetype-tracer's units)."""
    pr = _printer(rel)
    _simulate_completes(tmp_path, capsys, pr, _convert(test_data, rel, "inch" if "systems" in rel else "mm").job)


@pytest.mark.parametrize("rel, first, n, units", SLICES, ids=[f"{s[0].split('/')[-1]}@{s[1]}" for s in SLICES])
def test_slice_runs_to_completion_in_printserver_simulate(test_data, tmp_path, capsys, rel, first, n, units):
    pr = _printer(rel)
    _simulate_completes(tmp_path, capsys, pr, _slice(_convert(test_data, rel, units).job, first, n, pr))


def test_arcs_are_followed_exactly(test_data):
    """Every G2/G3 of the 3-axis files, in the path: points along it lie on the programmed circle
    (or helix), and each arc ends where the G-code says."""
    pr = demo_printer("cartesian")
    for name in ("51MeanderAve.ngc", "Cereal.ngc", "blur_torus.ngc", "tort.ngc"):
        job = parse_job(_convert(test_data, f"gcode/{name}").job)
        path = build_path(job, Pose(np.zeros(3)), pr.cartesian)
        arcs = 0
        for i, a, b in path.move_bounds():
            m = job.moves[i] if i >= 0 else None
            if m is None or m.type != "arc":
                continue
            arcs += 1
            c, nrm = np.array(m.center), np.array(m.normal, dtype=float)
            start = path.position(a)
            r0 = np.linalg.norm((start - c) - ((start - c) @ nrm) * nrm)
            rise = (np.array(m.to) - start) @ nrm
            for f in (0.25, 0.5, 0.75):
                p = path.position(a + f * (b - a))
                d = p - c
                assert np.linalg.norm(d - (d @ nrm) * nrm) == pytest.approx(r0, abs=1e-9)
                # a helix rises uniformly with the angle, hence with the path length
                assert (p - start) @ nrm == pytest.approx(f * rise, abs=1e-9)
            assert np.linalg.norm(path.position(b) - np.array(m.to)) < 1e-3 * max(1.0, r0)
        assert arcs > 50, name


def test_splines_are_followed_exactly(test_data):
    """The G6.2 and G5.2 curves, in the path, against geomdl's evaluation of the same NURBS."""
    pr = demo_printer("cartesian")
    for rel in ("nurbs/Curva_Chitarra_G6.ngc", "nurbs/Curva_Scrool_M_G6.ngc", "gcode/Curva_Delfino_G5.ngc"):
        job = parse_job(_convert(test_data, rel).job)
        path = build_path(job, Pose(np.zeros(3)), pr.cartesian)
        curves = [(i, a, b) for i, a, b in path.move_bounds() if i >= 0 and job.moves[i].type == "nurbs"]
        assert curves, rel
        for i, a, b in curves:
            m = job.moves[i]
            crv = GeomdlNurbs.Curve()
            crv.degree = m.degree
            crv.ctrlptsw = [[x * w, y * w, z * w, w] for (x, y, z), w in zip(m.points, m.weights)]
            crv.knotvector = list(m.knots)
            lo, hi = crv.knotvector[m.degree], crv.knotvector[-m.degree - 1]  # geomdl normalizes them
            exact = np.array(crv.evaluate_list([lo + (hi - lo) * u for u in np.linspace(0, 1, 201)]))
            on_path = np.array([path.position(s) for s in np.linspace(a, b, 2001)])
            # every exact point has a path point within the path's own sampling distance
            gap = np.min(np.linalg.norm(exact[:, None, :] - on_path[None, :, :], axis=2), axis=1)
            assert gap.max() < 0.5 * (b - a) / 2000 + 1e-6, rel
            assert np.linalg.norm(path.position(a) - exact[0]) < 1e-6
            assert np.linalg.norm(path.position(b) - exact[-1]) < 1e-6


def test_a_stationary_point_is_a_stop_not_a_nan(test_data):
    """Curva_Delfino's G5.2 repeats its first point (LinuxCNC starts the curve there): the curve
    starts with C'(u) = 0. Its table has finite curvature caps and a full stop at the start;
    seeded random curves with a repeated inner control point get one there too."""
    job = parse_job(_convert(test_data, "gcode/Curva_Delfino_G5.ngc").job)
    m = next(m for m in job.moves if m.type == "nurbs")
    t = build_table(m.points, m.degree, m.weights, m.knots)
    assert np.all(np.isfinite(t.kappa_max))
    assert t.kinks[0] == (0.0, pytest.approx(math.pi))
    rng = np.random.default_rng(7)
    for _ in range(20):
        pts = rng.uniform(-50, 50, (8, 3))
        pts[4] = pts[3]  # a doubled inner point of a quadratic: C'(u) = 0 at the knot between them
        t = build_table(pts.tolist(), 2)
        assert np.all(np.isfinite(t.kappa_max)) and np.all(t.kappa_max >= 0)
        knot_s = [s for s, ang in t.kinks if ang == pytest.approx(math.pi)]
        assert len(knot_s) >= 1
        # the stop is where the curve passes the doubled point
        assert min(np.linalg.norm(t.position(s) - pts[3]) for s in knot_s) < 1e-6


def test_systems_ngc_read_as_inches(test_data):
    mm = _convert(test_data, "gcode/systems.ngc")
    inch = _convert(test_data, "gcode/systems.ngc", "inch")
    (lo_mm, hi_mm), (lo_in, hi_in) = mm.bounds(), inch.bounds()
    assert np.allclose(np.array(hi_in) - np.array(lo_in), 25.4 * (np.array(hi_mm) - np.array(lo_mm)))
    assert hi_in[0] == pytest.approx(67.72148)  # 2.6662 inch: the text's width
    assert inch.job["feed"] == pytest.approx(100 * 25.4 / 60)  # F100 inch/min
    assert any("read as inches" in d.message for d in inch.diagnostics)
    with pytest.raises(ValueError, match="units"):
        convert("G1 X1 F60", units="furlong")


def test_junction_of_two_tilting_lines_keeps_c_within_its_acceleration():
    """Two tangent-continuous lines of impeller-7bl-xyzac whose tool axes turn at different rates:
    dC/ds steps where they meet, so C's speed would step within one Ts (240 deg/s^2 against 100)
    unless the path is slow enough there."""
    pr = demo_printer("xyzac")
    q0 = make_driver(pr).inverse(
        Pose(np.array([-18.906, -26.555, 6.142]), axis=np.array([0.548967573995, -0.681973246859, 0.483267103443])),
        np.array([0, 0, 0, -61.0, -39.0]),
    )
    job = {
        "name": "kink",
        "feed": 3.513,
        "start": {"joints": q0.tolist()},
        "moves": [
            {
                "type": "line",
                "to": [-20.051, -26.885, 5.55],
                "axis": [0.5702474643521637, -0.6575460341381886, 0.49239317865814125],
            },
            {
                "type": "line",
                "to": [-21.192, -27.213, 4.96],
                "axis": [0.589879510291849, -0.6335430600698378, 0.5006649122668718],
            },
        ],
    }
    run = planned_run(pr, parse_job(job))
    while run.outcome.value == "running":
        run.step()
    rep = run.report()
    assert rep["completed"] is True and rep["violations"] == NO_VIOLATIONS
    c = next(j for j in rep["joints"] if j["name"] == "c")
    assert c["peak_acceleration"] <= c["acceleration"]


def test_leaving_the_pole_at_the_very_start_turns_c_first(test_data):
    """impeller-7bl-xyzac from home: its first move tilts the tool away from A = 0, where C must be
    at the departure azimuth (-35.93 deg) at once. The run rests at s = 0 and turns C there, the
    tool point still, before the path moves."""
    pr = demo_printer("xyzac")
    drv = make_driver(pr)
    job = _convert(test_data, "gcode/impeller-7bl-xyzac.ngc").job
    run = planned_run(pr, parse_job(dict(job, moves=job["moves"][:5])))
    home = drv.forward(run.start_joints).xyz
    c = []
    while run.outcome.value == "running" and run.step().s == 0.0:
        assert run.last.speed == 0.0 and np.linalg.norm(drv.forward(run.last.joints).xyz - home) < 1e-6
        c.append(run.last.joints[4])
    assert c[-1] == pytest.approx(-35.93, abs=1e-6) and all(b <= a for a, b in zip(c, c[1:]))
    assert run.last.s > 0.0 and run.report()["violations"] == NO_VIOLATIONS


def test_after_the_turn_at_the_pole_the_path_goes_on_at_the_joints_speed(test_data):
    """boat-xyzac from moves[300] (the machine at A = 0): C turns by 25.6 deg at rest (2.6 s at
    10 deg/s), then the tilting line and the rest take a few seconds: what the limiter saw of the
    joints before the turn is forgotten, so it does not creep away from the pole."""
    pr = demo_printer("xyzac")
    doc = _slice(_convert(test_data, "gcode/boat-xyzac.ngc").job, 300, 8, pr)
    run = planned_run(pr, parse_job(doc))
    while run.outcome.value == "running":
        run.step()
        assert run.t < 60.0
    rep = run.report()
    assert rep["completed"] is True and rep["violations"] == NO_VIOLATIONS
    assert 2.6 < rep["duration_s"] < 8.0
