"""PPO training throughput (truss-bench --structure training): env-steps/s of rsl-rl's loop on a
structure's env, beside a zero-cost env of the same shapes.

torch, rsl-rl, Warp and the envs are imported where used (truss-bench checks its flags first).
"""

from __future__ import annotations

import contextlib
import io
import statistics
import time

from train.ppo.run_config import rsl_rl_config
from train.structures.section import sync


class ZeroCostEnv:
    """The cheapest possible VecEnv with a real env's shapes (the section env's by default):
    rsl-rl's own ceiling."""

    def __init__(self, num_envs, device, max_episode_length=300, policy_dim=2, critic_dim=3, num_actions=1):
        import torch
        from tensordict import TensorDict

        self.num_envs, self.device, self.cfg = num_envs, torch.device(device), {}
        self.num_actions = num_actions
        self.max_episode_length = max_episode_length
        self.episode_length_buf = torch.zeros(num_envs, dtype=torch.long, device=device)
        self._obs = TensorDict(
            {
                "policy": torch.zeros(num_envs, policy_dim, device=device),
                "critic": torch.zeros(num_envs, critic_dim, device=device),
            },
            batch_size=[num_envs],
        )
        self._zeros = torch.zeros(num_envs, device=device)
        self._extras = {"time_outs": torch.zeros(num_envs, dtype=torch.bool, device=device)}

    def get_observations(self):
        return self._obs

    def step(self, actions):
        return self._obs, self._zeros, self._zeros, self._extras


def bench_training(n, device, iterations, env_kind="real", ring_control=None, repeats=1):
    """env-steps/s of rsl-rl's OnPolicyRunner (collection + update) on the section env, or with
    `ring_control` (a ring-control file) on its ring env; env_kind "zero": on a zero-cost env of
    the same shapes and networks instead. The median of `repeats` timings of `iterations`
    iterations each, after 2 of warm-up."""
    import torch
    from rsl_rl.runners import OnPolicyRunner

    from envs.cases import load_case, load_train_settings

    torch.manual_seed(0)
    if ring_control is not None:
        from train.structures.ring import ring_control_env, ring_control_rsl_rl_config

        env, case, control = ring_control_env(ring_control, n, device)
        cfg = ring_control_rsl_rl_config(case, load_train_settings(), control)
        if env_kind == "zero":
            obs = env.get_observations()
            env = ZeroCostEnv(
                n, device, env.max_episode_length, obs["policy"].shape[1], obs["critic"].shape[1], env.num_actions
            )
    else:
        from envs.section_env import SectionDeployEnv

        case = load_case(3)
        env = SectionDeployEnv(case, n, device=device, desync=True) if env_kind == "real" else ZeroCostEnv(n, device)
        cfg = rsl_rl_config(case, load_train_settings(), None)
    with contextlib.redirect_stdout(io.StringIO()):
        runner = OnPolicyRunner(env, cfg, log_dir=None, device=device)
        runner.learn(2)  # warm-up: compile, allocate
        seconds = []
        for _ in range(repeats):
            sync(device)
            t0 = time.perf_counter()
            runner.learn(iterations)
            sync(device)
            seconds.append(time.perf_counter() - t0)
    return n * cfg["num_steps_per_env"] * iterations / statistics.median(seconds)
