"""rsl-rl's on-policy loop with what a deployment study needs around each iteration.

`TrussRunner.learn` is rsl-rl's `OnPolicyRunner.learn` loop (rollout, returns, PPO update,
TensorBoard scalars) with three additions: every value from the env is checked to be finite
(a NaN stops the run naming env, step and value), `hooks.before_iteration` /
`hooks.after_iteration` run around each iteration (curriculum, deterministic evaluation,
checkpoints, the progress line), and a SIGINT or SIGTERM ends the run cleanly after the
iteration in progress.

An iteration is rsl-rl's own (`stock_iteration`: its PPO, its logger's bookkeeping), or, with
the device learner (`[runner] learner`, train/ppo/device_loop.py), the same iteration with its
numbers on the device and, on CUDA, captured in CUDA graphs.
"""

from __future__ import annotations

import contextlib
import copy
import io
import os
import signal
import threading
import time
from pathlib import Path

import torch
from rsl_rl.runners import OnPolicyRunner


class NonFiniteError(ValueError):
    """A NaN or inf in the state, action or reward: the run stops before it reaches the optimizer."""


class Interrupted(BaseException):
    """A SIGINT or SIGTERM stopped the run; `phase` says where (a BaseException, as
    KeyboardInterrupt: no `except Exception` on the way swallows it)."""

    def __init__(self, signum: int, phase: str = "training"):
        super().__init__(signal.Signals(signum).name)
        self.signum, self.phase = signum, phase


def check_finite(name: str, tensor: torch.Tensor, it: int, step: int) -> None:
    bad = ~torch.isfinite(tensor)
    if bool(bad.any()):
        index = bad.nonzero()[0]
        env = int(index[0])
        value = tensor[tuple(index.tolist())].item()
        raise NonFiniteError(f"non-finite {name} {value} in env {env} at iteration {it}, step {step}")


def check_rollout_finite(storage, last_obs, it: int) -> None:
    """The first non-finite action, reward or observation of a stored rollout, in the order the
    stock loop checks them (each step's action, reward, then the observation after it), named as
    check_finite names it (the device learner's check, after the rollout: its rewards include
    rsl-rl's time-out bootstrap, which keeps a NaN a NaN)."""
    steps = storage.num_transitions_per_env
    for step in range(steps):
        check_finite("action", storage.actions[step], it, step)
        check_finite("reward", storage.rewards[step], it, step)
        after = storage.observations[step + 1] if step + 1 < steps else last_obs
        for group in after.keys():
            check_finite(f"observation '{group}'", after[group], it, step)
    raise NonFiniteError(f"non-finite value in the rollout of iteration {it}")


