"""One PPO iteration that asks nothing of the host: the device learner of truss-train.

rsl-rl's iteration (OnPolicyRunner.learn) reads the GPU from Python at every env step (its
logger's `.nonzero()` and `.cpu()` on the finished episodes, the env's own statistics) and in
every minibatch (the losses' `.item()`, the adaptive schedule's comparison). Here the same
iteration runs with its numbers on the device:

1. rollout: the actor's act, the env's step (a graph-safe env: envs.reset_draws), the storage
   write, the finished episodes' returns and statistics, for num_steps_per_env steps, then the
   returns (GAE): one CUDA graph;
2. one read of the host: the rollout's finite flag and episode records (a NaN stops the run
   before the update, naming env, step and value, as rsl-rl's check does);
3. update: DevicePPO.update (train/ppo/device_ppo.py), rsl-rl's minibatch loop: a second graph;
4. one read of the losses.

The first iteration runs eagerly (allocations, kernel loads, the optimizer's state), the graphs
are captured at the second and replayed from then on. On the CPU, or with graphs off, the same
code runs eagerly: the learner's numbers are then rsl-rl's (tests/rl/test_device_learner.py).
"""

from __future__ import annotations

import sys
import time

import torch

# iterations run eagerly before the graphs are captured (allocations, kernel loads, Adam's state)
EAGER_ITERATIONS = 1
# rsl-rl's logger keeps the last 100 finished episodes' returns and lengths (rsl_rl.utils.logger)
RETURN_WINDOW = 100
EAGER = "eager"  # a phase that could not be captured runs eagerly


class TrainingStream:
    """Torch and Warp on one non-default CUDA stream for the whole run (a graph is captured on
    a stream, and Warp's launches must land where torch's do)."""

    def __init__(self, device, warp_device: str):
        import warp as wp

        wp.init()
        self.stream = torch.cuda.Stream(device=device)
        self.stream.wait_stream(torch.cuda.current_stream(device))
        torch.cuda.set_stream(self.stream)
        self.warp_stream = wp.stream_from_torch(self.stream)
        wp.set_stream(self.warp_stream, device=warp_device)
        self.warp_device = warp_device

    def release(self) -> None:
        """Torch and Warp back on the device's default stream (after a bench)."""
        import warp as wp

        torch.cuda.set_stream(torch.cuda.default_stream(self.stream.device))
        wp.set_stream(wp.stream_from_torch(torch.cuda.default_stream(self.stream.device)), device=self.warp_device)

    def capture_or_none(self, work, what: str, generators=()) -> torch.cuda.CUDAGraph | None:
        """capture(work), or None where torch or Warp cannot capture it (an operation that asks the
        host, a library without graph support): the caller then runs `work` eagerly, as correct,
        and this says so once on stderr."""
        try:
            return self.capture(work, generators)
        except Exception as err:  # noqa: BLE001  (whatever broke the capture: the work itself runs eagerly)
            first = (str(err).strip().splitlines() or [type(err).__name__])[0]
            print(
                f"warning: the {what} could not be captured in a CUDA graph ({first}); it runs eagerly", file=sys.stderr
            )
            torch.cuda.synchronize()
            return None

    def capture(self, work, generators=()) -> torch.cuda.CUDAGraph:
        """`work()`'s torch and Warp launches as a CUDA graph (not run: replay it)."""
        import warp as wp

        graph = torch.cuda.CUDAGraph()
        register = getattr(graph, "register_generator_state", None)  # torch >= 2.4
        for g in generators if register else ():  # a generator of the env's own, advanced by every replay
            register(g)
        with torch.cuda.graph(graph, stream=self.stream):
            wp.capture_begin(stream=self.warp_stream, external=True, force_module_load=False)
            try:
                work()
            finally:
                wp.capture_end(stream=self.warp_stream)
        return graph


class EpisodeReturns:
    """rsl-rl's Logger.process_env_step bookkeeping on the device: each env's running return and
    length in the logger's own tensors, each finished episode's into a ring of the last
    RETURN_WINDOW (in the order rsl-rl extends its deques: by step, then by env); `read` moves
    the new ones into the logger's deques, once per iteration."""

    def __init__(self, logger, device):
        self.logger = logger
        # the last RETURN_WINDOW finished episodes (return, length); the extra slot takes the writes of
        # the envs that are not kept
        self.ring = torch.zeros(2, RETURN_WINDOW + 1, device=device)
        self.finished = torch.zeros((), dtype=torch.long, device=device)
        self.read_through = 0  # finished episodes already in the logger's deques

    def step(self, rewards: torch.Tensor, dones: torch.Tensor) -> None:
        lg = self.logger
        lg.cur_reward_sum += rewards
        lg.cur_episode_length += 1
        done = dones > 0
        count = done.sum()
        rank = torch.cumsum(done, 0) - 1  # each finished env's place among this step's
        kept = done & (rank >= count - RETURN_WINDOW)
        slot = torch.where(kept, (self.finished + rank) % RETURN_WINDOW, RETURN_WINDOW)
        self.ring[0].scatter_(0, slot, lg.cur_reward_sum)
        self.ring[1].scatter_(0, slot, lg.cur_episode_length)
        self.finished += count
        lg.cur_reward_sum.masked_fill_(done, 0.0)
        lg.cur_episode_length.masked_fill_(done, 0.0)

    def read(self, finished: int, ring) -> None:
        """Append the episodes finished since the last read (`finished`, `ring`: this object's
        counters, as read from the device) to the logger's deques, oldest first."""
        new = finished - self.read_through
        for j in range(finished - min(new, RETURN_WINDOW), finished):
            self.logger.rewbuffer.append(float(ring[0][j % RETURN_WINDOW]))
            self.logger.lenbuffer.append(float(ring[1][j % RETURN_WINDOW]))
        self.read_through = finished


