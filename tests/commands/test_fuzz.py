"""Property-based: malformed CSVs, configs and flags never give a traceback or a half-written file.

Every command answers bad input with exit status 2 and one `error: ...` line (or argparse's own
usage message for an unknown flag), and leaves no output file behind. The classes covered: malformed
input files, absurd-but-finite numbers (a finite result or a refusal, never NaN or a silently
rounded value), damaged files (policy.json, policy files, MCAP logs: named in the one line), and
output paths (any mix of unwritable, clashing and input paths: refused before work, nothing left).
"""

import contextlib
import io
import string
import tomllib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from envs.cases import ConfigError, load_case, load_case_file
from train.commands import truss_eval, truss_rollout, truss_train
from train.commands import truss_mcap as mcap_tool
from train.ppo.trainer import Trainer
from train.structures import ring as ring_mod
from train.structures import section as section_mod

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


cells = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers().map(str),
    st.text(alphabet=string.printable, max_size=8),
)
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


flag_values = st.one_of(
    st.integers(-5, 20).map(str),
    st.floats(allow_nan=True).map(repr),
    st.sampled_from(["", "abc", "0", "-1", "nan", "3,4", "0.001,0.0005", "1e9"]),
)
train_flags = st.sampled_from(
    [
        "--case",
        "--num-envs",
        "--iterations",
        "--seed",
        "--friction-curriculum",
        "--friction-nms",
        "--control-weight",
        "--init-from",
        "--steps-per-env",
        "--checkpoint-interval",
        "--set",
        "--device",
    ]
)


@FAST
@given(pairs=st.lists(st.tuples(train_flags, flag_values), max_size=5))
def test_train_flags_are_validated_before_any_work(tmp_path_factory, monkeypatch, pairs):
    d = tmp_path_factory.mktemp("train")
    argv = [x for pair in pairs for x in pair] + ["--out", str(d / "run")]
    started = []
    # a valid combination would train: stop right where the work would begin
    monkeypatch.setattr(
        Trainer,
        "__init__",
        lambda self, *a, **k: started.append(1) or (_ for _ in ()).throw(KeyboardInterrupt()),
    )
    code, _, err = run_cli(truss_train.main, argv)
    if started:
        assert code == 130
    else:
        assert_clean_refusal(code, err)
        assert not (d / "run").exists()


case_keys = st.sampled_from(
    [
        ("case", "cost"),
        ("case", "friction_nms"),
        ("reward", "q1"),
        ("reward", "scale"),
        ("actor", "mean_output"),
        ("actor", "std_scale"),
        ("case", "number"),
        ("reward", "constant"),
        ("observation", "actor_time"),
        ("reward", "nonsense"),
    ]
)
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
        text += f"[{section}]\n" + "".join(
            f"{k} = {tomllib_dump(v)}\n" for k, v in table.items() if not any(e[0] == (section, k) for e in edits)
        )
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
@given(
    pairs=st.lists(
        st.tuples(st.sampled_from(["--friction-nms", "--mcap-envs", "--structure", "--device"]), flag_values),
        max_size=3,
    )
)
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
@given(
    pairs=st.lists(
        st.tuples(
            st.sampled_from(
                ["--sizes", "--steps", "--repeats", "--sections", "--structure", "--device", "--iterations"]
            ),
            flag_values,
        ),
        min_size=1,
        max_size=3,
    )
)
def test_bench_flags_are_validated(monkeypatch, pairs):
    from train.commands import truss_bench as bench

    ran = []
    monkeypatch.setattr(section_mod, "bench_warp_section", lambda *a, **k: ran.append(1) or (1.0, 0))
    monkeypatch.setattr(section_mod, "bench_torch_section", lambda *a, **k: (1.0, 0))
    monkeypatch.setattr(bench, "bench_training", lambda *a, **k: ran.append(1) or (1.0, 1.0))
    monkeypatch.setattr(ring_mod, "bench_ring", lambda *a, **k: ran.append(1) or 1.0)
    code, _, err = run_cli(bench.main, [x for p in pairs for x in p])
    assert_clean_refusal(code, err)


@FAST
@given(
    body=rows,
    pairs=st.lists(st.tuples(st.sampled_from(["--sections", "--friction-nms", "--phi0-deg"]), flag_values), max_size=2),
)
def test_ring_rollout_survives_any_tension_csv_and_flags(tmp_path_factory, body, pairs):
    d = tmp_path_factory.mktemp("ring")
    (d / "in.csv").write_text("\n".join(["t_s,tension_n", *body]) + "\n")
    argv = [
        "--structure",
        "ring",
        "--tension-csv",
        str(d / "in.csv"),
        "--out",
        str(d / "o.csv"),
        *[x for p in pairs for x in p],
    ]
    code, _, err = run_cli(truss_rollout.main, argv)
    assert_clean_refusal(code, err)
    assert (d / "o.csv").exists() == (code == 0)


