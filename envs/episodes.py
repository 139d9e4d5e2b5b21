"""What the section and the ring envs share: the case's reward terms, the per-env friction
draws of a curriculum, desynchronized first episodes, and what an episode's end tells PPO."""

from __future__ import annotations

import math

import torch

from envs.rewards import COSTS, latch_penalty

# How a full episode's end (its 15 s run out) is reported to PPO (docs/model.md section 3.1):
# "time_out": every end is a time-out, and rsl-rl adds gamma V(s) to the last reward of every
# episode; "terminal": the deployment is over, nothing follows, and only a desynchronized first
# episode, cut short, is a time-out that PPO bootstraps.
EPISODE_ENDS = ("time_out", "terminal")


class DeploymentEpisodes:
    """Mixin over an env with `device`, `generator`, `num_envs`, `max_episode_length`, `episode_limit`."""

    friction_range_nms: tuple[float, float] | None = None  # (low, high) while a curriculum draws frictions
    episode_end: str = "time_out"  # EPISODE_ENDS
    graph_safe: bool = False  # a step that reads nothing back to the host (envs.reset_draws)
    _friction_range_t: torch.Tensor | None = None  # graph-safe: the range on the device

    def _set_episode_end(self, episode_end: str) -> None:
        if episode_end not in EPISODE_ENDS:
            raise ValueError(f"episode_end must be one of {', '.join(EPISODE_ENDS)}, got {episode_end!r}")
        self.episode_end = episode_end

    def _time_outs(self, ended: torch.Tensor, full: torch.Tensor) -> torch.Tensor:
        """Of the episodes ending now (`ended`; `full`: those that ran the whole 15 s), the ones
        PPO should bootstrap as cut short (extras["time_outs"]). The critic observes t, so a full
        episode's value ends with it; bootstrapping its last step with gamma V(s) would make the
        critic chase its own fixed point V = r / (1 - gamma) there (500 r at gamma = 0.998)."""
        return ended & ~full if self.episode_end == "terminal" else ended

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
        self._set_friction_range((float(low_nms), float(high_nms)))

    def _set_friction_range(self, low_high) -> None:
        """The range as numbers, and (graph-safe) in a device tensor that a captured step reads."""
        self.friction_range_nms = None if low_high is None else (float(low_high[0]), float(low_high[1]))
        if self.graph_safe and low_high is not None:
            if self._friction_range_t is None:
                self._friction_range_t = torch.zeros(2, dtype=self.friction.dtype, device=self.device)
            self._friction_range_t[0].fill_(self.friction_range_nms[0])  # no host-to-device copy
            self._friction_range_t[1].fill_(self.friction_range_nms[1])

    def friction_range(self):
        """(low, high) to draw from: numbers, or (graph-safe) the device tensor's two entries."""
        if self.graph_safe:
            return self._friction_range_t[0], self._friction_range_t[1]
        return self.friction_range_nms

    def _uniform(self, draw, low, high):
        """Uniform in [low, high] for the envs a reset draws for (envs.reset_draws)."""
        return low + (high - low) * draw.rand(generator=self.generator)

    def _episode_log(self, full: torch.Tensor) -> dict:
        """The extras of a step for the episodes that end now in full (`full`): graph-safe, the
        sums and counts of episode_log_terms ("log_terms", read by the device learner once per
        iteration); else their means where there is something to average ("log")."""
        if not self.auto_reset:  # an evaluation's env: its caller reads the deployment, not these
            return {"log": {}, "log_terms": {}}
        terms = self.episode_log_terms(full)
        if self.graph_safe:
            return {"log": {}, "log_terms": terms}
        if not bool(full.any()):
            return {"log": {}}
        counts = torch.stack([c for _, c in terms.values()]).tolist()
        return {"log": {k: total / c for (k, (total, c)), n in zip(terms.items(), counts) if n > 0}}
