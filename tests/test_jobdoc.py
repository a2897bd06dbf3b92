"""The job document of contract section 2: accepted forms, refused forms and their messages."""

import json
import math
import random

import pytest

from printserver.jobdoc import JobDoc, JobError, parse_job

CONTRACT_EXAMPLE = """{
  "name": "bracket",
  "printer": "two-link",
  "feed": 800.0,
  "start": {"joints": [0.0, 90.0]},
  "moves": [
    {"type": "line",  "to": [450.0, 100.0, 0.0]},
    {"type": "arc",   "to": [450.0, 100.0, 0.0], "center": [300.0, 100.0, 0.0], "normal": [0, 0, 1], "turns": 1},
    {"type": "nurbs", "degree": 3, "points": [[450,100,0],[460,105,0],[470,95,0],[480,100,0]],
                      "weights": [1, 1, 1, 1], "knots": [0,0,0,0,1,1,1,1]},
    {"type": "dwell", "seconds": 0.5}
  ]
}"""


def doc(*moves, **top):
    d = {"name": "t", "feed": 100.0, "moves": list(moves)}
    d.update(top)
    return d


def refused(raw, **kw) -> JobError:
    with pytest.raises(JobError) as ei:
        parse_job(raw, **kw)
    err = ei.value
    assert str(err) == f"{err.where}: {err.reason}"
    assert (err.where, err.reason) == err.errors[0]
    return err


LINE = {"type": "line", "to": [1.0, 2.0, 0.0]}


def test_contract_example_parses_with_defaults():
    job = parse_job(CONTRACT_EXAMPLE)
    assert isinstance(job, JobDoc)
    assert job.name == "bracket" and job.printer == "two-link" and job.feed == 800.0
    assert job.start.joints == [0.0, 90.0]
    assert [m.type for m in job.moves] == ["line", "arc", "nurbs", "dwell"]
    assert job.moves[1].turns == 1 and job.moves[1].normal == (0.0, 0.0, 1.0)
    assert job.moves[3].seconds == 0.5
    assert job.priority == 50 and job.hold is False
    arc = parse_job(doc({"type": "arc", "to": [1, 0, 0], "center": [0, 0, 0]})).moves[0]
    assert arc.normal == (0.0, 0.0, 1.0) and arc.turns == 0


def test_bytes_str_and_dict_give_the_same_job():
    a = parse_job(CONTRACT_EXAMPLE)
    assert parse_job(CONTRACT_EXAMPLE.encode()) == a
    assert parse_job(json.loads(CONTRACT_EXAMPLE)) == a


def test_model_dump_round_trips_unchanged():
    job = parse_job(
        doc(
            {"type": "line", "to": [1, 2, 3], "feed": 20.0, "axis": [0, 0, 2]},
            {"type": "nurbs", "degree": 2, "points": [[1, 2, 3], [2, 2, 3], [3, 4, 3]]},
            {"type": "dwell", "seconds": 1.5},
            printer="cartesian",
            start={"joints": [1, 2, 3]},
            priority=7,
            hold=True,
        )
    )
    dumped = job.model_dump()
    again = parse_job(dumped)
    assert again == job and again.model_dump() == dumped
    assert parse_job(job.model_dump_json()) == job


def test_axis_and_orientation_are_normalised():
    job = parse_job(
        doc({"type": "line", "to": [1, 0, 0], "axis": [0, 3, 4]}, {"type": "line", "to": [2, 0, 0], "axis": [0, 0, 1]})
    )
    assert job.moves[0].axis == pytest.approx((0.0, 0.6, 0.8))
    q = parse_job(doc({"type": "line", "to": [1, 0, 0], "orientation": [0.7071, 0.7071, 0, 0]})).moves[0].orientation
    assert math.isclose(sum(x * x for x in q), 1.0, rel_tol=1e-12)


