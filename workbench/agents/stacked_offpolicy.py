"""K copies of SB3's TD3 or SAC networks as stacked tensors, for :mod:`workbench.agents.vectorised_offpolicy`.

The parameters of K agents lie along a leading axis ``[K, ...]`` (the two critics ``[K, 2, ...]``), so
one ``torch.baddbmm`` per layer computes every agent's forward and backward. Each agent's slice is
computed alike whatever K is, so an agent is the same in any group (the output heads are a
multiply-and-sum for that reason, as :class:`~workbench.agents.vectorised.StackedPolicy`'s).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from workbench.agents.activations import activation as activation_fn

Layer = tuple[torch.Tensor, torch.Tensor]  # (weight [*lead, out, in], bias [*lead, out])


def stacked_mlp(x: torch.Tensor, layers: Sequence[Layer], activation: str) -> torch.Tensor:
    """SB3's ``create_mlp`` stack (Linear, act, ..., Linear) per network: x ``[N, B, in]`` -> ``[N, B, out]``.

    ``layers`` hold ``N`` networks' tensors (``nn.Linear``'s ``[out, in]`` layout after the leading
    ``N``). The hidden layers are one ``baddbmm``; the output layer (a few units) is a multiply-and-sum,
    since ``baddbmm`` with one output column rounds differently for ``N > 1`` than for ``N = 1`` (as
    :class:`~workbench.agents.vectorised.StackedPolicy`'s heads).
    """
    act = activation_fn(activation)
    for weight, bias in layers[:-1]:
        x = act(torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2)))
    weight, bias = layers[-1]
    return (x.unsqueeze(2) * weight.unsqueeze(1)).sum(dim=-1) + bias.unsqueeze(1)


def flat(layers: Sequence[Layer]) -> list[torch.Tensor]:
    return [t for layer in layers for t in layer]


def _positions(names: Sequence[str], prefix: str) -> list[int]:
    """The ``Sequential`` indices of the Linear layers under ``prefix`` (Linear, act, Linear, ...)."""
    found, position = [], 0
    while f"{prefix}.{position}.weight" in names:
        found.append(position)
        position += 2
    return found


LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # SB3's SAC actor clamps its log std to these


class StackedOffPolicy:
    """K copies of SB3's ``TD3Policy`` or ``SACPolicy`` (``MlpPolicy``) as stacked leaf tensors.

    ``tensors[name]`` is SB3's actor (and TD3's actor target) tensor ``name`` of every agent,
    ``[K, *sb3_shape]``; the critics' ``critic.qf0.X`` and ``critic.qf1.X`` are one tensor
    ``tensors["critic.X"]`` ``[K, 2, *sb3_shape]`` (their targets ``critic_target.X``).
    TD3: ``actor.mu`` (hidden layers, a head, tanh); SAC: ``actor.latent_pi`` (hidden layers) with the
    heads ``actor.mu`` and ``actor.log_std`` (clamped to [-20, 2]).
    """

    def __init__(self, states: Sequence[dict[str, torch.Tensor]], activation: str) -> None:
        if activation not in ("tanh", "relu"):
            raise ValueError(f"activation must be 'tanh' or 'relu', got {activation!r}")
        self.activation = activation
        self.names = tuple(states[0])
        for k, state in enumerate(states):
            if tuple(state) != self.names or any(state[n].shape != states[0][n].shape for n in self.names):
                raise ValueError(f"model {k} has another architecture than model 0: {list(state)}")
        self.sac = "actor.latent_pi.0.weight" in self.names
        self.tensors: dict[str, torch.Tensor] = {}
        for name in self.names:
            grad = not name.startswith(("actor_target.", "critic_target."))
            if name.startswith(("critic.qf0.", "critic_target.qf0.")):
                head, _, rest = name.partition(".qf0.")
                pair = [torch.stack([s[f"{head}.qf{j}.{rest}"] for j in range(2)]) for s in states]
                self.tensors[f"{head}.{rest}"] = torch.stack(pair).detach().clone().requires_grad_(grad)
            elif not name.startswith(("critic.", "critic_target.")):
                stacked = torch.stack([s[name] for s in states]).detach().clone()
                self.tensors[name] = stacked.requires_grad_(grad)
        if any(n.startswith(("critic.qf2", "critic_target.qf2")) for n in self.names):
            raise ValueError(f"not an MlpPolicy with two critics: {self.names}")
        self._actor = self._layers("actor.latent_pi" if self.sac else "actor.mu")
        self._critic = self._layers("critic")
        self._critic_target = self._layers("critic_target")
        if not self._actor or len(self._critic) != len(self._actor) + (1 if self.sac else 0):
            raise ValueError(f"not a TD3 or SAC MlpPolicy: {self.names}")

    def _layers(self, prefix: str) -> list[tuple[str, str]]:
        return [
            (f"{prefix}.{p}.weight", f"{prefix}.{p}.bias") for p in _positions(list(self.tensors), prefix)
        ]

    def _get(
        self, layers: Sequence[tuple[str, str]], prefix_from: str = "", prefix_to: str = ""
    ) -> list[Layer]:
        t = self.tensors
        return [
            (t[w.replace(prefix_from, prefix_to, 1)], t[b.replace(prefix_from, prefix_to, 1)])
            for w, b in layers
        ]

    @property
    def n_agents(self) -> int:
        return int(next(iter(self.tensors.values())).shape[0])

    def act(self, obs: torch.Tensor, target: bool = False) -> torch.Tensor:
        """TD3's actor (or its target) actions ``[K, B, A]`` in [-1, 1] of observations ``[K, B, obs]``."""
        layers = self._get(self._actor, "actor.", "actor_target.") if target else self._get(self._actor)
        return torch.tanh(stacked_mlp(obs, layers, self.activation))

    def gaussian(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """SAC's actor: the Gaussian's mean and clamped log std ``[K, B, A]`` before the tanh squashing."""
        act = activation_fn(self.activation)
        x = obs
        for w, b in self._get(self._actor):
            x = act(torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2)))
        t = self.tensors
        mean = stacked_mlp(x, [(t["actor.mu.weight"], t["actor.mu.bias"])], self.activation)
        log_std = stacked_mlp(x, [(t["actor.log_std.weight"], t["actor.log_std.bias"])], self.activation)
        return mean, torch.clamp(log_std, LOG_STD_MIN, LOG_STD_MAX)

    def q_values(self, obs: torch.Tensor, actions: torch.Tensor, target: bool = False) -> torch.Tensor:
        """Both critics' (or targets') Q values ``[K, 2, B, 1]`` of SB3's input ``cat([obs, actions])``."""
        layers = self._get(self._critic_target if target else self._critic)
        x = torch.cat([obs, actions], dim=-1)
        k_n, b_n, d_n = x.shape
        x = x.unsqueeze(1).expand(k_n, 2, b_n, d_n).reshape(2 * k_n, b_n, d_n)
        pairs = [(w.flatten(0, 1), b.flatten(0, 1)) for w, b in layers]
        return stacked_mlp(x, pairs, self.activation).view(k_n, 2, b_n, -1)

    def q1(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The first critic's Q ``[K, B, 1]`` (SB3's ``q1_forward``)."""
        x = torch.cat([obs, actions], dim=-1)
        layers = [(w[:, 0], b[:, 0]) for w, b in self._get(self._critic)]
        return stacked_mlp(x, layers, self.activation)

    def actor_params(self) -> list[torch.Tensor]:
        """The actor's tensors in SB3's ``actor.parameters()`` order (the actor optimizer's)."""
        return [t for name, t in self.tensors.items() if name.startswith("actor.")]

    def critic_params(self) -> list[torch.Tensor]:
        """The critics' stacked tensors, layer by layer (SB3's critic optimizer: qf0's, then qf1's)."""
        return flat(self._get(self._critic))

    def critic_targets(self) -> list[torch.Tensor]:
        """The critic targets' tensors, in :meth:`critic_params` order."""
        return flat(self._get(self._critic_target))

    def actor_targets(self) -> list[torch.Tensor]:
        """TD3's actor target's tensors, in :meth:`actor_params` order."""
        return [
            self.tensors[n.replace("actor.", "actor_target.", 1)]
            for n in self.tensors
            if n.startswith("actor.")
        ]

    def critic_optimizer_order(self) -> list[tuple[int, int]]:
        """SB3's critic optimizer parameter ``i`` -> (index into :meth:`critic_params`, critic j)."""
        n = len(self.critic_params())
        return [(i, j) for j in range(2) for i in range(n)]

    def state_dict(self, k: int) -> dict[str, torch.Tensor]:
        """Agent ``k``'s parameters under SB3's names, for ``policy.load_state_dict``."""
        out: dict[str, torch.Tensor] = {}
        for name in self.names:
            if name.startswith(("critic.", "critic_target.")):
                head, qf, rest = name.split(".", 2)
                out[name] = self.tensors[f"{head}.{rest}"][k, int(qf[2:])].detach().clone()
            else:
                out[name] = self.tensors[name][k].detach().clone()
        return out

    def non_finite(self) -> list[str | None]:
        """Per agent, the first tensor (by SB3's name) holding a NaN or inf, or None."""
        found: list[str | None] = [None] * self.n_agents
        with torch.no_grad():
            for k in range(self.n_agents):
                for name, t in self.state_dict(k).items():
                    bad = ~torch.isfinite(t)
                    if bool(bad.any()):
                        found[k] = f"policy parameter {name} holds {float(t[bad][0])}"
                        break
        return found


def polyak(params: Sequence[torch.Tensor], targets: Sequence[torch.Tensor], tau: float) -> None:
    """SB3's ``polyak_update``: ``target = (1 - tau) * target + tau * param``, the same two ops per tensor."""
    with torch.no_grad():
        for param, target in zip(params, targets, strict=True):
            target.mul_(1 - tau)
            torch.add(target, param, alpha=tau, out=target)
