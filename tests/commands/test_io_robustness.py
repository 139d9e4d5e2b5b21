"""What truss-rollout, truss-eval, truss-bench and truss-mcap do with what a user may hand them.

- `--device` that this machine does not have: one line, before any output exists.
- output paths (`--out`, `--mcap`, `--json`, `--plots`) that cannot be written, or that would
  overwrite an input or each other: one line naming the flag, nothing left behind.
- physics inputs outside where the integrator holds: refused, the bound backed by solve_ivp.
- damaged files (policy.json, policy files, MCAP chunks): one line naming the file.
- files written with the user's normal permissions; CSVs with a UTF-8 byte-order mark read.
- normal runs quiet: no Warp driver warning, no exporter chatter, no deprecation warnings; the
  torch.export program (policy.pt2) evaluates exactly as TorchScript does.
"""

import contextlib
import io
import json
import math
import os
import re
import stat
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import warp as wp

from kernels.geometry import load_section
from train.cli import atomic_write
from train.commands import truss_bench as bench
from train.commands import truss_eval
from train.commands import truss_mcap as mcap_tool
from train.commands import truss_rollout as rollout
from train.schedule import read_schedule
from train.structures import section as section_mod

REPO = Path(__file__).resolve().parents[2]
G = load_section()
TORQUE_CSV = "t_s,torque_nm\n0,0.002\n1,0.0005\n3,0\n"
TENSION_CSV = "t_s,tension_n\n0,0.5\n1,0\n"


def run(main, argv):
    """(exit status, stdout, stderr) of a command's main, argparse's exits included."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as stop:
            code = stop.code
    return code, out.getvalue(), err.getvalue()


def assert_one_line_error(code, err, *needles):
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), (code, err)
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    # no temporary names: the writability probe's, or atomic_write's ".NAME.xxxxxxxx" beside the output
    assert ".truss-probe" not in lines[0] and not re.search(r"/\.[\w.-]+\.[a-z0-9_]{8}\b", lines[0]), lines[0]


def files_in(d):
    return sorted(p.name for p in Path(d).rglob("*"))


@pytest.fixture
def torque_csv(tmp_path):
    path = tmp_path / "in.csv"
    path.write_text(TORQUE_CSV)
    return path


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """An exported (untrained) section policy: policy.pt2, policy.onnx, policy.pt, policy.json,
    written by train.ppo.export.export_policy from an rsl-rl runner, with what it printed and warned."""
    from rsl_rl.runners import OnPolicyRunner

    from envs.cases import load_case, load_train_settings
    from envs.section_env import SectionDeployEnv
    from train.ppo.export import export_policy
    from train.ppo.run_config import rsl_rl_config

    torch.manual_seed(0)
    case = load_case(3)
    env = SectionDeployEnv(case, 4, device="cpu")
    with contextlib.redirect_stdout(io.StringIO()):
        runner = OnPolicyRunner(env, rsl_rl_config(case, load_train_settings(), None), log_dir=None, device="cpu")
    folder = tmp_path_factory.mktemp("exported")
    err = io.StringIO()
    with warnings.catch_warnings(record=True) as caught, contextlib.redirect_stderr(err):
        warnings.simplefilter("always")
        export_policy(runner, folder, case, env.geometry)
    return folder, [str(w.message) for w in caught], err.getvalue()


def structure_flags(structure: str) -> list[str]:
    """truss-eval's flags for a structure: a ring of 4 sections (a fast one), or the section."""
    return ["--structure", "ring", "--sections", "4"] if structure == "ring" else ["--structure", "section"]


def copy_policy(exported, dest: Path) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    for name in ("policy.pt2", "policy.pt", "policy.json"):
        (dest / name).write_bytes((exported[0] / name).read_bytes())
    return dest


# --- 5. --device ------------------------------------------------------------------------------
NO_GPU = not (torch.cuda.is_available() and wp.is_cuda_available())
DEVICES = [("cuda:abc", "must be cpu, cuda or cuda:N"), ("gpu", "must be cpu, cuda or cuda:N"), ("cuda:99", "cuda:99")]
if NO_GPU:
    DEVICES.append(("cuda", "no CUDA GPU is available here"))