@pytest.mark.parametrize(
    "move,where,words",
    [
        ({"type": "line", "to": [1, 2]}, "moves[0].to", "too few"),
        ({"type": "line", "to": [1, 2, 3, 4]}, "moves[0].to", "at most 3"),
        ({"type": "line", "to": [1, "2", 3]}, "moves[0].to[1]", "number"),
        ({"type": "line"}, "moves[0].to", "missing"),
        ({"type": "line", "to": [1, 2, 3], "speed": 3}, "moves[0].speed", "unknown field"),
        ({"type": "spline", "to": [1, 2, 3]}, "moves[0].type", "unknown move type 'spline'"),
        ({"to": [1, 2, 3]}, "moves[0].type", "needs a 'type'"),
        ({"type": "arc", "to": [1, 0, 0], "center": [0, 0]}, "moves[0].center", "too few"),
        (
            {"type": "arc", "to": [1, 0, 0], "center": [0, 0, 0], "turns": -1},
            "moves[0].turns",
            "greater than or equal to 0",
        ),
        ({"type": "arc", "to": [1, 0, 0], "center": [0, 0, 0], "turns": 1.5}, "moves[0].turns", "integer"),
        ({"type": "dwell", "seconds": 0}, "moves[0].seconds", "greater than 0"),
        ({"type": "dwell"}, "moves[0].seconds", "missing"),
        ({"type": "line", "to": [1, 2, 3], "feed": -5}, "moves[0].feed", "greater than or equal to 0.001"),
        ({"type": "line", "to": [1, 2, 3], "axis": [0, 0, 0]}, "moves[0].axis", "zero vector"),
        ({"type": "line", "to": [1, 2, 3], "orientation": [1, 1, 0, 0]}, "moves[0].orientation", "unit quaternion"),
        ({"type": "line", "to": [1, 2, 3], "orientation": [1, 0, 0]}, "moves[0].orientation", "too few"),
        (
            {"type": "line", "to": [1, 2, 3], "axis": [0, 0, 1], "orientation": [1, 0, 0, 0]},
            "moves[0].orientation",
            "not both",
        ),
        ({"type": "dwell", "seconds": 1, "axis": [0, 0, 1]}, "moves[0].axis", "dwell"),
        (
            {"type": "nurbs", "degree": 0, "points": [[0, 0, 0], [1, 0, 0]]},
            "moves[0].degree",
            "greater than or equal to 1",
        ),
        (
            {"type": "nurbs", "degree": 3, "points": [[0, 0, 0], [1, 0, 0], [2, 0, 0]]},
            "moves[0].points",
            "at least 4 points",
        ),
        (
            {"type": "nurbs", "degree": 1, "points": [[0, 0, 0], [1, 0, 0]], "weights": [1, 0]},
            "moves[0].weights[1]",
            "positive",
        ),
        (
            {"type": "nurbs", "degree": 1, "points": [[0, 0, 0], [1, 0, 0]], "weights": [1]},
            "moves[0].weights",
            "one weight per point",
        ),
        (
            {"type": "nurbs", "degree": 1, "points": [[0, 0, 0], [1, 0, 0]], "knots": [0, 0, 1]},
            "moves[0].knots",
            "4 knots",
        ),
        (
            {"type": "nurbs", "degree": 1, "points": [[0, 0, 0], [1, 0, 0], [2, 0, 0]], "knots": [0, 0, 2, 1, 3]},
            "moves[0].knots[3]",
            "must not decrease",
        ),
        (
            {"type": "nurbs", "degree": 1, "points": [[0, 0, 0], [1, 0, 0]], "knots": [0, 1, 1, 1]},
            "moves[0].knots",
            "parameter range is empty",
        ),
    ],
)
def test_bad_move_names_the_move_and_field(move, where, words):
    err = refused(doc(LINE, move))
    assert err.where == where.replace("moves[0]", "moves[1]")
    assert words in err.reason


@pytest.mark.parametrize(
    "top,where,words",
    [
        ({"feed": 0}, "feed", "greater than or equal to 0.001"),
        ({"feed": "fast"}, "feed", "number"),
        ({"moves": []}, "moves", "at least 1"),
        ({"colour": "red"}, "colour", "unknown field"),
        ({"priority": 101}, "priority", "less than or equal to 100"),
        ({"hold": "yes"}, "hold", "boolean"),
        ({"start": {"joints": []}}, "start.joints", "at least 1"),
        ({"start": {"pose": [1, 2, 3]}}, "start.pose", "unknown field"),
    ],
)
def test_bad_top_level_field(top, where, words):
    err = refused(doc(LINE, **top))
    assert any(w == where and words in r for w, r in err.errors)


