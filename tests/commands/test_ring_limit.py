"""truss-limit: the shortest gentle deployment of the ring per friction (train/commands/truss_limit.py)."""

import json

import pytest

from train.commands.truss_limit import main


def test_limit_per_friction_and_the_lowest_friction_on_time(tmp_path, capsys):
    out = tmp_path / "limit.json"
    assert main(["--friction-nms", "0.0005,0.001", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    fast = {r["friction_nms"]: r["time_s"] for r in doc["fastest"]}
    # less friction brakes the whip less: the gentle deployment must be slower
    assert fast[0.0005] > 10.5 > fast[0.001]
    assert 0.0005 < doc["lowest_friction_on_time_nms"] < 0.001
    assert doc["shortest_deploy_time_s"] == pytest.approx(fast[0.0005] - 0.5)
    assert "lowest friction that can latch by" in capsys.readouterr().out


def test_hinge_dampers_brake_beside_the_friction(tmp_path, capsys):
    # a design with a damper d at every hinge: the limit at friction c is the undamped one at c + d
    from kernels.ring import RING_FILE

    design = tmp_path / "damped.toml"
    design.write_text(RING_FILE.read_text().replace("damper_nms = 0.0 ", "damper_nms = 0.0003 "))
    plain, damped = tmp_path / "plain.json", tmp_path / "damped.json"
    assert main(["--friction-nms", "0.0005,0.0008", "--json", str(plain)]) == 0
    assert main(["--friction-nms", "0.0005", "--ring-file", str(design), "--json", str(damped)]) == 0
    plain, damped = json.loads(plain.read_text()), json.loads(damped.read_text())
    assert damped["hinge_damper_nms"] == 0.0003 and damped["fastest"][0]["friction_nms"] == 0.0005
    assert damped["fastest"][0]["time_s"] == pytest.approx(plain["fastest"][1]["time_s"], rel=1e-9)
    assert damped["fastest"][0]["time_s"] < 10.5 < plain["fastest"][0]["time_s"]
    assert damped["lowest_friction_on_time_nms"] == pytest.approx(plain["lowest_friction_on_time_nms"] - 0.0003)
    # dampers that brake enough alone: every friction keeps the deadline
    design.write_text(RING_FILE.read_text().replace("damper_nms = 0.0 ", "damper_nms = 0.001 "))
    capsys.readouterr()
    assert main(["--friction-nms", "0.0005", "--ring-file", str(design), "--json", str(tmp_path / "d.json")]) == 0
    assert "every friction can latch by" in capsys.readouterr().out
    assert json.loads((tmp_path / "d.json").read_text())["lowest_friction_on_time_nms"] == 0.0


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--friction-nms", "0,0.001"], "--friction-nms must lie in (0, 0.05]"),
        (["--v-end-rad-s", "-1"], "--v-end-rad-s must lie in (0, 10]"),
        (["--deploy-time-s", "nan"], "--deploy-time-s must lie in (0, 1000]"),
        (["--sections", "2"], "--sections must be a whole number in [3, 256]"),
        (["--ring-file", "missing.toml"], "--ring-file not found"),
    ],
)
def test_bad_input_is_one_line(argv, message, tmp_path, capsys):
    assert main(argv + ["--json", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1
    assert not (tmp_path / "x.json").exists()


def test_a_ring_file_whose_fold_stop_lies_above_phi0_is_named_before_any_output(tmp_path, capsys):
    """The ring starts folded at section.toml's phi0 (10 deg): a fold stop above it is a design
    error of the ring file, named with its key, before the table's first line."""
    from kernels.ring import RING_FILE

    design = tmp_path / "r.toml"
    design.write_text(RING_FILE.read_text().replace("phi_min_deg = 5.0", "phi_min_deg = 60.0"))
    assert main(["--ring-file", str(design), "--json", str(tmp_path / "x.json")]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1
    assert captured.err.startswith(f"error: {design}: hinges.phi_min_deg = 60 deg must be below the section's phi0")
    assert not (tmp_path / "x.json").exists()


def test_the_json_never_overwrites_the_ring_file_it_reads(tmp_path, capsys):
    from kernels.ring import RING_FILE

    design = tmp_path / "r.toml"
    design.write_text(RING_FILE.read_text())
    assert main(["--ring-file", str(design), "--json", str(design)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --json {design} is the input --ring-file") and err.count("\n") == 1
    assert design.read_text() == RING_FILE.read_text()