@pytest.mark.parametrize("device,message", DEVICES)
def test_a_device_this_machine_lacks_is_refused_before_any_output(tmp_path, torque_csv, exported, device, message):
    before = files_in(tmp_path)
    code, _, err = run(
        rollout.main,
        [
            "--torque-csv",
            str(torque_csv),
            "--out",
            str(tmp_path / "o.csv"),
            "--mcap",
            str(tmp_path / "o.mcap"),
            "--device",
            device,
        ],
    )
    assert_one_line_error(code, err, "--device", message)
    (tmp_path / "ten.csv").write_text(TENSION_CSV)
    code, _, err = run(
        rollout.main,
        [
            "--structure",
            "ring",
            "--sections",
            "4",
            "--tension-csv",
            str(tmp_path / "ten.csv"),
            "--out",
            str(tmp_path / "o.csv"),
            "--mcap",
            str(tmp_path / "o.mcap"),
            "--device",
            device,
        ],
    )
    assert_one_line_error(code, err, "--device", message)
    policy = copy_policy(exported, tmp_path / "p") / "policy.pt"
    before = files_in(tmp_path)
    for structure in ("section", "ring"):
        code, _, err = run(
            truss_eval.main,
            [
                *structure_flags(structure),
                "--policy",
                str(policy),
                "--device",
                device,
                "--json",
                str(tmp_path / "e.json"),
                "--mcap",
                str(tmp_path / "e.mcap"),
                "--plots",
                str(tmp_path / "pl"),
            ],
        )
        assert_one_line_error(code, err, "--device", message)
    code, _, err = run(bench.main, ["--device", device, "--json", str(tmp_path / "b.json")])
    assert_one_line_error(code, err, "--device", message)
    assert files_in(tmp_path) == before, "no output file, no empty MCAP, no plots directory"


def run_quietly(argv, cwd, **env):
    return subprocess.run(
        [sys.executable, "-W", "default", *argv],
        cwd=cwd,
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO), **env},
        timeout=300,
    )


def test_normal_cpu_runs_print_no_warnings(tmp_path, torque_csv, exported):
    """A fresh process each (Warp initializes once per process): stderr stays empty, on a first
    run that compiles the kernels into an empty cache (Warp's temporary header directories) too."""
    done = run_quietly(
        [
            "-m",
            "train.commands.truss_rollout",
            "--torque-csv",
            str(torque_csv),
            "--out",
            str(tmp_path / "o.csv"),
            "--mcap",
            str(tmp_path / "o.mcap"),
        ],
        tmp_path,
        WARP_CACHE_PATH=str(tmp_path / "empty-cache"),
    )
    assert done.returncode == 0 and done.stderr == "", done.stderr
    assert any((tmp_path / "empty-cache").iterdir()), "the run compiled its kernels"
    policy = copy_policy(exported, tmp_path / "p")
    for name in ("policy.pt2", "policy.pt"):  # TorchScript's loader is deprecated in torch 2.13: not shown
        done = run_quietly(
            [
                "-m",
                "train.commands.truss_eval",
                "--policy",
                str(policy / name),
                "--friction-nms",
                "0.001",
                "--json",
                str(tmp_path / f"{name}.json"),
            ],
            tmp_path,
        )
        assert done.returncode == 0 and done.stderr == "", done.stderr
        assert "latch s" in done.stdout


def test_the_export_is_quiet_and_writes_a_torch_export_program(exported):
    folder, caught, err = exported
    assert {"policy.pt2", "policy.onnx", "policy.pt", "policy.json"} <= set(os.listdir(folder))
    assert caught == [], caught  # no DeprecationWarning (torch.jit.script), no FutureWarning (ONNX)
    assert "torchvision" not in err and err == "", err
    program = torch.export.load(str(folder / "policy.pt2")).module()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = torch.jit.load(str(folder / "policy.pt"))
    x = torch.stack([torch.linspace(0.17, math.pi, 33), torch.linspace(0.0, 0.8, 33)], dim=-1)
    with torch.no_grad():
        assert torch.equal(program(x), scripted(x))
        assert program(x[:1]).shape == (1, 1), "the batch dimension is free"


def test_truss_eval_reads_the_program_as_it_reads_torchscript(tmp_path, exported):
    policy = copy_policy(exported, tmp_path / "p")
    results = {}
    for name in ("policy.pt2", "policy.pt"):
        js = tmp_path / f"{name}.json"
        code, _, err = run(
            truss_eval.main, ["--policy", str(policy / name), "--friction-nms", "0.0005,0.0015", "--json", str(js)]
        )
        assert code == 0, err
        results[name] = [{k: v for k, v in d.items()} for d in json.loads(js.read_text())["deployments"]]
    assert results["policy.pt2"] == results["policy.pt"]


# --- 6. output paths ------------------------------------------------------------------------------
ROLLOUT_OUTPUTS = {
    "--out is the input": (["--out", "{in}"], "--out", "is the input --torque-csv"),
    "--mcap is --out": (["--out", "{d}/o.csv", "--mcap", "{d}/o.csv"], "--mcap", "same file as --out"),
    "--mcap is the input": (["--out", "{d}/o.csv", "--mcap", "{in}"], "--mcap", "is the input"),
    "--out in /sys": (["--out", "/sys/x"], "--out", "cannot write in /sys"),
    "--out in /proc": (["--out", "/proc/x.csv"], "--out", "cannot write in /proc"),
    "--mcap in /proc": (["--out", "{d}/o.csv", "--mcap", "/proc/x.mcap"], "--mcap", "cannot write in /proc"),
    "--out a directory": (["--out", "{d}"], "--out", "is a directory"),
    "--out under a file": (["--out", "{in}/o.csv"], "--out", "is not a directory"),
    "--out a device": (["--out", "/dev/null"], "--out", "not a regular file"),
}


