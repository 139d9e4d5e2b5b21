"""The commands' layout: each is the module of its name in train/commands/, takes a structure from
the registry, and imports no other command; data flows one way, kernels -> envs -> train."""

import ast
import tomllib
from pathlib import Path

import pytest

from train.cli import UsageError
from train.structures import STRUCTURES, get_structure
from train.structures.base import Structure

ROOT = Path(__file__).resolve().parents[2]
TRAIN = ROOT / "train"
COMMANDS = tuple(sorted(p.stem for p in (TRAIN / "commands").glob("*.py") if p.stem != "__init__"))


def imported_modules(path: Path) -> set[str]:
    """Every module the file imports, at the top or inside a function ("train.x" for `from train import x`)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


@pytest.mark.parametrize("command", COMMANDS)
def test_no_command_module_imports_another(command):
    others = {f"train.commands.{c}" for c in COMMANDS if c != command}
    assert not imported_modules(TRAIN / "commands" / f"{command}.py") & others


def test_every_installed_command_is_the_module_of_its_name():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert len(scripts) == 7
    for name, target in scripts.items():
        assert target == f"train.commands.{name.replace('-', '_')}:main", name
        assert name.replace("-", "_") in COMMANDS


def modules_of(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize(
    "package, upstream",
    [("kernels", ("envs", "train")), ("envs", ("train",))],
)
def test_data_flows_one_way(package, upstream):
    """kernels/ knows nothing of the envs and the commands, envs/ nothing of the commands."""
    for path in modules_of(package):
        bad = {m for m in imported_modules(path) if m.split(".")[0] in upstream}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_the_commands_are_the_only_modules_that_import_train_commands():
    for path in modules_of("train") + modules_of("envs") + modules_of("kernels"):
        if path.parent.name == "commands":
            continue
        bad = {m for m in imported_modules(path) if m.startswith("train.commands")}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_the_registry_gives_both_structures():
    assert set(STRUCTURES) == {"section", "ring"}
    for name in ("section", "ring"):
        s = get_structure(name)
        assert isinstance(s, Structure) and s.name == name


def test_the_registry_refuses_an_unknown_name_in_one_line():
    with pytest.raises(UsageError) as err:
        get_structure("torus")
    assert str(err.value) == "--structure must be section or ring, got 'torus'"
    assert "\n" not in str(err.value)


# --- a bad flag is answered at once ---------------------------------------------------------------
# Each command checks its flags (argparse, numbers, paths) before torch and Warp load: those take
# seconds to import (5 to 18 s on a loaded 2-core machine), and a typo must not wait for them.
BAD_FLAGS = [
    ("truss_train", ["--case", "3", "--num-envs", "0"], "--num-envs must be >= 1"),
    ("truss_train", ["--case", "3", "--num-envs", "8", "--seed", "-5"], "--seed must lie in"),
    ("truss_train", ["--case", "3", "--num-envs", "8", "--friction-nms", "0.05"], "--friction-nms must be"),
    ("truss_train", ["--case", "99", "--num-envs", "8"], "unknown case 99"),
    ("truss_train", ["--structure", "ring", "--ring-control", "missing.toml", "--num-envs", "8"], "not found"),
    ("truss_eval", ["--policy", "p.pt2", "--friction-nms", "-1"], "--friction-nms must be >= 0"),
    ("truss_eval", ["--policy", "p.pt2", "--friction-nms", "0.05"], "--friction-nms must be <= 0.0056"),
    ("truss_eval", ["--structure", "ring", "--policy", "p.pt2", "--seed", "-5"], "--seed must lie in"),
    ("truss_eval", ["--baseline", "open-loop", "--mismatch", "friction", "--draws", "0"], "--draws must be >= 1"),
    ("truss_eval", ["--policy", "missing.pt2"], "--policy file not found"),
    ("truss_eval", ["--structure", "ring", "--policy", "p.pt2", "--hinge-scatter", "1.5"], "--hinge-scatter must lie"),
    ("truss_eval", ["--structure", "ring", "--policy", "p.pt2", "--capstan-mu-scale", "1,20"], "--capstan-mu-scale"),
    ("truss_search", ["--csv", "a.csv", "--json", "a.json", "--seed", "-5"], "--seed must lie in"),
    ("truss_search", ["--csv", "a.csv", "--json", "a.json", "--knots", "1"], "--knots must lie in"),
    ("truss_search", ["--csv", "/proc/a.csv", "--json", "a.json"], "--csv: cannot write in /proc"),
    ("truss_rollout", ["--torque-csv", "in.csv", "--out", "o.csv", "--friction-nms", "0.05"], "must be <= 0.0056"),
    ("truss_rollout", ["--torque-csv", "in.csv", "--out", "/proc/o.csv"], "--out: cannot write in /proc"),
    ("truss_bench", ["--repeats", "0"], "--repeats must lie in"),
    ("truss_bench", ["--structure", "training", "--ring-control", "missing.toml"], "not found"),
    ("truss_limit", ["--friction-nms", "-1"], "--friction-nms must lie in"),
    ("truss_mcap", ["summary", "missing.mcap"], "not found"),
]
PROBE = """
import contextlib, io, json, sys
from train.commands import {command} as command
err = io.StringIO()
with contextlib.redirect_stderr(err):
    code = command.main({argv!r})
print(json.dumps([code, err.getvalue(), sorted(m for m in ("torch", "warp") if m in sys.modules)]))
"""


@pytest.mark.parametrize("command, argv, message", BAD_FLAGS, ids=[f"{c} {' '.join(a)}"[:60] for c, a, _ in BAD_FLAGS])
def test_a_bad_flag_is_refused_before_torch_and_warp_load(tmp_path, command, argv, message):
    import json
    import os
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-c", PROBE.format(command=command, argv=argv)],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    code, err, loaded = json.loads(done.stdout.strip().splitlines()[-1])
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], err
    assert loaded == [], f"{command} loaded {loaded} before refusing {argv}"
