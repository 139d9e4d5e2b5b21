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

A section episode under the paper's actor needs no graph at all: `SectionEpisodeKernel` runs the
whole episode, the actor's layers included, in one Warp launch (kernels/section_episode.py), one
thread per friction, and the rewards follow from its records. The graph holds everything else (a
section under a tracking law, the ring).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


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
        self.kernel = SectionEpisodeKernel.for_(env, self.policy)  # None: the graph's episode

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

        if self.kernel is not None:
            self.kernel.run(self)
            reward = self.reward.cpu().numpy().astype(np.float64)  # unscaled already
        else:
            if self.stream is not None and self.runs > 0 and self.graph is None:  # the first runs eagerly
                graph = self.stream.capture_or_none(self.episode, "evaluation", generators=(self.env.generator,))
                self.graph = EAGER if graph is None else graph
            if self.graph is None or self.graph is EAGER:
                self.episode()
            else:
                self.graph.replay()
            reward = (self.reward.cpu().numpy() / self.env.reward_scale).astype(np.float64)  # as run_episodes rounds it
        self.runs += 1
        phi, phidot, command, tension = (
            x.cpu().numpy().astype(np.float64) for x in (self.phi, self.phidot, self.command, self.tension)
        )
        t_d = self.env.geometry.deploy_time_s
        deployments = deployments_of(
            self.env, self.frictions, self.ctx.case.cost, t_d, phi, phidot, command, tension, reward
        )
        return self.t.spec.judge(self.ctx, deployments)


class SectionEpisodeKernel:
    """The evaluation's episode of a section under the paper's actor (envs.actor.PaperActor) as
    one launch of kernels/section_episode.py, its weights read from the live network."""

    @classmethod
    def for_(cls, env, policy):
        """The kernel's episode for this env and policy, or None where it does not apply: another
        structure or actor, a tracking law, sensor noise or any other draw."""
        from envs.section_env import SectionDeployEnv
        from kernels.section_episode import ACTIVATIONS

        fits = (
            isinstance(env, SectionDeployEnv)
            and env.tracking_law is None
            and env.draws is None
            and getattr(policy, "obs_groups", None) == ["policy"]
            and _two_head_layout(policy) is not None
            and _activation_name(policy.mlp.shared[1]) in ACTIVATIONS
        )
        return cls(env, policy) if fits else None

    def __init__(self, env, policy):
        import warp as wp

        self.env, self.policy = env, policy
        steps, r = env.max_episode_length, env.num_envs
        self.command = torch.zeros(steps, r, device=env.device)
        self.latched = torch.zeros(steps, r, dtype=torch.int32, device=env.device)
        self.records = {"command": wp.from_torch(self.command), "latched": wp.from_torch(self.latched)}
        self._policy, self._views_of = None, None  # the weights' views, and the addresses they view
        net = policy.mlp
        self.widths = (net.shared[0].in_features, net.shared[0].out_features, net.mean_head[0].out_features)

    def run(self, evaluation) -> None:
        """The episode into `evaluation`'s records (phi, phidot, command [N m], reward unscaled)."""
        import warp as wp

        from kernels.section_episode import run_episode

        env = self.env
        with torch.inference_mode():
            records = dict(self.records, phi=wp.from_torch(evaluation.phi[:, :, 0]))
            records["phidot"] = wp.from_torch(evaluation.phidot[:, :, 0])
            run_episode(env.model, env.state, env.phi0_wp, self.weights(), self.widths, records)
            evaluation.command[:, :, 0].copy_(self.command * env.geometry.u_max_nm)  # as the env's step applies it
            evaluation.reward.copy_(
                env.episode_rewards(evaluation.phi[:, :, 0], evaluation.phidot[:, :, 0], self.command, self.latched)
            )

    def weights(self):
        """The live actor as the kernel's TwoHeadPolicy: views of its tensors, no copy, made again
        only where a tensor has moved (the normalizer's std is a new tensor at each eager update)."""
        import warp as wp

        from kernels.section_episode import ACTIVATIONS, OUTPUTS, TwoHeadPolicy

        a, net = self.policy, self.policy.mlp
        norm = a.obs_normalizer
        layers = [net.shared[0], net.mean_head[0], net.mean_head[2], net.std_head[0], net.std_head[2]]
        tensors = [norm._mean[0], norm._std[0]] if hasattr(norm, "_mean") else [layers[0].bias] * 2
        tensors += [t for layer in layers for t in (layer.weight, layer.bias)]
        key = tuple(t.data_ptr() for t in tensors)
        if key == self._views_of:
            return self._policy
        views = [wp.from_torch(t.detach()) for t in tensors]
        pol = TwoHeadPolicy()
        pol.normalize = int(hasattr(norm, "_mean"))  # else the first two are read by nothing
        pol.obs_mean, pol.obs_std, pol.obs_eps = views[0], views[1], float(getattr(norm, "eps", 0.0))
        pol.w_shared, pol.b_shared, pol.w_mean1, pol.b_mean1, pol.w_mean2, pol.b_mean2 = views[2:8]
        pol.w_std1, pol.b_std1, pol.w_std2, pol.b_std2 = views[8:12]
        pol.activation = ACTIVATIONS[_activation_name(net.shared[1])]
        (mean_kind, mean_scale), (std_kind, std_scale) = _two_head_layout(a)
        pol.mean_output, pol.mean_scale = OUTPUTS[mean_kind], mean_scale
        pol.std_output, pol.std_scale = OUTPUTS[std_kind], std_scale
        pol.std_min, pol.std_max = (float(v) for v in a.distribution.std_range)
        self._policy, self._views_of = pol, key
        return pol


def _activation_name(module) -> str | None:
    return {nn.Tanh: "tanh", nn.ELU: "elu", nn.ReLU: "relu"}.get(type(module))


def _two_head_layout(policy):
    """((mean output, scale), (std output, scale)) of a PaperActor's TwoHeadNet whose deterministic
    command is the expected clipped one, with rsl-rl's normalizer or none; else None."""
    from envs.actor import ClippedCommandGaussian, ScaledTanh, TwoHeadNet

    net, norm = getattr(policy, "mlp", None), getattr(policy, "obs_normalizer", None)
    if not isinstance(net, TwoHeadNet) or not isinstance(getattr(policy, "distribution", None), ClippedCommandGaussian):
        return None
    if not (isinstance(norm, nn.Identity) or hasattr(norm, "_mean")):
        return None
    out = []
    for head in (net.mean_head, net.std_head):
        act = head[3]
        if isinstance(act, ScaledTanh):
            out.append(("tanh_scaled", act.scale))
        elif isinstance(act, nn.Softplus) and act.beta == 1.0 and act.threshold == 20.0:
            out.append(("softplus", 1.0))
        else:
            return None
    if type(net.mean_head[1]) is not type(net.shared[1]) or type(net.std_head[1]) is not type(net.shared[1]):
        return None
    return tuple(out)
