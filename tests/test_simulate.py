"""`printserver simulate`: exit statuses, the report, the trace, the plot, the refusals."""

import csv
import json

import pytest

from printserver.cli import main
from printserver.config import demo_printer
from printserver.jobdoc import JobError, parse_job
from printserver.simulate import dry_run

SQUARE = {
    "name": "square",
    "printer": "cartesian",
    "feed": 150.0,
    "moves": [
        {"type": "line", "to": p} for p in ([40.0, 0.0, 0.0], [40.0, 40.0, 0.0], [0.0, 40.0, 0.0], [0.0, 0.0, 0.0])
    ],
}
PAST_90 = {
    "name": "past-90",
    "printer": "two-link",
    "feed": 800.0,
    "start": {"joints": [0.0, 90.0]},
    "moves": [{"type": "line", "to": [-400.0, 300.0, 0.0]}],
}


def write(tmp_path, doc, name="job.json"):
    p = tmp_path / name
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return str(p)


def simulate(capsys, *args):
    code = main(["simulate", *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_completed_job_exits_0_with_the_json_report_last(tmp_path, capsys):
    code, out, _ = simulate(capsys, write(tmp_path, SQUARE), "--json")
    assert code == 0
    rep = json.loads(out.strip().splitlines()[-1])
    assert rep["completed"] is True and rep["stop_reason"] is None
    assert rep["distance_mm"] == pytest.approx(160.0)
    assert rep["violations"] == {"position": 0, "velocity": 0, "acceleration": 0}
    assert [j["name"] for j in rep["joints"]] == ["x", "y", "z"]
    assert set(rep["joints"][0]) >= {
        "name",
        "min",
        "max",
        "peak_velocity",
        "peak_acceleration",
        "lower",
        "upper",
        "velocity",
        "acceleration",
    }
    assert "pulses" in rep["limiter"]


def test_position_stop_exits_3_and_names_the_joint(tmp_path, capsys):
    code, out, _ = simulate(capsys, write(tmp_path, PAST_90), "--json")
    rep = json.loads(out.strip().splitlines()[-1])
    assert code == 3 and rep["completed"] is False and rep["stop_reason"] == "position limit j1"
    code, out, _ = simulate(capsys, write(tmp_path, PAST_90), "--json", "--no-limiter")
    rep = json.loads(out.strip().splitlines()[-1])
    assert code == 0 and rep["violations"]["position"] > 0 and rep["limiter"]["enabled"] is False


def test_trace_has_one_row_per_step_and_the_contract_header(tmp_path, capsys):
    trace = tmp_path / "t.csv"
    code, out, _ = simulate(capsys, write(tmp_path, SQUARE), "--trace", str(trace), "--json")
    rep = json.loads(out.strip().splitlines()[-1])
    with trace.open() as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["t", "s", "speed", "override", "x", "y", "z", "x_actual", "y_actual", "z_actual"]
    assert len(rows) - 1 == rep["steps"] == round(rep["duration_s"] / 0.001)
    last = [float(x) for x in rows[-1]]
    assert last[0] == pytest.approx(rep["duration_s"]) and last[1] == pytest.approx(160.0)
    assert last[4:7] == pytest.approx([0.0, 0.0, 0.0], abs=1e-6)
    assert last[7:] == pytest.approx([j["actual"] for j in rep["joints"]], abs=1e-6)
    assert all(0.0 <= float(r[3]) <= 2.0 for r in rows[1:])


def test_plot_is_written(tmp_path, capsys):
    png = tmp_path / "p.png"
    code, _, _ = simulate(capsys, write(tmp_path, PAST_90), "--plot", str(png))
    assert code == 3
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


def test_printer_option_wins_over_the_job_field(tmp_path, capsys):
    doc = dict(SQUARE, printer="no-such-printer")
    code, out, _ = simulate(capsys, write(tmp_path, doc), "--printer", "cartesian", "--json")
    assert code == 0
    code, _, err = simulate(capsys, write(tmp_path, doc))
    assert code == 2 and "no-such-printer" in err
    toml = tmp_path / "mine.toml"
    toml.write_text("[printer]\nname = 'x'\n")
    code, _, err = simulate(capsys, write(tmp_path, SQUARE), "--printer", str(toml))
    assert code == 2 and "mine.toml" in err


@pytest.mark.parametrize(
    "doc, where",
    [
        ("{not json", "not valid JSON"),
        ({k: v for k, v in SQUARE.items() if k != "printer"}, "no printer"),
        (
            dict(SQUARE, moves=[{"type": "line", "to": [9.0, 0.0, 0.0]}, {"type": "line", "to": [9.0, 0.0, 0.0]}]),
            "moves[1]",
        ),
        (dict(SQUARE, moves=[{"type": "spiral"}]), "moves[0]"),
        (dict(PAST_90, moves=[{"type": "line", "to": [900.0, 0.0, 0.0]}]), "moves[0].to"),
    ],
)
def test_refusals_exit_2_with_a_clear_message(tmp_path, capsys, doc, where):
    code, out, err = simulate(capsys, write(tmp_path, doc), "--json")
    assert code == 2 and where in err and "refused" in err
    assert out == ""


def test_missing_file_is_refused(tmp_path, capsys):
    code, _, err = simulate(capsys, str(tmp_path / "nope.json"))
    assert code == 2 and "nope.json" in err


def test_dry_run_for_the_validate_route(tmp_path):
    job = parse_job(SQUARE)
    trace = tmp_path / "v.csv"
    rep = dry_run(demo_printer("cartesian"), job, trace_path=trace)
    assert rep["completed"] and trace.read_text().startswith("t,s,speed,override,x,y,z")
    with pytest.raises(JobError):
        dry_run(demo_printer("two-link"), parse_job(dict(PAST_90, moves=[{"type": "line", "to": [900.0, 0.0, 0.0]}])))
