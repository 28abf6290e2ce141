"""`machdr-sim` circle / spiral / harmonic: JSON shapes, gains files, one-line errors."""

from __future__ import annotations

import json

import pytest

from machdr.simulator.cli import main

FAST = ["--periods", "1"]


def run(capsys, *argv) -> tuple[int, str, str]:
    try:
        main(list(argv))
        rc = 0
    except SystemExit as exc:
        rc = exc.code
    out = capsys.readouterr()
    return rc, out.out, out.err


def doc(capsys, *argv) -> dict:
    rc, out, err = run(capsys, *argv, "--json")
    assert rc == 0, err
    return json.loads(out)


def test_circle_json(capsys):
    d = doc(capsys, "circle", "--plane", "XZ", "--radius-mm", "0.5", "--freq-hz", "4", *FAST)
    assert set(d["tracking_rmse_mm"]) == set(d["tracking_max_mm"]) == {"X", "Z"}
    for a in "XZ":
        assert 0 < d["tracking_rmse_mm"][a] < d["tracking_max_mm"][a] < 0.5 * 2
    assert 0 < d["contour_rmse_mm"] <= d["contour_max_mm"]


def test_circle_by_feed_json_has_units_in_every_key(capsys):
    d = doc(capsys, "circle", "--plane", "YZ", "--radius-mm", "10", "--feed-mm-min", "2000", *FAST)
    assert d["radius_mm"] == 10 and d["feed_mm_min"] == 2000 and d["plane"] == "YZ"
    assert d["freq_hz"] == pytest.approx(2000 / 60 / (2 * 3.141592653589793 * 10))
    assert d["min_radial_um"] < d["mean_radial_um"] < d["max_radial_um"]
    assert d["roundness_um"] == pytest.approx(d["max_radial_um"] - d["min_radial_um"])
    assert [(g["axis"], g["reversal_deg"]) for g in d["quadrant_glitches"]] == [
        ("Y", 0.0), ("Z", 90.0), ("Y", 180.0), ("Z", 270.0)]
    assert set(d["quadrant_glitches"][0]) == {"axis", "reversal_deg", "angle_deg", "height_um"}
    lm = d["linear_model"]
    assert set(lm["axes"]) == {"Y", "Z"}
    assert set(lm["axes"]["Y"]) == {"circle_radial_um", "following_um"}
    assert {"max_radial_um", "min_radial_um", "roundness_um", "mean_radial_um"} <= set(lm)


def test_circle_by_feed_human_output(capsys):
    rc, out, _ = run(capsys, "circle", "--radius-mm", "10", "--feed-mm-min", "1000", *FAST)
    assert rc == 0 and "1000 mm/min" in out and "roundness" in out and "quadrant glitches" in out
    assert "linear model" in out


def test_spiral_json(capsys):
    d = doc(capsys, "spiral", "--radius-mm", "1", "--freq-hz", "2", "--pitch-mm", "1", *FAST)
    assert set(d["tracking_rmse_mm"]) == {"X", "Y", "Z"}
    assert 0 < d["contour_rmse_mm"] <= d["contour_max_mm"]


def test_harmonic_json(capsys):
    d = doc(capsys, "harmonic", "--axis", "c", "--amplitude-deg", "2", "--freq-hz", "1", *FAST)
    assert d["axis"] == "C" and 0 < d["tracking_rmse_deg"] < d["tracking_max_deg"] < 2


def test_human_output(capsys):
    rc, out, _ = run(capsys, "circle", "--no-realism", *FAST)
    assert rc == 0 and "contour error RMSE" in out and out.count("\n") >= 4


@pytest.mark.parametrize("fmt", ["toml", "json", "tune"])
def test_gains_files_change_the_result(capsys, tmp_path, fmt):
    base = doc(capsys, "circle", "--no-realism", "--radius-mm", "0.2", "--freq-hz", "3", *FAST)
    g = {"kpp": 70.0, "kvp": 10.0, "kvi": 1000.0}
    path = tmp_path / ("gains.toml" if fmt == "toml" else "gains.json")
    if fmt == "toml":
        path.write_text("[X]\nkpp = 70.0\n\n[Y]\nkpp = 45.0\n")
    elif fmt == "json":
        path.write_text(json.dumps({"X": g, "Y": {**g, "kpp": 45.0}}))
    else:
        path.write_text(json.dumps({"axes": [{"axis": "X", "before": g, "after": g},
                                             {"axis": "Y", "after": {**g, "kpp": 45.0}}]}))
    tuned = doc(capsys, "circle", "--no-realism", "--radius-mm", "0.2", "--freq-hz", "3",
                "--gains", str(path), *FAST)
    for a in "XY":   # a higher Kpp tracks better
        assert tuned["tracking_rmse_mm"][a] < 0.9 * base["tracking_rmse_mm"][a]


