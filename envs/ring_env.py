"""rsl-rl VecEnv over the batched Warp ring kernel, and the ring actor-critic fine-tuned from a section.

The env (`RingDeployEnv`), many N-section rings in parallel:
- "policy" observation: per ring, every section's [phi_k, phidot_k], interleaved and flattened,
  [phi_0, phidot_0, phi_1, phidot_1, ..] (2 N values; t_s appended if the case gives the actor
  time); "critic": the same pairs and t / episode_s.
- action: the motor command a_m in [0, 1] per motor (RingParams.motors of them); the
  motor tension is T_m = T_max clip(a_m, 0, 1), which the env writes into the kernel's control
  (kernels.ring.RingControl, in newtons). With `nominal_tension_n` (a
  whole-ring controller, envs.ring_control) the action is the log of the tension over a nominal
  one, T_m = min(T_nom exp(a_m), T_max), and the actor's observation always ends with t_s. With
  `governor_residual_n` the action is a tension added to the model-based controller's (the env
  runs an envs.controllers.governor.RingGovernor per ring, reset with its ring and told the tensions
  applied),
  T_m = clip(T_gov,m + governor_residual_n a_m, 0, T_max), the governor of `governor_settings`;
  the observation also ends with t_s. With `governor_residual_fraction` f instead the residual
  scales the governor's tension, T_m = clip(T_gov,m (1 + f clip(a_m, -1, 1)), 0, T_max): its reach
  is in proportion to the governor's own tension (some 0.02 N with 4 motors, where an added
  -0.05 N slackens the cable): it can neither slacken a cable the governor pulls (f < 1) nor
  pull harder than (1 + f) times the governor.
  With `residual_outputs="shared"` the residual is one action a added to every motor's tension
  (the ring's common mode; per-motor actions also drive the modes in which the motors differ,
  far lighter than the common one, which the governor itself keeps to 1 % of its correction).
- rings: with a `RingRandomization`, each ring's hinge frictions (and the real cable's mu_p, as
  the model's per-ring cable terms) are drawn anew at its every reset; with a `RingMismatch`
  (envs/ring_mismatch.py) also what differs from the model in a real ring, and its faults: the
  encoders' noise, an actuation delay, each motor's calibration, the tension limit, the rod
  masses, each section's starting angle, each hinge's damper, a dead or a stuck motor.
- reward: the case's cost function (envs.rewards) applied to every section, with its own phi_k,
  phidot_k, latch flag and u_n,k = r_p T_k / u_max (the torque of the tension T_k arriving at its
  top pulley, in units of the section's u_max), then averaged over the sections (`reduce="mean"`,
  the default) or the worst section taken (`reduce="min"`). The mean is the default: every
  section's tracking error and latch velocity then counts in every step, while the minimum gives
  the gradient of one section at a time and hides improvements of the others; with the variant's
  latch-velocity penalty, the mean charges -w v_k^2 / N at each section's latch, so a ring's
  episode carries the same -w mean(v_k^2) as a section's; a section still unlatched when a full
  episode ends is charged as a latch at UNLATCHED_VELOCITY_RAD_S (see there).
- episodes of 15 s end by time only (`extras["time_outs"]`; with `episode_end="terminal"` only
  the cut first episodes), finished rings are reset inside `step`; `desync=True` cuts each
  ring's first episode at a random length, as the section env.
- per finished episode, `extras["log"]` holds the section env's /deploy/* keys (over all sections)
  and /ring/*: the fraction of sections latched, the spread (max - min) of the latch times and
  velocities, the worst section's latch velocity and timing error, and the section that was worst
  most often.

The kernel's state and control arrays are viewed by torch with no copy (`wp.to_torch`).
With `graph_safe=True` a step reads nothing back to the host (as the section env's: resets
draw for every ring and keep the draws where a ring finished, the real cable's terms are
recomputed on the device, the statistics come as sums and counts in `extras["log_terms"]`): the
step can be captured in a CUDA graph.

The observed section (`ring_features`): of each motor's sections still free (phi_k below
straight: a latched hinge sits at phi_latch exactly), the slowest one, with the smallest phi_k.
The deployment is over only when the last section latches, so a controller that follows the
slowest section keeps pulling until then; one that follows the mean, the fastest or the section
at the motor lets the ring stall: on 24 sections the case-3 section policy so mapped latches 2
of 24 sections (mean, with or without the latched ones) or none (fastest, the motor's) in 15 s,
and all 24 when it follows the slowest. Beside it, the mean and the fastest free section give a
ring-trained policy the spread of the ring.

The ring actor (`RingSectionActor`) is the section's two-head network applied to the observed
section: its command a (section units, u = u_max a) is the hinge torque the observed section
should get, so the motor tension is T = u / (r_p f_j), f_j the mean capstan factor of section j's
three pulleys (the tension arriving there over the motor's): section j's three V hinges then get
the section policy's torque u, the sections nearer the motor more. Its first layer also takes the
mean and fastest free sections' pairs, with zero weights to start: loaded from a section
checkpoint (`load_section_checkpoint`), it commands exactly what truss-eval's mapping of that
section policy commands, and fine-tuning may then use the spread.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import torch
import warp as wp
from rsl_rl.models import MLPModel
from tensordict import TensorDict
from torch import nn

from envs.actor import PaperActor, expected_clipped
from envs.cases import Case
from envs.controllers.governor import GovernorSettings, RingGovernor
from envs.episodes import DeploymentEpisodes
from envs.frames import StepFrame, ring_frame
from envs.reset_draws import reset_draws
from envs.ring_control import (
    RingRandomization,
    RingReward,
    check_governor_residual,
    check_nominal_tension,
    design_capstan_mu,
)
from envs.ring_mismatch import RingDraws, RingMismatch
from envs.score import SUCCESS_TIME_TOL_S, SUCCESS_VELOCITY_RAD_S
from envs.section_env import warp_device
from kernels import ring
from kernels.configfile import ConfigError
from kernels.geometry import SectionGeometry, load_section
from kernels.ring import section_factors

REDUCTIONS = ("mean", "min")

# With the case's latch-velocity penalty -w v^2, a section that never latches pays only the
# indicator's -2 per step from t_d to the episode's end (-200), less than a latch at 1 rad/s,
# a speed the ring's last sections exceed under the section policy (their closure whips them
# straight together): the ring would learn to leave them folded. So a section still unlatched
# when a full episode ends pays -w v^2 at this speed, as if it had latched hard.
UNLATCHED_VELOCITY_RAD_S = 10.0

# A latched hinge sits at phi_latch exactly; a free one stops at least ~1e-5 rad short of it
# (kernels.ring.LATCH_ZONE_RAD). The tolerance also covers phi_latch rounded to float32.
LATCHED_TOL_RAD = 1e-6

# what a mismatched ring carries from step to step beside its draws (envs.ring_mismatch)
MISMATCH_STATE = ("noise", "tension_prev", "stuck_tension", "stuck_held", "friction_true", "rod_masses")

# what a residual controller's governor carries from step to step (envs.controllers.governor)
GOVERNOR_STATE = (
    "evidence",
    "weighted",
    "last_phi",
    "last_rate",
    "last_drive",
    "last_free",
    "has_last",
    "applied_n",
    "applied_before_n",
)

# features per motor: the observed (slowest free) section's pair, then the mean and fastest free
# sections' pairs
FEATURES = 6


# --- the observed section -------------------------------------------------------------------
def ring_features(
    phi: torch.Tensor,
    phidot: torch.Tensor,
    groups: torch.Tensor,
    factors: torch.Tensor,
    phi_latch_rad: float,
    latched_tol_rad: float = LATCHED_TOL_RAD,
):
    """Per ring and motor, from the sections' phi, phidot (B, N); a section is free below
    phi_latch - latched_tol:

    features (B, M, 6): the slowest free section's (phi, phidot), the mean (phi, phidot) of the
    free sections, the fastest free section's (phi, phidot); a motor whose sections have all
    latched reads straight and at rest. factor (B, M): the observed section's capstan factor f_j.
    index (B, M): the observed section j.
    """
    b, n = phi.shape
    m = groups.shape[0]
    free = phi < phi_latch_rad - latched_tol_rad
    valid = free.unsqueeze(1) & groups.unsqueeze(0)  # (B, M, N)
    phi3 = phi.unsqueeze(1).expand(b, m, n)
    phidot3 = phidot.unsqueeze(1).expand(b, m, n)
    slow_phi, slow = torch.min(torch.where(valid, phi3, torch.full_like(phi3, 1e9)), dim=-1)
    fast_phi, fast = torch.max(torch.where(valid, phi3, torch.full_like(phi3, -1e9)), dim=-1)
    slow_phidot = torch.gather(phidot3, 2, slow.unsqueeze(-1)).squeeze(-1)
    fast_phidot = torch.gather(phidot3, 2, fast.unsqueeze(-1)).squeeze(-1)
    count = valid.sum(dim=-1)
    denom = torch.clamp(count, min=1).to(phi.dtype)
    zero3 = torch.zeros_like(phi3)
    mean_phi = torch.where(valid, phi3, zero3).sum(dim=-1) / denom
    mean_phidot = torch.where(valid, phidot3, zero3).sum(dim=-1) / denom
    feats = torch.stack([slow_phi, slow_phidot, mean_phi, mean_phidot, fast_phi, fast_phidot], dim=-1)
    done = (count == 0).unsqueeze(-1)
    # a motor whose sections have all latched reads straight and at rest: (phi_latch, 0) three times
    # (made on the device, with no copy from the host: a captured step can run it)
    at_rate = torch.arange(6, device=phi.device) % 2
    rest = (1 - at_rate).to(phi.dtype) * phi_latch_rad
    feats = torch.where(done, rest.expand_as(feats), feats)
    return feats, factors[slow], slow


def motor_command(
    a: torch.Tensor, factor: torch.Tensor, u_max_nm: float, pulley_radius_m: float, tension_max_n: float
) -> torch.Tensor:
    """From a section command a (u = u_max clip(a, 0, 1)) at a section of capstan factor f to the
    motor command: T = clip(u / (r_p f), 0, T_max), returned as T / T_max."""
    u = u_max_nm * torch.clamp(a, 0.0, 1.0)
    tension = torch.clamp(u / (pulley_radius_m * factor), 0.0, tension_max_n)
    return tension / tension_max_n


# --- the env ----------------------------------------------------------------------------------
class RingDeployEnv(DeploymentEpisodes):
    """Many rings deployed in parallel under one case's reward (an rsl_rl.env.VecEnv)."""

    def __init__(
        self,
        case: Case,
        num_envs: int,
        device: str = "cpu",
        seed: int = 0,
        geometry: SectionGeometry | None = None,
        params: ring.RingParams | None = None,
        friction_nms=None,
        phi0_range_rad=None,
        auto_reset: bool = True,
        desync: bool = False,
        reduce: str = "mean",
        unlatched_velocity_rad_s: float = UNLATCHED_VELOCITY_RAD_S,
        dtype=wp.float32,
        randomization: RingRandomization | None = None,
        ring_reward: RingReward | None = None,
        nominal_tension_n: float | None = None,
        capstan_mu=None,
        governor_residual_n: float | None = None,
        episode_end: str = "time_out",
        residual_outputs: str = "per-motor",
        governor_settings: GovernorSettings | None = None,
        governor_residual_fraction: float | None = None,
        graph_safe: bool = False,
        mismatch: RingMismatch | None = None,
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if reduce not in REDUCTIONS:
            raise ValueError(f"reduce must be one of {', '.join(REDUCTIONS)}, got {reduce!r}")
        self.case = case
        self.geometry = g = geometry or load_section()
        self.params = params or ring.load_ring()
        if not isinstance(self.params, ring.RingParams):
            raise ConfigError(f"params must be a kernels.ring.RingParams, got {type(self.params).__name__}")
        self.num_envs = num_envs
        self.num_sections = n = self.params.sections
        self.num_actions = self.params.num_motors
        self.device = torch.device(device)
        self.wp_device = warp_device(device)
        if self.device.type == "cuda":  # Warp launches on torch's stream: no sync between them
            wp.set_stream(wp.stream_from_torch(torch.cuda.current_stream(self.device)), device=self.wp_device)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.max_episode_length = g.episode_steps
        self.dt = g.control_dt_s
        self.reduce = reduce
        self.graph_safe = bool(graph_safe)
        self._set_episode_end(episode_end)
        self.cfg = {
            "case": case.raw,
            "num_envs": num_envs,
            "structure": "ring",
            "sections": n,
            "motor_layout": self.params.motor_layout,
            "reduce": reduce,
            "episode_end": episode_end,
        }

        friction = case.friction_nms if friction_nms is None else friction_nms
        self.model = ring.make_ring_model(
            g, self.params, num_envs, friction, dtype=dtype, device=self.wp_device, capstan_mu=capstan_mu
        )
        self.state = ring.make_ring_state(self.model)
        self.control = ring.make_ring_control(self.model)
        self.phi0_range_rad = phi0_range_rad or (g.phi0_rad, g.phi0_rad)
        ring.check_phi0(self.params, g, np.asarray(self.phi0_range_rad))
        # a whole-ring controller (envs.ring_control): rings drawn per reset, action about a nominal tension
        self.randomization = randomization
        self.ring_reward = ring_reward or RingReward()
        check_nominal_tension(nominal_tension_n)
        self.nominal_tension_n = nominal_tension_n
        residual = check_governor_residual(governor_residual_n, governor_residual_fraction, residual_outputs)
        if residual and nominal_tension_n is not None:
            raise ValueError("give nominal_tension_n or a governor residual, not both")
        self.governor_residual_n = governor_residual_n
        self.governor_residual_fraction = governor_residual_fraction
        self.governor = None
        if residual:  # the action is a residual over the governor's tension
            settings = governor_settings or GovernorSettings()
            self.governor = RingGovernor(g, self.params, num_envs, settings=settings, device=self.device)
            if governor_residual_n is not None:
                self.cfg["governor_residual_n"] = governor_residual_n
            else:
                self.cfg["governor_residual_fraction"] = governor_residual_fraction
            self.cfg["governor"] = dataclasses.asdict(settings)
            self.cfg["residual_outputs"] = residual_outputs
            if residual_outputs == "shared":
                self.num_actions = 1  # added to every motor's tension (broadcast in step)
        if randomization is not None:
            self.cfg["randomization"] = dict(randomization.__dict__)
        if nominal_tension_n is not None:
            self.cfg["nominal_tension_n"] = nominal_tension_n

        t, s = wp.to_torch, self.state
        self.phi, self.phidot, self.hinge_mode = t(s.phi_rad), t(s.phidot_rad_s), t(s.hinge_mode)
        self.t_latch, self.v_latch, self.latch_group = t(s.t_latch_s), t(s.phidot_latch_rad_s), t(s.latch_group)
        self.tension, self.step_count = t(s.tension_n), t(s.step_count)
        self.base_pos, self.base_vel = t(s.base_pos_m), t(s.base_vel_m_s)
        self.accumulators = [t(a) for a in (s.motor_work_j, s.hinge_work_j, s.friction_loss_j, s.impact_loss_j)]
        self.motor_tension, self.friction = t(self.control.tension_n), t(self.model.friction_nms)
        self.applied_tension = t(s.motor_tension_n)  # what the motors applied over the last step [N]
        self._set_friction_range(None)
        # the normalized command a of the last step, per motor (evaluation, logs, checkpoints)
        self.command = torch.zeros_like(self.motor_tension)
        # T_max in the kernel's scalar type: T = clip(a, 0, 1) T_max rounds as kernels.ring.tension_from_command
        self._tension_max = torch.tensor(self.params.tension_max_n, dtype=self.command.dtype, device=self.device)
        self.cable_terms = t(self.model.cable_terms)
        self.capstan_mu = torch.as_tensor(self.model.capstan_mu, dtype=torch.float64, device=self.device)
        self.cable = CableTerms(self.params, self.device)  # a drawn cable's terms, on the device
        self.mismatch = mismatch or RingMismatch()
        self.mismatch.check_motors(self.params.num_motors)
        self.draws = None
        if self.mismatch.enabled:
            self._setup_mismatch()
        spread = self.mismatch.phi0_spread_deg > 0  # then each section's own start angle
        self.phi0 = torch.full((num_envs, n if spread else 1), g.phi0_rad, dtype=self.phi.dtype, device=self.device)
        self.phi0_wp = wp.from_torch(self.phi0)
        self.reset_mask = torch.zeros(num_envs, dtype=torch.int32, device=self.device)
        self.reset_mask_wp = wp.from_torch(self.reset_mask)
        self.episode_length_buf = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self.episode_limit = torch.full((num_envs,), self.max_episode_length, dtype=torch.long, device=self.device)
        self.torque_scale = self.params.pulley_radius_m / g.u_max_nm  # u_n,k = r_p T_k / u_max

        self._setup_reward(case, g)
        if not (math.isfinite(unlatched_velocity_rad_s) and unlatched_velocity_rad_s >= 0):
            raise ValueError(f"unlatched_velocity_rad_s must be finite and >= 0, got {unlatched_velocity_rad_s!r}")
        self.unlatched_velocity_rad_s = float(unlatched_velocity_rad_s)
        self.actor_time = (
            bool(case.observation.get("actor_time")) or nominal_tension_n is not None or self.governor is not None
        )
        self.auto_reset = auto_reset
        self.ring_done = torch.zeros(num_envs, dtype=torch.bool, device=self.device)
        self._reset(torch.ones(num_envs, dtype=torch.bool, device=self.device))
        if desync:
            self._desynchronize()

    def _setup_mismatch(self) -> None:
        """The mismatch's per-ring draws and what the step needs to apply them."""
        mm, r, m, n = self.mismatch, self.num_envs, self.params.num_motors, self.num_sections
        self.draws = RingDraws(mm, r, m, n, self.device)
        self.noise = torch.zeros(r, n, 2, dtype=self.phi.dtype, device=self.device)  # this step's, on (phi, phidot)
        self.noise_scale = torch.tensor(
            [mm.phi_noise_rad, mm.phidot_noise_rad_s], dtype=self.phi.dtype, device=self.device
        )
        self.tension_prev = torch.zeros(r, m, dtype=self.motor_tension.dtype, device=self.device)  # a delayed motor's
        self.stuck_tension = torch.zeros(r, dtype=torch.float64, device=self.device)
        self.stuck_held = torch.zeros(r, dtype=torch.bool, device=self.device)
        self.motor_index = torch.arange(m, device=self.device)
        # the hinges' own friction; the kernel's array holds it plus each damper's difference from the design's
        self.friction_true = self.friction.clone()
        self.rod_masses = wp.to_torch(self.model.rod_masses)
        g = self.geometry
        self.design_masses = (g.horizontal_half_mass_kg, g.diagonal_half_mass_kg, g.vertical_mass_kg)
        self.closure_floor = ring.CLOSURE_CUT[self.model.dtype][1] * g.horizontal_half_m**2

    # --- resets ------------------------------------------------------------------------------
    def _reset(self, done: torch.Tensor) -> None:
        draw = reset_draws(done, self.graph_safe)
        if draw.empty:
            return
        lo, hi = self.phi0_range_rad
        if hi > lo:
            draw.put(self.phi0, self._uniform(draw, lo, hi).to(self.phi0.dtype).unsqueeze(-1))
        else:
            self.phi0.masked_fill_(done.unsqueeze(-1), lo)
        if self.draws is not None:
            self._draw_mismatch(draw)
        if self.randomization is not None:
            rnd, n = self.randomization, draw.count
            per_ring = self._uniform(draw, *self.friction_range()) if self.friction_range_nms is not None else None
            friction = rnd.draw_friction(self.generator, n, self.num_sections, self.device, per_ring)
            draw.put(self.friction, friction.to(self.friction.dtype))
            if rnd.capstan_mu_scale != (1.0, 1.0):
                mu = design_capstan_mu(self.params) * rnd.draw_capstan_scale(self.generator, n, self.device)
                if self.graph_safe:
                    terms = self.cable.terms(mu)
                else:  # the kernel's own numpy terms, as the model was made with
                    terms = torch.as_tensor(ring.cable_terms(self.params, mu.cpu().numpy()), device=self.device)
                draw.put(self.cable_terms, terms.to(self.cable_terms.dtype))
                draw.put(self.capstan_mu, mu)
        elif self.friction_range_nms is not None:
            draw.put(self.friction, self._uniform(draw, *self.friction_range()).to(self.friction.dtype)[:, None, None])
        if self.draws is not None:
            self._apply_mismatch(draw)
        self.ring_done.masked_fill_(done, False)
        self.reset_mask.copy_(done.to(torch.int32))
        ring.ring_reset(self.model, self.state, self.reset_mask_wp, self.phi0_wp)
        if self.governor is not None:
            self.governor.reset(done)
        self.episode_length_buf.masked_fill_(done, 0)
        self.episode_limit.masked_fill_(done, self.max_episode_length)

    def _draw_mismatch(self, draw) -> None:
        """The drawn rings' mismatch and faults (before the frictions of a RingRandomization)."""
        d, mm = self.draws, self.mismatch
        d.draw(draw, self.generator, self.geometry.deploy_time_s)
        if mm.phi0_spread_deg:  # about the ring's start angle (drawn above)
            draw.put(self.phi0, (draw.take(self.phi0) + draw.take(d.phi0_offset_rad)).to(self.phi0.dtype))
        self.tension_prev.masked_fill_(draw.done.unsqueeze(-1), 0.0)
        self.stuck_held.masked_fill_(draw.done, False)

    def _apply_mismatch(self, draw) -> None:
        """What the kernel reads of the drawn rings: their rod masses, and their hinges' friction
        plus each damper's difference from the design's (a damper brakes as friction does)."""
        d, mm = self.draws, self.mismatch
        if mm.rod_mass_frac:  # kernels.ring.rod_mass_table, on the device
            f = draw.take(d.mass)
            m_h, m_d = self.design_masses[0] * f[:, 0], self.design_masses[1] * f[:, 1]
            m_body = self.design_masses[2] * f[:, 2] + 4.0 * m_h + 2.0 * m_d
            table = torch.stack([m_h, m_d, m_body, self.closure_floor / m_body], dim=-1)
            draw.put(self.rod_masses, table.to(self.rod_masses.dtype))
        if mm.damper_frac:
            if self.randomization is not None or self.friction_range_nms is not None:
                draw.put(self.friction_true, draw.take(self.friction))  # the frictions just drawn
            delta = self.params.hinge_damper_nms * (d.damper - 1.0)
            self.friction.copy_((self.friction_true.double() + delta).to(self.friction.dtype))

    def restart(self) -> None:
        """Every ring back at its start (an evaluation's next episode; graph-safe where nothing is drawn)."""
        self._reset(torch.ones(self.num_envs, dtype=torch.bool, device=self.device))

    _STATE_NAMES = (
        "phi",
        "phidot",
        "hinge_mode",
        "t_latch",
        "v_latch",
        "latch_group",
        "tension",
        "step_count",
        "base_pos",
        "base_vel",
        "command",
        "friction",
        "cable_terms",
        "capstan_mu",
        "phi0",
        "episode_length_buf",
        "episode_limit",
        "ring_done",
        "applied_tension",
    )

    def state_dict(self) -> dict:
        """Everything needed to continue these rings exactly (checkpoints, resume)."""
        out = {n: getattr(self, n).clone() for n in self._STATE_NAMES}
        out["accumulators"] = [a.clone() for a in self.accumulators]
        out["generator"] = self.generator.get_state()
        if self.governor is not None:
            out["governor"] = {n: getattr(self.governor, n).clone() for n in GOVERNOR_STATE}
        if self.draws is not None:
            out["mismatch_draws"] = self.draws.state_dict()
            for name in MISMATCH_STATE:
                out[name] = getattr(self, name).clone()
        out["friction_range_nms"] = self.friction_range_nms
        return out

    def load_state_dict(self, saved: dict) -> None:
        for name, value in saved.items():
            if name == "generator":
                self.generator.set_state(value)
            elif name == "friction_range_nms":
                self._set_friction_range(value)
            elif name == "governor":
                for n, v in value.items():
                    mine = getattr(self.governor, n, None)
                    if mine is not None and mine.shape == v.shape:  # a run of an older estimate starts afresh
                        mine.copy_(v)
            elif name == "mismatch_draws":
                self.draws.load_state_dict(value)
            elif name == "accumulators":
                for a, v in zip(self.accumulators, value):
                    a.copy_(v)
            else:
                getattr(self, name).copy_(value)  # in place: the Warp arrays keep sharing the memory

    # --- what an evaluation reads (envs.evaluate.run_episodes): arrays (rings, sections) -------
    def state_tensors(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.phi, self.phidot

    def applied_tensors(self) -> tuple[torch.Tensor, torch.Tensor]:
        """What the last step applied: the motor commands (rings, motors) and the cable tension
        arriving at each section's top pulley (rings, sections)."""
        return self.command, self.tension

    def section_state(self) -> tuple[np.ndarray, np.ndarray]:
        return self.phi.cpu().numpy(), self.phidot.cpu().numpy()

    def applied(self) -> tuple[np.ndarray, np.ndarray]:
        return self.command.cpu().numpy(), self.tension.cpu().numpy()

    def latch_record(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(latched, t_latch_s, latch_velocity_rad_s, latch_group), each (rings, sections), NaN where unlatched."""
        latched = self.hinge_mode.cpu().numpy() == ring.MODE_LATCHED
        t = np.where(latched, self.t_latch.cpu().numpy(), np.nan).astype(np.float64)
        v = np.where(latched, self.v_latch.cpu().numpy(), np.nan).astype(np.float64)
        return latched, t, v, self.latch_group.cpu().numpy()

    def actuator_work_j(self, phi_rad: np.ndarray, command: np.ndarray) -> np.ndarray:
        """Per ring, the motors' work over the episode (the kernel accumulates it)."""
        return self.accumulators[0].cpu().numpy().astype(np.float64)

    def step_frame(self, k: int, reward=None) -> StepFrame:
        """The envs.frames.StepFrame of every ring after control step k (reward: unscaled, (rings,))."""
        return ring_frame(k, k * self.dt, self.state, self.control, reward)

    # --- the VecEnv interface -------------------------------------------------------------------
    @property
    def t_s(self) -> torch.Tensor:
        return self.episode_length_buf.to(torch.float32) * self.dt

    def measured(self) -> tuple[torch.Tensor, torch.Tensor]:
        """phi and phidot (R, N) as the encoders give them (with the mismatch's noise of this step)."""
        if self.draws is None or not self.mismatch.noisy:
            return self.phi, self.phidot
        return self.phi + self.noise[..., 0], self.phidot + self.noise[..., 1]

    def _draw_noise(self) -> None:
        z = torch.randn(self.num_envs, self.num_sections, 2, generator=self.generator, device=self.device)
        self.noise.copy_(z.to(self.noise.dtype) * self.noise_scale)

    def get_observations(self) -> TensorDict:
        pairs = torch.stack([self.phi, self.phidot], dim=-1).reshape(self.num_envs, -1).to(torch.float32)
        seen = pairs
        if self.draws is not None and self.mismatch.noisy:  # the controller sees the encoders, the critic the truth
            seen = torch.stack(self.measured(), dim=-1).reshape(self.num_envs, -1).to(torch.float32)
        t = self.t_s.unsqueeze(-1)
        policy = torch.cat([seen, t], dim=-1) if self.actor_time else seen
        critic = torch.cat([pairs, t / self.geometry.episode_s], dim=-1)
        return TensorDict({"policy": policy, "critic": critic}, batch_size=[self.num_envs], device=self.device)

    def step(self, actions: torch.Tensor):
        a = actions.reshape(self.num_envs, self.num_actions)
        if self.nominal_tension_n is not None:  # a whole-ring controller's action: T = T_nom exp(a)
            top = math.log(self.params.tension_max_n / self.nominal_tension_n)
            a = self.nominal_tension_n / self.params.tension_max_n * torch.exp(torch.clamp(a, max=top))
        elif self.governor is not None:  # a residual over the governor's tension (a shared one broadcasts)
            base = self.governor.command(*self.measured(), self.t_s)
            if self.governor_residual_fraction is not None:  # T = T_gov (1 + f clip(a, -1, 1))
                a = base * (1.0 + self.governor_residual_fraction * torch.clamp(a, -1.0, 1.0))
            else:  # T = T_gov + T_res a
                a = base + self.governor_residual_n / self.params.tension_max_n * a
        self.command.copy_(torch.clamp(a, 0.0, 1.0).to(self.command.dtype))
        if self.governor is not None:  # its estimate reads the drive from what the motors were commanded
            self.governor.applied(self.command)
        torch.mul(self.command, self._tension_max, out=self.motor_tension)
        if self.draws is not None:
            self._actuate()
        was_latched = self.hinge_mode == ring.MODE_LATCHED
        ring.ring_step(self.model, self.state, self.control)
        self.episode_length_buf += 1
        latched = self.hinge_mode == ring.MODE_LATCHED
        t = self.t_s.unsqueeze(-1)
        phi, phidot = self.phi.to(torch.float32), self.phidot.to(torch.float32)
        u_n = self.tension.to(torch.float32) * self.torque_scale
        per_section = self.reward_fn(
            t_s=t,
            latched=latched,
            u_n=u_n,
            phi=phi,
            phidot=phidot,
            phi0_rad=self.phi0.to(torch.float32),
            **self.reward_args,
        )
        time_outs = self.episode_length_buf >= self.episode_limit
        full = time_outs & (self.episode_length_buf >= self.max_episode_length)  # not the cut first ones
        if self.latch_velocity_weight:
            v_latch = self.ring_reward.charged_velocity(self.v_latch.to(torch.float32))
            per_section = per_section + self._latch_terms(
                latched & ~was_latched, v_latch, full.unsqueeze(-1) & ~latched
            )
        reward = per_section.mean(dim=-1) if self.reduce == "mean" else per_section.min(dim=-1).values
        if self.ring_reward.active:
            reward = reward + self._ring_figure_terms(latched & ~was_latched, latched, full)
        reward = reward * self.reward_scale
        extras = {"time_outs": self._time_outs(time_outs, full), **self._episode_log(full)}
        if self.auto_reset:
            self._reset(time_outs)
        if self.draws is not None and self.mismatch.noisy:
            self._draw_noise()
        return self.get_observations(), reward, time_outs.to(torch.float32), extras

    def _actuate(self) -> None:
        """What real motors pull for the commanded tensions (self.motor_tension, in place): a
        period late where delayed, times each motor's gain, within the ring's limit; a dead motor
        nothing, a stuck one, from its moment on, what it pulled then."""
        d, mm, commanded = self.draws, self.mismatch, self.motor_tension
        pulled = commanded.double()
        if mm.delay_probability:
            pulled = torch.where(d.delayed.unsqueeze(-1), self.tension_prev.double(), pulled)
            self.tension_prev.copy_(commanded)
        pulled = torch.minimum(pulled * d.gain, (self.params.tension_max_n * d.limit).unsqueeze(-1))
        if mm.dead_motor is not None:
            pulled = torch.where(self.motor_index == d.dead.unsqueeze(-1), 0.0, pulled)
        if mm.stuck_motor is not None:
            stuck = self.motor_index == d.stuck.unsqueeze(-1)  # (R, M)
            now = self.episode_length_buf.double() * self.dt  # this step's start
            sticking = (now >= d.stuck_at_s) & ~self.stuck_held
            at_motor = torch.where(stuck, pulled, 0.0).sum(dim=-1)
            self.stuck_tension.copy_(torch.where(sticking, at_motor, self.stuck_tension))
            self.stuck_held |= sticking
            pulled = torch.where(stuck & self.stuck_held.unsqueeze(-1), self.stuck_tension.unsqueeze(-1), pulled)
        commanded.copy_(pulled.to(commanded.dtype))

    def _ring_figure_terms(self, just_latched, latched, full) -> torch.Tensor:
        """Per ring, the RingReward charges of this step (unscaled; see envs.ring_control)."""
        rr, t_d = self.ring_reward, self.geometry.deploy_time_s
        t_end = self.t_s.unsqueeze(-1).expand_as(self.t_latch)
        t_latch = torch.where(latched, self.t_latch.to(torch.float32), t_end)  # unlatched: at the episode's end
        counted = just_latched | (full.unsqueeze(-1) & ~latched)
        out = -rr.latch_time_weight * (counted.float() * rr.charged_lateness_sq(t_latch - t_d)).mean(dim=-1)
        all_latched = latched.all(dim=-1)
        finished = (all_latched & ~self.ring_done) | (full & ~all_latched)
        spread = t_latch.max(dim=-1).values - t_latch.min(dim=-1).values
        self.ring_done |= all_latched
        return out - rr.spread_weight * finished.float() * spread**2

    EPISODE_LOG_KEYS = (
        "/deploy/latched",
        "/deploy/success",
        "/ring/sections_latched",
        "/deploy/latch_time_s",
        "/deploy/latch_velocity_rad_s",
        "/ring/latch_time_spread_s",
        "/ring/latch_velocity_spread_rad_s",
        "/ring/worst_latch_velocity_rad_s",
        "/ring/worst_timing_error_s",
        "/ring/worst_section",
    )

    def episode_log_terms(self, done: torch.Tensor) -> dict:
        """Over the rings that finish now (`done`): per EPISODE_LOG_KEYS key, (sum, count) of what
        its mean averages: the /deploy/* keys of the section env over all their sections (whole
        rings latched and successful, latch times and velocities), and /ring/*: the share of
        sections latched, the spread (max - min) of the latch times and velocities, the worst
        section's latch velocity and timing error (over the rings with a latched section), and the
        section that was worst in most of them (the lowest index of a tie)."""
        ended = done.unsqueeze(-1)
        latched = (self.hinge_mode == ring.MODE_LATCHED) & ended
        t_latch, v_latch = self.t_latch.float(), self.v_latch.float()
        t_d = self.geometry.deploy_time_s
        timing_ok = latched & ((t_latch - t_d).abs() <= SUCCESS_TIME_TOL_S)
        ok = timing_ok & (v_latch <= SUCCESS_VELOCITY_RAD_S) if self.case.cost == 3 else timing_ok
        rings, count = done.sum(), latched.sum()
        zero, inf = torch.zeros_like(t_latch), torch.full_like(t_latch, math.inf)
        t_hi = torch.where(latched, t_latch, -inf).max(dim=-1).values
        t_lo = torch.where(latched, t_latch, inf).min(dim=-1).values
        v_hi, worst = torch.where(latched, v_latch, -inf).max(dim=-1)
        v_lo = torch.where(latched, v_latch, inf).min(dim=-1).values
        timing = torch.where(latched, (t_latch - t_d).abs(), -inf).max(dim=-1).values
        some = latched.any(dim=-1)
        with_some = some.sum()
        per_ring = lambda x: torch.where(some, x, torch.zeros_like(x)).sum()  # noqa: E731
        votes = torch.zeros(self.num_sections, device=self.device).scatter_add_(0, worst, some.float())
        return {
            "/deploy/latched": (((latched.sum(dim=-1) == self.num_sections) & done).sum(), rings),
            "/deploy/success": (((ok.sum(dim=-1) == self.num_sections) & done).sum(), rings),
            "/ring/sections_latched": (count, rings * self.num_sections),
            "/deploy/latch_time_s": (torch.where(latched, t_latch, zero).sum(), count),
            "/deploy/latch_velocity_rad_s": (torch.where(latched, v_latch, zero).sum(), count),
            "/ring/latch_time_spread_s": (per_ring(t_hi - t_lo), with_some),
            "/ring/latch_velocity_spread_rad_s": (per_ring(v_hi - v_lo), with_some),
            "/ring/worst_latch_velocity_rad_s": (per_ring(v_hi), with_some),
            "/ring/worst_timing_error_s": (per_ring(timing), with_some),
            "/ring/worst_section": (torch.argmax(votes).float() * (with_some > 0), (with_some > 0).long()),
        }


class CableTerms:
    """kernels.ring.cable_terms in torch on the env's device: a drawn cable's terms without a trip
    through numpy (what a graph-safe reset writes; float64, as the kernel's own)."""

    def __init__(self, params: ring.RingParams, device):
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), device=device)  # noqa: E731
        radii = ring.pulley_radii(params)
        self.exponent = t(params.wrap_angle_rad * ring.pulley_index(params))  # (N, 3): f = exp(-mu this)
        self.radii = t(radii)
        self.same_top_bottom = torch.as_tensor(radii[:, 0] == radii[:, 2], device=device)

    def terms(self, capstan_mu: torch.Tensor) -> torch.Tensor:
        """(R, N, 3) for the rings' mu_p (R,): kernels.ring.cable_terms_of's three columns."""
        f = torch.exp(-capstan_mu.reshape(-1, 1, 1) * self.exponent)
        r = self.radii
        f_top, f_d, f_bot = f[..., 0], f[..., 1], f[..., 2]
        hb = torch.where(self.same_top_bottom, r[:, 0] * (f_top + f_bot), r[:, 0] * f_top + r[:, 2] * f_bot)
        return torch.stack([hb, r[:, 1] * f_d, f_top], dim=-1)


# --- the ring actor-critic -------------------------------------------------------------------
def _ring_buffers(module: nn.Module, sections: int, motor_of_section, pulley_factor) -> None:
    motor = torch.as_tensor(motor_of_section, dtype=torch.long)
    factor = torch.as_tensor(pulley_factor, dtype=torch.float32)
    if motor.shape != (sections,) or factor.shape != (sections,):
        raise ValueError(
            f"motor_of_section and pulley_factor need {sections} values, got "
            f"{tuple(motor.shape)} and {tuple(factor.shape)}"
        )
    motors = int(motor.max()) + 1
    module.register_buffer("groups", torch.stack([motor == m for m in range(motors)]), persistent=False)
    module.register_buffer("factors", factor, persistent=False)


def ring_actor_kwargs(geometry: SectionGeometry, params: ring.RingParams) -> dict:
    """What RingSectionActor and RingCritic need to know of the ring (plain data, for a config)."""
    motor, _ = ring.cable_layout(params)
    return {
        "sections": params.sections,
        "motor_of_section": motor.tolist(),
        "pulley_factor": section_factors(params).tolist(),
        "u_max_nm": geometry.u_max_nm,
        "pulley_radius_m": params.pulley_radius_m,
        "tension_max_n": params.tension_max_n,
        "phi_latch_rad": geometry.phi_latch_rad,
    }


class RingSectionActor(PaperActor):
    """The paper's two-head actor applied to each motor's observed section (module docstring).

    Input: the ring's "policy" observation (2 N pairs, t_s last if actor_time); output per motor:
    the motor command a_m = u_max / (r_p f_j T_max) a, a the section network's command (a
    Gaussian in the motor's command units: mean and std both scaled). Deterministic output
    (evaluation, exports): `motor_command` of the section's expected clipped command
    E[clip(a, 0, 1)], the very operations truss-eval applies to an exported section policy.
    """

    def __init__(
        self,
        obs,
        obs_groups,
        obs_set,
        output_dim,
        sections: int = 24,
        motor_of_section=None,
        pulley_factor=None,
        u_max_nm: float = 2e-3,
        pulley_radius_m: float = 0.01,
        tension_max_n: float = 5.0,
        phi_latch_rad: float = math.pi,
        actor_time: bool = False,
        **kwargs,
    ):
        self.sections, self.actor_time = int(sections), bool(actor_time)
        super().__init__(obs, obs_groups, obs_set, 1, **kwargs)
        _ring_buffers(
            self, self.sections, motor_of_section or [0] * self.sections, pulley_factor or [1.0] * self.sections
        )
        if self.groups.shape[0] != output_dim:
            raise ValueError(f"the ring has {self.groups.shape[0]} motor(s), the actor {output_dim} output(s)")
        self.u_max_nm, self.pulley_radius_m = float(u_max_nm), float(pulley_radius_m)
        self.tension_max_n, self.phi_latch_rad = float(tension_max_n), float(phi_latch_rad)
        shared = self.mlp.shared[0].out_features
        self.context = nn.Linear(FEATURES - 2, shared, bias=False)  # the spread, zero to start
        nn.init.zeros_(self.context.weight)

    def _get_obs_dim(self, obs, obs_groups, obs_set):
        groups = obs_groups[obs_set]
        total = sum(obs[g].shape[-1] for g in groups)
        expected = 2 * self.sections + int(self.actor_time)
        if total != expected:
            raise ValueError(f"a {self.sections}-section ring's observation has {expected} values, got {total}")
        return groups, 2 + int(self.actor_time)  # the section network's input

    def _features(self, obs: TensorDict):
        x = torch.cat([obs[g] for g in self.obs_groups], dim=-1)
        n = self.sections
        pairs = x[:, : 2 * n].reshape(-1, n, 2)
        feats, factor, _ = ring_features(pairs[..., 0], pairs[..., 1], self.groups, self.factors, self.phi_latch_rad)
        main = feats[..., :2]
        if self.actor_time:
            main = torch.cat([main, x[:, 2 * n :].unsqueeze(1).expand(-1, feats.shape[1], 1)], dim=-1)
        return main, feats[..., 2:], factor

    def _normalize_context(self, ctx: torch.Tensor) -> torch.Tensor:
        norm = self.obs_normalizer
        if not self.obs_normalization:
            return ctx
        mean, std = norm.mean[:2].repeat(2), norm.std[:2].repeat(2)
        return (ctx - mean) / (std + norm.eps)

    def section_output(self, obs: TensorDict):
        """(section (mean, std) (B, M, 2), the observed section's capstan factor f_j (B, M))."""
        main, ctx, factor = self._features(obs)
        net = self.mlp
        z = net.shared[1](net.shared[0](self.obs_normalizer(main)) + self.context(self._normalize_context(ctx)))
        out = torch.cat([net.mean_head(z), net.std_head(z)], dim=-1)
        return out, factor

    def forward(self, obs, masks=None, hidden_state=None, stochastic_output: bool = False):
        out, factor = self.section_output(obs)
        if stochastic_output:
            scale = self.u_max_nm / (self.pulley_radius_m * factor) / self.tension_max_n
            ring_out = (out * scale.unsqueeze(-1)).transpose(-1, -2)  # (B, 2, M): rsl-rl's layout
            self.distribution.update(ring_out)
            return self.distribution.sample()
        std = torch.clamp(out[..., 1], self.distribution.std_range[0], self.distribution.std_range[1])
        return motor_command(
            expected_clipped(out[..., 0], std), factor, self.u_max_nm, self.pulley_radius_m, self.tension_max_n
        )

    def update_normalization(self, obs) -> None:
        if self.obs_normalization:
            main, _, _ = self._features(obs)
            self.obs_normalizer.update(main.reshape(-1, main.shape[-1]))

    def as_jit(self) -> nn.Module:
        return RingPolicyExport(self)

    def as_onnx(self, verbose: bool = False) -> nn.Module:
        # rsl-rl 5.5.1 calls as_onnx(verbose=...), 5.5.2 as_onnx(): the project allows both
        return RingPolicyOnnx(self)


class RingPolicyExport(nn.Module):
    """The ring actor's deterministic command as plain tensor code (TorchScript, ONNX):
    flat ring observation (B, 2 N [+ 1]) -> motor commands (B, M) in [0, 1]."""

    def __init__(self, actor: RingSectionActor):
        super().__init__()
        self.sections, self.actor_time = actor.sections, actor.actor_time
        self.u_max_nm, self.pulley_radius_m = actor.u_max_nm, actor.pulley_radius_m
        self.tension_max_n, self.phi_latch_rad = actor.tension_max_n, actor.phi_latch_rad
        self.register_buffer("groups", actor.groups.detach().clone().cpu())
        self.register_buffer("factors", actor.factors.detach().clone().cpu())
        d = 2 + int(actor.actor_time)
        if actor.obs_normalization:
            norm = actor.obs_normalizer
            mean, std, eps = norm.mean.detach().clone().cpu(), norm.std.detach().clone().cpu(), norm.eps  # copies
        else:
            mean, std, eps = torch.zeros(d), torch.ones(d), 0.0
        self.register_buffer("in_mean", mean)
        self.register_buffer("in_div", std + eps)  # rsl-rl's EmpiricalNormalization, same operations
        self.mlp = copy.deepcopy(actor.mlp).cpu()
        self.context = copy.deepcopy(actor.context).cpu()
        self.std_min, self.std_max = float(actor.distribution.std_range[0]), float(actor.distribution.std_range[1])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = self.sections
        pairs = x[:, : 2 * n].reshape(-1, n, 2)
        feats, factor, _ = ring_features(pairs[:, :, 0], pairs[:, :, 1], self.groups, self.factors, self.phi_latch_rad)
        main = feats[:, :, :2]
        if self.actor_time:
            main = torch.cat([main, x[:, 2 * n :].unsqueeze(1).expand(-1, feats.shape[1], 1)], dim=-1)
        b, m = factor.shape[0], factor.shape[1]
        # one row per (ring, motor), as a section policy is evaluated (identical rounding)
        main = ((main - self.in_mean) / self.in_div).reshape(b * m, -1)
        ctx = ((feats[:, :, 2:] - self.in_mean[:2].repeat(2)) / self.in_div[:2].repeat(2)).reshape(b * m, -1)
        z = self.mlp.shared[1](self.mlp.shared[0](main) + self.context(ctx))
        mean = self.mlp.mean_head(z)[:, 0]
        std = torch.clamp(self.mlp.std_head(z)[:, 0], self.std_min, self.std_max)
        a = expected_clipped(mean, std).reshape(b, m)
        return motor_command(a, factor, self.u_max_nm, self.pulley_radius_m, self.tension_max_n)

    @torch.jit.export
    def reset(self) -> None:
        pass


class RingPolicyOnnx(RingPolicyExport):
    is_recurrent = False

    def get_dummy_inputs(self):
        x = torch.stack([torch.full((self.sections,), 1.0), torch.zeros(self.sections)], dim=-1).reshape(1, -1)
        return (torch.cat([x, torch.zeros(1, 1)], dim=-1) if self.actor_time else x,)

    @property
    def input_names(self):
        return ["obs"]

    @property
    def output_names(self):
        return ["actions"]


class RingCritic(MLPModel):
    """The section's critic on [phi, phidot, t/15] of the observed section (motor 0's), its first
    layer widened to every motor's features with zero weights to start (so a section critic
    loads into it and values the ring as it valued that section)."""

    def __init__(
        self,
        obs,
        obs_groups,
        obs_set,
        output_dim,
        sections: int = 24,
        motor_of_section=None,
        pulley_factor=None,
        u_max_nm: float = 2e-3,
        pulley_radius_m: float = 0.01,
        tension_max_n: float = 5.0,
        phi_latch_rad: float = math.pi,
        **kwargs,
    ):
        self.sections = int(sections)
        super().__init__(obs, obs_groups, obs_set, output_dim, **kwargs)
        _ring_buffers(
            self, self.sections, motor_of_section or [0] * self.sections, pulley_factor or [1.0] * self.sections
        )
        self.phi_latch_rad = float(phi_latch_rad)
        motors = self.groups.shape[0]
        self.context = nn.Linear(FEATURES * motors - 2, self.mlp[0].out_features, bias=False)
        nn.init.zeros_(self.context.weight)

    def _get_obs_dim(self, obs, obs_groups, obs_set):
        groups = obs_groups[obs_set]
        total = sum(obs[g].shape[-1] for g in groups)
        if total != 2 * self.sections + 1:
            raise ValueError(
                f"a {self.sections}-section ring's critic observation has {2 * self.sections + 1} values, got {total}"
            )
        return groups, 3

    def _features(self, obs: TensorDict):
        x = torch.cat([obs[g] for g in self.obs_groups], dim=-1)
        n = self.sections
        pairs = x[:, : 2 * n].reshape(-1, n, 2)
        feats, _, _ = ring_features(pairs[..., 0], pairs[..., 1], self.groups, self.factors, self.phi_latch_rad)
        main = torch.cat([feats[:, 0, :2], x[:, -1:]], dim=-1)
        rest = feats.reshape(feats.shape[0], -1)[:, 2:]
        return main, rest

    def forward(self, obs, masks=None, hidden_state=None, stochastic_output: bool = False):
        main, rest = self._features(obs)
        norm = self.obs_normalizer
        if self.obs_normalization:
            mean, std = norm.mean[:2], norm.std[:2]
            k = rest.shape[-1] // 2
            rest = (rest - mean.repeat(k)) / (std.repeat(k) + norm.eps)
        h = self.mlp[0](norm(main)) + self.context(rest)
        for j in range(1, len(self.mlp)):
            h = self.mlp[j](h)
        return h

    def update_normalization(self, obs) -> None:
        if self.obs_normalization:
            self.obs_normalizer.update(self._features(obs)[0])


def load_section_checkpoint(actor: RingSectionActor, critic: RingCritic, checkpoint: dict) -> str:
    """Load a checkpoint into the ring actor-critic: a ring run's as it is, a section run's into
    the section networks (the context weights stay zero). Returns "ring" or "section"."""
    a, c = checkpoint["actor_state_dict"], checkpoint["critic_state_dict"]
    if "context.weight" in a:
        actor.load_state_dict(a)
        critic.load_state_dict(c)
        return "ring"
    want = actor.mlp.shared[0].in_features
    got = a["mlp.shared.0.weight"].shape[1] if "mlp.shared.0.weight" in a else None
    if got != want:
        raise ConfigError(f"--init-from: a section actor with {want} inputs expected, got {got}")
    missing = set(actor.load_state_dict(a, strict=False).missing_keys)
    if missing - {"context.weight"}:
        raise ConfigError(f"--init-from: the section actor lacks {sorted(missing - {'context.weight'})}")
    if "mlp.0.weight" in c and c["mlp.0.weight"].shape[1] == critic.mlp[0].in_features:
        critic.load_state_dict(c, strict=False)
    return "section"
