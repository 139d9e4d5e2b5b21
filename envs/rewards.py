"""The paper's three cost functions, as rewards to maximize (docs/model.md sections 3.3-3.4).

All inputs are per-env tensors after the control step: t_s is the time at the end of the step,
latched says phi has reached phi_d, u_n = u / u_max is the normalized torque that was applied.
"""

from __future__ import annotations

import torch


def violated(t_s, latched, deploy_time_s):
    """Late (t > t_d and not latched) or early (t <= t_d and latched)."""
    late = (t_s > deploy_time_s) & ~latched
    early = (t_s <= deploy_time_s) & latched
    return late | early


def indicator(t_s, latched, deploy_time_s):
    """Cost 1: +1 while the deadline is kept, -1 while it is violated."""
    return 1.0 - 2.0 * violated(t_s, latched, deploy_time_s).float()


def parabolic_reference(t_s, phi0_rad, phi_d_rad, deploy_time_s):
    """The paper's reference: parabolic angular velocity, from phi0 at rest to phi_d at rest at t_d."""
    s = torch.clamp(t_s / deploy_time_s, max=1.0)
    span = phi_d_rad - phi0_rad
    return phi0_rad + span * (3 * s * s - 2 * s * s * s), 6 * span * s * (1 - s) / deploy_time_s


def cost1(t_s, latched, u_n, deploy_time_s, **_):
    return indicator(t_s, latched, deploy_time_s)


def cost2(t_s, latched, u_n, deploy_time_s, r1, **_):
    return indicator(t_s, latched, deploy_time_s) - r1 * u_n * u_n


def cost3(
    t_s, latched, u_n, deploy_time_s, phi, phidot, phi0_rad, phi_d_rad, q1, q2, r1, r2, t_switch_s, constant, **_
):
    """1 - e^T Q e - R u_n^2 with e the error to the parabolic reference; Q, R switch at t_p.

    constant = "one" is the paper's printed form; "indicator" replaces the +1 by Cost 1's +-1;
    "none" drops it (the ring controller's reward, where latch times are charged directly).
    """
    phi_ref, phidot_ref = parabolic_reference(t_s, phi0_rad, phi_d_rad, deploy_time_s)
    e_phi, e_phidot = phi - phi_ref, phidot - phidot_ref
    after = t_s > t_switch_s
    q_phi = torch.where(after, q2[0], q1[0])
    q_phidot = torch.where(after, q2[1], q1[1])
    r = torch.where(after, r2, r1)
    if constant == "indicator":
        base = indicator(t_s, latched, deploy_time_s)
    else:
        base = torch.full_like(t_s, 1.0 if constant == "one" else 0.0)
    return base - q_phi * e_phi * e_phi - q_phidot * e_phidot * e_phidot - r * u_n * u_n


def latch_penalty(just_latched, latch_velocity_rad_s, weight):
    """A one-off -w v_latch^2 at the step that latches (a documented variant, not in the paper)."""
    return -weight * just_latched.float() * latch_velocity_rad_s * latch_velocity_rad_s


COSTS = {1: cost1, 2: cost2, 3: cost3}
