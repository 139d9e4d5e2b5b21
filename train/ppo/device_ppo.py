"""rsl-rl's PPO with every number on the training device: an update that a CUDA graph can capture.

`DevicePPO` is rsl-rl's `PPO` (rsl_rl.algorithms.ppo), the same algorithm: the clipped
surrogate, the value loss (clipped or not), the entropy bonus, GAE with time-out bootstrapping,
the advantage normalization, the adaptive-KL learning rate, the gradient clipping and the
observation normalizers. What it changes is where the numbers live, so that an iteration asks
nothing of the host:

- the learning rate is a 0-dim device tensor, which the optimizer reads (on CUDA torch's fused,
  capturable Adam) and the adaptive schedule updates with `torch.where`, where rsl-rl compares a
  GPU value in Python;
- the losses are summed on the device, where rsl-rl calls `.item()` on each minibatch's, and
  `update` returns them as tensors (the caller reads them once per iteration);
- the actor samples its Gaussian as mean + std N(0, 1) (`sample_without_check`), where torch.normal
  checks std >= 0 on the host: the same numbers;
- `compute_returns` and the normalizers' update (InPlaceNormalization) leave their results in
  the tensors that held them before: rsl-rl's rebind them to new ones, which a captured graph
  would not see, and its normalizer makes a device tensor of a number (a copy from the host).

On the CPU the optimizer is rsl-rl's own (torch's Adam) with a float64 learning rate: an update
then computes the very numbers of rsl-rl's (tests/rl/test_device_ppo.py).
"""

from __future__ import annotations

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.modules import EmpiricalNormalization
from torch import nn

# rsl-rl's adaptive schedule: its bounds and its factor (rsl_rl.algorithms.ppo.PPO.update)
LEARNING_RATE_MIN, LEARNING_RATE_MAX, LEARNING_RATE_FACTOR = 1e-5, 1e-2, 1.5

LOSS_NAMES = ("value", "surrogate", "entropy")


class InPlaceNormalization(EmpiricalNormalization):
    """rsl-rl's EmpiricalNormalization, its update asking nothing of the host: the batch's size a
    number, where rsl-rl makes a device tensor of it (a copy from the host, which a CUDA graph
    cannot hold), and the std written into its tensor. The same statistics, bit for bit."""

    @torch.jit.unused
    def update(self, x: torch.Tensor) -> None:
        if self.until is not None or torch.distributed.is_initialized():
            return super().update(x)  # rsl-rl's own: its cut-off and all-reduce read the host
        if not self.training:
            return
        count_x = x.shape[0]
        var_x = torch.var(x, dim=0, unbiased=False, keepdim=True)
        mean_x = torch.mean(x, dim=0, keepdim=True)
        self.count += count_x
        rate = count_x / self.count
        delta_mean = mean_x - self._mean
        self._mean += rate * delta_mean
        self._var += rate * (var_x - self._var + delta_mean * (mean_x - self._mean))
        self._std.copy_(torch.sqrt(self._var))


def sample_without_check(distribution) -> torch.Tensor:
    """rsl-rl's sample of its Gaussian, torch.normal(mean, std), drawn as mean + std N(0, 1):
    torch.normal checks std >= 0 on the host (a synchronization a CUDA graph cannot hold);
    the same random numbers and the same sums, bit for bit."""
    with torch.no_grad():
        return distribution._distribution.rsample()


def capturable_distribution(distribution) -> None:
    """Give an rsl-rl distribution module (it keeps a torch Normal in `_distribution`) the
    check-free sample, as a subclass of its own class: every other behaviour stays rsl-rl's."""
    cls = type(distribution)
    if getattr(cls, "_samples_without_check", False) or not hasattr(distribution, "_distribution"):
        return
    distribution.__class__ = type(
        f"Capturable{cls.__name__}",
        (cls,),
        {"sample": sample_without_check, "_samples_without_check": True, "__module__": cls.__module__},
    )


