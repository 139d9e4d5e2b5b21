"""rsl-rl VecEnv over the batched Warp section kernel.

Observations (a TensorDict of groups):
- "policy": [phi_rad, phidot_rad_s] as in the paper (with t_s appended if the case asks for it);
- "critic": [phi_rad, phidot_rad_s, t_s / episode_s]: the value of a fixed-deadline task depends
  on time, which the actor need not see.
Action a (one per env): normalized torque command, u = u_max clip(a, 0, 1); with a case's
`[tracking]` table a residual over the model-based tracking law instead (envs/controllers/tracking.py: the
law's command moved by residual (2 clip(a, 0, 1) - 1), the law fed the measured phi and phidot).
Episodes last 15 s (300 control steps) and end only by time (`extras["time_outs"]`; with
`episode_end="terminal"` only a cut first episode, envs.episodes); finished envs are reset inside
`step`, and their latch time, latch velocity and success are logged.

With `desync=True` (training) each env's first episode is cut short at a random length (a
time-out, so PPO bootstraps it): afterwards the envs are spread over the episode's phases, and
each PPO update sees every phase of the deployment, not one 1.2 s window shared by all envs.

A case's `[mismatch]` table (envs/mismatch.py; none by default) makes each env draw, at every
reset, rod masses, the initial angle, the friction of each hinge, the torque's scale and an
actuation delay, and adds sensor noise to the policy's phi and phidot; with no table the env
computes, and draws from its generator, exactly what it did before mismatches existed.

With `graph_safe=True` a step reads nothing back to the host: resets draw for every env and keep
the draws where an env finished (envs.reset_draws), and the finished episodes' statistics come as
sums and counts (`extras["log_terms"]`) instead of means: the step can be captured in a CUDA graph.

The kernel's state arrays are Warp arrays viewed by torch with no copy.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp
from tensordict import TensorDict

from envs.cases import Case
from envs.controllers.tracking import TrackingLaw, residual_command
from envs.episodes import DeploymentEpisodes
from envs.frames import StepFrame
from envs.mismatch import Draws, Mismatch
from envs.reset_draws import reset_draws
from envs.score import SUCCESS_TIME_TOL_S, SUCCESS_VELOCITY_RAD_S
from kernels import section
from kernels.geometry import SectionGeometry, load_section

# friction [N m s] x this in the critic's observation (the critic normalizes its inputs anyway)
CRITIC_FRICTION_SCALE = 1000.0


def warp_device(torch_device) -> str:
    """Warp's name of a torch device; initializes Warp, whose torch interop needs its runtime."""
    wp.init()
    dev = torch.device(torch_device)
    if dev.type == "cuda":
        return f"cuda:{dev.index if dev.index is not None else torch.cuda.current_device()}"
    if dev.type != "cpu":
        raise ValueError(f"unsupported device {torch_device!r} (cpu or cuda[:N])")
    return "cpu"


