"""The paper's actor (Tables 2-4) as an rsl-rl model.

    obs -> Linear(n, 32) -> act -> { mean path: Linear(32, 16) -> act -> Linear(16, 1) -> mean output
                                   { std path:  Linear(32, 16) -> act -> Linear(16, 1) -> std output

Output activations (Table 4), with the scaling layer read as y = s (tanh(z) + 1), so that the
output spans (0, 2 s) and stays positive:
- "tanh_scaled" with scale 0.5: the mean command lies in (0, 1), inside the feasible torque
  range u = u_max a; with scale 0.1 (0.05) the std lies in (0, 0.2) ((0, 0.1), the paper's
  "[0...0.1]" for case 6);
- "softplus": log(1 + e^z), positive and unbounded (the env clips a to [0, 1]).

The network returns [..., 2, 1] (mean, std), the layout of rsl-rl's
HeteroscedasticGaussianDistribution with std_type "scalar".

The deterministic command (evaluation, export) is the expected applied command E[clip(a, 0, 1)]
for a ~ N(mean, std), not the bare mean. The env can only apply clip(a, 0, 1): near straight the
trained command is small (about u/c = 0.05), the same size as the exploration noise, and the
stochastic policy that PPO improves gets its push from the noise's clipped positive half. Its
bare mean there is near zero and stalls the deterministic deployment short of the latch; the
expected clipped command is what the stochastic policy applies on average, and equals the mean
wherever the mean is well inside (0, 1) with small std.
"""

from __future__ import annotations

import math

import torch
from rsl_rl.models import MLPModel
from rsl_rl.modules.distribution import HeteroscedasticGaussianDistribution
from rsl_rl.utils import resolve_nn_activation
from torch import nn

OUTPUTS = ("tanh_scaled", "softplus")


def _normal_cdf(x: torch.Tensor) -> torch.Tensor:
    return 0.5 * (1.0 + torch.erf(x * (1.0 / math.sqrt(2.0))))


def _normal_pdf(x: torch.Tensor) -> torch.Tensor:
    return torch.exp(-0.5 * x * x) * (1.0 / math.sqrt(2.0 * math.pi))


def expected_clipped(mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """E[clip(X, 0, 1)] for X ~ N(mean, std), in closed form (TorchScript and ONNX: erf and exp only)."""
    std = torch.clamp(std, min=1e-6)
    alpha = -mean / std
    beta = (1.0 - mean) / std
    return (
        mean * (_normal_cdf(beta) - _normal_cdf(alpha))
        + std * (_normal_pdf(alpha) - _normal_pdf(beta))
        + (1.0 - _normal_cdf(beta))
    )


class ExpectedClippedCommand(nn.Module):
    """From the network's [..., 2, 1] (mean, std) to the expected applied command [..., 1], the
    std clamped into the distribution's range as in training (a std head at exactly 0 would
    otherwise divide by zero)."""

    def __init__(self, std_min: float, std_max: float):
        super().__init__()
        self.std_min, self.std_max = float(std_min), float(std_max)

    def forward(self, mlp_output: torch.Tensor) -> torch.Tensor:
        std = torch.clamp(mlp_output[..., 1, :], self.std_min, self.std_max)
        return expected_clipped(mlp_output[..., 0, :], std)


class ClippedCommandGaussian(HeteroscedasticGaussianDistribution):
    """rsl-rl's state-dependent Gaussian whose deterministic output is E[clip(a, 0, 1)]."""

    def deterministic_output(self, mlp_output: torch.Tensor) -> torch.Tensor:
        std = torch.clamp(mlp_output[..., 1, :], self.std_range[0], self.std_range[1])
        return expected_clipped(mlp_output[..., 0, :], std)

    def as_deterministic_output_module(self) -> nn.Module:
        return ExpectedClippedCommand(*self.std_range)


class ScaledTanh(nn.Module):
    def __init__(self, scale: float):
        super().__init__()
        self.scale = float(scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.scale * (torch.tanh(x) + 1.0)


def output_activation(kind: str, scale: float) -> nn.Module:
    if kind == "tanh_scaled":
        return ScaledTanh(scale)
    if kind == "softplus":
        return nn.Softplus()
    raise ValueError(f"unknown actor output activation {kind!r} (known: {', '.join(OUTPUTS)})")


class TwoHeadNet(nn.Module):
    """A shared layer and two heads, output stacked as [..., 2, 1]."""

    def __init__(
        self, input_dim, shared_dim, head_dim, activation, mean_output, mean_scale, std_output, std_scale, init_std
    ):
        super().__init__()
        self.shared = nn.Sequential(nn.Linear(input_dim, shared_dim), resolve_nn_activation(activation))
        self.mean_head = nn.Sequential(
            nn.Linear(shared_dim, head_dim),
            resolve_nn_activation(activation),
            nn.Linear(head_dim, 1),
            output_activation(mean_output, mean_scale),
        )
        self.std_head = nn.Sequential(
            nn.Linear(shared_dim, head_dim),
            resolve_nn_activation(activation),
            nn.Linear(head_dim, 1),
            output_activation(std_output, std_scale),
        )
        # Start from a mid-range command and the requested spread, whatever the state: the mean
        # head's last layer is shrunk, the std head's last layer is set to give init_std.
        with torch.no_grad():
            self.mean_head[2].weight.mul_(0.1)
            self.mean_head[2].bias.fill_(
                _inverse(mean_output, mean_scale, 0.5 if mean_output == "tanh_scaled" else 0.3)
            )
            self.std_head[2].weight.zero_()
            self.std_head[2].bias.fill_(_inverse(std_output, std_scale, init_std))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = self.shared(x)
        return torch.stack((self.mean_head(z), self.std_head(z)), dim=-2)


def _inverse(kind: str, scale: float, y: float) -> float:
    """The pre-activation that gives output y (clamped into the output's open range)."""
    if kind == "tanh_scaled":
        r = min(max(y / scale - 1.0, -0.999), 0.999)
        return float(torch.atanh(torch.tensor(r)))
    return float(torch.log(torch.expm1(torch.tensor(max(y, 1e-4)))))


class PaperActor(MLPModel):
    """rsl-rl actor with the paper's two-head network (select it as "envs.actor:PaperActor")."""

    def __init__(
        self,
        obs,
        obs_groups,
        obs_set,
        output_dim,
        shared_dim: int = 32,
        head_dim: int = 16,
        activation: str = "tanh",
        mean_output: str = "tanh_scaled",
        mean_scale: float = 0.5,
        std_output: str = "tanh_scaled",
        std_scale: float = 0.1,
        init_std: float = 0.1,
        obs_normalization: bool = True,
        distribution_cfg: dict | None = None,
    ):
        if output_dim != 1:
            raise ValueError(f"the paper's actor commands one torque, got output_dim = {output_dim}")
        distribution_cfg = distribution_cfg or {
            "class_name": "envs.actor:ClippedCommandGaussian",
            "std_type": "scalar",
            "init_std": init_std,
        }
        super().__init__(
            obs,
            obs_groups,
            obs_set,
            output_dim,
            hidden_dims=(shared_dim,),
            activation=activation,
            obs_normalization=obs_normalization,
            distribution_cfg=distribution_cfg,
        )
        self.mlp = TwoHeadNet(
            self.obs_dim, shared_dim, head_dim, activation, mean_output, mean_scale, std_output, std_scale, init_std
        )
