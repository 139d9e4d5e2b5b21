"""Every command the README and the guides show runs, shrunk, so that a page cannot rot.

Which commands. The pages are README.md and docs/*.md; the run records of docs/results/ keep each
command as it was run on its date and are not collected. A block is an indented code block (lines
indented by four spaces, after a blank line) or a fenced block (``` ... ```). In a block a line
ending in a backslash continues on the next, and a line, or each part of it between ` && `, that
starts with `truss-<name>`, `python3 -m train.commands.<module>` or `torchrun ... -m
train.commands.<module>` is a command. So the README's first block gives its training command
here (its install and test commands are .ci/run's, tests/commands/test_ci.py). A block's command
is written as a user types it: no [optional] flags, no A|B choices, no placeholders.

How each runs. As a subprocess from the repository root, `python -m train.commands.<module>` with
the tests' interpreter (the module each console script names, tests/commands/test_commands.py),
with its sizes shrunk:
    --num-envs 8, --iterations 2 (with --resume 3: one past the run it extends), --rings-per-friction 1,
    --draws 4, --generations 2, --popsize 4, --ensemble 2, --eval-rings 2, --repeats 1, --steps 2,
    --maxiter 2, --sizes 256 / 2 / 8 for truss-bench's section / ring / training, --iterations 1 for
    truss-bench --structure training, --device cuda -> cpu, torchrun --nproc_per_node 2; a size a
    command leaves at its default (a full run's) is added: truss-bench's --sizes, truss-train's
    --iterations (not with --resume), truss-search's --generations, truss-eval --mismatch's --draws;
every other flag as written. Paths: every output (--out, --json, --csv, --plots, --mcap) and every
argument naming a path (a "/" in it, or a file suffix) that is not in the repository is taken in the
test's temporary directory; a truss-train with neither --out nor --resume gets an --out there. An
input under another command's output (`runs/case3/exported/policy.pt2` under `--out runs/case3`)
makes that command run first, once. Asserted: exit status 0, and every output it names exists.

The default run takes every command of README.md and, of each (program, structure, mode) -- the
mode being the first of MODES that the command names -- the first command in page order (README.md,
then docs/*.md by name), so that every program and mode a page shows runs in the default suite; the
others, and torchrun (two processes), are marked slow (`pytest -m slow`). Identical shrunk commands
run once; a slow command that a default one needs (a run to evaluate) runs in the default suite as
that need.

Beside the commands: the README's command table names only flags its command has (--help), the
helper scripts of docs/sessions/ parse (bash -n) and name only flags their commands have, and
every `docs/...` path the tree names and every relative link of a page exists.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PROGRAMS = ("train", "eval", "rollout", "bench", "mcap", "search", "limit")
OUTPUT_FLAGS = ("--out", "--json", "--csv", "--plots", "--mcap")
SUFFIXES = (".csv", ".json", ".mcap", ".toml", ".pt", ".pt2", ".onnx", ".png")
SHRINK = {
    "--num-envs": "8",
    "--iterations": "2",
    "--rings-per-friction": "1",
    "--draws": "4",
    "--generations": "2",
    "--popsize": "4",
    "--ensemble": "2",
    "--eval-rings": "2",
    "--repeats": "1",
    "--steps": "2",
    "--maxiter": "2",
}
BENCH_SIZES = {"section": "256", "ring": "2", "training": "8"}
# sizes given where a command names none (their defaults are a full run's)
ADDED = {"truss_train": ("--iterations",), "truss_search": ("--generations",), "truss_eval": ("--draws",)}
# the flags that make a command's mode, first match wins (default run: one command per mode)
MODES = (
    "--resume",
    "--governor",
    "--mismatch",
    "--ring-control",
    "--ring-policy",
    "--init-from",
    "--friction-curriculum",
    "--deploy-time-s",
    "--deployment",
    "--mcap",
    "--plots",
    "--tension-csv",
    "--set",
)
# named by a page but added on another branch: a link to them may be dangling until it lands
_BESIDE = Path(sys.executable).with_name("torchrun")
TORCHRUN = shutil.which("torchrun") or (str(_BESIDE) if _BESIDE.exists() else None)
PENDING = {"docs/mcap-foxglove.md", "assets/foxglove/ring.json", "assets/foxglove/section.json"}


@dataclass
class Command:
    page: str
    line: int
    text: str
    module: str
    args: list[str]
    torchrun: list[str] = field(default_factory=list)

    @property
    def program(self) -> str:
        return self.module.removeprefix("train.commands.")

    def flag(self, name: str) -> str | None:
        return self.args[self.args.index(name) + 1] if name in self.args[:-1] else None

    @property
    def structure(self) -> str:
        return self.flag("--structure") or "section"

    @property
    def mode(self) -> tuple[str, str, str]:
        return (self.program, self.structure, next((m for m in MODES if m in self.args), ""))

    def outputs(self) -> list[str]:
        found = [self.flag(f) for f in OUTPUT_FLAGS]
        return [o for o in found if o]


def blocks(text: str):
    """(first line number, lines) of each indented or fenced code block of a markdown page."""
    lines = text.split("\n")
    out, i = [], 0
    while i < len(lines):
        if lines[i].lstrip().startswith("```"):
            j = i + 1
            while j < len(lines) and not lines[j].lstrip().startswith("```"):
                j += 1
            out.append((i + 2, [ln.strip() for ln in lines[i + 1 : j]]))
            i = j + 1
        elif lines[i].startswith("    ") and lines[i].strip() and (i == 0 or not lines[i - 1].strip()):
            j = i
            while j < len(lines) and (lines[j].startswith("    ") or not lines[j].strip()):
                j += 1
            out.append((i + 1, [ln.strip() for ln in lines[i:j]]))
            i = j
        else:
            i += 1
    return out


def parse(page: str, line: int, text: str) -> Command:
    words = shlex.split(text)
    torchrun = []
    if words[0] == "torchrun":
        m = words.index("-m")
        torchrun, module, args = words[1:m], words[m + 1], words[m + 2 :]
    elif words[0] == "python3":
        module, args = words[2], words[3:]
    else:
        assert words[0][6:] in PROGRAMS, f"{page}:{line}: no command {words[0]}"
        module, args = f"train.commands.truss_{words[0][6:]}", words[1:]
    assert (ROOT / (module.replace(".", "/") + ".py")).is_file(), f"{page}:{line}: no module {module}"
    return Command(page, line, text, module, args, torchrun)


@cache
def collect() -> tuple[Command, ...]:
    """Every command of the pages, in page order (README first)."""
    found = []
    for path in PAGES:
        page = path.relative_to(ROOT).as_posix()
        for first, lines in blocks(path.read_text()):
            k = 0
            while k < len(lines):
                start, joined = first + k, lines[k]
                while joined.endswith("\\") and k + 1 < len(lines):
                    k += 1
                    joined = joined[:-1].rstrip() + " " + lines[k]
                k += 1
                for part in joined.split(" && "):
                    part = part.strip()
                    if re.match(r"(truss-|python3 -m train\.commands\.|torchrun .*-m train\.commands\.)", part):
                        found.append(parse(page, start, part))
    return tuple(found)


def shrunk(cmd: Command) -> list[str]:
    """The command's arguments with its sizes shrunk (paths not yet placed)."""
    args = list(cmd.args)
    for i, a in enumerate(args[:-1]):
        if a in SHRINK:
            args[i + 1] = SHRINK[a]
        elif a == "--device" and args[i + 1].startswith("cuda"):
            args[i + 1] = "cpu"
        elif a == "--sizes" and cmd.program == "truss_bench":
            args[i + 1] = BENCH_SIZES[cmd.structure]
    if cmd.program == "truss_train" and "--resume" in args and "--iterations" in args:
        args[args.index("--iterations") + 1] = str(int(SHRINK["--iterations"]) + 1)
    for flag in ADDED.get(cmd.program, ()):
        if flag not in args and not ("--resume" in args or (flag == "--draws" and "--mismatch" not in args)):
            args += [flag, SHRINK[flag]]
    if cmd.program == "truss_bench":
        if "--sizes" not in args:
            args += ["--sizes", BENCH_SIZES[cmd.structure]]
        if cmd.structure == "training":
            if "--iterations" not in args:
                args += ["--iterations", "1"]
            args[args.index("--iterations") + 1] = "1"
    return args


