"""Choosing a section run's best policy over seeded mismatch draws (a case's [selection] table).

Without the table the best policy is the one whose worst deployment at the evaluation's frictions
scores best. With it, the score is the share of the table's draws (an evaluation axis of
envs/mismatch.py, its own seed) on which the policy fails the criterion, equal counts ordered by
the mean draw score (never by more than one failure): the best policy is the one that fails the
fewest structures.
"""

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from envs import mismatch as mm
from envs.cases import ConfigError, load_case, load_case_file
from envs.controllers import section_baselines as baselines
from envs.evaluate import evaluate_draws
from kernels.geometry import load_section
from train.commands import truss_train
from train.robustness import draw_scores, selection_verdict

G = load_section()
RECIPE = "assets/curriculum/case3-tracking-mismatch.toml"


def write_case(tmp_path, table: str):
    text = Path("assets/cases/case3.toml").read_text() + "\n[selection]\n" + table + "\n"
    path = tmp_path / "case.toml"
    path.write_text(text)
    return path


def test_the_table_is_read_with_its_defaults(tmp_path):
    assert load_case(3).selection == mm.Selection() and not mm.Selection().enabled
    case = load_case_file(write_case(tmp_path, 'axis = "friction"'))
    assert case.selection == mm.Selection(axis="friction", draws=256, seed=1234) and case.selection.enabled
    assert load_case_file(RECIPE).selection == mm.Selection(axis="all", draws=256, seed=1234)


@pytest.mark.parametrize(
    "table, message",
    [
        ("draws = 64", "[selection] needs selection.axis"),
        ('axis = "gravity"', "selection.axis must be one of"),
        ('axis = "all"\ndraws = 0', "selection.draws must be >= 1"),
        ('axis = "all"\nsize = 3', "selection.size"),
    ],
)
def test_a_bad_table_is_one_clear_error(tmp_path, table, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_case_file(write_case(tmp_path, table))


def test_the_score_is_the_share_of_failing_draws():
    """An actor at a = 0.5 applies the tracking law: its verdict is the law's over the same draws."""
    recipe = load_case_file(RECIPE)
    weak = dataclasses.replace(recipe.tracking, omega_rad_s=6.0, zeta=1.0)  # a law that fails some draws
    case = dataclasses.replace(recipe, tracking=weak, selection=mm.Selection(axis="all", draws=48, seed=7))
    verdict = selection_verdict(lambda x: torch.full((x.shape[0], 1), 0.5), case, G)
    law = baselines.Tracking(G, friction=weak.friction_nms, omega_rad_s=6.0, zeta=1.0)
    draws = evaluate_draws(law, load_case(3), mm.axis("all"), draws=48, seed=7)
    share = draws.success().mean()
    assert 0.0 < share < 1.0
    assert verdict["selection"]["success_share"] == pytest.approx(share)
    mean = np.minimum(draw_scores(draws, G.deploy_time_s), 10.0).mean()
    assert verdict["selection"]["mean_draw_score"] == pytest.approx(mean, rel=1e-6)
    assert verdict["score"] == pytest.approx(1.0 - share + mean / 11.0 / 48, rel=1e-6)


def test_a_run_keeps_the_policy_that_fails_the_fewest_draws(tmp_path):
    text = Path(RECIPE).read_text().replace("draws = 256", "draws = 12")
    text = text.replace("eval_interval = 5", "eval_interval = 1")  # 12 draws after every iteration
    path = tmp_path / "case.toml"
    path.write_text(text)
    out = tmp_path / "run"
    argv = ["--case-file", str(path), "--num-envs", "16", "--iterations", "3", "--steps-per-env", "8"]
    assert truss_train.main([*argv, "--out", str(out), "--quiet"]) == 0
    with open(out / "history.csv") as f:
        scores = [float(row["eval_score"]) for row in csv.DictReader(f)]
    summary = json.loads((out / "summary.json").read_text())
    best = summary["best"]
    assert best["score"] == pytest.approx(min(scores), rel=1e-5)  # history.csv keeps 6 digits
    assert best["iteration"] == 1 + scores.index(min(scores))
    sel = best["selection"]
    assert (sel["axis"], sel["draws"], sel["seed"]) == ("all", 12, 1234)
    assert best["score"] == pytest.approx(1.0 - sel["success_share"] + sel["mean_draw_score"] / 11.0 / 12)
    assert json.loads((out / "exported" / "policy.json").read_text())["best_score"] == best["score"]


def test_a_ring_run_refuses_a_selection_table(tmp_path, capsys):
    path = write_case(tmp_path, 'axis = "all"')
    argv = ["--structure", "ring", "--sections", "6", "--case-file", str(path), "--num-envs", "2"]
    assert truss_train.main([*argv, "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "[selection]" in err and "\n" not in err
    assert not (tmp_path / "r").exists()