@pytest.mark.parametrize("case", list(ROLLOUT_OUTPUTS))
def test_rollout_output_paths_are_checked_before_work(tmp_path, torque_csv, monkeypatch, case):
    argv, flag, message = ROLLOUT_OUTPUTS[case]
    argv = [a.replace("{in}", str(torque_csv)).replace("{d}", str(tmp_path)) for a in argv]
    monkeypatch.setattr(section_mod, "rollout_section", lambda *a, **k: pytest.fail("simulated despite bad output"))
    code, _, err = run(rollout.main, ["--torque-csv", str(torque_csv), *argv])
    assert_one_line_error(code, err, flag, message)
    assert files_in(tmp_path) == ["in.csv"] and torque_csv.read_text() == TORQUE_CSV


def test_a_read_only_working_directory_is_refused(torque_csv, monkeypatch):
    monkeypatch.chdir("/proc")  # unwritable even for root, unlike a chmod'ed directory
    code, _, err = run(rollout.main, ["--torque-csv", str(torque_csv), "--out", "out.csv"])
    assert_one_line_error(code, err, "--out: cannot write in .")


EVAL_OUTPUTS = {
    "--plots is a file": (["--plots", "{p}/policy.json"], "--plots", "is a file, not a directory"),
    "--plots under a file": (["--plots", "{p}/policy.pt/plots"], "--plots", "is a file, not a directory"),
    "--plots in /proc": (["--plots", "/proc/plots"], "--plots", "cannot write in /proc"),
    "--json in /sys": (["--json", "/sys/x.json"], "--json", "cannot write in /sys"),
    "--json is policy.json": (["--json", "{p}/policy.json"], "--json", "is the input --policy's policy.json"),
    "--mcap is the policy": (["--mcap", "{p}/policy.pt"], "--mcap", "is the input --policy"),
    "--mcap is --json": (["--json", "{d}/x", "--mcap", "{d}/x"], "--mcap", "same file as --json"),
    "--plots is --json": (["--json", "{d}/x", "--plots", "{d}/x"], "--plots", "same file as --json"),
}


@pytest.mark.parametrize("structure", ["section", "ring"])
@pytest.mark.parametrize("case", list(EVAL_OUTPUTS))
def test_eval_output_paths_are_checked_before_work(tmp_path, exported, case, structure):
    argv, flag, message = EVAL_OUTPUTS[case]
    p = copy_policy(exported, tmp_path / "p")
    argv = [a.replace("{p}", str(p)).replace("{d}", str(tmp_path)) for a in argv]
    before = files_in(tmp_path)
    code, _, err = run(
        truss_eval.main,
        [
            *structure_flags(structure),
            "--policy",
            str(p / "policy.pt"),
            "--friction-nms",
            "0.001",
            *argv,
        ],
    )
    assert_one_line_error(code, err, flag, message)
    assert files_in(tmp_path) == before


def test_bench_json_is_checked_before_timing(tmp_path, monkeypatch):
    monkeypatch.setattr(section_mod, "bench_warp_section", lambda *a, **k: pytest.fail("timed despite a bad --json"))
    for path, message in (("/proc/b.json", "cannot write in /proc"), (str(tmp_path), "is a directory")):
        code, _, err = run(bench.main, ["--json", path])
        assert_one_line_error(code, err, "--json", message)


# --- 7. physics inputs -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "cell,message",
    [
        ("1e30", "torque_nm must be <= 0.2"),
        ("1e308", "torque_nm must be <= 0.2"),
        ("10", "torque_nm must be <= 0.2"),
        ("0_002", "not a number"),
        ("0x10", "not a number"),
        ("1e400", "values must be finite"),
    ],
)
def test_torque_tables_outside_the_model_are_refused(tmp_path, cell, message):
    inp = tmp_path / "in.csv"
    inp.write_text(f"t_s,torque_nm\n0,0.001\n0.5,{cell}\n1,0\n")
    code, _, err = run(
        rollout.main, ["--torque-csv", str(inp), "--out", str(tmp_path / "o.csv"), "--mcap", str(tmp_path / "o.mcap")]
    )
    assert_one_line_error(code, err, str(inp), "line 3", message)
    assert files_in(tmp_path) == ["in.csv"]


