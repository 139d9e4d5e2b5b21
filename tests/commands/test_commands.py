"""The commands' layout: each takes a structure from the registry, and none imports another."""

import ast
from pathlib import Path

import pytest

from train.cli import UsageError
from train.structures import STRUCTURES, get_structure
from train.structures.base import Structure

TRAIN = Path(__file__).resolve().parents[2] / "train"
COMMANDS = ("train", "evaluate", "rollout", "bench", "search_ring", "mcap_tool", "baselines")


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
    others = {f"train.{c}" for c in COMMANDS if c != command}
    assert not imported_modules(TRAIN / f"{command}.py") & others


def test_the_ring_modules_of_the_commands_are_gone():
    for name in ("train_ring", "evaluate_ring", "rollout_ring", "bench_ring"):
        assert not (TRAIN / f"{name}.py").exists()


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
