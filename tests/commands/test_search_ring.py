"""truss-search: the open-loop limit of a ring design. A small ring (6 sections), few generations.

What it must do: write a best profile that truss-rollout replays to the very latch figures its
summary reports, improve on its first guess, refuse bad input in one line before any work, and
keep the best profile so far when interrupted.
"""

import json
import os
import re
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from envs.controllers import ring_search
from train.commands import truss_rollout as rollout
from train.commands import truss_search as search_ring
from train.schedule import read_schedule, tension_headers

ROOT = Path(__file__).resolve().parents[2]
SMALL = ["--sections", "6", "--knots", "6", "--popsize", "6", "--ensemble", "2", "--print-every", "1"]


def run_search(tmp_path, *extra, name="best"):
    csv, js = tmp_path / f"{name}.csv", tmp_path / f"{name}.json"
    rc = search_ring.main(["--csv", str(csv), "--json", str(js), *SMALL, *extra])
    return rc, csv, js


@pytest.fixture(scope="module")
def searched(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("search")
    rc, csv, js = run_search(
        tmp, "--generations", "8", "--plots", str(tmp / "plots"), "--eval-rings", "3", "--hinge-scatter", "0.1"
    )
    assert rc == 0
    return tmp, csv, json.loads(js.read_text())


def test_best_profile_replays_through_truss_rollout_to_the_summary_latch(searched, capsys):
    tmp, csv, summary = searched
    assert csv.read_text().splitlines()[0] == "t_s,tension_n"
    assert summary["replay"].startswith("truss-rollout --structure ring --sections 6 --friction-nms 0.001 ")
    nominal = summary["nominal_float64"]
    assert nominal["sections_latched"] == 6
    capsys.readouterr()
    assert (
        rollout.main(
            [
                "--structure",
                "ring",
                "--sections",
                "6",
                "--friction-nms",
                "0.001",
                "--tension-csv",
                str(csv),
                "--out",
                str(tmp / "replay.csv"),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert (
        f"the last at t = {nominal['last_latch_s']:.4f} s "
        f"(fastest latch {nominal['worst_latch_velocity_rad_s']:.4f} rad/s)"
    ) in printed
    # per section, to rounding: the CSV holds the tension the search applied at every step
    import dataclasses

    from kernels.geometry import load_section
    from kernels.ring import load_ring, ring_rollout

    times, tension = read_schedule(csv, ("t_s", "tension_n"))
    out = ring_rollout(load_section(), dataclasses.replace(load_ring(), sections=6), times, tension, friction_nms=0.001)
    np.testing.assert_allclose(out["t_latch_s"], nominal["t_latch_s"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(out["phidot_latch_rad_s"], nominal["latch_velocity_rad_s"], rtol=0, atol=1e-9)
    assert times[-1] == pytest.approx(summary["episode_s"]) and summary["episode_s"] == 15.0
    assert max(tension) == pytest.approx(nominal["peak_tension_n"])


def test_search_improves_on_its_first_guess_and_reports_what_it_found(searched):
    _, _, summary = searched
    assert summary["best_objective"] < summary["initial_objective"]
    assert summary["generations"] == 8 and summary["stop"] == "generations"
    assert summary["evaluations"] == 6 * 9 and summary["ring_episodes"] == 2 * 6 * 9  # first guess + 8 gens
    history = np.asarray(summary["history"])
    assert np.all(np.diff(history[:, 1]) <= 0) and history[-1, 1] == summary["best_objective"]
    # the objective is the ensemble's worst ring, re-evaluated from the best profile
    rings = summary["ensemble"]["per_ring"]
    assert len(rings) == 2
    assert max(r["objective"] for r in rings) == pytest.approx(summary["best_objective"], rel=1e-9)
    # ring 0 is the nominal friction; float32 and float64 agree on a gentle latch to ~1e-4 s
    np.testing.assert_allclose(rings[0]["t_latch_s"], summary["nominal_float64"]["t_latch_s"], atol=2e-3)
    for key in (
        "last_latch_s",
        "latch_time_spread_s",
        "worst_latch_velocity_rad_s",
        "peak_tension_n",
        "motor_energy_j",
    ):
        assert np.isfinite(summary["nominal_float64"][key])


def test_best_profile_is_evaluated_on_fresh_random_rings(searched):
    _, _, summary = searched
    fresh, ens = summary["eval_rings"], summary["ensemble"]
    assert fresh["rings"] == 3 and len(fresh["per_ring"]) == 3
    assert fresh["rings_succeeding"] == sum(r["success"] for r in fresh["per_ring"])
    # fresh draws: friction per ring within +-5 % of the nominal, none equal to the search's rings
    c = np.array(fresh["friction_nms_mean_per_ring"])
    assert np.all(np.abs(c / 0.001 - 1) <= 0.05 + 0.1) and not set(c) & set(ens["friction_nms_mean_per_ring"])
    assert fresh["worst_latch_velocity_rad_s"] == max(r["worst_latch_velocity_rad_s"] for r in fresh["per_ring"])


def test_plots_are_written(searched):
    tmp, _, _ = searched
    names = sorted(p.name for p in (tmp / "plots").iterdir())
    assert names == [
        "ring_latch_per_section.png",
        "ring_phi_sections.png",
        "ring_search_history.png",
        "ring_search_tension.png",
    ]


def test_section_score_is_the_papers_criterion():
    t = np.array([[10.4, 9.6, 10.0, 10.0], [10.6, 10.0, 10.0, 10.0]])
    v = np.array([[0.1, 0.05, 0.0, 0.02], [0.05, 0.05, 0.05, 0.11]])
    latched = np.ones_like(t, dtype=bool)
    sc = ring_search.section_scores(latched, t, v, np.full_like(t, np.pi), np.pi, 10.0)
    assert np.all(sc[0] <= 1.0) and sc[0, 0] == pytest.approx(1.0)
    assert sc[1, 0] == pytest.approx(1.2) and sc[1, 3] == pytest.approx(1.1)
    # an unlatched section scores worse than any latched one, the more so the farther from straight
    latched[1, 1] = False
    sc = ring_search.section_scores(latched, t, v, np.array([[0, 0, 0, 0], [0, 3.0, 0, 0]]), np.pi, 10.0)
    assert sc[1, 1] > ring_search.UNLATCHED_SCORE
    assert sc[1, 1] > ring_search.section_scores(latched, t, v, np.full_like(t, 3.1), np.pi, 10.0)[1, 1]


def test_profile_is_piecewise_linear_through_its_knots():
    space = ring_search.ProfileSpace(
        knots=3, motors=2, shared=False, episode_s=2.0, control_dt_s=0.05, tension_max_n=5.0
    )
    x = np.array([0.0, 0.2, 0.1, 0.4, 0.4, 0.4])  # motor 0: 0 -> 1 N -> 0.5 N; motor 1: 2 N flat
    tension = space.tension_n(x)
    assert tension.shape == (40, 2)
    assert tension[0, 0] == 0.0 and tension[20, 0] == pytest.approx(1.0) and tension[10, 0] == pytest.approx(0.5)
    assert tension[30, 0] == pytest.approx(0.75)
    np.testing.assert_allclose(tension[:, 1], 2.0)
    shared = ring_search.ProfileSpace(3, 2, True, 2.0, 0.05, 5.0)
    assert shared.dim == 3 and np.array_equal(shared.tension_n(x[:3])[:, 0], shared.tension_n(x[:3])[:, 1])


def test_bisection_finds_the_shortest_deadline_that_succeeds():
    class R:
        best_x = None

    tried = []

    def attempt(td, warm):
        tried.append(td)
        return R(), td >= 13.3

    best, _ = ring_search.bisect_deadline(attempt, 10.0, 20.0, 0.5)
    assert 13.3 <= best <= 13.3 + 0.5 and tried[0] == 20.0
    tried.clear()
    assert ring_search.bisect_deadline(lambda td, w: (R(), False), 10.0, 20.0, 0.5)[0] is None


def two_motor_ring_file(tmp_path):
    text = (ROOT / "assets" / "ring.toml").read_text()
    path = tmp_path / "ring-two.toml"
    # the ring file names the motors by layout ("one" | "two") or, in the M-motor kernel, by count
    text = re.sub(
        r"^motors = 1\b", "motors = 2", re.sub(r'motor_layout = "one"', 'motor_layout = "two"', text), flags=re.M
    )
    path.write_text(text)
    return path


def replay(summary, out, capsys) -> str:
    """Run the summary's replay command (truss-rollout) with its ROLLOUT.csv at `out`; its output."""
    argv = shlex.split(summary["replay"])
    assert argv[:1] == ["truss-rollout"] and argv[-2:] == ["--out", "ROLLOUT.csv"]
    capsys.readouterr()
    assert rollout.main(argv[1:-1] + [str(out)]) == 0
    printed = capsys.readouterr().out
    nominal = summary["nominal_float64"]
    if nominal["sections_latched"] == nominal["sections"]:
        assert f"the last at t = {nominal['last_latch_s']:.4f} s" in printed
    else:
        assert f"{nominal['sections_latched']} of {nominal['sections']} sections latched" in printed
    return printed


def test_two_motors_one_column_per_profile_replayed_by_truss_rollout(tmp_path, capsys):
    """A design of its own (a ring file with two motors): one profile per motor, a column each,
    and the summary's replay command (truss-rollout --ring-file ...) reproduces its latches."""
    ring_file = two_motor_ring_file(tmp_path)
    rc, csv, js = run_search(tmp_path, "--ring-file", str(ring_file), "--generations", "2", "--ensemble", "1")
    assert rc == 0
    assert csv.read_text().splitlines()[0] == "t_s,tension_0_n,tension_1_n"
    summary = json.loads(js.read_text())
    assert summary["num_motors"] == 2 and summary["profiles"] == 2
    assert f"--ring-file {ring_file} --sections 6 " in summary["replay"]
    nominal = summary["nominal_float64"]
    replay(summary, tmp_path / "replay.csv", capsys)
    # per section, to rounding: the rollout CSV's tensions are the ones the search applied
    table = np.genfromtxt(tmp_path / "replay.csv", delimiter=",", names=True)
    times, tension = read_schedule(csv, tension_headers(2))
    assert tension.shape == (times.size, 2)
    import dataclasses

    from kernels.geometry import load_section
    from kernels.ring import load_ring, ring_rollout

    out = ring_rollout(
        load_section(), dataclasses.replace(load_ring(ring_file), sections=6), times, tension, friction_nms=0.001
    )
    np.testing.assert_allclose(out["t_latch_s"], np.array(nominal["t_latch_s"], dtype=float), atol=1e-9)
    np.testing.assert_allclose(table["phi_5_rad"], out["phi_rad"][:, 5], rtol=0, atol=1e-8)
    rc, csv, js = run_search(
        tmp_path,
        "--ring-file",
        str(ring_file),
        "--generations",
        "1",
        "--ensemble",
        "1",
        "--profiles",
        "shared",
        name="shared",
    )
    assert rc == 0 and csv.read_text().splitlines()[0] == "t_s,tension_n"
    replay(json.loads(js.read_text()), tmp_path / "replay-shared.csv", capsys)


BAD = {
    "one knot": (["--knots", "1"], "--knots"),
    "negative friction": (["--friction-nms", "-0.001"], "--friction-nms"),
    "nan friction": (["--friction-nms", "nan"], "--friction-nms"),
    "empty ensemble": (["--ensemble", "0"], "--ensemble"),
    "popsize one": (["--popsize", "1"], "--popsize"),
    "no generations": (["--generations", "0"], "--generations"),
    "deadline too short": (["--deadline-s", "0.2"], "t_d must be > 0.5"),
    "episode ends before the window": (["--episode-s", "10.2"], "--episode-s"),
    "scatter of 100 %": (["--hinge-scatter", "1.0"], "--hinge-scatter"),
    "friction past the integrator's bound": (["--friction-nms", "0.006"], "(1 + --hinge-scatter), plus"),
    "reversed deadline range": (["--shortest-deadline", "12,10"], "--shortest-deadline"),
    "deadline range of one": (["--shortest-deadline", "12"], "--shortest-deadline"),
    "two sections": (["--sections", "2"], "sections"),
    "missing ring file": (["--ring-file", "nope.toml"], "--ring-file not found"),
    "unknown device": (["--device", "tpu"], "--device"),
    "a deadline beside the bisection": (
        ["--shortest-deadline", "10,14", "--deadline-s", "12"],
        "--deadline-s is not read with --shortest-deadline",
    ),
    "a bisection tolerance without one": (["--deadline-tol-s", "0.2"], "--deadline-tol-s is not read"),
    "a negative seed": (["--seed", "-5"], "--seed must lie in [0,"),
    # the rings of one generation and CMA-ES's state are checked against the memory there is,
    # before numpy is asked for 77 GB of first guesses
    "a population that cannot fit": (["--popsize", "100000000"], "--popsize 100000000 x --ensemble 2 rings"),
    "the ring file's friction past the bound": (["--ring-file", "FRICTION"], "hinges.friction_nms times"),
    "the ring file's cable past the capstan bound": (["--ring-file", "MU", "--mu-spread", "0.5"], "--mu-spread"),
}
RING_EDITS = {
    # 0.0055 N m s is within the bound (0.0056), times the 5 % friction spread it is not
    "FRICTION": ("friction_nms = 0.001 ", "friction_nms = 0.0055 "),
    "MU": ("capstan_mu = 0.01", "capstan_mu = 0.9"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_line_error_and_no_output(tmp_path, capsys, case):
    extra, message = BAD[case]
    for i, a in enumerate(extra):
        if a in RING_EDITS:  # a ring file of its own, edited
            design = tmp_path / "ring.toml"
            design.write_text((ROOT / "assets" / "ring.toml").read_text().replace(*RING_EDITS[a]))
            extra = [*extra[:i], str(design), *extra[i + 1 :]]
    capsys.readouterr()
    rc, csv, js = run_search(tmp_path, *extra)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0]
    assert not csv.exists() and not js.exists()


def test_output_in_a_missing_directory_is_refused(tmp_path, capsys):
    rc = search_ring.main(["--csv", str(tmp_path / "no" / "best.csv"), "--json", str(tmp_path / "s.json"), *SMALL])
    assert rc == 2 and "--csv directory does not exist" in capsys.readouterr().err
    assert not (tmp_path / "s.json").exists()


def test_ctrl_c_writes_the_best_profile_so_far(tmp_path):
    csv, js = tmp_path / "best.csv", tmp_path / "best.json"
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "WARP_CACHE_PATH": os.environ.get("WARP_CACHE_PATH", str(ROOT / ".warp_cache")),
    }
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "train.commands.truss_search",
            "--csv",
            str(csv),
            "--json",
            str(js),
            *SMALL,
            "--generations",
            "100000",
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        for line in proc.stdout:
            if line.startswith("gen     2/"):
                break
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and "interrupted" in err
    summary = json.loads(js.read_text())
    assert summary["stop"] == "interrupted" and 2 <= summary["generations"] < 100000
    assert summary["best_objective"] == min(h[1] for h in summary["history"])
    assert csv.read_text().splitlines()[0] == "t_s,tension_n" and "wrote" in out


def test_shortest_deadline_mode_bisects_on_a_ring_that_can_succeed(tmp_path):
    # without capstan loss every section sees the motor's tension: a gentle, timely latch exists
    text = (ROOT / "assets" / "ring.toml").read_text()
    ring_file = tmp_path / "ring-mu0.toml"
    ring_file.write_text(re.sub(r"capstan_mu = [0-9.]+", "capstan_mu = 0.0", text))
    rc, csv, js = run_search(
        tmp_path,
        "--ring-file",
        str(ring_file),
        "--shortest-deadline",
        "10,20",
        "--deadline-tol-s",
        "3",
        "--generations",
        "60",
        "--ensemble",
        "1",
    )
    assert rc == 0
    summary = json.loads(js.read_text())
    assert summary["mode"] == "shortest-deadline" and summary["deadline_range_s"] == [10.0, 20.0]
    tried = summary["deadlines_tried"]
    assert [t["deadline_s"] for t in tried][:2] == [20.0, 15.0] and tried[0]["success"]
    for t in tried:
        assert t["success"] == (t["nominal_score"] <= 1.0 and t["ensemble_worst_score"] <= 1.0)
    shortest = min(t["deadline_s"] for t in tried if t["success"])
    assert summary["shortest_deadline_s"] == shortest and shortest <= 15.0
    # the outputs are the profile at the shortest deadline, and it meets the criterion there
    assert summary["deadline_s"] == shortest and summary["episode_s"] == shortest + 5.0
    assert summary["success"] and summary["nominal_float64"]["success"]
    nominal = summary["nominal_float64"]
    assert abs(nominal["last_latch_s"] - shortest) <= 0.5 and abs(nominal["first_latch_s"] - shortest) <= 0.5
    assert nominal["worst_latch_velocity_rad_s"] <= 0.1


def test_outputs_never_overwrite_the_ring_file_or_each_other(tmp_path, capsys):
    design = tmp_path / "ring.toml"
    design.write_text((ROOT / "assets" / "ring.toml").read_text())
    before = design.read_text()
    for argv, says in (
        (["--csv", str(design), "--json", str(tmp_path / "s.json"), "--ring-file", str(design)], "--csv"),
        (["--csv", str(tmp_path / "s.csv"), "--json", str(design), "--ring-file", str(design)], "--json"),
    ):
        assert search_ring.main([*argv, *SMALL]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"error: {says} {design} is the input --ring-file") and "\n" not in err
    same = tmp_path / "s.json"
    assert search_ring.main(["--csv", str(same), "--json", str(same), *SMALL]) == 2
    assert capsys.readouterr().err.strip() == f"error: --json {same} is the same file as --csv"
    assert design.read_text() == before and sorted(p.name for p in tmp_path.iterdir()) == ["ring.toml"]


def search_process(csv, js, *extra):
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "WARP_CACHE_PATH": os.environ.get("WARP_CACHE_PATH", str(ROOT / ".warp_cache")),
    }
    argv = ["--csv", str(csv), "--json", str(js), *SMALL, "--generations", "100000", *extra]
    return subprocess.Popen(
        [sys.executable, "-m", "train.commands.truss_search", *argv],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_for_generation(proc, n: int = 2) -> None:
    for line in proc.stdout:
        if line.startswith(f"gen {n:>5}/"):
            return
    pytest.fail(f"the search ended before generation {n}: {proc.stderr.read()[-2000:]}")


def test_a_second_search_writing_the_same_csv_refuses_while_the_first_runs(tmp_path, capsys):
    """Two searches with one --csv would leave one's table beside the other's JSON (its replay
    command replaying the wrong profile): the second refuses in one line, before any work."""
    csv = tmp_path / "best.csv"
    first = search_process(csv, tmp_path / "first.json")
    try:
        wait_for_generation(first)
        capsys.readouterr()
        assert search_ring.main(["--csv", str(csv), "--json", str(tmp_path / "second.json"), *SMALL]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"error: --csv {csv} is being written by another truss-search (process {first.pid})")
        assert "\n" not in err and not (tmp_path / "second.json").exists()
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=120)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 130
    summary = json.loads((tmp_path / "first.json").read_text())
    assert summary["replay"].endswith(f"--tension-csv {csv} --out ROLLOUT.csv")
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".lock")], "the claims are given back"
    # once the first is done the path is free again
    assert (
        search_ring.main(["--csv", str(csv), "--json", str(tmp_path / "second.json"), *SMALL, "--generations", "1"])
        == 0
    )


def test_sigterm_stops_the_search_as_ctrl_c_does_with_the_best_profile_so_far(tmp_path):
    """SIGTERM (a scheduler's stop, `kill`) is not a silent death with nothing written: the best
    profile so far is written as on Ctrl-C, and the exit status is 143."""
    csv, js = tmp_path / "best.csv", tmp_path / "best.json"
    proc = search_process(csv, js)
    try:
        wait_for_generation(proc)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143 and err.strip().splitlines()[-1] == "interrupted by SIGTERM"
    summary = json.loads(js.read_text())
    assert summary["stop"] == "interrupted" and 2 <= summary["generations"] < 100000
    assert csv.read_text().splitlines()[0] == "t_s,tension_n" and "wrote" in out