def test_name_is_required():
    d = doc(LINE)
    del d["name"]
    assert refused(d).where == "name"


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity"])
def test_nan_and_infinity_tokens_are_refused(token):
    raw = '{"name": "t", "feed": 100, "moves": [{"type": "line", "to": [1, ' + token + ", 0]}]}"
    err = refused(raw)
    assert err.where == "moves[0].to[1]" and "finite" in err.reason
    err = refused(raw.replace('"feed": 100', f'"feed": {token}'))
    assert any(w == "feed" for w, _ in err.errors)


def test_malformed_json_gives_line_and_column():
    raw = '{"name": "t",\n "feed": 100,\n "moves": [{"type": "line" "to": [1, 2, 0]}]}'
    err = refused(raw)
    assert err.where == "(document)"
    assert "line 3 column" in err.reason
    assert refused(b"\xff\xfe{").where == "(document)"
    assert "JSON object" in refused("[1, 2]").reason


def test_every_problem_is_listed_at_once():
    err = refused(
        doc(
            {"type": "line", "to": [1, 2]},
            LINE,
            {"type": "dwell", "seconds": -1},
            {"type": "nurbs", "degree": 2, "points": [[0, 0, 0]], "weights": [0]},
            feed=-1,
        )
    )
    wheres = {w for w, _ in err.errors}
    assert {"moves[0].to", "moves[2].seconds", "feed"} <= wheres
    # the NURBS structure is checked once the fields are well formed; here they are, so rerun without the rest
    err = refused(doc({"type": "nurbs", "degree": 2, "points": [[0, 0, 0]], "weights": [0]}))
    assert {w for w, _ in err.errors} == {"moves[0].points", "moves[0].weights[0]"}


def test_mixing_tool_axes_and_quaternions_is_refused():
    err = refused(
        doc(
            {"type": "line", "to": [1, 0, 0], "axis": [0, 0, 1]},
            {"type": "line", "to": [2, 0, 0], "orientation": [1, 0, 0, 0]},
        )
    )
    assert err.where == "moves[1].orientation"


def test_max_moves():
    d = doc(*([LINE] * 11))
    err = refused(d, max_moves=10)
    assert err.where == "moves" and "11" in err.reason and "10" in err.reason
    assert len(parse_job(d, max_moves=11).moves) == 11
    assert refused(json.dumps(d), max_moves=3).where == "moves"
    # Moves of no kind at all (empty objects, numbers) are refused by their count too, not
    # listed one error each: the door's flood test sends 16 MB of them.
    for junk in ({}, 0):
        assert refused(json.dumps({"name": "e", "moves": [junk] * 4}), max_moves=3).where == "moves"


def test_ten_thousand_random_moves_parse_and_a_bad_one_is_found():
    rng = random.Random(7)
    moves = []
    for i in range(10_000):
        p = [rng.uniform(-500, 500) for _ in range(3)]
        kind = i % 4
        if kind == 0:
            moves.append({"type": "line", "to": p, "feed": rng.uniform(1, 900)})
        elif kind == 1:
            moves.append({"type": "arc", "to": p, "center": [0, 0, 0], "turns": rng.randrange(3)})
        elif kind == 2:
            moves.append({"type": "nurbs", "degree": 2, "points": [p, p, p, p], "weights": [1, 2, 2, 1]})
        else:
            moves.append({"type": "dwell", "seconds": rng.uniform(0.01, 2)})
    raw = json.dumps(doc(*moves))
    job = parse_job(raw)
    assert len(job.moves) == 10_000
    bad = rng.randrange(10_000)
    moves[bad] = dict(moves[bad], feed=float("nan"))
    err = refused(json.dumps(doc(*moves)))
    assert err.where == f"moves[{bad}].feed"