def key(cmd: Command) -> tuple:
    return (cmd.module, tuple(cmd.torchrun), tuple(shrunk(cmd)))


@cache
def unique() -> tuple[Command, ...]:
    """The commands, identical shrunk ones once (the first in page order)."""
    seen, out = set(), []
    for c in collect():
        if key(c) not in seen:
            seen.add(key(c))
            out.append(c)
    return tuple(out)


def is_path(word: str) -> bool:
    return not word.startswith("-") and "=" not in word and ("/" in word or word.endswith(SUFFIXES))


def producer(path: str) -> Command | None:
    """The command whose output holds `path` (a relative path as a page writes it)."""
    for c in unique():
        for o in c.outputs():
            if path == o or path.startswith(o.rstrip("/") + "/"):
                return c
    return None


def inputs(cmd: Command) -> list[str]:
    outs = set(cmd.outputs())
    return [a for a in cmd.args if is_path(a) and a not in outs and not (ROOT / a).exists()]


def argv(cmd: Command, tmp: Path) -> list[str]:
    """The full command line: shrunk, its outputs and non-repository paths in `tmp`."""
    args = shrunk(cmd)
    placed = []
    for i, a in enumerate(args):
        if (i and args[i - 1] in OUTPUT_FLAGS) or (is_path(a) and not (ROOT / a).exists()):
            a = str(tmp / a)
        placed.append(a)
    if cmd.program == "truss_train" and "--out" not in args and "--resume" not in args:
        placed += ["--out", str(tmp / "runs" / f"auto-{cmd.line}")]
    head = [sys.executable, "-m", cmd.module]
    if cmd.torchrun:
        nproc = [w for w in cmd.torchrun if not w.startswith("--nproc_per_node")]
        head = [TORCHRUN, "--nproc_per_node=2", "--master_port=29543", *nproc, "-m", cmd.module]
    return head + placed