class DevicePPO(PPO):
    """rsl-rl's PPO, sync-free (module docstring). Feed-forward models on one process; no RND,
    no symmetry augmentation, Adam (rsl-rl's default optimizer)."""

    def __init__(self, *args, optimizer: str = "adam", **kwargs):
        if optimizer != "adam":
            raise ValueError(f"the device learner runs Adam, rsl-rl's default optimizer, got optimizer = {optimizer!r}")
        super().__init__(*args, optimizer=optimizer, **kwargs)
        if self.rnd is not None or self.symmetry is not None or self.is_multi_gpu:
            raise ValueError("the device learner runs plain PPO on one process (no RND, symmetry or multi-GPU)")
        if self.actor.is_recurrent or self.critic.is_recurrent:
            raise ValueError("the device learner runs feed-forward models")
        for model in (self.actor, self.critic):  # the normalizers update in place (InPlaceNormalization)
            for m in model.modules():
                if type(m) is EmpiricalNormalization:
                    m.__class__ = InPlaceNormalization
        if getattr(self.actor, "distribution", None) is not None:  # sampling without torch.normal's host check
            capturable_distribution(self.actor.distribution)
        device = torch.device(self.device)
        on_cuda = device.type == "cuda"
        # float64 on the CPU: the schedule's arithmetic is then Python's (rsl-rl's) exactly
        self.learning_rate = torch.tensor(
            float(self.learning_rate), dtype=torch.float32 if on_cuda else torch.float64, device=device
        )
        self.optimizer_options = {"capturable": on_cuda, "fused": True if on_cuda else None}
        params = self.optimizer.param_groups[0]["params"]
        self.optimizer = torch.optim.Adam(params, lr=self.learning_rate, **self.optimizer_options)
        self.loss_sums = torch.zeros(len(LOSS_NAMES), dtype=torch.float64, device=device)

    # --- the algorithm: rsl-rl's, with its numbers kept on the device ---------------------------
    def compute_returns(self, obs) -> None:
        """rsl-rl's GAE and advantage normalization, the advantages left in their tensor."""
        st = self.storage
        advantages = st.advantages
        super().compute_returns(obs)
        if st.advantages is not advantages:
            advantages.copy_(st.advantages)
            st.advantages = advantages

    def adapt_learning_rate(self, kl_mean: torch.Tensor) -> None:
        """rsl-rl's adaptive schedule on the device: the rate over 1.5 (at least 1e-5) when the
        KL divergence exceeds twice desired_kl, times 1.5 (at most 1e-2) when it is positive
        and under half of it."""
        lr = self.learning_rate
        lower = torch.clamp(lr / LEARNING_RATE_FACTOR, min=LEARNING_RATE_MIN)
        higher = torch.clamp(lr * LEARNING_RATE_FACTOR, max=LEARNING_RATE_MAX)
        grow = (kl_mean < self.desired_kl / 2.0) & (kl_mean > 0.0)
        lr.copy_(torch.where(kl_mean > self.desired_kl * 2.0, lower, torch.where(grow, higher, lr)))

    def update(self) -> dict[str, torch.Tensor]:
        """rsl-rl's PPO.update for feed-forward models, minibatch by minibatch in its order: the
        losses, the learning rate and the normalizers as rsl-rl computes them; the mean losses
        returned as device tensors."""
        self.loss_sums.zero_()
        for batch in self.storage.mini_batch_generator(self.num_mini_batches, self.num_learning_epochs):
            if self.normalize_advantage_per_mini_batch and batch.advantages.numel() > 1:
                with torch.no_grad():
                    batch.advantages = (batch.advantages - batch.advantages.mean()) / (batch.advantages.std() + 1e-8)
            with torch.amp.autocast(
                device_type=torch.device(self.device).type, enabled=self.use_mixed_precision, dtype=torch.bfloat16
            ):
                self.actor(batch.observations, stochastic_output=True)
                actions_log_prob = self.actor.get_output_log_prob(batch.actions)
                values = self.critic(batch.observations)
                distribution_params = self.actor.output_distribution_params
                entropy = self.actor.output_entropy
                if self.desired_kl is not None and self.schedule == "adaptive":
                    with torch.inference_mode():
                        kl = self.actor.get_kl_divergence(batch.old_distribution_params, distribution_params)
                        kl_mean = torch.mean(kl)
                    self.adapt_learning_rate(kl_mean)
                surrogate_loss, value_loss = self.losses(batch, actions_log_prob, values)
                loss = surrogate_loss + self.value_loss_coef * value_loss - self.entropy_coef * entropy.mean()
            self.optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(self.actor.parameters(), self.max_grad_norm)
            nn.utils.clip_grad_norm_(self.critic.parameters(), self.max_grad_norm)
            self.optimizer.step()
            terms = (value_loss.detach(), surrogate_loss.detach(), entropy.mean().detach())
            self.loss_sums += torch.stack(terms).to(torch.float64)
        obs = self.storage.observations.flatten(0, 1)
        self.actor.update_normalization(obs)
        self.critic.update_normalization(obs)
        self.storage.clear()
        means = self.loss_sums / (self.num_learning_epochs * self.num_mini_batches)
        return dict(zip(LOSS_NAMES, means))

    def losses(self, batch, actions_log_prob: torch.Tensor, values: torch.Tensor):
        """rsl-rl's clipped surrogate and value losses of a minibatch."""
        ratio = torch.exp(actions_log_prob - batch.old_actions_log_prob.squeeze(-1))
        surrogate = -batch.advantages.squeeze(-1) * ratio
        surrogate_clipped = -batch.advantages.squeeze(-1) * torch.clamp(
            ratio, 1.0 - self.clip_param, 1.0 + self.clip_param
        )
        surrogate_loss = torch.max(surrogate, surrogate_clipped).mean()
        if self.use_clipped_value_loss:
            value_clipped = batch.values + (values - batch.values).clamp(-self.clip_param, self.clip_param)
            value_losses = (values - batch.returns).pow(2)
            value_losses_clipped = (value_clipped - batch.returns).pow(2)
            value_loss = torch.max(value_losses, value_losses_clipped).mean()
        else:
            value_loss = (batch.returns - values).pow(2).mean()
        return surrogate_loss, value_loss

    # --- checkpoints any PPO reads ----------------------------------------------------------------
    def save(self) -> dict:
        """rsl-rl's save, the optimizer's learning rate a number and its options rsl-rl's: a
        checkpoint of either learner resumes in the other."""
        saved = super().save()
        state = dict(saved["optimizer_state_dict"])
        state["param_groups"] = [
            {**g, "lr": float(g["lr"]), "capturable": False, "fused": None} for g in state["param_groups"]
        ]
        saved["optimizer_state_dict"] = state
        return saved

    def load(self, loaded_dict: dict, load_cfg: dict | None, strict: bool) -> bool:
        lr = self.learning_rate
        out = super().load(loaded_dict, load_cfg, strict)  # sets the optimizer's state and a float rate
        lr.fill_(float(self.optimizer.param_groups[0]["lr"]))
        for group in self.optimizer.param_groups:
            group.update(lr=lr, **self.optimizer_options)
        if self.optimizer_options["capturable"]:  # a capturable Adam counts its steps on the device
            for state in self.optimizer.state.values():
                if "step" in state:
                    state["step"] = state["step"].to(device=lr.device, dtype=torch.float32)
        self.learning_rate = lr
        return out
