"""The training cases of the paper's Table 4 (assets/cases/caseN.toml) and the shared PPO settings.

A case file states the case exactly as the paper prints it; its optional [variant] table holds
the documented changes that make it train. `load_case(n)` applies them, `load_case(n,
paper_form=True)` does not. An optional [mismatch] table randomizes what differs between the
model and a real truss (envs/mismatch.py; none by default). An optional [tracking] table makes
the actor's command a residual over the model-based tracking law (envs/controllers/tracking.py). An optional
[selection] table chooses a section run's best policy over seeded mismatch draws. Optional
[ppo] and [runner] tables set keys of assets/train.toml's tables for this case
(`load_train_settings(case=...)`; --set still overrides them). Every key is validated
(kernels.configfile) before any work.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from envs.actor import OUTPUTS
from envs.controllers.tracking import TRACKING_SCHEMA, TrackingSettings, settings_from_table
from envs.episodes import EPISODE_ENDS
from envs.limits import (  # noqa: F401  (envs.cases' names of them, as before)
    ACTOR_SCALE_MAX,
    CASE_NUMBERS,
    HIDDEN_DIM_MAX,
    HIDDEN_LAYERS_MAX,
    ITERATIONS_MAX,
    SCALE_RANGE,
    STEPS_PER_ENV_MAX,
    WEIGHT_MAX,
    friction_limit_nms,
)
from envs.mismatch import (
    MISMATCH_SCHEMA,
    SELECTION_SCHEMA,
    Mismatch,
    Selection,
    check_friction_draws,
    from_table,
    selection_from_table,
)
from kernels.configfile import ASSETS_DIR, ConfigError, Field, check_value, read_toml, validate

CASES_DIR = ASSETS_DIR / "cases"
TRAIN_FILE = ASSETS_DIR / "train.toml"

# The bounds on what a case, train.toml or a flag may ask for: envs/limits.py (no torch there: the
# commands check their flags against them before torch loads).

_NONNEG = Field(float, low=0.0)
_POS = Field(float, low=0.0, low_open=True)
_WEIGHT = Field(float, low=0.0, high=WEIGHT_MAX)
_ACTOR_SCALE = Field(float, low=0.0, high=ACTOR_SCALE_MAX, low_open=True)
_OPT = dict(required=False)

CASE_SCHEMA = {
    "case": {
        "number": Field(int, choices=CASE_NUMBERS),
        "cost": Field(int, choices=(1, 2, 3)),
        "friction_nms": _NONNEG,
        "test_friction_nms": Field(list),
        "trained_as": Field(int, choices=CASE_NUMBERS, **_OPT),
    },
    "reward": {
        "q1": Field(list, **_OPT, default=[0.0, 0.0]),
        "q2": Field(list, **_OPT, default=[0.0, 0.0]),
        "r1": Field(float, low=0.0, high=WEIGHT_MAX, **_OPT, default=0.0),
        "r2": Field(float, low=0.0, high=WEIGHT_MAX, **_OPT, default=0.0),
        "t_switch_s": Field(float, low=0.0, **_OPT, default=1e9),
        "constant": Field(str, choices=("one", "indicator"), **_OPT, default="one"),
        "latch_velocity_weight": Field(float, low=0.0, high=WEIGHT_MAX, **_OPT, default=0.0),
        # section env: an env still unlatched when a full episode ends pays the latch penalty at
        # this velocity (0: not charged); the ring env charges its own (envs/ring_env.py)
        "unlatched_velocity_rad_s": Field(float, low=0.0, high=100.0, **_OPT, default=0.0),
        "scale": Field(float, low=SCALE_RANGE[0], high=SCALE_RANGE[1]),
    },
    "actor": {
        "mean_output": Field(str, choices=OUTPUTS),
        "mean_scale": _ACTOR_SCALE,
        "std_output": Field(str, choices=OUTPUTS),
        "std_scale": _ACTOR_SCALE,
        "init_std": Field(float, low=0.0, high=ACTOR_SCALE_MAX, low_open=True, **_OPT, default=None),
    },
    "observation": {
        "actor_time": Field(bool, **_OPT, default=False),
    },
    "mismatch": MISMATCH_SCHEMA,
    "tracking": TRACKING_SCHEMA,
    "selection": SELECTION_SCHEMA,
}

# How a PPO iteration runs (train/ppo/runner.py): "rsl-rl", rsl-rl's own; "device", the same
# iteration with its numbers on the device and, on CUDA, in CUDA graphs (train/ppo/device_loop.py);
# "auto", the device learner on CUDA and rsl-rl's on the CPU.
LEARNERS = ("auto", "device", "rsl-rl")

TRAIN_SCHEMA = {
    "ppo": {
        "learning_rate": Field(float, low=0.0, high=1.0, low_open=True),
        "schedule": Field(str, choices=("adaptive", "fixed")),
        "desired_kl": Field(float, low=0.0, high=1.0, low_open=True),
        "num_learning_epochs": Field(int, low=1, high=1000),
        "num_mini_batches": Field(int, low=1, high=1_000_000),  # and at most the samples (train.ppo.run_config)
        "clip_param": Field(float, low=0.0, high=10.0, low_open=True),
        "gamma": Field(float, low=0.0, high=1.0),
        "lam": Field(float, low=0.0, high=1.0),
        "entropy_coef": Field(float, low=0.0, high=100.0),
        "value_loss_coef": Field(float, low=0.0, high=1000.0, low_open=True),
        "max_grad_norm": Field(float, low=0.0, high=1e6, low_open=True),
        "use_clipped_value_loss": Field(bool),
    },
    "runner": {
        "num_steps_per_env": Field(int, low=1, high=STEPS_PER_ENV_MAX),
        "eval_interval": Field(int, low=1, high=ITERATIONS_MAX),
        "eval_worker_iterations": Field(int, low=0, high=ITERATIONS_MAX, required=False, default=0),
        # a run.json written before the key existed trained with every episode's end a time-out
        "episode_end": Field(str, choices=EPISODE_ENDS, required=False, default="time_out"),
        # a run.json written before the key existed trained with rsl-rl's own iteration
        "learner": Field(str, choices=LEARNERS, required=False, default="rsl-rl"),
        "cuda_graphs": Field(bool, required=False, default=True),
        "save_interval": Field(int, low=1, high=ITERATIONS_MAX),
        "critic_hidden_dims": Field(list),
        "activation": Field(str, choices=("tanh", "elu", "relu")),
    },
    "curriculum": {
        "low_nms": _NONNEG,
        "high_nms": _NONNEG,
        "widen_iterations": Field(int, low=1, high=ITERATIONS_MAX),
        "critic_friction": Field(bool),
    },
}

# A case file's [ppo] and [runner]: any keys of train.toml's tables of those names, none required.
TRAIN_TABLES_IN_CASE = ("ppo", "runner")
CASE_SCHEMA.update(
    {
        t: {k: Field(f.kind, f.low, f.high, f.low_open, f.choices, required=False) for k, f in TRAIN_SCHEMA[t].items()}
        for t in TRAIN_TABLES_IN_CASE
    }
)


def read_config(path: str | Path) -> dict:
    """read_toml (kernels.configfile): a file that is not UTF-8 text (binary, UTF-16) named in one line."""
    return read_toml(path)


@dataclass
class Case:
    number: int
    cost: int
    friction_nms: float
    test_friction_nms: list
    reward: dict
    actor: dict
    observation: dict
    trained_as: int | None = None
    paper_form: bool = False
    variant_note: str | None = None
    source: str = ""
    raw: dict = field(default_factory=dict)
    mismatch: Mismatch = field(default_factory=Mismatch)  # the [mismatch] table's draws (none by default)
    train_settings: dict = field(default_factory=dict)  # its [ppo] / [runner] keys over assets/train.toml's
    tracking: TrackingSettings = field(default_factory=TrackingSettings)  # a residual's law (none by default)
    selection: Selection = field(default_factory=Selection)  # the draws that choose the best policy (none)

    @property
    def training_case(self) -> int:
        return self.trained_as or self.number


def case_path(number) -> Path:
    if isinstance(number, bool) or not isinstance(number, int) or number not in CASE_NUMBERS:
        raise ConfigError(f"unknown case {number!r} (known: {', '.join(map(str, CASE_NUMBERS))})")
    return CASES_DIR / f"case{number}.toml"


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for section, table in over.items():
        out.setdefault(section, {}).update(table)
    return out


def load_case_file(path: str | Path, paper_form: bool = False) -> Case:
    path = Path(path)
    data = read_config(path)
    variant = data.pop("variant", {})
    if not isinstance(variant, dict):
        raise ConfigError(f"{path}: [variant] must be a table, got {variant!r}")
    note = variant.pop("note", None)
    if note is not None and not isinstance(note, str):
        raise ConfigError(f"{path}: variant.note must be a string, got {note!r}")
    # the variant's tables are checked against the same schema as the printed form
    validate(
        _merge({s: {} for s in CASE_SCHEMA}, variant),
        {
            s: {k: Field(f.kind, f.low, f.high, f.low_open, f.choices, required=False) for k, f in fs.items()}
            for s, fs in CASE_SCHEMA.items()
        },
        f"{path} [variant]",
    )
    merged = data if paper_form or not variant else _merge(data, variant)
    return case_from_table(merged, str(path), paper_form or not variant, None if (paper_form or not variant) else note)


def case_from_table(merged: dict, source: str, paper_form: bool, variant_note: str | None) -> Case:
    """A case from its tables with the variant applied (a run.json's "case"), every value checked."""
    if not isinstance(merged, dict):
        raise ConfigError(f"{source}: a case must be a table of tables, got {merged!r}")
    v = validate(merged, CASE_SCHEMA, source)
    for key in ("q1", "q2"):
        if len(v["reward"][key]) != 2 or min(v["reward"][key]) < 0 or max(v["reward"][key]) > WEIGHT_MAX:
            raise ConfigError(
                f"{source}: reward.{key} must be two weights in [0, {WEIGHT_MAX:g}], got {v['reward'][key]!r}"
            )
    tests = v["case"]["test_friction_nms"]
    if not tests or min(tests) < 0:
        raise ConfigError(f"{source}: case.test_friction_nms must be frictions >= 0, got {tests!r}")
    check_frictions(source, ("case.friction_nms", [v["case"]["friction_nms"]]), ("case.test_friction_nms", tests))
    mismatch = from_table(merged.get("mismatch"), source)
    # the case's frictions with the [mismatch] table's hinge factors (a range's own end: from_table)
    check_friction_draws(
        dataclasses.replace(mismatch, friction_nms=None),
        [v["case"]["friction_nms"], *tests],
        f"{source}: case.friction_nms and case.test_friction_nms",
    )
    if v["case"]["cost"] == 3 and "q1" not in merged.get("reward", {}):
        raise ConfigError(f"{source}: cost 3 needs reward.q1, reward.q2, reward.r1, reward.r2, reward.t_switch_s")
    actor = v["actor"]
    if (
        actor["init_std"] is not None
        and actor["std_output"] == "tanh_scaled"
        and actor["init_std"] >= 2 * actor["std_scale"]
    ):
        raise ConfigError(
            f"{source}: actor.init_std must lie inside the std head's range (0, 2 x std_scale = "
            f"{2 * actor['std_scale']:g}), got {actor['init_std']!r}"
        )
    return Case(
        number=v["case"]["number"],
        cost=v["case"]["cost"],
        friction_nms=v["case"]["friction_nms"],
        test_friction_nms=tests,
        reward=v["reward"],
        actor=v["actor"],
        observation=v["observation"],
        trained_as=v["case"]["trained_as"],
        paper_form=paper_form,
        variant_note=variant_note,
        source=source,
        raw=copy.deepcopy(merged),
        mismatch=mismatch,
        train_settings={t: dict(merged[t]) for t in TRAIN_TABLES_IN_CASE if merged.get(t)},
        tracking=settings_from_table(merged.get("tracking"), v["tracking"], source),
        selection=selection_from_table(merged.get("selection"), v["selection"], source),
    )


def check_frictions(source: str, *named) -> None:
    """ConfigError naming the first (name, values) pair with a friction above friction_limit_nms."""
    limit = friction_limit_nms()
    for name, values in named:
        for value in values:
            if value > limit:
                raise ConfigError(
                    f"{source}: {name} must be <= {limit:.4g} N m s (above it one RK4 step of the "
                    f"hinge is unstable), got {value!r}"
                )


def load_case(number, paper_form: bool = False) -> Case:
    return load_case_file(case_path(number), paper_form)


def load_train_settings(path: str | Path = TRAIN_FILE, overrides: dict | None = None, case: Case | None = None) -> dict:
    """train.toml's tables, then the case file's [ppo] / [runner] keys over them (if a case is
    given), then `overrides` (--set) over both; every value checked."""
    data = read_config(path)
    if case is not None and case.train_settings:
        data = _merge(data, case.train_settings)
        check_train_settings(data, case.source)  # what the case file sets is refused naming the case file
    if overrides:
        data = _merge(data, overrides)
    return check_train_settings(data, str(path))


def check_train_settings(data: dict, source: str) -> dict:
    """train.toml's tables (or a run.json's "settings"), every value checked."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the training settings must be a table of tables, got {data!r}")
    v = validate(data, TRAIN_SCHEMA, source)
    c = v["curriculum"]
    check_frictions(source, ("curriculum.low_nms", [c["low_nms"]]), ("curriculum.high_nms", [c["high_nms"]]))
    if c["low_nms"] > c["high_nms"]:
        raise ConfigError(f"{source}: curriculum.low_nms must be <= curriculum.high_nms, got {c['low_nms']!r}")
    dims = v["runner"]["critic_hidden_dims"]
    if not 1 <= len(dims) <= HIDDEN_LAYERS_MAX or any(d < 1 or d > HIDDEN_DIM_MAX or d != int(d) for d in dims):
        raise ConfigError(
            f"{source}: runner.critic_hidden_dims must be 1 to {HIDDEN_LAYERS_MAX} integers in "
            f"[1, {HIDDEN_DIM_MAX}], got {dims!r}"
        )
    v["runner"]["critic_hidden_dims"] = [int(d) for d in dims]
    return v


__all__ = [
    "Case",
    "ConfigError",
    "case_from_table",
    "check_train_settings",
    "load_case",
    "load_case_file",
    "load_train_settings",
    "check_value",
    "friction_limit_nms",
]