@pytest.mark.parametrize("args, text", [
    (["circle", "--plane", "XA"], "rotary"),
    (["circle", "--plane", "YY"], "twice"),
    (["circle", "--plane", "XW"], "no axis"),
    (["harmonic", "--axis", "Y"], "linear"),
    (["circle", "--machine", "/nonexistent.toml"], "not found"),
    (["circle", "--freq-hz", "6000"], "at most 500 Hz"),          # above fs/20 of mcu5x
    (["circle", "--freq-hz", "0.001", "--periods", "1000"], "samples"),
    (["frf", "--fmin-hz", "100", "--fmax-hz", "10"], "must exceed"),
    (["circle", "--feed-mm-min", "6000", "--freq-hz", "2"], "both"),
    (["circle", "--radius-mm", "10", "--feed-mm-min", "2e6"], "at most 1.88496e+06 mm/min"),
    (["circle", "--plane", "XC", "--feed-mm-min", "1000"], "rotary"),
])
def test_bad_input_one_line_exit_1(capsys, args, text):
    rc, out, err = run(capsys, *args, "--json")
    assert rc == 1 and out == ""
    assert err.count("\n") == 1 and err.startswith("machdr-sim: error:") and text in err


@pytest.mark.parametrize("args", [
    ["circle", "--freq-hz", "inf"], ["circle", "--radius-mm", "inf"],
    ["spiral", "--pitch-mm", "nan"], ["harmonic", "--amplitude-deg", "inf"],
    ["frf", "--fmax-hz", "inf"], ["frf", "--fmax-hz", "nan"],
])
def test_non_finite_options_are_usage_errors(capsys, args):
    rc, out, err = run(capsys, *args, "--json")
    assert rc == 2 and out == "" and err.count("\n") == 1 and "Invalid value" in err, err
    word = "'nan' is not a number" if "nan" in args else "inf is not a finite number"
    assert word in err, err     # not "should be >= 1e-06": nan fails every range check


@pytest.mark.parametrize("args", [["circle", "--radius-mm", "0"], ["circle", "--radius-mm", "-5"],
                                  ["circle", "--feed-mm-min", "0"]])
def test_a_radius_or_feed_not_above_zero_is_one_line_with_a_hint(capsys, args):
    rc, out, err = run(capsys, *args, "--json")
    assert rc == 2 and out == "" and err.count("\n") == 1 and "below the minimum" in err, err
    assert "hint:" in err


@pytest.mark.parametrize("args", [["circle", "--radius-mm", "nan"], ["circle", "--freq-hz", "nan"],
                                  ["harmonic", "--freq-hz", "nan"]])
def test_nan_on_a_ranged_option_says_it_is_not_a_number(capsys, args):
    rc, out, err = run(capsys, *args, "--json")
    assert rc == 2 and out == "" and "'nan' is not a number" in err, err


def test_a_binary_machine_file_is_one_line(capsys, tmp_path):
    path = tmp_path / "m.toml"
    path.write_bytes(b"\xff\xfe\x00binary")
    rc, _, err = run(capsys, "margins", "--machine", str(path))
    assert rc == 1 and err.count("\n") == 1 and "not UTF-8" in err, err


@pytest.mark.parametrize("content, text", [
    ("{not json nor toml", "neither"),
    ('{"W": {"kpp": 1}}', "no axis"),
    ('{"X": {"kpp": 50, "kvpp": 3}}', "unknown entries"),
    ('{"X": {"kpp": -5}}', "axis X"),
    ('{"X": {"kpp": 100000}}', "outside"),                 # GainError from the driver
    ('{"axes": [{"axis": "X"}]}', "after"),
])
def test_bad_gains_file(capsys, tmp_path, content, text):
    path = tmp_path / "g.txt"
    path.write_text(content)
    rc, _, err = run(capsys, "circle", "--gains", str(path), *FAST)
    assert rc == 1 and err.count("\n") == 1 and text in err, err


def test_missing_gains_file(capsys, tmp_path):
    rc, _, err = run(capsys, "circle", "--gains", str(tmp_path / "none.toml"))
    assert rc == 1 and "cannot be read" in err


def test_existing_commands_still_work(capsys):
    d = doc(capsys, "margins", "--axis", "X")
    assert d[0]["axis"] == "X" and d[0]["stable"]
    d = doc(capsys, "frf", "--axis", "A", "--points", "5")
    assert len(d["mag"]) == 5
