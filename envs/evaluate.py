"""Deterministic evaluation of a policy on the section: one env per friction, one full episode.

`policy` maps the actor observation [n, obs_dim] to the normalized command a [n, 1] (a trained
actor's mean, a TorchScript file, or any controller); u = u_max clip(a, 0, 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from envs.cases import Case
from envs.frames import StepFrame
from envs.section_env import SUCCESS_TIME_TOL_S, SUCCESS_VELOCITY_RAD_S, SectionDeployEnv
from kernels.section import psi_rad


@dataclass
class Deployment:
    """One evaluated episode at one friction."""

    friction_nms: float
    latched: bool
    t_latch_s: float  # nan if it never latched
    latch_velocity_rad_s: float  # nan if it never latched
    peak_torque_nm: float
    control_energy_j: float  # work of the three hinge torques, sum u (2 dphi + dpsi)
    episode_return: float  # unscaled reward sum
    success: bool
    t_s: np.ndarray
    phi_rad: np.ndarray
    phidot_rad_s: np.ndarray
    torque_nm: np.ndarray  # applied in the step that ends at t_s[k + 1]
    reward: np.ndarray

    def summary(self) -> dict:
        return {
            k: getattr(self, k)
            for k in (
                "friction_nms",
                "latched",
                "t_latch_s",
                "latch_velocity_rad_s",
                "peak_torque_nm",
                "control_energy_j",
                "episode_return",
                "success",
            )
        }


def deployment_score(d: Deployment, cost: int, deploy_time_s: float) -> float:
    """<= 1 exactly when the success criterion holds; lower is better (used to keep the best policy).

    Cost 3: the larger of |t_latch - t_d| / 0.5 s and v_latch / 0.1 rad/s. Costs 1 and 2 (no
    velocity limit): |t_latch - t_d| / 0.5 s while that misses the deadline; once it is met, the
    gentler latch is the better one: v_latch / (v_latch + 1 rad/s), below 1. An env that never
    latches scores 10 plus how far it stopped short of straight.
    """
    if not d.latched:
        return 10.0 + float(math.pi - d.phi_rad[-1])
    timing = abs(d.t_latch_s - deploy_time_s) / SUCCESS_TIME_TOL_S
    if cost == 3:
        return max(timing, d.latch_velocity_rad_s / SUCCESS_VELOCITY_RAD_S)
    return timing if timing > 1.0 else d.latch_velocity_rad_s / (d.latch_velocity_rad_s + 1.0)


@torch.no_grad()
def evaluate(
    policy, case: Case, frictions_nms, device="cpu", geometry=None, phi0_rad=None, on_step=None
) -> list[Deployment]:
    """One deterministic episode per friction. `on_step(frame)` (an envs.frames.StepFrame, arrays
    over the envs) is called at t = 0 and after every control step, as it runs."""
    frictions = [float(c) for c in frictions_nms]
    env = SectionDeployEnv(
        case,
        len(frictions),
        device=device,
        geometry=geometry,
        friction_nms=frictions,
        phi0_range_rad=None if phi0_rad is None else (phi0_rad, phi0_rad),
        auto_reset=False,
    )
    g = env.geometry
    steps = env.max_episode_length
    n = len(frictions)
    phi = np.empty((steps + 1, n))
    phidot = np.empty((steps + 1, n))
    torque = np.empty((steps, n))
    reward = np.empty((steps, n))
    obs = env.get_observations()
    phi[0], phidot[0] = env.phi.cpu().numpy(), env.phidot.cpu().numpy()
    t_latch = np.full(n, math.nan)
    v_latch = np.full(n, math.nan)
    if on_step:
        on_step(
            StepFrame(0, 0.0, phi[0], phidot[0], np.zeros(n, dtype=bool), reward=np.zeros(n), torque_nm=np.zeros(n))
        )
    for k in range(steps):
        action = policy(obs["policy"])
        obs, r, done, _ = env.step(action.reshape(n, 1))
        torque[k] = env.torque.cpu().numpy()
        reward[k] = r.cpu().numpy() / env.reward_scale
        phi[k + 1], phidot[k + 1] = env.phi.cpu().numpy(), env.phidot.cpu().numpy()
        latched_now = env.latched_i32.cpu().numpy() != 0
        newly = latched_now & np.isnan(t_latch)
        t_latch[newly] = env.t_latch.cpu().numpy()[newly]
        v_latch[newly] = env.v_latch.cpu().numpy()[newly]
        if on_step:
            on_step(
                StepFrame(
                    k + 1,
                    (k + 1) * env.dt,
                    phi[k + 1],
                    phidot[k + 1],
                    latched_now,
                    reward=reward[k],
                    torque_nm=torque[k],
                )
            )
    t = np.arange(steps + 1) * env.dt
    out = []
    for i, c in enumerate(frictions):
        psi = psi_rad(g, phi[:, i])
        energy = float(np.sum(torque[:, i] * (2 * np.diff(phi[:, i]) + np.diff(psi))))
        d = Deployment(
            c,
            not math.isnan(t_latch[i]),
            float(t_latch[i]),
            float(v_latch[i]),
            float(torque[:, i].max()),
            energy,
            float(reward[:, i].sum()),
            False,
            t,
            phi[:, i].copy(),
            phidot[:, i].copy(),
            torque[:, i].copy(),
            reward[:, i].copy(),
        )
        d.success = deployment_score(d, case.cost, g.deploy_time_s) <= 1.0
        out.append(d)
    return out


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
