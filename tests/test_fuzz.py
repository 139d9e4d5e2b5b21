"""Property-based: malformed CSVs, configs and flags never give a traceback or a half-written file.

Every command answers bad input with exit status 2 and one `error: ...` line (or argparse's own
usage message for an unknown flag), and leaves no output file behind.
"""

import contextlib
import io
import string
import tomllib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from envs.cases import ConfigError, load_case, load_case_file
from train import evaluate as truss_eval
from train import mcap_tool
from train import rollout as truss_rollout
from train import train as truss_train

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def run_cli(main, argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as stop:  # argparse's own usage errors
            code = stop.code
    return code, out.getvalue(), err.getvalue()


def assert_clean_refusal(code, err):
    assert "Traceback" not in err
    if code != 0:
        assert code == 2
        lines = [ln for ln in err.strip().splitlines() if ln.startswith("error:") or "error:" in ln]
        assert len(lines) == 1, err


cells = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers().map(str),
                  st.text(alphabet=string.printable, max_size=8))
rows = st.lists(st.lists(cells, min_size=0, max_size=4).map(",".join), max_size=6)


@FAST
@given(header=st.sampled_from(["t_s,torque_nm", "t_s,torque", "", "t_s;torque_nm", "torque_nm,t_s"]), body=rows)
def test_rollout_survives_any_torque_csv(tmp_path_factory, header, body):
    d = tmp_path_factory.mktemp("csv")
    inp = d / "in.csv"
    inp.write_text("\n".join([header, *body]) + "\n")
    out = d / "out.csv"
    code, _, err = run_cli(truss_rollout.main, ["--torque-csv", str(inp), "--out", str(out)])
    assert_clean_refusal(code, err)
    assert out.exists() == (code == 0)
    assert [p.name for p in d.iterdir() if p.name.startswith(".")] == [], "no temporary file left"


@FAST
@given(data=st.binary(max_size=64))
def test_rollout_survives_binary_input(tmp_path_factory, data):
    d = tmp_path_factory.mktemp("bin")
    (d / "in.csv").write_bytes(data)
    code, _, err = run_cli(truss_rollout.main, ["--torque-csv", str(d / "in.csv"), "--out", str(d / "o.csv")])
    assert_clean_refusal(code, err)


flag_values = st.one_of(st.integers(-5, 20).map(str), st.floats(allow_nan=True).map(repr),
                        st.sampled_from(["", "abc", "0", "-1", "nan", "3,4", "0.001,0.0005", "1e9"]))
train_flags = st.sampled_from(["--case", "--num-envs", "--iterations", "--seed", "--friction-curriculum",
                               "--friction-nms", "--control-weight", "--init-from", "--steps-per-env",
                               "--checkpoint-interval", "--set", "--device"])


@FAST
@given(pairs=st.lists(st.tuples(train_flags, flag_values), max_size=5))
def test_train_flags_are_validated_before_any_work(tmp_path_factory, monkeypatch, pairs):
    d = tmp_path_factory.mktemp("train")
    argv = [x for pair in pairs for x in pair] + ["--out", str(d / "run")]
    started = []
    # a valid combination would train: stop right where the work would begin
    monkeypatch.setattr(truss_train.Trainer, "__init__", lambda self, *a, **k: started.append(1) or
                        (_ for _ in ()).throw(KeyboardInterrupt()))
    code, _, err = run_cli(truss_train.main, argv)
    if started:
        assert code == 130
    else:
        assert_clean_refusal(code, err)
        assert not (d / "run").exists()


case_keys = st.sampled_from([("case", "cost"), ("case", "friction_nms"), ("reward", "q1"), ("reward", "scale"),
                             ("actor", "mean_output"), ("actor", "std_scale"), ("case", "number"),
                             ("reward", "constant"), ("observation", "actor_time"), ("reward", "nonsense")])
toml_values = st.sampled_from(["-1", "0", "nan", "inf", '"text"', "[1.0]", "[1.0, -2.0]", "true", "99", "1e-3"])


