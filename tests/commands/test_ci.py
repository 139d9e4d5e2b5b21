"""CI installs and tests the project exactly as the README tells a newcomer to."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def readme_commands():
    """The README's two commands: the first indented block under the title."""
    text = (ROOT / "README.md").read_text()
    block = re.search(r"\n\n((?:    \S.*\n)+)", text).group(1)
    return [line.strip() for line in block.splitlines()]


def test_ci_runs_the_readmes_install_and_test_commands_in_a_fresh_virtual_environment():
    install_and_train, test = readme_commands()
    install = install_and_train.split(" && ")[0]
    assert install == "pip install torch==2.13.0 -e '.[test]'"
    script = (ROOT / ".ci" / "run").read_text()
    lines = [ln.strip() for ln in script.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    venv = next(i for i, ln in enumerate(lines) if "python3 -m venv" in ln)
    activate = next(i for i, ln in enumerate(lines) if re.match(r"(source|\.) .*bin/activate", ln))
    installed = next(i for i, ln in enumerate(lines) if install in ln)
    tested = next(i for i, ln in enumerate(lines) if ln == test)
    # a new environment, entered before the install, and the tests run with its python3
    assert venv < activate < installed < tested
    assert not [ln for ln in lines if "pip install" in ln and install not in ln], "one install, the README's"


def test_ci_checks_lint_and_format_with_the_pyproject_settings_before_the_tests():
    _, test = readme_commands()
    lines = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    tested = lines.index(test)
    assert lines.index("ruff check .") < tested and lines.index("ruff format --check .") < tested
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert "line-length = 120" in pyproject and '"I"' in pyproject, "ruff: line length 120, import sorting"


def test_the_install_takes_every_package_of_the_project():
    """A subpackage left out of pyproject.toml's package list imports from a clone but not from an install."""
    import tomllib

    from setuptools import find_namespace_packages

    include = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    installed = set(find_namespace_packages(str(ROOT), include=include))
    on_disk = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for top in ("kernels", "envs", "train")
        for p in (ROOT / top).rglob("__init__.py")
    }
    assert on_disk <= installed, f"not installed: {sorted(on_disk - installed)}"