class SectionDeployEnv(DeploymentEpisodes):
    """N sections deployed in parallel under one case's reward (an rsl_rl.env.VecEnv)."""

    num_actions = 1

    def __init__(
        self,
        case: Case,
        num_envs: int,
        device: str = "cpu",
        seed: int = 0,
        geometry: SectionGeometry | None = None,
        friction_nms=None,
        phi0_range_rad=None,
        auto_reset: bool = True,
        desync: bool = False,
        critic_friction: bool = False,
        mismatch: Mismatch | None = None,
        episode_end: str = "time_out",
        graph_safe: bool = False,
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        self.case = case
        self.geometry = geometry or load_section()
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.wp_device = warp_device(device)
        if self.device.type == "cuda":  # Warp launches on torch's stream: no sync between them
            wp.set_stream(wp.stream_from_torch(torch.cuda.current_stream(self.device)), device=self.wp_device)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        g = self.geometry
        self.max_episode_length = g.episode_steps
        self.dt = g.control_dt_s
        self._set_episode_end(episode_end)
        self.cfg = {"case": case.raw, "num_envs": num_envs, "episode_end": episode_end}

        friction = case.friction_nms if friction_nms is None else friction_nms
        # the case's [mismatch] table, or the one given (an evaluation's draws)
        self.mismatch = mismatch if mismatch is not None else getattr(case, "mismatch", None) or Mismatch()
        mm = self.mismatch
        per_env = {}  # per-env kernel arrays only where a mismatch varies them (else shared, as before)
        if mm.per_hinge:
            per_env["hinge_friction_nms"] = np.stack(
                [np.broadcast_to(np.asarray(friction, dtype=np.float64), (num_envs,))] * 3, axis=1
            )
            friction = 0.0
        if mm.per_rod:
            per_env["rod_mass_factors"] = np.ones((num_envs, len(section.ROD_NAMES)))
        self.model = section.make_model(g, num_envs, friction, device=self.wp_device, **per_env)
        self.state = section.make_state(self.model)
        self.control = section.make_control(self.model)
        self.phi0_range_rad = phi0_range_rad or mm.phi0_range_rad() or (g.phi0_rad, g.phi0_rad)
        self.graph_safe = bool(graph_safe)

        t = wp.to_torch
        self.phi, self.phidot = t(self.state.phi_rad), t(self.state.phidot_rad_s)
        self.latched_i32, self.step_count = t(self.state.latched), t(self.state.step_count)
        self.t_latch, self.v_latch = t(self.state.t_latch_s), t(self.state.phidot_latch_rad_s)
        self.torque, self.friction = t(self.control.torque_nm), t(self.model.friction_nms)
        self._set_friction_range(mm.friction_nms)  # (low, high) while a curriculum or a mismatch draws frictions
        self.draws = None
        if mm.enabled:
            self.draws = Draws(mm, num_envs, self.device)
            # c before the per-hinge factors; the kernel gets the top and bottom's mean and the diagonal's difference
            self.friction_base = self.friction.clone()
            self.diag_friction_delta = t(self.model.diag_friction_delta_nms)
            self.inertia_views = [
                t(a) for a in (self.model.inertia_m0_kgm2, self.model.inertia_m1_kg, self.model.inertia_m2_kg)
            ]
            self.rod_mass_weights = section.rod_mass_weights(g)
            self.command_prev = torch.zeros(num_envs, device=self.device)  # the delayed envs' last command [N m]
            self.noise = torch.zeros(num_envs, 2, device=self.device)  # the policy's sensor noise, this step
            self.noise_scale = torch.tensor([mm.phi_noise_rad, mm.phidot_noise_rad_s], device=self.device)
        self.phi0 = torch.full((num_envs,), g.phi0_rad, device=self.device)
        self.phi0_wp = wp.from_torch(self.phi0)
        self.reset_mask = torch.zeros(num_envs, dtype=torch.int32, device=self.device)
        self.reset_mask_wp = wp.from_torch(self.reset_mask)
        self.episode_length_buf = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self.episode_limit = torch.full((num_envs,), self.max_episode_length, dtype=torch.long, device=self.device)

        self._setup_reward(case, g)
        self.tracking_law = TrackingLaw(g, num_envs, case.tracking, self.device) if case.tracking.enabled else None
        self.actor_time = bool(case.observation.get("actor_time"))
        self.critic_friction = bool(critic_friction)
        self.auto_reset = auto_reset  # False: finished envs keep their final state (for evaluation)
        self._reset(torch.ones(num_envs, dtype=torch.bool, device=self.device))
        if self.draws is not None and self.mismatch.noisy:
            self._draw_noise()
        if desync:
            self._desynchronize()

    # --- resets ------------------------------------------------------------------------------
    def _reset(self, done: torch.Tensor) -> None:
        draw = reset_draws(done, self.graph_safe)
        if draw.empty:
            return
        lo, hi = self.phi0_range_rad
        if hi > lo:
            draw.put(self.phi0, self._uniform(draw, lo, hi))
        else:
            self.phi0.masked_fill_(done, lo)
        if self.draws is None:
            if self.friction_range_nms is not None:
                draw.put(self.friction, self._uniform(draw, *self.friction_range()))
        else:
            self._draw_mismatch(draw)
        self.reset_mask.copy_(done.to(torch.int32))
        section.reset(self.model, self.state, self.reset_mask_wp, self.phi0_wp)
        self.episode_length_buf.masked_fill_(done, 0)
        self.episode_limit.masked_fill_(done, self.max_episode_length)

    def _draw_mismatch(self, draw) -> None:
        if self.friction_range_nms is not None:
            draw.put(self.friction_base, self._uniform(draw, *self.friction_range()))
        d = self.draws
        d.draw(draw, self.generator)
        if self.mismatch.per_hinge:
            c = draw.take(self.friction_base).double()
            factors = draw.take(d.hinge_factors)
            top, diag, bottom = (c * factors[:, k] for k in range(3))
            mean = 0.5 * (top + bottom)
            draw.put(self.friction, mean.to(self.friction.dtype))
            draw.put(self.diag_friction_delta, (diag - mean).to(self.friction.dtype))
        else:
            draw.put(self.friction, draw.take(self.friction_base))
        if self.mismatch.per_rod:
            m = section.combine_rod_masses(self.rod_mass_weights, draw.take(d.rod_mass_factors))
            for view, v in zip(self.inertia_views, m):
                draw.put(view, v.to(view.dtype))
        self.command_prev.masked_fill_(draw.done, 0.0)

    def hinge_friction_nms(self) -> torch.Tensor:
        """Each env's (top, diagonal, bottom) V hinge friction [N m s], as the kernel has it."""
        if self.draws is None or not self.mismatch.per_hinge:
            return self.friction[:, None].expand(-1, 3).clone()
        c = self.friction_base.double()[:, None] * self.draws.hinge_factors
        return c.to(self.friction.dtype)

    def state_dict(self) -> dict:
        """Everything needed to continue these envs exactly (checkpoints, resume)."""
        names = (
            "phi",
            "phidot",
            "latched_i32",
            "step_count",
            "t_latch",
            "v_latch",
            "friction",
            "phi0",
            "episode_length_buf",
            "episode_limit",
        )
        out = {n: getattr(self, n).clone() for n in names}
        out["generator"] = self.generator.get_state()
        out["friction_range_nms"] = self.friction_range_nms
        if self.draws is not None:
            out["mismatch_draws"] = self.draws.state_dict()
            for name in ("friction_base", "diag_friction_delta", "command_prev", "noise"):
                out[name] = getattr(self, name).clone()
            out["inertia"] = [v.clone() for v in self.inertia_views]
        if self.tracking_law is not None:  # where each env's profile starts
            law = self.tracking_law
            out["tracking_start"] = [law.phi0.clone(), law.amp.clone(), law.t_end.clone()]
        return out

    def load_state_dict(self, saved: dict) -> None:
        for name, value in saved.items():
            if name == "generator":
                self.generator.set_state(value)
            elif name == "friction_range_nms":
                self._set_friction_range(value)
            elif name == "mismatch_draws":
                self.draws.load_state_dict(value)
            elif name == "inertia":
                for view, v in zip(self.inertia_views, value):
                    view.copy_(v)
            elif name == "tracking_start":
                law = self.tracking_law
                law.phi0, law.amp, law.t_end = (v.clone().to(self.device) for v in value)
            else:
                getattr(self, name).copy_(value)  # in place: the Warp arrays keep sharing the memory

    # --- the VecEnv interface ----------------------------------------------------------------
    @property
    def t_s(self) -> torch.Tensor:
        return self.episode_length_buf.to(torch.float32) * self.dt

    def measured(self) -> tuple[torch.Tensor, torch.Tensor]:
        """phi and phidot as the sensors give them (with the mismatch's noise of this step)."""
        if self.draws is None or not self.mismatch.noisy:
            return self.phi, self.phidot
        return self.phi + self.noise[:, 0], self.phidot + self.noise[:, 1]

    def _draw_noise(self) -> None:
        mm = self.mismatch
        z = torch.randn(self.num_envs, 2, generator=self.generator, device=self.device)
        self.noise.copy_(z * self.noise_scale)
        if mm.noise_probability < 1.0:  # the episodes drawn without noise see the true state
            self.noise.mul_(self.draws.noisy[:, None])

    def get_observations(self) -> TensorDict:
        t = self.t_s
        phi, phidot = self.measured()
        policy = torch.stack([phi, phidot, t] if self.actor_time else [phi, phidot], dim=-1)
        critic = [self.phi, self.phidot, t / self.geometry.episode_s]
        if self.critic_friction:  # privileged: the return depends on it, the actor must not see it
            critic.append(self.friction * CRITIC_FRICTION_SCALE)
        critic = torch.stack(critic, dim=-1)
        return TensorDict({"policy": policy, "critic": critic}, batch_size=[self.num_envs], device=self.device)

    def step(self, actions: torch.Tensor):
        u_n = (
            torch.clamp(actions[:, 0], 0.0, 1.0) if self.tracking_law is None else self._residual_command(actions[:, 0])
        )
        if self.draws is None:
            self.torque.copy_(u_n * self.geometry.u_max_nm)
        else:
            self._actuate(u_n)
        was_latched = self.latched_i32 != 0
        section.step(self.model, self.state, self.control)
        self.episode_length_buf += 1
        latched = self.latched_i32 != 0
        t = self.t_s
        reward = self.reward_fn(
            t_s=t, latched=latched, u_n=u_n, phi=self.phi, phidot=self.phidot, phi0_rad=self.phi0, **self.reward_args
        )
        time_outs = self.episode_length_buf >= self.episode_limit
        full = time_outs & (self.episode_length_buf >= self.max_episode_length)  # not the cut first ones
        if self.latch_velocity_weight:
            reward = reward + self._latch_terms(latched & ~was_latched, self.v_latch, full & ~latched)
        reward = reward * self.reward_scale
        extras = {"time_outs": self._time_outs(time_outs, full), **self._episode_log(full)}
        if self.auto_reset:
            self._reset(time_outs)
        if self.draws is not None and self.mismatch.noisy:
            self._draw_noise()
        return self.get_observations(), reward, time_outs.to(torch.float32), extras

    def episode_rewards(self, phi, phidot, u_n, latched) -> torch.Tensor:
        """The unscaled rewards (steps, envs) that `step` gives over one episode from the start,
        from its records: phi and phidot (steps + 1, envs), the applied command u_n and the latch
        flag (steps, envs), for an episode run in one kernel (kernels/section_episode.py)."""
        steps = u_n.shape[0]
        t = torch.arange(1, steps + 1, device=self.device).to(torch.float32)[:, None] * self.dt
        latched = latched != 0
        reward = self.reward_fn(
            t_s=t, latched=latched, u_n=u_n, phi=phi[1:], phidot=phidot[1:], phi0_rad=self.phi0, **self.reward_args
        )
        if self.latch_velocity_weight:
            before = torch.cat([torch.zeros_like(latched[:1]), latched[:-1]])
            at_end = torch.zeros_like(latched)
            if steps >= self.max_episode_length:  # a full episode's end
                at_end[-1] = ~latched[-1]
            reward = reward + self._latch_terms(latched & ~before, self.v_latch.expand_as(u_n), at_end)
        return reward

    def _residual_command(self, a: torch.Tensor) -> torch.Tensor:
        """The tracking law's command from what the sensors give, moved by the actor's residual; the
        law aims its profile from the measured phi at each episode's first step."""
        phi, phidot = self.measured()
        self.tracking_law.start(phi, self.episode_length_buf == 0)
        law_n = self.tracking_law.torque_nm(phi, phidot, self.t_s) / self.geometry.u_max_nm
        return residual_command(law_n, a.double(), self.case.tracking.residual).to(self.phi.dtype)

    def _actuate(self, u_n: torch.Tensor) -> None:
        """The torque a real drive delivers: scaled by the drawn torque limit, one period late where delayed."""
        command = u_n * (self.geometry.u_max_nm * self.draws.torque_scale)
        self.torque.copy_(torch.where(self.draws.delayed, self.command_prev, command))
        self.command_prev.copy_(command)

    # --- what an evaluation reads (envs.evaluate.run_episodes): arrays (envs, sections = 1) ------
    def state_tensors(self) -> tuple[torch.Tensor, torch.Tensor]:
        """phi and phidot per env, as (envs, 1) views."""
        return self.phi.reshape(-1, 1), self.phidot.reshape(-1, 1)

    def applied_tensors(self) -> tuple[torch.Tensor, torch.Tensor]:
        """What the last step applied: the hinge torque [N m] (envs, 1), and no cable tension (envs, 0)."""
        return self.torque.reshape(-1, 1), self.torque[:, None][:, :0]

    def section_state(self) -> tuple[np.ndarray, np.ndarray]:
        return tuple(x.cpu().numpy() for x in self.state_tensors())

    def applied(self) -> tuple[np.ndarray, np.ndarray]:
        return self.torque.cpu().numpy().reshape(-1, 1), np.empty((self.num_envs, 0))

    def restart(self) -> None:
        """Every env back at its start (an evaluation's next episode; graph-safe where nothing is drawn)."""
        self._reset(torch.ones(self.num_envs, dtype=torch.bool, device=self.device))

    def latch_record(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(latched, t_latch_s, latch_velocity_rad_s, latch_group), each (envs, 1), NaN where unlatched."""
        latched = (self.latched_i32.cpu().numpy() != 0).reshape(-1, 1)
        t = np.where(latched, self.t_latch.cpu().numpy().reshape(-1, 1), np.nan).astype(np.float64)
        v = np.where(latched, self.v_latch.cpu().numpy().reshape(-1, 1), np.nan).astype(np.float64)
        return latched, t, v, np.zeros(latched.shape, dtype=np.int32)

    def step_frame(self, k: int, reward=None) -> StepFrame:
        """The envs.frames.StepFrame of every env after control step k, arrays (envs,); the torque
        applied over the step and the unscaled reward are zero at k = 0."""
        phi, phidot = self.section_state()
        n = self.num_envs
        return StepFrame(
            k,
            k * self.dt,
            phi[:, 0],
            phidot[:, 0],
            self.latched_i32.cpu().numpy() != 0,
            reward=np.zeros(n) if reward is None else np.asarray(reward),
            torque_nm=self.applied()[0][:, 0] if k else np.zeros(n),
        )

    def actuator_work_j(self, phi_rad: np.ndarray, command: np.ndarray) -> np.ndarray:
        """Per env, the work of the three hinge torques over an episode, sum u (2 dphi + dpsi)
        (docs/model.md), from its phi (steps + 1, envs, 1) and torque (steps, envs, 1)."""
        out = np.empty(phi_rad.shape[1])
        for i in range(out.size):
            phi = phi_rad[:, i, 0]
            psi = section.psi_rad(self.geometry, phi)
            out[i] = float(np.sum(command[:, i, 0] * (2 * np.diff(phi) + np.diff(psi))))
        return out

    EPISODE_LOG_KEYS = ("/deploy/latched", "/deploy/success", "/deploy/latch_time_s", "/deploy/latch_velocity_rad_s")

    def episode_log_terms(self, done: torch.Tensor) -> dict:
        """Over the envs that finish now (`done`): per EPISODE_LOG_KEYS key, (sum, count) of
        what its mean averages: the latched and successful shares over those envs, the latch
        time and velocity over those that latched."""
        latched = (self.latched_i32 != 0) & done
        timing_ok = latched & ((self.t_latch - self.geometry.deploy_time_s).abs() <= SUCCESS_TIME_TOL_S)
        success = timing_ok & (self.v_latch <= SUCCESS_VELOCITY_RAD_S) if self.case.cost == 3 else timing_ok
        ended, count = done.sum(), latched.sum()
        zero = torch.zeros_like(self.t_latch)
        return {
            "/deploy/latched": (latched.sum(), ended),
            "/deploy/success": (success.sum(), ended),
            "/deploy/latch_time_s": (torch.where(latched, self.t_latch, zero).sum(), count),
            "/deploy/latch_velocity_rad_s": (torch.where(latched, self.v_latch, zero).sum(), count),
        }
