"""PPO training throughput (truss-bench --structure training): env-steps/s of a PPO iteration
(collection and update) on a structure's env, beside a zero-cost env of the same shapes, with
either learner: rsl-rl's own loop (OnPolicyRunner.learn) or the device learner (train/ppo/
device_loop.py: on CUDA its graphs).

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
    rsl-rl's own ceiling. Graph-safe: it reads nothing and logs nothing."""

    EPISODE_LOG_KEYS = ()

    def __init__(self, num_envs, device, max_episode_length=300, policy_dim=2, critic_dim=3, num_actions=1):
        import torch
        from tensordict import TensorDict

        self.num_envs, self.device, self.cfg = num_envs, torch.device(device), {}
        self.num_actions = num_actions
        self.max_episode_length = max_episode_length
        self.wp_device = "cpu" if self.device.type == "cpu" else f"cuda:{self.device.index or 0}"
        self.generator = torch.Generator(device=self.device)
        self.episode_length_buf = torch.zeros(num_envs, dtype=torch.long, device=device)
        self._obs = TensorDict(
            {
                "policy": torch.zeros(num_envs, policy_dim, device=device),
                "critic": torch.zeros(num_envs, critic_dim, device=device),
            },
            batch_size=[num_envs],
        )
        self._zeros = torch.zeros(num_envs, device=device)
        self._extras = {"time_outs": torch.zeros(num_envs, dtype=torch.bool, device=device), "log_terms": {}}

    def get_observations(self):
        return self._obs

    def step(self, actions):
        return self._obs, self._zeros, self._zeros, self._extras


LEARNERS = ("rsl-rl", "device")
SPREAD_WARNING = 1.5  # timings of one setting spread more than this (max/min): the bench warns


def training_setup(n, device, env_kind="real", ring_control=None, learner="rsl-rl"):
    """(env, rsl-rl config) of a training bench: case 3's section env, or the ring env of a
    ring-control file; env_kind "zero": a zero-cost env of the same shapes instead."""
    from envs.cases import load_case, load_train_settings

    graph_safe = learner == "device"
    if ring_control is not None:
        from train.structures.ring import ring_control_env, ring_control_rsl_rl_config

        env, case, control = ring_control_env(ring_control, n, device, graph_safe=graph_safe)
        cfg = ring_control_rsl_rl_config(case, load_train_settings(), control)
        if env_kind == "zero":
            obs = env.get_observations()
            env = ZeroCostEnv(
                n, device, env.max_episode_length, obs["policy"].shape[1], obs["critic"].shape[1], env.num_actions
            )
    else:
        from envs.section_env import SectionDeployEnv

        case = load_case(3)
        if env_kind == "real":
            env = SectionDeployEnv(case, n, device=device, desync=True, graph_safe=graph_safe)
        else:
            env = ZeroCostEnv(n, device)
        cfg = rsl_rl_config(case, load_train_settings(), None)
    if learner == "device":
        cfg["algorithm"]["class_name"] = "train.ppo.device_ppo:DevicePPO"
    return env, cfg


def bench_training(n, device, iterations, env_kind="real", ring_control=None, repeats=1, learner="rsl-rl"):
    """env-steps/s of PPO training (collection + update) with `learner` (LEARNERS) on the
    section env, or with `ring_control` (a ring-control file) on its ring env; env_kind "zero":
    on a zero-cost env of the same shapes and networks instead. The median of `repeats`
    timings of `iterations` iterations each, after 2 of warm-up (the device learner's first
    runs eagerly, its second captures the graphs). Returns (env-steps/s, max/min of the timings)."""
    import torch
    from rsl_rl.runners import OnPolicyRunner

    torch.manual_seed(0)
    stream = None
    if learner == "device" and torch.device(device).type == "cuda":
        from train.ppo.device_loop import TrainingStream

        stream = TrainingStream(device, "cuda:0" if device == "cuda" else device)
    env, cfg = training_setup(n, device, env_kind, ring_control, learner)
    with contextlib.redirect_stdout(io.StringIO()):
        runner = OnPolicyRunner(env, cfg, log_dir=None, device=device)
        if learner == "device":
            from train.ppo.device_loop import DeviceLearner

            loop = DeviceLearner(runner, stream)

            def run(k):
                for it in range(k):
                    loop.iterate(it)

        else:
            run = runner.learn
        run(2)  # warm-up: kernels, allocations (and the device learner's graphs)
        seconds = []
        for _ in range(repeats):
            sync(device)
            t0 = time.perf_counter()
            run(iterations)
            sync(device)
            seconds.append(time.perf_counter() - t0)
    if stream is not None:
        stream.release()
    return n * cfg["num_steps_per_env"] * iterations / statistics.median(seconds), max(seconds) / min(seconds)
