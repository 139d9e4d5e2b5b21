"""truss-limit: the shortest gentle deployment of the ring per friction (train/ring_limit.py)."""

import json

import pytest

from train.ring_limit import main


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
