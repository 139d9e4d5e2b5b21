"""The deterministic evaluation after each iteration, on the training GPU as one CUDA graph.

The evaluation that chooses the best policy (train/structures/base.py, Training.run_evaluation)
deploys the current policy once per evaluation friction (or per ring of the structure's fixed
ensemble) for a whole episode: 300 control steps of a few envs, a few hundred small launches
each. On the CPU it runs on a copy of the policy (in the training process or a worker process);
here it runs on the training device, as one graph: the evaluation env's reset, then every step's
deterministic command of the live actor (its current weights, no copy), the env's step and the
record of the state, command and reward. One replay and one read per evaluation; the records
become the same Deployments and the same verdict (`Training.judge`) as on the CPU, to float32
rounding.

Only an evaluation that is one fixed episode can be captured: the structure's `evaluation_env`
gives none where the evaluation draws anything (a case's [mismatch] draws, a [selection] table),
and the trainer then evaluates on the CPU as before.
"""

from __future__ import annotations

import numpy as np
import torch


class DeviceEvaluation:
    """The per-iteration evaluation of a Trainer (`t`) on its device, captured once (its stream:
    train.ppo.device_loop.TrainingStream) and replayed at every `verdict()`."""

    def __init__(self, t, env, stream=None):
        self.t, self.env, self.stream = t, env, stream
        self.ctx = t.eval_context()
        self.frictions = list(self.ctx.eval_frictions)
        self.policy = t.runner.alg.get_policy()  # the live actor: deterministic output, current weights
        r, steps = env.num_envs, env.max_episode_length
        phi, _ = env.state_tensors()
        command, tension = env.applied_tensors()
        dev = env.device
        self.phi = torch.zeros(steps + 1, *phi.shape, dtype=phi.dtype, device=dev)
        self.phidot = torch.zeros_like(self.phi)
        self.command = torch.zeros(steps, *command.shape, dtype=command.dtype, device=dev)
        self.tension = torch.zeros(steps, *tension.shape, dtype=tension.dtype, device=dev)
        self.reward = torch.zeros(steps, r, device=dev)
        self.graph = None
        self.runs = 0

    def episode(self) -> None:
        """The evaluation's episode (what the graph holds): the env from its start, every step recorded."""
        env = self.env
        with torch.inference_mode():
            env.restart()
            obs = env.get_observations()
            phi, phidot = env.state_tensors()
            self.phi[0].copy_(phi)
            self.phidot[0].copy_(phidot)
            for k in range(env.max_episode_length):
                obs, rew, _, _ = env.step(self.policy(obs).reshape(env.num_envs, env.num_actions))
                command, tension = env.applied_tensors()
                self.command[k].copy_(command)
                self.tension[k].copy_(tension)
                self.reward[k].copy_(rew)
                phi, phidot = env.state_tensors()
                self.phi[k + 1].copy_(phi)
                self.phidot[k + 1].copy_(phidot)

    def verdict(self) -> dict:
        """The current policy's evaluation: Training.judge's verdict on its deployments."""
        from envs.evaluate import deployments_of
        from train.ppo.device_loop import EAGER

        if self.stream is not None and self.runs > 0 and self.graph is None:  # the first runs eagerly
            graph = self.stream.capture_or_none(self.episode, "evaluation", generators=(self.env.generator,))
            self.graph = EAGER if graph is None else graph
        if self.graph is None or self.graph is EAGER:
            self.episode()
        else:
            self.graph.replay()
        self.runs += 1
        phi, phidot, command, tension = (
            x.cpu().numpy().astype(np.float64) for x in (self.phi, self.phidot, self.command, self.tension)
        )
        reward = (self.reward.cpu().numpy() / self.env.reward_scale).astype(np.float64)  # as run_episodes rounds it
        t_d = self.env.geometry.deploy_time_s
        deployments = deployments_of(
            self.env, self.frictions, self.ctx.case.cost, t_d, phi, phidot, command, tension, reward
        )
        return self.t.spec.judge(self.ctx, deployments)