class TrussRunner(OnPolicyRunner):
    def __init__(
        self, env, train_cfg: dict, log_dir: str | None, device: str, hooks, device_learner: bool = False, stream=None
    ):
        """device_learner: iterate with train.ppo.device_loop.DeviceLearner (the config's algorithm
        a DevicePPO), capturing its graphs on `stream` (a TrainingStream; None: eagerly)."""
        with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints the models; the run.json has them
            super().__init__(env, train_cfg, log_dir=log_dir, device=device)
        self.hooks = hooks
        self.use_device_learner, self.stream = device_learner, stream
        self.device_learner = None  # made at the first iteration, after the weights are loaded
        self.stop_signal: int | None = None
        self._deferring = False
        # rsl-rl stores `git diff` of the repositories listed here in the run dir: this project's
        # own checkout, not the one that rsl-rl happens to be installed in
        self.logger.git_status_repos = [str(Path(__file__).resolve().parents[2])]

    def _on_signal(self, signum, _frame):
        if self.stop_signal is not None:  # a second signal: stop now
            raise KeyboardInterrupt
        self.stop_signal = signum
        print(
            f"\n{signal.Signals(signum).name}: stopping at the next safe point (after the current iteration)",
            flush=True,
        )

    @contextlib.contextmanager
    def deferred_signals(self):
        """SIGINT and SIGTERM only set stop_signal (the loop stops after the iteration, the
        trainer after its evaluation or export); a second one stops at once."""
        if self._deferring or threading.current_thread() is not threading.main_thread():
            yield
            return
        handlers = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        self._deferring = True
        try:
            yield
        finally:
            self._deferring = False
            for s, h in handlers.items():
                signal.signal(s, h)

    def learn(self, num_learning_iterations: int, init_at_random_ep_len: bool = False) -> None:
        try:
            with self.deferred_signals():
                self._learn(num_learning_iterations)
        finally:
            if self.logger.writer is not None:
                self.logger.writer.flush()
                self.logger.writer.close()
                self.logger.writer = None

    def _configure_multi_gpu(self) -> None:
        """rsl-rl's multi-GPU setup (NCCL, one GPU per rank), plus gloo when the device is the CPU."""
        world = int(os.getenv("WORLD_SIZE", "1"))
        if world > 1 and torch.device(self.device).type == "cpu":
            self.gpu_world_size, self.is_distributed = world, True
            self.gpu_local_rank = int(os.getenv("LOCAL_RANK", "0"))
            self.gpu_global_rank = int(os.getenv("RANK", "0"))
            self.cfg["multi_gpu"] = {
                "global_rank": self.gpu_global_rank,
                "local_rank": self.gpu_local_rank,
                "world_size": world,
            }
            if not torch.distributed.is_initialized():
                torch.distributed.init_process_group(backend="gloo", rank=self.gpu_global_rank, world_size=world)
            return
        super()._configure_multi_gpu()

    def parameter_digest(self) -> str:
        """A short hash of the actor and critic parameters (to compare ranks)."""
        import hashlib

        h = hashlib.sha256()
        for model in (self.alg.actor, self.alg.critic):
            for t in model.state_dict().values():
                h.update(t.detach().cpu().numpy().tobytes())
        return h.hexdigest()[:16]

    def _learn(self, num_learning_iterations: int) -> None:
        obs = self.env.get_observations().to(self.device)
        self.alg.train_mode()
        if self.is_distributed:  # every rank starts from rank 0's parameters
            self.alg.broadcast_parameters()
        with contextlib.redirect_stdout(io.StringIO()):
            self.logger.init_logging_writer()
        start_it = self.current_learning_iteration
        total_it = start_it + num_learning_iterations
        iterate = self.stock_iteration
        if self.use_device_learner:
            if self.device_learner is None:
                from train.ppo.device_loop import DeviceLearner

                self.device_learner = DeviceLearner(self, self.stream)
            iterate = self.device_learner.iterate
        self._obs = obs
        for it in range(start_it, total_it):
            self.hooks.before_iteration(it)
            episode_logs, collect_time, learn_time, loss_dict = iterate(it)
            self.current_learning_iteration = it + 1  # a checkpoint saved now resumes at it + 1
            with contextlib.redirect_stdout(io.StringIO()):  # our progress line replaces its block
                self.logger.log(
                    it=it,
                    start_it=start_it,
                    total_it=total_it,
                    collect_time=collect_time,
                    learn_time=learn_time,
                    loss_dict=loss_dict,
                    learning_rate=self.alg.learning_rate,
                    action_std=self.alg.get_policy().output_std,
                    rnd_weight=None,
                )
            stop = self.hooks.after_iteration(it, total_it, collect_time + learn_time, episode_logs)
            if self.stop_signal is not None:
                self.hooks.checkpoint()  # the last finished iteration
                raise Interrupted(self.stop_signal)
            if stop:
                break

    def stock_iteration(self, it: int):
        """rsl-rl's iteration (OnPolicyRunner.learn's body), every env value checked to be
        finite: (episode_logs, collect_time, learn_time, loss_dict)."""
        obs, steps = self._obs, self.cfg["num_steps_per_env"]
        start = time.time()
        episode_logs = []
        with torch.inference_mode():
            for step in range(steps):
                actions = self.alg.act(obs)
                check_finite("action", actions, it, step)
                obs, rewards, dones, extras = self.env.step(actions.to(self.env.device))
                check_finite("reward", rewards, it, step)
                for group in obs.keys():
                    check_finite(f"observation '{group}'", obs[group], it, step)
                obs, rewards, dones = obs.to(self.device), rewards.to(self.device), dones.to(self.device)
                self.alg.process_env_step(obs, rewards, dones, extras)
                self.logger.process_env_step(rewards, dones, extras, None)
                if extras.get("log"):
                    episode_logs.append({k: float(v) for k, v in extras["log"].items()})
            collect_time = time.time() - start
            start = time.time()
            self.alg.compute_returns(obs)
        loss_dict = self.alg.update()
        self._obs = obs
        return episode_logs, collect_time, time.time() - start, loss_dict

    # --- whole-run state: model, optimizer, normalizers, env and RNGs -------------------------
    def snapshot(self) -> dict:
        """The networks' and optimizer's state now, copied (what save writes of them)."""
        return {"models": copy.deepcopy(self.alg.save()), "iter": self.current_learning_iteration}

    def save(self, path: str, infos: dict | None = None, snapshot: dict | None = None) -> None:
        """The run's state (or, given a snapshot, the networks of that moment) with `infos`."""
        saved = dict(snapshot["models"]) if snapshot else self.alg.save()
        saved["iter"] = snapshot["iter"] if snapshot else self.current_learning_iteration
        saved["infos"] = infos
        tmp = f"{path}.tmp{os.getpid()}"
        torch.save(saved, tmp)
        os.replace(tmp, path)  # a crash while saving never leaves a corrupt checkpoint
