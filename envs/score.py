"""The one score of a deployment, section or ring (docs/model.md, the success criterion): <= 1
exactly when every section latches within t_d +- 0.5 s (and, for cost 3, at no more than
0.1 rad/s); lower is better. numpy only: the open-loop search (truss-search) scores with it
without torch.
"""

from __future__ import annotations

import math

import numpy as np

# Success, for the cost-3 cases: latch within t_d +- 0.5 s at no more than 0.1 rad/s.
SUCCESS_TIME_TOL_S = 0.5
SUCCESS_VELOCITY_RAD_S = 0.1

# a deployment in which a section never latches scores this plus how far the unlatched sections
# stopped short of straight [rad]: worse than any that latches (a 40 rad/s whip scores 400)
UNLATCHED_SCORE = 1000.0


def latched_scores(t_latch_s, v_latch_rad_s, cost: int, deploy_time_s: float) -> np.ndarray:
    """Per latched section (any shape): <= 1 exactly when it meets the success criterion.

    Cost 3: the larger of |t_latch - t_d| / 0.5 s and v_latch / 0.1 rad/s. Costs 1 and 2 (no
    velocity limit): |t_latch - t_d| / 0.5 s while that misses the deadline; once it is met, the
    gentler latch is the better one: v_latch / (v_latch + 1 rad/s), below 1."""
    timing = np.abs(np.asarray(t_latch_s) - deploy_time_s) / SUCCESS_TIME_TOL_S
    v = np.asarray(v_latch_rad_s)
    if cost == 3:
        return np.maximum(timing, v / SUCCESS_VELOCITY_RAD_S)
    return np.where(timing > 1.0, timing, v / (v + 1.0))


def deployment_score(d, cost: int, deploy_time_s: float) -> float:
    """The score of d (an envs.evaluate.Deployment), used to keep the best policy: with every
    section latched, the worst section's latched_scores; otherwise UNLATCHED_SCORE plus how far
    the unlatched sections stopped short of straight in total [rad]."""
    if not d.latched.all():
        return UNLATCHED_SCORE + float(np.sum(math.pi - d.phi_rad[-1][~d.latched]))
    return float(np.max(latched_scores(d.t_latch_s, d.latch_velocity_rad_s, cost, deploy_time_s)))