def is_slow(cmd: Command) -> bool:
    if cmd.torchrun:
        return True
    if cmd.page == "README.md":
        return False
    firsts = {}
    for c in unique():
        firsts.setdefault(c.mode, c)
    return firsts[cmd.mode] is not cmd


class Runs:
    """Runs the commands once each in one temporary directory, producers first."""

    def __init__(self, tmp: Path):
        self.tmp, self.done = tmp, {}

    def run(self, cmd: Command) -> subprocess.CompletedProcess:
        k = key(cmd)
        if k in self.done:
            return self.done[k]
        for path in inputs(cmd):
            made_by = producer(path)
            assert made_by is not None, (
                f"{cmd.page}:{cmd.line}: {path} is neither in the repository nor made by a command"
            )
            first = self.run(made_by)
            assert first.returncode == 0, f"{cmd.page}:{cmd.line} needs {made_by.page}:{made_by.line}, which failed"
        env = {
            **os.environ,
            "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]),
            "PYTHONUNBUFFERED": "1",
            "OMP_NUM_THREADS": "1",
        }
        line = argv(cmd, self.tmp)
        done = subprocess.run(line, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
        done.line = line
        self.done[k] = done
        return done


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return Runs(tmp_path_factory.mktemp("docs"))


def params():
    for c in unique():
        marks = [pytest.mark.slow] if is_slow(c) else []
        if c.torchrun:
            marks.append(pytest.mark.skipif(TORCHRUN is None, reason="no torchrun"))
        yield pytest.param(c, id=f"{c.page}:{c.line}:{c.program}", marks=marks)


@pytest.mark.parametrize("cmd", list(params()))
def test_the_command_runs_as_the_page_shows_it(cmd, runs):
    done = runs.run(cmd)
    assert done.returncode == 0, f"{cmd.text}\n{shlex.join(done.line)}\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
    for out in cmd.outputs():
        assert (runs.tmp / out).exists(), f"{cmd.text}: names {out}, which it did not write"
    if cmd.program == "truss_train" and cmd.flag("--out"):
        assert (runs.tmp / cmd.flag("--out") / "exported" / "policy.pt2").is_file()


def test_the_pages_show_commands_of_every_program():
    assert {c.program for c in collect()} >= {f"truss_{p}" for p in PROGRAMS}
    readme = [c for c in collect() if c.page == "README.md"]
    assert readme[0].text == "truss-train --case 3 --num-envs 1024 --iterations 250", "the README's first command"


def test_no_two_commands_write_the_same_output():
    owner = {}
    for c in unique():
        for o in c.outputs():
            assert o not in owner, f"{c.page}:{c.line} and {owner[o].page}:{owner[o].line} both write {o}"
            owner[o] = c


def test_every_input_a_page_names_is_in_the_repository_or_made_by_a_command():
    for c in unique():
        for path in inputs(c):
            assert producer(path) is not None, f"{c.page}:{c.line}: {path}"


@cache
def flags_of(module: str) -> set[str]:
    """The flags a command's --help lists (its subcommand's too, for truss-mcap)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    helps = [[]] + ([["summary"]] if module.endswith("truss_mcap") else [])
    text = ""
    for sub in helps:
        run = [sys.executable, "-m", module, *sub, "--help"]
        text += subprocess.run(run, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120).stdout
    return set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", text))


def test_the_readme_command_table_names_only_flags_of_its_commands():
    text = (ROOT / "README.md").read_text()
    rows = [ln for ln in text.split("\n") if ln.startswith("| `truss-")]
    assert len(rows) >= len(PROGRAMS)
    for row in rows:
        cell = row.split("|")[1] + "|".join(row.split("|")[2:])
        program = re.match(r"\| `truss-(\w+)", row).group(1)
        named = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", cell))
        assert named <= flags_of(f"train.commands.truss_{program}"), (
            program,
            named - flags_of(f"train.commands.truss_{program}"),
        )


SESSIONS = sorted((ROOT / "docs" / "sessions").glob("*.sh"))


@pytest.mark.parametrize("script", SESSIONS, ids=lambda p: p.name)
def test_a_session_script_parses_and_names_only_flags_of_its_commands(script):
    assert subprocess.run(["bash", "-n", str(script)], capture_output=True).returncode == 0
    text = re.sub(r"\\\n\s*", " ", script.read_text())
    calls = re.findall(r"python3 -m (train\.commands\.\w+)([^\n>|&;]*)", text)
    assert calls, script.name
    for module, rest in calls:
        named = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", rest))
        assert named <= flags_of(module), (script.name, module, named - flags_of(module))
    for path in re.findall(r"(?<![\w./$-])((?:assets|docs)/[\w./-]*\w)", text):
        assert (ROOT / path).exists(), (script.name, path)


def tracked_text_files():
    listed = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    for name in listed:
        path = ROOT / name
        if path.suffix in (".py", ".md", ".toml", ".sh") or name == ".ci/run":
            yield path


def test_every_docs_path_the_tree_names_exists():
    """`docs/...` in code, tests, assets, scripts and pages: a moved page leaves no reference behind."""
    missing = []
    for path in tracked_text_files():
        if not path.exists():
            continue
        for ref in re.findall(r"(?<![\w./-])(docs/[\w./{},-]*[\w/])", path.read_text()):
            ref = ref.rstrip("/")
            if "{" in ref or ref in PENDING or "<" in ref:
                continue
            # the ring record (and this test) name the page it came from, in the git history
            if ref == "docs/ring-results.md" and (path.parent.name == "results" or path == Path(__file__)):
                continue
            if not (ROOT / ref).exists():
                missing.append(f"{path.relative_to(ROOT)}: {ref}")
    assert not missing, "\n".join(missing)


def test_every_relative_link_of_a_page_exists():
    missing = []
    for page in [*PAGES, *sorted((ROOT / "docs" / "results").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if re.match(r"[a-z]+://", target):
                continue
            resolved = (page.parent / target).resolve()
            if resolved.relative_to(ROOT).as_posix() not in PENDING and not resolved.exists():
                missing.append(f"{page.relative_to(ROOT)}: {target}")
    assert not missing, "\n".join(missing)