# --- absurd-but-finite numbers: run with finite results, or refuse in one line -------------------
finite = st.floats(min_value=0.0, max_value=1e308, allow_nan=False, allow_infinity=False)
absurd = st.one_of(finite, st.sampled_from([1e-300, 5e-324, 1e30, 1e308, 0.2, 0.2000001, 0.0056, 0.0057]))


def finite_table(path):
    import numpy as np

    data = np.genfromtxt(path, delimiter=",", skip_header=1)
    return bool(np.all(np.isfinite(data)))


@FAST
@given(
    torques=st.lists(absurd, min_size=1, max_size=3),
    friction=absurd,
    phi0=st.one_of(st.none(), st.floats(min_value=1e-300, max_value=179.999999)),
)
def test_rollout_absurd_numbers_give_finite_tables_or_a_refusal(tmp_path_factory, torques, friction, phi0):
    d = tmp_path_factory.mktemp("absurd")
    rows = [f"{0.3 * k!r},{u!r}" for k, u in enumerate(torques)] + [f"{0.3 * len(torques) + 0.3!r},0"]
    (d / "in.csv").write_text("t_s,torque_nm\n" + "\n".join(rows) + "\n")
    argv = ["--torque-csv", str(d / "in.csv"), "--out", str(d / "o.csv"), "--friction-nms", repr(friction)]
    argv += [] if phi0 is None else ["--phi0-deg", repr(phi0)]
    code, out, err = run_cli(truss_rollout.main, argv)
    assert_clean_refusal(code, err)
    if code == 0:
        assert finite_table(d / "o.csv") and "nan" not in out and "inf" not in out, out
    else:
        assert not (d / "o.csv").exists()


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(tension=absurd, friction=absurd)
def test_ring_rollout_absurd_numbers_give_finite_tables_or_a_refusal(tmp_path_factory, tension, friction):
    d = tmp_path_factory.mktemp("absurd_ring")
    (d / "in.csv").write_text(f"t_s,tension_n\n0,{tension!r}\n0.5,0\n")
    argv = [
        "--structure",
        "ring",
        "--sections",
        "4",
        "--tension-csv",
        str(d / "in.csv"),
        "--out",
        str(d / "o.csv"),
        "--friction-nms",
        repr(friction),
    ]
    code, out, err = run_cli(truss_rollout.main, argv)
    assert_clean_refusal(code, err)
    if code == 0:
        assert finite_table(d / "o.csv") and "nan" not in out, out
    else:
        assert not (d / "o.csv").exists()


big_flags = st.sampled_from(["1e308", "-1e308", "1.5", "1_0", "99999999999999999999", "0", "-1", "2", "0x10"])


@FAST
@given(
    pairs=st.lists(
        st.tuples(st.sampled_from(["--sizes", "--steps", "--repeats", "--sections", "--iterations"]), big_flags),
        min_size=1,
        max_size=3,
    ),
    structure=st.sampled_from(["section", "ring", "training"]),
)
def test_bench_absurd_numbers_are_refused_or_used_as_given(monkeypatch, pairs, structure):
    from train.commands import truss_bench as bench

    seen = []
    monkeypatch.setattr(
        section_mod,
        "bench_warp_section",
        lambda n, d, steps, repeats, g: seen.append((n, steps, repeats)) or (1.0, 0),
    )
    monkeypatch.setattr(section_mod, "bench_torch_section", lambda *a, **k: (1.0, 0))
    monkeypatch.setattr(bench, "bench_training", lambda *a, **k: (1.0, 1.0))
    monkeypatch.setattr(
        ring_mod, "bench_ring", lambda n, s, d, steps, repeats, **k: seen.append((n, steps, repeats)) or 1.0
    )
    code, out, err = run_cli(bench.main, ["--structure", structure, *[x for p in pairs for x in p]])
    assert_clean_refusal(code, err)
    given_ = dict(pairs)  # argparse keeps a repeated flag's last value, as dict() does
    for n, steps, repeats in seen:  # what ran is what was asked, never a rounded or defaulted value
        assert n >= 1 and steps >= 1 and repeats >= 1
        if "--steps" in given_:
            assert str(steps) == given_["--steps"]


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frictions=st.lists(absurd, min_size=1, max_size=2))
def test_eval_absurd_frictions_are_refused_or_evaluated(tmp_path_factory, frictions):
    d = tmp_path_factory.mktemp("eval_absurd")
    policy = constant_policy_file(d)
    argv = ["--policy", str(policy), "--friction-nms", ",".join(map(repr, frictions)), "--json", str(d / "e.json")]
    code, _, err = run_cli(truss_eval.main, argv)
    assert_clean_refusal(code, err)
    assert (d / "e.json").exists() == (code == 0)


