"""truss-eval --structure ring --governor: the model-based ring controller on a design's rings."""

import json

import pytest

from train.commands.truss_eval import main

DESIGN = "assets/ring-control/m24-uniform.toml"


def test_governor_on_an_ensemble(tmp_path, capsys):
    out = tmp_path / "gov.json"
    argv = ["--structure", "ring", "--governor", "--ring-control", DESIGN, "--friction-nms", "0.001"]
    argv += ["--rings-per-friction", "2", "--hinge-scatter", "0.1", "--json", str(out)]
    assert main(argv) == 0
    doc = json.loads(out.read_text())
    assert doc["controller"] == "governor" and doc["ring_params"]["motors"] == 24
    row = doc["results"]["0.001"]
    assert row["rings"] == 2 and row["all_latched_share"] == 1.0
    assert "governor (estimating the friction), 24 motor(s)" in capsys.readouterr().out
    assert doc["deploy_time_s"] == 10.0


def test_a_ring_control_files_ring_is_judged_without_sections(tmp_path):
    """m48-damped.toml's 48 sections (set over its base, m24-damped.toml) are the ring judged when
    --sections is left out; a --sections given still wins."""
    out = tmp_path / "gov.json"
    argv = ["--structure", "ring", "--governor", "--ring-control", "assets/ring-control/m48-damped.toml"]
    argv += ["--friction-nms", "0.001", "--rings-per-friction", "1", "--json", str(out)]
    assert main(argv) == 0
    doc = json.loads(out.read_text())
    assert (doc["ring_params"]["sections"], doc["ring_params"]["motors"]) == (48, 48)
    assert doc["results"]["0.001"]["all_latched_share"] == 1.0
    assert main([*argv[:5], "--sections", "24", "--friction-nms", "0.001"]) == 2  # 48 motors on 24 sections


def test_governor_rollouts_are_logged_to_mcap(tmp_path):
    from mcap.reader import make_reader

    log = tmp_path / "gov.mcap"
    argv = ["--structure", "ring", "--governor", "--ring-control", DESIGN, "--friction-nms", "0.001"]
    assert main(argv + ["--mcap", str(log)]) == 0
    with open(log, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        topics = {channel.topic for _, channel, _ in reader.iter_messages()}
    assert DESIGN in meta["governor"]["ring_control"] and "false" in meta["governor"]["told_friction"].lower()
    assert topics  # the ring's state after every control step


def test_a_later_deadline_is_kept_and_judged(tmp_path):
    # 0.0007 N m s cannot deploy gently by 10.5 s (truss-limit: 9.5 s plus the margin); by 13 s it can
    out = tmp_path / "gov.json"
    argv = ["--structure", "ring", "--governor", "--ring-control", DESIGN, "--friction-nms", "0.0007"]
    argv += ["--rings-per-friction", "2", "--hinge-scatter", "0.1", "--deploy-time-s", "13", "--json", str(out)]
    assert main(argv) == 0
    doc = json.loads(out.read_text())
    row = doc["results"]["0.0007"]
    assert doc["deploy_time_s"] == 13.0 and row["success_share"] == 1.0
    assert 12.5 <= row["first_latch_s"] and row["last_latch_s"] <= 13.5


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--governor", "--ring-control", DESIGN], "--governor is not read with --structure section"),
        (["--structure", "ring", "--governor"], "--governor needs --ring-control"),
        (["--structure", "ring", "--governor", "--ring-control", DESIGN, "--policy", "p.pt"], "replaces --policy"),
        (["--structure", "ring", "--governor", "--ring-control", "nope.toml"], "--ring-control file not found"),
        (["--structure", "ring", "--policy", "p.pt", "--governor-told"], "go with --governor"),
        (["--structure", "ring", "--policy", "p.pt", "--deploy-time-s", "13"], "go with --governor"),
        (["--structure", "ring", "--governor", "--ring-control", DESIGN, "--deploy-time-s", "0.5"], "in [1, 60]"),
    ],
)
def test_bad_combinations_are_one_line(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1


def test_a_damper_that_the_integrator_cannot_hold_is_one_line(tmp_path, capsys):
    # the stiffest hinge is braked by its friction plus the damper: 0.005 + 0.001 N m s is past the
    # ring's one-substep bound (about 0.0056), though each alone is within it
    design = tmp_path / "damped.toml"
    design.write_text("[design]\nmotors = 24\nhinge_damper_nms = 0.001\n[rings]\nfriction_nms = [0.0005, 0.0015]\n")
    argv = ["--structure", "ring", "--governor", "--ring-control", str(design), "--friction-nms", "0.005"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "plus the design's hinge damper must be <=" in err and err.count("\n") == 1


def test_a_real_cable_past_the_capstan_bound_is_one_line(tmp_path, capsys):
    # every ring's mu_p is the design's times --capstan-mu-scale: 0.5 x 10 is past mu_p <= 1
    design = tmp_path / "rough.toml"
    design.write_text("[design]\nmotors = 24\ncapstan_mu = 0.5\n[rings]\nfriction_nms = [0.0005, 0.0015]\n")
    argv = ["--structure", "ring", "--governor", "--ring-control", str(design), "--capstan-mu-scale", "1,10"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "--capstan-mu-scale's HIGH" in err and err.count("\n") == 1


def test_the_json_never_overwrites_the_ring_control_file(tmp_path, capsys):
    design = tmp_path / "design.toml"
    design.write_text(open(DESIGN).read())
    before = design.read_text()
    argv = ["--structure", "ring", "--governor", "--ring-control", str(design), "--json", str(design)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --json {design} is the input --ring-control") and err.count("\n") == 1
    assert design.read_text() == before