def test_the_torque_bound_itself_runs(tmp_path):
    inp = tmp_path / "in.csv"
    inp.write_text("t_s,torque_nm\n0,0.2\n1,0\n")
    code, out, err = run(rollout.main, ["--torque-csv", str(inp), "--out", str(tmp_path / "o.csv")])
    assert code == 0 and "wrote" in out, err
    assert np.all(np.isfinite(np.genfromtxt(tmp_path / "o.csv", delimiter=",", skip_header=1)))


@pytest.mark.parametrize(
    "value,message", [("1e308", "must be <= 0.0056"), ("0.01", "must be <= 0.0056"), ("0_001", "0_001")]
)
def test_friction_outside_the_model_is_refused_everywhere(tmp_path, torque_csv, exported, value, message):
    (tmp_path / "ten.csv").write_text(TENSION_CSV)
    policy = copy_policy(exported, tmp_path / "p") / "policy.pt2"
    before = files_in(tmp_path)
    commands = [
        (
            rollout.main,
            ["--torque-csv", str(torque_csv), "--out", str(tmp_path / "o.csv"), "--mcap", str(tmp_path / "o.mcap")],
        ),
        (
            rollout.main,
            [
                "--structure",
                "ring",
                "--sections",
                "4",
                "--tension-csv",
                str(tmp_path / "ten.csv"),
                "--out",
                str(tmp_path / "o.csv"),
                "--mcap",
                str(tmp_path / "o.mcap"),
            ],
        ),
        (
            truss_eval.main,
            ["--policy", str(policy), "--mcap", str(tmp_path / "e.mcap"), "--plots", str(tmp_path / "pl")],
        ),
        (
            truss_eval.main,
            ["--structure", "ring", "--sections", "4", "--policy", str(policy), "--mcap", str(tmp_path / "e.mcap")],
        ),
    ]
    for main, argv in commands:
        friction = value if main is rollout.main else f"0.001,{value}"
        code, _, err = run(main, [*argv, "--friction-nms", friction])
        assert_one_line_error(code, err, "--friction-nms", message)
    assert files_in(tmp_path) == before


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--iterations", "-1", "--structure", "training"], "--iterations must lie in [1,"),
        (["--steps", "0"], "--steps must lie in [1,"),
        (["--repeats", "0"], "--repeats must lie in [1,"),
        (["--sizes", "1.5"], "--sizes must be comma-separated whole numbers, got '1.5'"),
        (["--sizes", "4096,0"], "--sizes must lie in [1,"),
        (["--sections", "2.5", "--structure", "ring"], "--sections"),
        (["--structure", "ring", "--sizes", "10000000"], "exceed"),
    ],
)
def test_bench_numbers_are_refused_not_rounded(monkeypatch, argv, message):
    monkeypatch.setattr(section_mod, "bench_warp_section", lambda *a, **k: pytest.fail("timed despite bad input"))
    monkeypatch.setattr(bench, "bench_training", lambda *a, **k: pytest.fail("timed despite bad input"))
    code, _, err = run(bench.main, argv)
    assert_one_line_error(code, err, message)


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--iterations", "3"], "--iterations is not read with --structure section"),
        (["--sections", "6"], "--sections is not read with --structure section (it goes with --structure ring)"),
        (["--structure", "training", "--steps", "5"], "--steps is not read with --structure training"),
        (["--structure", "training", "--deployment"], "--deployment is not read with --structure training"),
        (["--structure", "ring", "--no-torch"], "--no-torch is not read with --structure ring"),
    ],
)
def test_bench_refuses_a_flag_of_another_structure(monkeypatch, argv, message):
    monkeypatch.setattr(section_mod, "bench_warp_section", lambda *a, **k: pytest.fail("timed despite bad input"))
    monkeypatch.setattr(bench, "bench_training", lambda *a, **k: pytest.fail("timed despite bad input"))
    code, _, err = run(bench.main, argv)
    assert_one_line_error(code, err, message)


def test_bench_runs_the_steps_it_is_given(monkeypatch):
    seen = []
    monkeypatch.setattr(section_mod, "bench_warp_section", lambda n, d, steps, *a: seen.append(steps) or (1.0, 0))
    code, out, err = run(bench.main, ["--steps", "3", "--sizes", "8", "--no-torch"])
    assert code == 0 and seen == [3] and "3 steps" in out, err


