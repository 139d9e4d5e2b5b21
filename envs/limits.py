"""The bounds on what a case, train.toml or a flag may ask for, without torch or Warp: truss-train
checks its flags against them before either loads (envs/cases.py applies them to the files)."""

from __future__ import annotations

CASE_NUMBERS = tuple(range(1, 10))

# Where the model holds and float32 training stays finite (a typo such as 1e308 is refused naming
# the key, not trained on as NaN).
# Friction: at most kernels.bounds.max_friction_nms (where one RK4 substep of the hinge is stable,
# 0.0056 N m s at section.toml's one substep per control period; docs/integrator-bounds.md),
# checked in case_from_table and check_train_settings (it depends on section.toml).
# Reward weights: the cases use up to 8 (Q, R) and 1000 (latch velocity); 1e6 x the largest
# squared error (pi^2, a few (rad/s)^2) x scale 1e3 x 300 steps keeps returns near 1e13, finite in float32.
WEIGHT_MAX = 1e6
SCALE_RANGE = (1e-6, 1e3)
# The command a is clipped to [0, 1]: a mean or std head spanning more than (0, 20) only saturates.
ACTOR_SCALE_MAX = 10.0
STEPS_PER_ENV_MAX = 10_000  # an episode is 300 control steps
HIDDEN_DIM_MAX, HIDDEN_LAYERS_MAX = 4096, 16
ITERATIONS_MAX = 10_000_000


def friction_limit_nms() -> float:
    """The largest hinge friction [N m s] the section integrator holds for (assets/section.toml's substeps)."""
    from kernels.bounds import max_friction_nms
    from kernels.geometry import load_section

    return float(max_friction_nms(load_section()))
