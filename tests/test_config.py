import pytest

from printserver.config import DEMO_PRINTERS, ConfigError, demo_printer, load_printer, parse_printer


def test_demo_printers_load():
    for name in DEMO_PRINTERS:
        cfg = demo_printer(name)
        assert cfg.name == name
        assert len(cfg.joints) == len(cfg.printer.home)


def test_xyzac_is_table_iii():
    cfg = demo_printer("xyzac")
    rows = [(j.name, j.lower, j.upper, j.velocity, j.acceleration) for j in cfg.joints]
    assert rows == [
        ("x", -150, 150, 300, 3000),
        ("y", -150, 150, 300, 3000),
        ("z", -100, 100, 300, 3000),
        ("a", -145, 145, 10, 100),
        ("c", None, None, 10, 100),
    ]
    assert cfg.cartesian.jerk == 30000


def test_unknown_key_is_named():
    text = demo_printer_text("two-link").replace("step = 0.001", "step = 0.001\nstpe = 2")
    with pytest.raises(ConfigError, match=r"printer\.stpe"):
        parse_printer(text)


def test_bad_values_are_named():
    text = demo_printer_text("two-link").replace("velocity = 229.18", "velocity = -1", 1)
    with pytest.raises(ConfigError, match=r"joints\.0\.velocity"):
        parse_printer(text)
    with pytest.raises(ConfigError, match="not valid TOML"):
        parse_printer("[printer\nname=")
    with pytest.raises(ConfigError, match="no demo printer"):
        load_printer("no-such-printer")


def test_home_outside_limits():
    text = demo_printer_text("two-link").replace("home = [0.0, 90.0]", "home = [100.0, 90.0]")
    with pytest.raises(ConfigError, match="home of joint j1"):
        parse_printer(text)


def demo_printer_text(name):
    from importlib import resources

    return resources.files("printserver").joinpath("demo_printers", f"{name}.toml").read_text()


def test_gcode_tolerance_is_read_and_checked():
    text = demo_printer_text("cartesian")
    assert parse_printer(text).gcode.tolerance == 0.0  # absent: programs that give none keep their path
    assert parse_printer(text + "\n[gcode]\ntolerance = 0.02\n").gcode.tolerance == 0.02
    with pytest.raises(ConfigError, match=r"gcode\.tolerance"):
        parse_printer(text + "\n[gcode]\ntolerance = -0.1\n")
    with pytest.raises(ConfigError, match=r"gcode\.tolernce"):
        parse_printer(text + "\n[gcode]\ntolernce = 0.1\n")