# --- 8. damaged files ------------------------------------------------------------------------------------
def damage(folder: Path, kind: str) -> Path:
    """The file truss-eval is given, damaged as `kind` says; returns the file the error must name."""
    meta = folder / "policy.json"
    if kind == "policy.json a list":
        meta.write_text("[1, 2]")
    elif kind == "policy.json malformed":
        meta.write_text('{"inputs": [')
    elif kind == "policy.json UTF-16":
        meta.write_text(json.dumps({"inputs": ["phi_rad", "phidot_rad_s"]}), encoding="utf-16")
    elif kind == "policy.json unknown inputs":
        meta.write_text(json.dumps({**json.loads(meta.read_text()), "inputs": ["phi_rad", "torque"]}))
    elif kind == "policy.json an input the module does not take":
        meta.write_text(json.dumps({**json.loads(meta.read_text()), "inputs": ["phi_rad", "phidot_rad_s", "t_s"]}))
        return folder / "policy.pt"
    elif kind == "policy.json case 99":
        meta.write_text(json.dumps({**json.loads(meta.read_text()), "case": 99}))
    else:
        name, how = kind.split()
        data = (folder / name).read_bytes()
        (folder / name).write_bytes(
            {"truncated": data[: len(data) // 3], "empty": b"", "random": np.random.default_rng(0).bytes(4096)}[how]
        )
        return folder / name
    return meta


DAMAGE = [
    "policy.json a list",
    "policy.json malformed",
    "policy.json UTF-16",
    "policy.json unknown inputs",
    "policy.json an input the module does not take",
    "policy.json case 99",
    "policy.pt truncated",
    "policy.pt empty",
    "policy.pt random",
    "policy.pt2 truncated",
    "policy.pt2 empty",
    "policy.pt2 random",
]


@pytest.mark.parametrize("structure", ["section", "ring"])
@pytest.mark.parametrize("kind", DAMAGE)
def test_a_damaged_policy_is_named_in_one_line(tmp_path, exported, kind, structure):
    folder = copy_policy(exported, tmp_path / "p")
    named = damage(folder, kind)
    policy = folder / ("policy.pt2" if "policy.pt2" in kind else "policy.pt")
    code, _, err = run(
        truss_eval.main,
        [
            *structure_flags(structure),
            "--policy",
            str(policy),
            "--friction-nms",
            "0.001",
            "--mcap",
            str(tmp_path / "e.mcap"),
        ],
    )
    assert_one_line_error(code, err, str(named))
    assert not (tmp_path / "e.mcap").exists()


def test_a_corrupted_mcap_chunk_is_named_in_one_line(tmp_path, torque_csv):
    log = tmp_path / "o.mcap"
    assert rollout.main(["--torque-csv", str(torque_csv), "--out", str(tmp_path / "o.csv"), "--mcap", str(log)]) == 0
    good = log.read_bytes()
    for where in (len(good) // 3, len(good) // 2, 100, len(good) - 200):
        bad = bytearray(good)
        bad[where : where + 64] = bytes(b ^ 0x5A for b in bad[where : where + 64])
        path = tmp_path / f"bad{where}.mcap"
        path.write_bytes(bytes(bad))
        code, _, err = run(mcap_tool.main, ["summary", str(path)])
        assert_one_line_error(code, err, str(path))


# --- 12, 13. permissions, byte-order marks -------------------------------------------------------------
@pytest.mark.parametrize("umask,mode", [(0o022, 0o644), (0o027, 0o640), (0o002, 0o664)])
def test_written_files_get_the_users_normal_permissions(tmp_path, torque_csv, umask, mode):
    old = os.umask(umask)
    try:
        assert rollout.main(["--torque-csv", str(torque_csv), "--out", str(tmp_path / "o.csv")]) == 0
        with atomic_write(tmp_path / "x.json") as f:
            f.write("{}")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "o.csv").stat().st_mode) == mode
    assert stat.S_IMODE((tmp_path / "x.json").stat().st_mode) == mode


def test_an_existing_file_keeps_its_permissions(tmp_path):
    path = tmp_path / "x.csv"
    path.write_text("old")
    path.chmod(0o600)
    with atomic_write(path) as f:
        f.write("new")
    assert path.read_text() == "new" and stat.S_IMODE(path.stat().st_mode) == 0o600


def test_csv_with_a_byte_order_mark_reads_as_without(tmp_path):
    for columns, text in ((("t_s", "torque_nm"), TORQUE_CSV), (("t_s", "tension_n"), TENSION_CSV)):
        plain, bom = tmp_path / "plain.csv", tmp_path / "bom.csv"
        plain.write_text(text)
        bom.write_bytes(b"\xef\xbb\xbf" + text.encode())
        for a, b in zip(read_schedule(plain, columns), read_schedule(bom, columns)):
            np.testing.assert_array_equal(a, b)
    bom = tmp_path / "torque_bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + TORQUE_CSV.encode())
    code, out, err = run(rollout.main, ["--torque-csv", str(bom), "--out", str(tmp_path / "o.csv")])
    assert code == 0 and "wrote" in out, err


def test_a_ring_program_evaluates_on_the_ring_as_its_torchscript(tmp_path):
    """A ring actor exported with train.ppo.export (ring_example_inputs) and as TorchScript: the ring
    evaluator reports the same deployment from either file."""
    import dataclasses

    from envs.cases import load_case
    from envs.ring_env import RingDeployEnv, RingPolicyExport, RingSectionActor, ring_actor_kwargs
    from kernels import ring
    from train.ppo.export import export_program, ring_example_inputs

    torch.manual_seed(0)
    params, case = dataclasses.replace(ring.load_ring(), sections=4), load_case(3)
    obs = RingDeployEnv(case, 2, params=params).get_observations()
    actor = RingSectionActor(
        obs,
        {"actor": ["policy"]},
        "actor",
        1,
        **ring_actor_kwargs(G, params),
        **{k: v for k, v in case.actor.items() if v is not None},
    )
    module = RingPolicyExport(actor)
    export_program(module, ring_example_inputs(4, False), tmp_path / "policy.pt2")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.script(module).save(str(tmp_path / "policy.pt"))
    inputs = [name for k in range(4) for name in (f"phi_{k}_rad", f"phidot_{k}_rad_s")]
    (tmp_path / "policy.json").write_text(
        json.dumps(
            {
                "structure": "ring",
                "sections": 4,
                "motor_layout": "one",
                "inputs": inputs,
                "case": 3,
                "u_max_nm": G.u_max_nm,
            }
        )
    )
    reports = []
    for name in ("policy.pt2", "policy.pt"):
        js = tmp_path / f"{name}.json"
        code, _, err = run(
            truss_eval.main,
            [
                "--structure",
                "ring",
                "--sections",
                "4",
                "--policy",
                str(tmp_path / name),
                "--friction-nms",
                "0.001",
                "--json",
                str(js),
            ],
        )
        assert code == 0, err
        reports.append(json.loads(js.read_text())["deployments"])
    assert reports[0] == reports[1] and reports[0][0]["sections"] == 4


@pytest.mark.parametrize(
    "history,plotted",
    [
        (b"\xef\xbb\xbfiteration,episodes,mean_return\n1,10,5.0\n2,20,7.5\n", True),  # a spreadsheet's save
        (b"iteration,episodes\n1,10\n", False),
        (b"\xff\xfe\x00garbage", False),
    ],
)
def test_the_reward_plot_reads_a_bom_history_and_names_a_damaged_one(tmp_path, exported, history, plotted):
    run_dir = tmp_path / "run"
    policy = copy_policy(exported, run_dir / "exported") / "policy.pt2"
    (run_dir / "history.csv").write_bytes(history)
    code, out, err = run(
        truss_eval.main, ["--policy", str(policy), "--friction-nms", "0.001", "--plots", str(tmp_path / "plots")]
    )
    assert code == 0, err
    assert (tmp_path / "plots" / "reward_vs_episode.png").exists() == plotted
    if not plotted:  # the evaluation stands; one note names the damaged log
        assert err.strip().startswith("note: no reward plot: ") and str(run_dir / "history.csv") in err
        assert len(err.strip().splitlines()) == 1


# --- the shared checks themselves (train.cli), as truss-train uses them too ----------------------------
def test_shared_path_checks_create_nothing_and_name_the_flag(tmp_path):
    from train.cli import UsageError, check_distinct, check_output_dir, check_writable

    target = tmp_path / "a" / "b" / "run"
    assert check_output_dir(target, "--out") == target and not (tmp_path / "a").exists()
    (tmp_path / "file").write_text("x")
    for bad, message in (
        (tmp_path / "file", "is a file, not a directory"),
        (tmp_path / "file" / "run", "is a file, not a directory"),
        (Path("/proc/run"), "cannot write in /proc"),
    ):
        with pytest.raises(UsageError, match=message) as err:
            check_output_dir(bad, "--out")
        assert str(err.value).startswith("--out")
    with pytest.raises(UsageError, match="--json path is a directory"):
        check_writable(tmp_path, "--json")
    (tmp_path / "link.csv").symlink_to(tmp_path / "file")
    with pytest.raises(UsageError, match="--out .*link.csv is the input --torque-csv"):
        check_distinct({"--out": tmp_path / "link.csv"}, {"--torque-csv": tmp_path / "file"})
    check_distinct({"--out": tmp_path / "o.csv", "--mcap": None, "--json": tmp_path / "o.json"}, {"--in": None})
    assert sorted(os.listdir(tmp_path)) == ["file", "link.csv"], "no probe file left"


def test_shared_readers_name_the_file(tmp_path):
    from kernels.configfile import ConfigError
    from train.cli import parse_float, parse_float_list, parse_int_list, read_csv_rows, read_json

    (tmp_path / "r.json").write_text('{"a": [1,}')
    with pytest.raises(ConfigError, match=r"r.json: run.json is not valid JSON \(line 1"):
        read_json(tmp_path / "r.json", "run.json")
    with pytest.raises(ConfigError, match="run.json not found"):
        read_json(tmp_path / "missing.json", "run.json")
    (tmp_path / "b.json").write_bytes(b'\xef\xbb\xbf{"a": 1}')
    assert read_json(tmp_path / "b.json") == {"a": 1}
    (tmp_path / "u16.csv").write_text("t_s,x\n0,1\n", encoding="utf-16")
    with pytest.raises(ConfigError, match="u16.csv: not a readable CSV"):
        read_csv_rows(tmp_path / "u16.csv")
    assert parse_float(" 1e-3 ", "--x") == 0.001 and math.isnan(parse_float("nan", "--x"))
    for text in ("0_002", "0x10", "1.5.2", "", "1e"):
        with pytest.raises(ValueError, match="--x must be"):
            parse_float(text, "--x")
    with pytest.raises(ValueError, match="comma-separated numbers"):
        parse_float_list("0.001,1_0", "--x")
    assert parse_int_list("4096, 65536", "--sizes", 1, 10**6) == [4096, 65536]


def test_a_config_file_that_is_not_utf8_is_named(tmp_path):
    ring_file = tmp_path / "ring.toml"
    ring_file.write_text((REPO / "assets" / "ring.toml").read_text(), encoding="utf-16")
    (tmp_path / "ten.csv").write_text(TENSION_CSV)
    argv = ["--structure", "ring", "--ring-file", str(ring_file), "--tension-csv", str(tmp_path / "ten.csv")]
    code, _, err = run(rollout.main, [*argv, "--out", str(tmp_path / "o.csv")])
    assert_one_line_error(code, err, f"{ring_file}: not a UTF-8 text file")
    assert "codec" not in err


def ring_constant_policy(folder: Path, **meta) -> Path:
    """A TorchScript policy of a 4-section ring commanding 0.5 at its one motor, with its
    policy.json (and `meta` over it)."""

    class Constant(torch.nn.Module):
        def forward(self, obs):
            return torch.full((obs.shape[0], 1), 0.5) + 0.0 * obs[:, :1]

    folder.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.script(Constant()).save(str(folder / "policy.pt"))
    inputs = [name for k in range(4) for name in (f"phi_{k}_rad", f"phidot_{k}_rad_s")]
    doc = {"structure": "ring", "sections": 4, "motor_layout": "one", "inputs": inputs, "case": 3}
    (folder / "policy.json").write_text(json.dumps({**doc, **meta}))
    return folder / "policy.pt"


@pytest.mark.parametrize(
    "meta, says",
    [
        ({"ring_params": {"tension_max_n": 1e308}}, "tension_max_n must be <= 1000"),
        ({"ring_params": {"tension_max_n": 100.0}}, "hinge torque of 1 N m, above the 0.2 N m"),
        ({"ring_params": {"capstan_mu": 5.0}}, "capstan_mu must lie in [0, 1]"),
        ({"ring_params": {"substeps": 10**5}}, "substeps must lie in [1, 64]"),
        ({"sections": None}, "policy.json sections must be the ring's number of sections"),
        # the action's tensions: a ring-control file's [policy] bounds, for a policy.json's keys too
        ({"nominal_tension_n": 1e308}, "nominal_tension_n must lie in [0.001, 100] N"),
        ({"governor_residual_n": 1e308}, "governor_residual_n must lie in (0, 100] N"),
    ],
)
def test_a_ring_policy_json_past_the_integrators_bounds_is_named_not_evaluated(tmp_path, meta, says):
    """A ring policy's own design (policy.json ring_params) meets the bounds of a ring file: a
    tension of 1e308 N gave a table of NaN with exit status 0."""
    policy = ring_constant_policy(tmp_path / "p", **meta)
    js = tmp_path / "e.json"
    argv = ["--structure", "ring", "--sections", "4", "--policy", str(policy), "--friction-nms", "0.001"]
    code, out, err = run(truss_eval.main, [*argv, "--json", str(js)])
    assert_one_line_error(code, err, str(policy.with_name("policy.json")), says)
    assert not js.exists() and "nan" not in out


def test_a_plain_ring_policy_json_evaluates(tmp_path):
    policy = ring_constant_policy(tmp_path / "p", ring_params={"tension_max_n": 5.0})
    js = tmp_path / "e.json"
    argv = ["--structure", "ring", "--sections", "4", "--policy", str(policy), "--friction-nms", "0.001"]
    code, _, err = run(truss_eval.main, [*argv, "--json", str(js)])
    assert code == 0, err
    assert all(math.isfinite(d["t_latch_s"]) for d in json.loads(js.read_text())["deployments"])


@pytest.mark.parametrize(
    "edit, says",
    [
        (("substeps = 1 ", "substeps = 100000 "), "integration.substeps must be <= 64"),
        (("capstan_mu = 0.01", "capstan_mu = 50.0"), "cable.capstan_mu must be <= 1"),
        (("phi_min_deg = 5.0", "phi_min_deg = 60.0"), "hinges.phi_min_deg = 60 deg must be below the section's phi0"),
        (("friction_nms = 0.001 ", "friction_nms = 0.05 "), "hinges.friction_nms"),
    ],
)
def test_a_ring_file_past_the_bounds_is_named_by_the_rollout_before_any_output(tmp_path, edit, says):
    ring_file = tmp_path / "ring.toml"
    ring_file.write_text((REPO / "assets" / "ring.toml").read_text().replace(*edit))
    (tmp_path / "ten.csv").write_text(TENSION_CSV)
    argv = ["--structure", "ring", "--ring-file", str(ring_file), "--tension-csv", str(tmp_path / "ten.csv")]
    code, _, err = run(rollout.main, [*argv, "--out", str(tmp_path / "o.csv"), "--mcap", str(tmp_path / "o.mcap")])
    assert_one_line_error(code, err, str(ring_file), says)
    assert files_in(tmp_path) == ["ring.toml", "ten.csv"]


def test_ring_rollout_names_the_phi0_flag_against_the_fold_stop(tmp_path):
    (tmp_path / "ten.csv").write_text(TENSION_CSV)
    argv = ["--structure", "ring", "--sections", "4", "--tension-csv", str(tmp_path / "ten.csv"), "--phi0-deg", "3"]
    code, _, err = run(rollout.main, [*argv, "--out", str(tmp_path / "o.csv")])
    assert_one_line_error(code, err, "--phi0-deg", "hinges.phi_min_deg", "got 3 deg")


def test_ring_rollout_out_never_overwrites_its_ring_file(tmp_path):
    ring_file = tmp_path / "ring.toml"
    ring_file.write_text((REPO / "assets" / "ring.toml").read_text())
    (tmp_path / "ten.csv").write_text(TENSION_CSV)
    before = ring_file.read_text()
    base = ["--structure", "ring", "--sections", "4", "--ring-file", str(ring_file), "--tension-csv"]
    for flag in ("--out", "--mcap"):
        argv = [*base, str(tmp_path / "ten.csv"), "--out", str(tmp_path / "o.csv"), flag, str(ring_file)]
        code, _, err = run(rollout.main, argv)
        assert_one_line_error(code, err, flag, "is the input --ring-file")
    assert ring_file.read_text() == before and not (tmp_path / "o.csv").exists()


def test_bench_json_never_overwrites_its_ring_control_file(tmp_path, monkeypatch):
    monkeypatch.setattr(bench, "bench_training", lambda *a, **k: pytest.fail("timed despite a bad --json"))
    design = tmp_path / "design.toml"
    design.write_text((REPO / "assets" / "ring-control" / "m4-capstan.toml").read_text())
    before = design.read_text()
    code, _, err = run(bench.main, ["--structure", "training", "--ring-control", str(design), "--json", str(design)])
    assert_one_line_error(code, err, "--json", "is the input --ring-control")
    assert design.read_text() == before


def test_cpu_runs_of_search_mcap_and_the_mismatch_evaluation_print_no_cuda_line(tmp_path, torque_csv):
    """Warp's 'Could not find or load the NVIDIA CUDA driver' (no GPU) is hidden on every command
    that runs the kernels (train.cli.init_warp), not on some: a fresh process each."""
    done = run_quietly(
        ["-m", "train.commands.truss_rollout", "--torque-csv", str(torque_csv), "--out", str(tmp_path / "o.csv")]
        + ["--mcap", str(tmp_path / "o.mcap")],
        tmp_path,
    )
    assert done.returncode == 0, done.stderr
    runs = {
        "truss-search": [
            "-m",
            "train.commands.truss_search",
            "--csv",
            str(tmp_path / "s.csv"),
            "--json",
            str(tmp_path / "s.json"),
            *("--sections", "6", "--knots", "4", "--popsize", "4", "--ensemble", "1", "--generations", "1"),
        ],
        "truss-mcap": ["-m", "train.commands.truss_mcap", "summary", str(tmp_path / "o.mcap")],
        "truss-eval --baseline": [
            "-m",
            "train.commands.truss_eval",
            *("--baseline", "open-loop", "--mismatch", "nominal", "--draws", "1"),
        ],
    }
    for name, argv in runs.items():
        done = run_quietly(argv, tmp_path)
        assert done.returncode == 0, (name, done.stderr)
        assert done.stderr == "", (name, done.stderr)


def test_an_evaluation_that_cannot_fit_in_memory_is_refused_before_allocating(tmp_path):
    frictions = ",".join(["0.001"] * 2000)
    argv = ["--structure", "ring", "--policy", str(tmp_path / "p.pt"), "--friction-nms", frictions]
    code, _, err = run(truss_eval.main, [*argv, "--rings-per-friction", "4096", "--json", str(tmp_path / "e.json")])
    assert_one_line_error(code, err, "--friction-nms: 2000 friction(s) x --rings-per-friction 4096 rings", "need about")
    assert files_in(tmp_path) == []
