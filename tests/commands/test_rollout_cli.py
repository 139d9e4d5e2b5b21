"""truss-rollout end to end: the CSV contract, the printed latch, and refusals of bad input."""

import math

import numpy as np
import pytest

from kernels.geometry import sample_per_step
from train.commands import truss_rollout as rollout
from train.schedule import read_schedule
from train.structures.section import rollout_section


def write(tmp_path, text, name="in.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_rollout_writes_one_row_per_control_step(tmp_path, capsys):
    inp = write(tmp_path, "t_s,torque_nm\n0,0.002\n1.0,0.0005\n5,0.0002\n12,0\n")
    out = tmp_path / "out.csv"
    assert rollout.main(["--torque-csv", str(inp), "--friction-nms", "0.001", "--out", str(out)]) == 0
    data = np.genfromtxt(out, delimiter=",", names=True)
    assert data.dtype.names == ("t_s", "phi_rad", "phidot_rad_s", "latched")
    np.testing.assert_allclose(data["t_s"], np.arange(241) * 0.05, atol=1e-9)
    assert data["phi_rad"][0] == pytest.approx(math.radians(10))
    first = int(np.argmax(data["latched"] > 0))
    assert data["latched"][-1] == 1 and np.all(data["phi_rad"][first:] == pytest.approx(math.pi))
    printed = capsys.readouterr().out
    result = rollout_section(sample_per_step(*read_schedule(inp, ("t_s", "torque_nm")), 0.05), 0.001)
    assert f"latch time {result['t_latch_s']:.4f} s" in printed
    assert (first - 1) * 0.05 < result["t_latch_s"] <= first * 0.05


def test_schedule_is_held_from_each_row_to_the_next():
    per_step = sample_per_step(np.array([0.0, 0.1, 0.22]), np.array([1.0, 2.0, 3.0]), 0.05)
    # steps start at 0, 0.05, 0.10, 0.15; the last one ends at 0.20, the last grid time before 0.22
    np.testing.assert_array_equal(per_step, [1.0, 1.0, 2.0, 2.0])


BAD = {
    "negative friction": ("t_s,torque_nm\n0,0.001\n1,0\n", ["--friction-nms", "-0.001"], "--friction-nms"),
    "nan friction": ("t_s,torque_nm\n0,0.001\n1,0\n", ["--friction-nms", "nan"], "--friction-nms"),
    "negative torque": ("t_s,torque_nm\n0,0.001\n1,-0.002\n", [], "line 3: torque_nm must be >= 0"),
    "nan torque": ("t_s,torque_nm\n0,nan\n1,0\n", [], "line 2: values must be finite"),
    "empty csv": ("", [], "empty CSV"),
    "header only": ("t_s,torque_nm\n", [], "no data rows"),
    "wrong header": ("time,torque\n0,1\n", [], "header must be t_s,torque_nm"),
    "malformed row": ("t_s,torque_nm\n0,0.001,7\n", [], "line 2: expected 2 values"),
    "not a number": ("t_s,torque_nm\n0,abc\n", [], "line 2: not a number"),
    "time not increasing": ("t_s,torque_nm\n0,0.001\n2,0\n1,0\n", [], "t_s must increase"),
    "an hour and more": ("t_s,torque_nm\n0,0.001\n4000,0\n", [], "must be at t_s <= 3600"),
    "first row not at zero": ("t_s,torque_nm\n0.5,0.001\n1,0\n", [], "first row must be at t_s = 0"),
    "phi0 zero": ("t_s,torque_nm\n0,0.001\n1,0\n", ["--phi0-deg", "0"], "--phi0-deg must lie in (0, 180)"),
    "phi0 180": ("t_s,torque_nm\n0,0.001\n1,0\n", ["--phi0-deg", "180"], "--phi0-deg must lie in (0, 180)"),
    "phi0 negative": ("t_s,torque_nm\n0,0.001\n1,0\n", ["--phi0-deg", "-3"], "--phi0-deg must lie in (0, 180)"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_line_error_and_no_output(tmp_path, capsys, case):
    text, extra, message = BAD[case]
    inp = write(tmp_path, text)
    out = tmp_path / "out.csv"
    assert rollout.main(["--torque-csv", str(inp), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert list(tmp_path.iterdir()) == [inp], "no output, not even a partial or temporary file"


def test_missing_input_and_unwritable_output(tmp_path, capsys):
    out = tmp_path / "out.csv"
    assert rollout.main(["--torque-csv", str(tmp_path / "nope.csv"), "--out", str(out)]) == 2
    assert "input CSV not found" in capsys.readouterr().err
    inp = write(tmp_path, "t_s,torque_nm\n0,0.001\n1,0\n")
    assert rollout.main(["--torque-csv", str(inp), "--out", str(tmp_path / "no_dir" / "o.csv")]) == 2
    assert "--out directory does not exist" in capsys.readouterr().err
