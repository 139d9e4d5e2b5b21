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