class StepLog:
    """The env's per-step episode statistics (envs.episodes: extras["log_terms"], sums and counts
    per key) for every step of a rollout, kept on the device and turned into the per-step dicts
    of means rsl-rl's loop collects (extras["log"]) once per iteration."""

    def __init__(self, steps: int, keys, device):
        self.keys = tuple(keys)
        self.sums = torch.zeros(steps, len(self.keys), device=device)
        self.counts = torch.zeros(steps, len(self.keys), dtype=torch.long, device=device)

    def record(self, step: int, terms: dict) -> None:
        if not self.keys:
            return
        self.sums[step].copy_(torch.stack([terms[k][0].to(self.sums.dtype) for k in self.keys]))
        self.counts[step].copy_(torch.stack([terms[k][1] for k in self.keys]))

    def dicts(self, sums: torch.Tensor, counts: torch.Tensor) -> list[dict]:
        """The steps' dicts as the env's eager step gives them (envs.episodes._episode_log): the
        means where there is something to average, the steps in which no episode ended left out."""
        means = sums / counts.clamp(min=1)
        out = []
        for s in range(sums.shape[0] if self.keys else 0):
            if counts[s, 0] > 0:
                out.append({k: means[s, i] for i, k in enumerate(self.keys) if counts[s, i] > 0})
        return out


def all_finite(actions: torch.Tensor, rewards: torch.Tensor, obs) -> torch.Tensor:
    ok = torch.isfinite(actions).all() & torch.isfinite(rewards).all()
    for group in obs.keys():
        ok = ok & torch.isfinite(obs[group]).all()
    return ok


class DeviceLearner:
    """The iteration of the module docstring over a runner's algorithm (a DevicePPO), env (a
    graph-safe one) and logger."""

    def __init__(self, runner, stream: TrainingStream | None = None):
        """stream: the run's CUDA stream, whose graphs it captures (None: every iteration eager)."""
        self.runner, self.alg, self.env = runner, runner.alg, runner.env
        self.device = torch.device(runner.device)
        self.steps = runner.cfg["num_steps_per_env"]
        self.stream = stream
        self.obs = self.env.get_observations().to(self.device)  # the rollout's start (the graph's input)
        self.returns = EpisodeReturns(runner.logger, self.device) if runner.logger.writer is not None else None
        self.step_log = StepLog(self.steps, self.env.EPISODE_LOG_KEYS, self.device)
        self.finite = torch.ones((), dtype=torch.bool, device=self.device)
        self.rollout_graph = self.update_graph = None
        self.losses = None
        self.iterations = 0

    # --- the work the graphs hold -----------------------------------------------------------------
    def rollout(self) -> None:
        """num_steps_per_env steps of rsl-rl's rollout, then the returns (what the rollout graph holds)."""
        alg, env, obs = self.alg, self.env, self.obs
        self.finite.fill_(True)
        with torch.inference_mode():
            for step in range(self.steps):
                actions = alg.act(obs)
                obs, rewards, dones, extras = env.step(actions.to(env.device))
                obs, rewards, dones = obs.to(self.device), rewards.to(self.device), dones.to(self.device)
                self.finite &= all_finite(actions, rewards, obs)
                alg.process_env_step(obs, rewards, dones, extras)
                if self.returns is not None:
                    self.returns.step(rewards, dones)
                self.step_log.record(step, extras["log_terms"])
            alg.compute_returns(obs)
            self.obs.update_(obs)

    def update(self) -> None:
        self.losses = self.alg.update()

    # --- one iteration ----------------------------------------------------------------------------
    def iterate(self, it: int):
        """One iteration: (episode_logs, collect_time, learn_time, loss_dict), as rsl-rl's loop
        gives them; NonFiniteError (train.ppo.runner) before the update if the rollout met a NaN."""
        start = time.time()
        self._run("rollout_graph", self.rollout)
        episode_logs = self._read_rollout(it)
        collect_time = time.time() - start
        start = time.time()
        self._run("update_graph", self.update)
        loss_dict = dict(zip(self.losses, torch.stack(list(self.losses.values())).tolist()))
        self.iterations += 1
        return episode_logs, collect_time, time.time() - start, loss_dict

    def _run(self, name: str, work) -> None:
        """`work` eagerly, or (from the second iteration on) as its captured graph (eagerly where
        it cannot be captured)."""
        if self.stream is None or self.iterations < EAGER_ITERATIONS or getattr(self, name) is EAGER:
            work()
            return
        if getattr(self, name) is None:
            what = name.replace("_graph", "")
            self.alg.storage.step = 0  # a capture cut short leaves rsl-rl's write index where it stopped
            graph = self.stream.capture_or_none(work, what, generators=(self.env.generator,))
            setattr(self, name, EAGER if graph is None else graph)
            if graph is None:
                self.alg.storage.step = 0
                work()
                return
        getattr(self, name).replay()

    def _read_rollout(self, it: int) -> list[dict]:
        """The rollout's one read of the device: its finite flag, the episodes' records."""
        from train.ppo.runner import check_rollout_finite

        host = [self.finite, self.step_log.sums, self.step_log.counts]
        if self.returns is not None:
            host += [self.returns.finished, self.returns.ring]
        host = [t.cpu() for t in host]  # one synchronization (the copies queue behind the rollout)
        if not bool(host[0]):
            check_rollout_finite(self.alg.storage, self.obs, it)
        if self.returns is not None:
            self.returns.read(int(host[3]), host[4])
        logs = self.step_log.dicts(host[1], host[2])
        if self.runner.logger.writer is not None:  # what rsl-rl's logger collects per step
            self.runner.logger.ep_extras.extend(logs)
        return [{k: float(v) for k, v in d.items()} for d in logs]