@FAST
@given(edits=st.lists(st.tuples(case_keys, toml_values), min_size=1, max_size=3))
def test_case_files_fail_only_with_config_errors(tmp_path_factory, edits):
    base = tomllib.loads(open(load_case(3).source).read())
    # rebuild case 3's file with the edited keys replacing the originals
    for (section, key), _ in edits:
        base.get(section, {}).pop(key, None)
    text = ""
    for section, table in base.items():
        if section == "variant":
            continue
        text += f"[{section}]\n" + "".join(f"{k} = {tomllib_dump(v)}\n" for k, v in table.items()
                                             if not any(e[0] == (section, k) for e in edits))
        text += "".join(f"{k} = {v}\n" for (s, k), v in edits if s == section)
    for (section, key), value in edits:
        if section not in base:
            text += f"[{section}]\n{key} = {value}\n"
    path = tmp_path_factory.mktemp("case") / "c.toml"
    path.write_text(text)
    try:
        load_case_file(path)
    except ConfigError as err:
        assert "\n" not in str(err) and str(path) in str(err)


def tomllib_dump(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    return repr(v)


@FAST
@given(pairs=st.lists(st.tuples(st.sampled_from(["--friction-nms", "--mcap-envs", "--structure", "--device"]),
                                flag_values), max_size=3))
def test_eval_flags_without_a_policy_file(tmp_path_factory, pairs):
    d = tmp_path_factory.mktemp("eval")
    argv = ["--policy", str(d / "missing.pt"), "--json", str(d / "e.json")] + [x for p in pairs for x in p]
    code, _, err = run_cli(truss_eval.main, argv)
    assert code != 0
    assert_clean_refusal(code, err)
    assert not (d / "e.json").exists()


@FAST
@given(data=st.binary(max_size=256))
def test_mcap_summary_survives_any_file(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("mcap") / "x.mcap"
    path.write_bytes(data)
    code, _, err = run_cli(mcap_tool.main, ["summary", str(path)])
    assert_clean_refusal(code, err)
    assert code == 2


def test_the_fuzzers_can_fail():
    """The property above is not vacuous: a refusal with two error lines would be caught."""
    with pytest.raises(AssertionError):
        assert_clean_refusal(2, "error: one\nerror: two\n")
    with pytest.raises(AssertionError):
        assert_clean_refusal(1, "Traceback (most recent call last):\n")


@FAST
@given(pairs=st.lists(st.tuples(st.sampled_from(["--sizes", "--steps", "--repeats", "--sections", "--structure",
                                                 "--device", "--iterations"]), flag_values), min_size=1, max_size=3))
def test_bench_flags_are_validated(monkeypatch, pairs):
    from train import bench

    ran = []
    monkeypatch.setattr(bench, "bench_warp_section", lambda *a, **k: ran.append(1) or (1.0, 0))
    monkeypatch.setattr(bench, "bench_torch_section", lambda *a, **k: (1.0, 0))
    monkeypatch.setattr(bench, "bench_training", lambda *a, **k: ran.append(1) or 1.0)
    import train.bench_ring

    monkeypatch.setattr(train.bench_ring, "bench_ring", lambda *a, **k: ran.append(1) or 1.0)
    code, _, err = run_cli(bench.main, [x for p in pairs for x in p])
    assert_clean_refusal(code, err)


@FAST
@given(body=rows, pairs=st.lists(st.tuples(st.sampled_from(["--sections", "--friction-nms", "--phi0-deg"]),
                                           flag_values), max_size=2))
def test_ring_rollout_survives_any_tension_csv_and_flags(tmp_path_factory, body, pairs):
    d = tmp_path_factory.mktemp("ring")
    (d / "in.csv").write_text("\n".join(["t_s,tension_n", *body]) + "\n")
    argv = ["--structure", "ring", "--tension-csv", str(d / "in.csv"), "--out", str(d / "o.csv"),
            *[x for p in pairs for x in p]]
    code, _, err = run_cli(truss_rollout.main, argv)
    assert_clean_refusal(code, err)
    assert (d / "o.csv").exists() == (code == 0)
