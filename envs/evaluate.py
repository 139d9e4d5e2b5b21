"""Deterministic evaluation of a controller on the section or the ring: one env per friction, one
full episode, and the one record and score of a deployment.

A controller maps (observation, t_s) -- the env's TensorDict and the time since the deployment
started, per env -- to the env's action [envs, actions]: a section's normalized command a
(u = u_max clip(a, 0, 1)), a ring's motor commands. The same loop (run_episodes) evaluates both.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from envs.cases import Case
from envs.score import SUCCESS_TIME_TOL_S, SUCCESS_VELOCITY_RAD_S, deployment_score
from envs.section_env import SectionDeployEnv


@dataclass
class Deployment:
    """One evaluated episode at one friction: a section (N = 1) or a ring of N sections.
    Per-section arrays (N,) are NaN where the section did not latch."""

    friction_nms: float
    t_latch_s: np.ndarray
    latch_velocity_rad_s: np.ndarray
    latch_group: np.ndarray
    episode_return: float  # unscaled reward sum (a ring's: the per-section mean)
    t_s: np.ndarray  # (steps + 1,)
    phi_rad: np.ndarray  # (steps + 1, N)
    phidot_rad_s: np.ndarray
    command: np.ndarray  # (steps, M) over the step ending at t_s[k + 1]: the hinge torque [N m], or motor commands
    tension_n: np.ndarray  # (steps, N) arriving at each section's top pulley; (steps, 0) for the section
    reward: np.ndarray  # (steps,) unscaled
    actuator_work_j: float  # the section's three hinge torques, sum u (2 dphi + dpsi); the ring's motors
    success: bool = False

    @property
    def latched(self) -> np.ndarray:
        return np.isfinite(self.t_latch_s)

    def figures(self) -> dict:
        """Deployment time (the last latch), spreads and the worst section (the fastest latch)."""
        lat = self.latched
        out = {
            "friction_nms": self.friction_nms,
            "sections": int(lat.size),
            "sections_latched": int(lat.sum()),
            "latched": bool(lat.all()),
            "t_latch_s": math.nan,
            "first_latch_s": math.nan,
            "latch_time_spread_s": math.nan,
            "latch_velocity_rad_s": math.nan,
            "worst_section": None,
            "mean_latch_velocity_rad_s": math.nan,
            "latch_velocity_spread_rad_s": math.nan,
            "peak_tension_n": float(self.tension_n.max()) if self.tension_n.size else 0.0,
            "motor_work_j": self.actuator_work_j,
            "episode_return": self.episode_return,
            "success": self.success,
        }
        if lat.any():
            t, v = self.t_latch_s[lat], self.latch_velocity_rad_s[lat]
            worst = int(np.flatnonzero(lat)[np.argmax(v)])
            out.update(
                t_latch_s=float(t.max()),
                first_latch_s=float(t.min()),
                latch_time_spread_s=float(np.ptp(t)),
                latch_velocity_rad_s=float(v.max()),
                worst_section=worst,
                mean_latch_velocity_rad_s=float(v.mean()),
                latch_velocity_spread_rad_s=float(np.ptp(v)),
            )
        return out

    def summary(self) -> dict:
        """figures() and the per-section record (None where a section did not latch)."""
        col = lambda a: [None if not math.isfinite(x) else float(x) for x in a]  # noqa: E731
        return {
            **self.figures(),
            "per_section": {
                "t_latch_s": col(self.t_latch_s),
                "latch_velocity_rad_s": col(self.latch_velocity_rad_s),
                "latch_group": [int(g) for g in self.latch_group],
                "final_phi_rad": [float(x) for x in self.phi_rad[-1]],
            },
        }


@torch.no_grad()
def run_episodes(env, controller, frictions_nms, cost: int, deploy_time_s: float, on_step=None) -> list[Deployment]:
    """One deterministic episode of every env of `env` (a SectionDeployEnv or RingDeployEnv made
    with auto_reset=False), env i labelled frictions_nms[i]. `on_step(frame)` (an envs.frames.StepFrame
    of every env, `env.step_frame(k, reward)`) is called at t = 0 and after every control step (reward:
    unscaled, over the envs), as it runs."""
    r, steps = env.num_envs, env.max_episode_length
    phi0, phidot0 = env.section_state()
    n = phi0.shape[1]
    phi, phidot = np.empty((steps + 1, r, n)), np.empty((steps + 1, r, n))
    command, tension, reward = None, None, np.empty((steps, r))
    phi[0], phidot[0] = phi0, phidot0
    obs = env.get_observations()
    if on_step:
        on_step(env.step_frame(0))
    for k in range(steps):
        action = controller(obs, env.t_s)
        obs, rew, _, _ = env.step(action.reshape(r, env.num_actions))
        reward[k] = rew.cpu().numpy() / env.reward_scale
        applied, arriving = env.applied()
        if command is None:
            command = np.empty((steps, r, applied.shape[1]))
            tension = np.empty((steps, r, arriving.shape[1]))
        command[k], tension[k] = applied, arriving
        phi[k + 1], phidot[k + 1] = env.section_state()
        if on_step:
            on_step(env.step_frame(k + 1, reward[k]))
    return deployments_of(env, frictions_nms, cost, deploy_time_s, phi, phidot, command, tension, reward)


def deployments_of(
    env, frictions_nms, cost: int, deploy_time_s: float, phi, phidot, command, tension, reward
) -> list[Deployment]:
    """The Deployment of every env of an episode that ended now, from its records (float64):
    phi and phidot (steps + 1, envs, N), command (steps, envs, M), tension (steps, envs, N or 0),
    the unscaled reward (steps, envs)."""
    _, t_latch, v_latch, group = env.latch_record()
    work = env.actuator_work_j(phi, command)
    t = np.arange(phi.shape[0]) * env.dt
    out = []
    for i, c in enumerate(frictions_nms):
        d = Deployment(
            float(c),
            t_latch[i],
            v_latch[i],
            group[i].copy(),
            float(reward[:, i].sum()),
            t,
            phi[:, i].copy(),
            phidot[:, i].copy(),
            command[:, i].copy(),
            tension[:, i].copy(),
            reward[:, i].copy(),
            float(work[i]),
        )
        d.success = deployment_score(d, cost, deploy_time_s) <= 1.0
        out.append(d)
    return out


def evaluation_env(
    case: Case, frictions_nms, device="cpu", geometry=None, phi0_rad=None, graph_safe: bool = False
) -> SectionDeployEnv:
    """The env of `evaluate`: one section per friction, its case's [mismatch] drawn from the env's
    fixed seed, except a friction range (each env runs at the friction it is labelled with)."""
    mismatch = getattr(case, "mismatch", None)
    if mismatch is not None and mismatch.friction_nms is not None:
        mismatch = dataclasses.replace(mismatch, friction_nms=None)
    return SectionDeployEnv(
        case,
        len(frictions_nms),
        device=device,
        geometry=geometry,
        friction_nms=[float(c) for c in frictions_nms],
        phi0_range_rad=None if phi0_rad is None else (phi0_rad, phi0_rad),
        auto_reset=False,
        mismatch=mismatch,
        graph_safe=graph_safe,
    )


def evaluate(
    controller, case: Case, frictions_nms, device="cpu", geometry=None, phi0_rad=None, on_step=None
) -> list[Deployment]:
    """One deterministic section episode per friction (run_episodes), on the case's structure: its
    [mismatch] table applies (drawn from the env's fixed seed, noise included), except a friction
    range: each env runs at the friction it is labelled with."""
    frictions = [float(c) for c in frictions_nms]
    env = evaluation_env(case, frictions, device, geometry, phi0_rad)
    return run_episodes(env, controller, frictions, case.cost, env.geometry.deploy_time_s, on_step)


# --- evaluation over random draws of the model-to-real mismatches ---------------------------------
@dataclass
class DrawResults:
    """One deployment per random draw of a mismatch (envs/mismatch.py), arrays over the draws."""

    mismatch: object  # envs.mismatch.Mismatch
    seed: int
    latched: np.ndarray
    t_latch_s: np.ndarray  # nan where it never latched
    latch_velocity_rad_s: np.ndarray  # nan where it never latched
    phi_end_rad: np.ndarray  # the fold angle at the episode's end (phi_d once latched)
    parameters: dict  # what each draw drew: name -> array over the draws (or (draws, k))

    def success(
        self,
        time_tol_s: float = SUCCESS_TIME_TOL_S,
        velocity_rad_s: float = SUCCESS_VELOCITY_RAD_S,
        deploy_time_s: float = 10.0,
    ) -> np.ndarray:
        t = np.where(self.latched, self.t_latch_s, np.inf)
        v = np.where(self.latched, self.latch_velocity_rad_s, np.inf)
        return self.latched & (np.abs(t - deploy_time_s) <= time_tol_s) & (v <= velocity_rad_s)


@torch.no_grad()
def evaluate_draws(
    controller, case: Case, mismatch, draws: int = 1000, seed: int = 0, device="cpu", geometry=None
) -> DrawResults:
    """One episode per draw, all draws in one batch of envs seeded with `seed`.

    `controller(obs)` maps the measured observation [draws, 3] = (phi_rad, phidot_rad_s, t_s) to
    the hinge torque [N m] it asks for, shape [draws] (the env delivers u_max clip(torque / u_max,
    0, 1), scaled and delayed as the draw says); a controller with a `reset(env)` method is given
    the env before the first step (a baseline that is told the true friction reads it there).
    """
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        raise ValueError(f"draws must be an integer >= 1, got {draws!r}")
    env = SectionDeployEnv(
        case, draws, device=device, seed=seed, geometry=geometry, mismatch=mismatch, auto_reset=False
    )
    g = env.geometry
    parameters = {
        "friction_nms": env.friction.cpu().numpy().copy(),
        "hinge_friction_nms": env.hinge_friction_nms().cpu().numpy(),
        "phi0_rad": env.phi0.cpu().numpy().copy(),
    }
    if env.draws is not None:
        parameters.update({k: v.cpu().numpy().copy() for k, v in env.draws.state_dict().items()})
    if hasattr(controller, "reset"):
        controller.reset(env)
    t_latch = np.full(draws, math.nan)
    v_latch = np.full(draws, math.nan)
    for _ in range(env.max_episode_length):
        phi, phidot = env.measured()
        obs = torch.stack([phi, phidot, env.t_s], dim=-1)
        torque = controller(obs).reshape(draws)
        env.step((torque / g.u_max_nm).reshape(draws, 1))
    latched = env.latched_i32.cpu().numpy() != 0
    t_latch[latched] = env.t_latch.cpu().numpy()[latched]
    v_latch[latched] = env.v_latch.cpu().numpy()[latched]
    return DrawResults(mismatch, seed, latched, t_latch, v_latch, env.phi.cpu().numpy().copy(), parameters)
