"""What the section and the ring envs share: the case's reward terms, the per-env friction
draws of a curriculum, and desynchronized first episodes."""

from __future__ import annotations

import math

import torch

from envs.rewards import COSTS, latch_penalty


class DeploymentEpisodes:
    """Mixin over an env with `device`, `generator`, `num_envs`, `max_episode_length`, `episode_limit`."""

    friction_range_nms: tuple[float, float] | None = None  # (low, high) while a curriculum draws frictions

    def _setup_reward(self, case, geometry) -> None:
        r = case.reward
        f = lambda x: torch.tensor(x, dtype=torch.float32, device=self.device)  # noqa: E731
        self.reward_fn = COSTS[case.cost]
        self.reward_args = dict(
            deploy_time_s=geometry.deploy_time_s,
            phi_d_rad=geometry.phi_latch_rad,
            q1=f(r["q1"]),
            q2=f(r["q2"]),
            r1=f(r["r1"]),
            r2=f(r["r2"]),
            t_switch_s=r["t_switch_s"],
            constant=r["constant"],
        )
        self.reward_scale = r["scale"]
        self.latch_velocity_weight = r["latch_velocity_weight"]
        self.unlatched_velocity_rad_s = r["unlatched_velocity_rad_s"]

    def _latch_terms(self, just_latched, v_latch, unlatched_at_end):
        """The case's one-off -w v_latch^2 at each latch, and -w v_u^2 (v_u: the case's, or the ring
        env's, unlatched_velocity_rad_s) for what is still unlatched when a full episode ends: with
        a large w, a policy that never latches would otherwise pay less than one that latches hard."""
        terms = latch_penalty(just_latched, v_latch, self.latch_velocity_weight)
        if self.unlatched_velocity_rad_s:
            terms = terms + latch_penalty(
                unlatched_at_end, torch.full_like(terms, self.unlatched_velocity_rad_s), self.latch_velocity_weight
            )
        return terms

    def _desynchronize(self) -> None:
        """Cut each env's first episode at a random length (see the section env's docstring)."""
        self.episode_limit.copy_(
            torch.randint(
                1, self.max_episode_length + 1, (self.num_envs,), generator=self.generator, device=self.device
            )
        )

    def set_friction_range(self, low_nms: float, high_nms: float) -> None:
        """Draw each env's friction uniformly from [low, high] at its next reset."""
        if not (0.0 <= low_nms <= high_nms) or not math.isfinite(high_nms):
            raise ValueError(f"friction range must satisfy 0 <= low <= high, got [{low_nms}, {high_nms}]")
        self.friction_range_nms = (float(low_nms), float(high_nms))

    def _uniform(self, n, low, high):
        return low + (high - low) * torch.rand(n, generator=self.generator, device=self.device)
