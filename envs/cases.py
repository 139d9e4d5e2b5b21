"""The training cases of the paper's Table 4 (assets/cases/caseN.toml) and the shared PPO settings.

A case file states the case exactly as the paper prints it; its optional [variant] table holds
the documented changes that make it train. `load_case(n)` applies them, `load_case(n,
paper_form=True)` does not. An optional [mismatch] table randomizes what differs between the
model and a real truss (envs/mismatch.py; none by default). Every key is validated
(kernels.configfile) before any work.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

from kernels.configfile import ASSETS_DIR, ConfigError, Field, check_value, read_toml, validate
from envs.actor import OUTPUTS
from envs.mismatch import MISMATCH_SCHEMA, Mismatch, from_table

CASES_DIR = ASSETS_DIR / "cases"
TRAIN_FILE = ASSETS_DIR / "train.toml"
CASE_NUMBERS = tuple(range(1, 10))

_NONNEG = Field(float, low=0.0)
_POS = Field(float, low=0.0, low_open=True)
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
        "r1": Field(float, low=0.0, **_OPT, default=0.0),
        "r2": Field(float, low=0.0, **_OPT, default=0.0),
        "t_switch_s": Field(float, low=0.0, **_OPT, default=1e9),
        "constant": Field(str, choices=("one", "indicator"), **_OPT, default="one"),
        "latch_velocity_weight": Field(float, low=0.0, **_OPT, default=0.0),
        # section env: an env still unlatched when a full episode ends pays the latch penalty at
        # this velocity (0: not charged); the ring env charges its own (envs/ring_env.py)
        "unlatched_velocity_rad_s": Field(float, low=0.0, **_OPT, default=0.0),
        "scale": _POS,
    },
    "actor": {
        "mean_output": Field(str, choices=OUTPUTS),
        "mean_scale": _POS,
        "std_output": Field(str, choices=OUTPUTS),
        "std_scale": _POS,
        "init_std": Field(float, low=0.0, low_open=True, **_OPT, default=None),
    },
    "observation": {
        "actor_time": Field(bool, **_OPT, default=False),
    },
    "mismatch": MISMATCH_SCHEMA,
}

TRAIN_SCHEMA = {
    "ppo": {
        "learning_rate": _POS, "schedule": Field(str, choices=("adaptive", "fixed")), "desired_kl": _POS,
        "num_learning_epochs": Field(int, low=1), "num_mini_batches": Field(int, low=1),
        "clip_param": _POS, "gamma": Field(float, low=0.0, high=1.0), "lam": Field(float, low=0.0, high=1.0),
        "entropy_coef": _NONNEG, "value_loss_coef": _POS, "max_grad_norm": _POS,
        "use_clipped_value_loss": Field(bool),
    },
    "runner": {
        "num_steps_per_env": Field(int, low=1), "eval_interval": Field(int, low=1),
        "save_interval": Field(int, low=1), "critic_hidden_dims": Field(list),
        "activation": Field(str, choices=("tanh", "elu", "relu")),
    },
    "curriculum": {"low_nms": _NONNEG, "high_nms": _NONNEG, "widen_iterations": Field(int, low=1),
                   "critic_friction": Field(bool)},
}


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
    data = read_toml(path)
    variant = data.pop("variant", {})
    if not isinstance(variant, dict):
        raise ConfigError(f"{path}: [variant] must be a table, got {variant!r}")
    note = variant.pop("note", None)
    if note is not None and not isinstance(note, str):
        raise ConfigError(f"{path}: variant.note must be a string, got {note!r}")
    # the variant's tables are checked against the same schema as the printed form
    validate(_merge({s: {} for s in CASE_SCHEMA}, variant), {s: {k: Field(f.kind, f.low, f.high, f.low_open,
             f.choices, required=False) for k, f in fs.items()} for s, fs in CASE_SCHEMA.items()},
             f"{path} [variant]")
    merged = data if paper_form or not variant else _merge(data, variant)
    v = validate(merged, CASE_SCHEMA, str(path))
    for key in ("q1", "q2"):
        if len(v["reward"][key]) != 2 or min(v["reward"][key]) < 0:
            raise ConfigError(f"{path}: reward.{key} must be two weights >= 0, got {v['reward'][key]!r}")
    tests = v["case"]["test_friction_nms"]
    if not tests or min(tests) < 0:
        raise ConfigError(f"{path}: case.test_friction_nms must be frictions >= 0, got {tests!r}")
    if v["case"]["cost"] == 3 and "q1" not in merged.get("reward", {}):
        raise ConfigError(f"{path}: cost 3 needs reward.q1, reward.q2, reward.r1, reward.r2, reward.t_switch_s")
    return Case(number=v["case"]["number"], cost=v["case"]["cost"], friction_nms=v["case"]["friction_nms"],
                test_friction_nms=tests, reward=v["reward"], actor=v["actor"], observation=v["observation"],
                trained_as=v["case"]["trained_as"], paper_form=paper_form or not variant,
                variant_note=None if (paper_form or not variant) else note, source=str(path), raw=merged,
                mismatch=from_table(merged.get("mismatch"), str(path)))


def load_case(number, paper_form: bool = False) -> Case:
    return load_case_file(case_path(number), paper_form)


def load_train_settings(path: str | Path = TRAIN_FILE, overrides: dict | None = None) -> dict:
    data = read_toml(path)
    if overrides:
        data = _merge(data, overrides)
    v = validate(data, TRAIN_SCHEMA, str(path))
    c = v["curriculum"]
    if c["low_nms"] > c["high_nms"]:
        raise ConfigError(f"{path}: curriculum.low_nms must be <= curriculum.high_nms, got {c['low_nms']!r}")
    dims = v["runner"]["critic_hidden_dims"]
    if not dims or any(d < 1 or d != int(d) for d in dims):
        raise ConfigError(f"{path}: runner.critic_hidden_dims must be positive integers, got {dims!r}")
    v["runner"]["critic_hidden_dims"] = [int(d) for d in dims]
    return v


__all__ = ["Case", "ConfigError", "load_case", "load_case_file", "load_train_settings", "check_value"]