# --- damaged files: named in one line ------------------------------------------------------------
def constant_policy_file(folder, inputs=("phi_rad", "phidot_rad_s")):
    """A TorchScript policy commanding 0.12 everywhere, and its policy.json."""
    import json
    import warnings

    import torch

    class Constant(torch.nn.Module):
        def forward(self, obs):
            return torch.full((obs.shape[0], 1), 0.12) + 0.0 * obs[:, :1]

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.script(Constant()).save(str(folder / "policy.pt"))
    (folder / "policy.json").write_text(json.dumps({"case": 3, "inputs": list(inputs), "u_max_nm": 0.002}))
    return folder / "policy.pt"


json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-10, 100), st.floats(allow_nan=False), st.text(max_size=12)),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=12,
)
meta_fields = st.fixed_dictionaries(
    {},
    optional={
        "inputs": st.one_of(
            json_values,
            st.sampled_from([["phi_rad", "phidot_rad_s"], ["phi_rad", "phidot_rad_s", "t_s"], ["phi_rad"], []]),
        ),
        "case": st.one_of(json_values, st.integers(0, 10)),
        "paper_form": json_values,
        "case_file": json_values,
        "u_max_nm": st.one_of(json_values, st.floats()),
        "structure": st.sampled_from(["ring", "section", 3]),
    },
)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(meta=st.one_of(json_values, meta_fields), structure=st.sampled_from(["section", "ring"]))
def test_eval_survives_any_policy_json(tmp_path_factory, meta, structure):
    import json

    d = tmp_path_factory.mktemp("meta")
    policy = constant_policy_file(d)
    (d / "policy.json").write_text(json.dumps(meta))
    argv = [
        "--structure",
        structure,
        "--sections",
        "4",
        "--policy",
        str(policy),
        "--friction-nms",
        "0.001",
        "--mcap",
        str(d / "e.mcap"),
    ]
    code, _, err = run_cli(truss_eval.main, argv)
    assert_clean_refusal(code, err)
    assert (d / "e.mcap").exists() == (code == 0)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.floats(0.0, 1.0), flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(1, 255)), max_size=4))
def test_eval_survives_a_damaged_policy_file(tmp_path_factory, cut, flips):
    d = tmp_path_factory.mktemp("damaged_policy")
    policy = constant_policy_file(d)
    data = bytearray(policy.read_bytes())
    for where, mask in flips:
        data[int(where * (len(data) - 1))] ^= mask
    policy.write_bytes(bytes(data[: max(int(cut * len(data)), 0)] if cut < 1.0 else data))
    code, _, err = run_cli(truss_eval.main, ["--policy", str(policy), "--friction-nms", "0.001"])
    assert_clean_refusal(code, err)
    if code != 0:
        assert str(policy) in err


@pytest.fixture(scope="module")
def good_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("good_log")
    (d / "in.csv").write_text("t_s,torque_nm\n0,0.002\n2.5,0\n")
    assert (
        truss_rollout.main(["--torque-csv", str(d / "in.csv"), "--out", str(d / "o.csv"), "--mcap", str(d / "o.mcap")])
        == 0
    )
    return d / "o.mcap"


@FAST
@given(flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(1, 255)), min_size=1, max_size=6))
def test_mcap_summary_names_a_damaged_log(tmp_path_factory, good_log, flips):
    data = bytearray(good_log.read_bytes())
    for where, mask in flips:
        data[int(where * (len(data) - 1))] ^= mask
    path = tmp_path_factory.mktemp("damaged_log") / "x.mcap"
    path.write_bytes(bytes(data))
    code, _, err = run_cli(mcap_tool.main, ["summary", str(path)])
    assert_clean_refusal(code, err)
    if code != 0:
        assert str(path) in err


# --- output paths: checked before work, nothing left behind ---------------------------------------
path_kinds = st.sampled_from(
    ["ok", "ok2", "input", "dir", "missing_dir", "under_file", "/proc/x.csv", "/sys/x", "/dev/null", "", "."]
)


def place(d, kind, inp):
    return {
        "ok": str(d / "o.csv"),
        "ok2": str(d / "o2.mcap"),
        "input": str(inp),
        "dir": str(d),
        "missing_dir": str(d / "no" / "o.csv"),
        "under_file": str(inp / "o.csv"),
    }.get(kind, kind)


@FAST
@given(out=path_kinds, mcap=st.one_of(st.none(), path_kinds))
def test_rollout_output_paths_any_combination(tmp_path_factory, out, mcap):
    d = tmp_path_factory.mktemp("paths")
    inp = d / "in.csv"
    inp.write_text("t_s,torque_nm\n0,0.001\n0.5,0\n")
    argv = ["--torque-csv", str(inp), "--out", place(d, out, inp)]
    argv += [] if mcap is None else ["--mcap", place(d, mcap, inp)]
    code, _, err = run_cli(truss_rollout.main, argv)
    assert_clean_refusal(code, err)
    assert inp.read_text() == "t_s,torque_nm\n0,0.001\n0.5,0\n", "the input is never overwritten"
    if code != 0:
        assert sorted(p.name for p in d.iterdir()) == ["in.csv"], "a refused run leaves nothing"
        assert ".truss-probe" not in err
