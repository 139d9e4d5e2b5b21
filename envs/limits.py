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


def ring_substeps() -> int:
    """assets/ring.toml's RK4 substeps per control period, read without kernels.ring (which loads
    Warp), so that a ring command checks its frictions (kernels.bounds.check_friction) first."""
    from kernels.bounds import check_substeps
    from kernels.configfile import RING_FILE, ConfigError, read_toml

    substeps = read_toml(RING_FILE).get("integration", {}).get("substeps")
    try:
        check_substeps(substeps, "integration.substeps")
    except ValueError as err:
        raise ConfigError(f"{RING_FILE}: {err}") from None
    return substeps


# What differs from ring to ring (envs.ring_control.RingRandomization, truss-eval's ensemble flags):
# a friction per ring up to 0.1 N m s (the integrator's bound, with the ring's substeps and damper,
# is checked beside it), a factor per hinge 1 +- s with s < 1 (the factor stays > 0), the real
# cable's mu_p up to 10 times the design's (and at most kernels.bounds.MAX_CAPSTAN_MU).
RING_FRICTION_MAX_NMS = 0.1
CAPSTAN_MU_SCALE_MAX = 10.0


def check_ring_draws(
    friction_nms,
    hinge_scatter,
    capstan_mu_scale,
    names=("rings.friction_nms", "rings.hinge_scatter", "rings.capstan_mu_scale"),
) -> None:
    """ConfigError naming the first of `names` (the keys or flags the values came from) whose
    range is out of bounds: friction_nms and capstan_mu_scale [low, high], hinge_scatter s."""
    import math

    from kernels.configfile import ConfigError

    lo, hi = friction_nms
    if not (0.0 <= lo <= hi <= RING_FRICTION_MAX_NMS):
        raise ConfigError(
            f"{names[0]} must be [low, high] with 0 <= low <= high <= {RING_FRICTION_MAX_NMS:g} N m s, "
            f"got {list(friction_nms)}"
        )
    if not (isinstance(hinge_scatter, (int, float)) and math.isfinite(hinge_scatter) and 0.0 <= hinge_scatter < 1.0):
        raise ConfigError(f"{names[1]} must lie in [0, 1), got {hinge_scatter!r}")
    lo, hi = capstan_mu_scale
    if not (0.0 <= lo <= hi <= CAPSTAN_MU_SCALE_MAX):
        raise ConfigError(
            f"{names[2]} must be [low, high] with 0 <= low <= high <= {CAPSTAN_MU_SCALE_MAX:g}, "
            f"got {list(capstan_mu_scale)}"
        )
