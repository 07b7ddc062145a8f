"""The residual policy (``guided.residual``, not in the paper): a frozen start policy plus a bounded
correction that PPO learns.

Mean action ``a(s) = a_clone(s) + b tanh(c(s))``: ``a_clone`` is the start policy's actor (hidden layers
``mlp_extractor.policy_net`` and head ``action_net``, both frozen), ``c`` a correction MLP of the same
hidden layers (``mlp_extractor.correction_net``, head ``action_net.correction``), ``b`` =
``residual_bound`` in action units. The correction head starts at zero, so at the start the policy acts
as its clone does; however PPO moves it, the mean stays within ``b`` of the clone's. The critic and
``log_std`` learn as in PPO. The clone's tensors keep their names, so a clone's ``state_dict`` loads
into it with only the correction missing (:func:`load_start`).

Why: PPO from a clone unlearns it (the critic is not the clone's, the first updates move the actor
away); a correction that cannot leave a band around the clone keeps what the clone knows.
"""

from __future__ import annotations

from typing import Any

import torch
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.type_aliases import Schedule
from torch import nn


class ResidualExtractor(nn.Module):
    """The latent of the residual actor: the frozen clone's hidden layers and the correction's,
    concatenated (clone first); the critic's as in SB3's ``MlpExtractor``."""

    def __init__(
        self,
        policy_net: nn.Module,
        value_net: nn.Module,
        correction_net: nn.Module,
        dims: tuple[int, int, int],
    ) -> None:
        super().__init__()
        self.policy_net = policy_net
        self.value_net = value_net
        self.correction_net = correction_net
        clone_dim, correction_dim, value_dim = dims
        self.clone_dim = clone_dim
        self.latent_dim_pi = clone_dim + correction_dim
        self.latent_dim_vf = value_dim

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.forward_actor(features), self.forward_critic(features)

    def forward_actor(self, features: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.policy_net(features), self.correction_net(features)], dim=-1)

    def forward_critic(self, features: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.value_net(features)
        return out


class ResidualHead(nn.Linear):
    """The mean action of a :class:`ResidualExtractor`'s latent: the clone's linear head (this layer's
    ``weight`` and ``bias``) on the clone's part plus ``bound * tanh(correction(...))`` on the rest."""

    def __init__(self, clone_head: nn.Linear, correction_dim: int, bound: float) -> None:
        super().__init__(clone_head.in_features, clone_head.out_features)
        self.load_state_dict(clone_head.state_dict())
        self.correction = nn.Linear(correction_dim, clone_head.out_features)
        nn.init.zeros_(self.correction.weight)
        nn.init.zeros_(self.correction.bias)
        self.bound = bound

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        clone = nn.functional.linear(latent[..., : self.in_features], self.weight, self.bias)
        return clone + self.bound * torch.tanh(self.correction(latent[..., self.in_features :]))

    def clone_action(self, latent: torch.Tensor) -> torch.Tensor:
        """The frozen clone's mean action alone."""
        return nn.functional.linear(latent[..., : self.in_features], self.weight, self.bias)


def _mlp(in_dim: int, arch: list[int], activation: type[nn.Module]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in arch:
        layers += [nn.Linear(in_dim, width), activation()]
        in_dim = width
    return nn.Sequential(*layers)


class ResidualPolicy(ActorCriticPolicy):
    """SB3's actor-critic with the residual actor of the module docstring; ``residual_bound`` in action
    units. The frozen tensors are left out of the optimizer."""

    def __init__(self, *args: Any, residual_bound: float = 0.2, **kwargs: Any) -> None:
        self.residual_bound = residual_bound
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        base = self.mlp_extractor
        arch = self.net_arch["pi"] if isinstance(self.net_arch, dict) else list(self.net_arch)
        correction = _mlp(self.features_dim, list(arch), self.activation_fn)
        correction_dim = arch[-1] if arch else self.features_dim
        head = self.action_net
        if not isinstance(head, nn.Linear):
            raise TypeError(f"a residual policy needs a Gaussian head (nn.Linear), got {type(head).__name__}")
        dims = (base.latent_dim_pi, correction_dim, base.latent_dim_vf)
        self.mlp_extractor = ResidualExtractor(base.policy_net, base.value_net, correction, dims)  # type: ignore[assignment]
        self.action_net = ResidualHead(head, correction_dim, self.residual_bound)
        for p in [*self.mlp_extractor.policy_net.parameters(), self.action_net.weight, self.action_net.bias]:
            p.requires_grad_(False)
        trainable = [p for p in self.parameters() if p.requires_grad]
        self.optimizer = self.optimizer_class(trainable, lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "residual_bound": self.residual_bound}


def load_start(policy: ResidualPolicy, start: ActorCriticPolicy) -> None:
    """Load the start policy's weights (a plain SB3 actor-critic of the same ``net_arch``) into
    ``policy``: every tensor but the correction, which stays at its zero start. A ``ValueError`` when
    anything else is missing or left over."""
    result = policy.load_state_dict(start.state_dict(), strict=False)
    missing = [k for k in result.missing_keys if "correction" not in k]
    if missing or result.unexpected_keys:
        raise ValueError(
            f"residual policy: the start policy lacks {missing} and has extra "
            f"{list(result.unexpected_keys)}; the start policy and the residual policy need the same "
            "ppo.net_arch"
        )
