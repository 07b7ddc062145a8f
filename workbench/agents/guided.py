"""PPO fine-tuning that keeps what its start policy knows: the ``[guided]`` options (not in the paper).

The start policy is the one PPO starts from, usually a DP clone (:mod:`workbench.agents.pretrain`).
:func:`fine_tuner` returns the model PPO trains: the model itself when every ``guided.*`` field is at
its default (the paper's PPO, untouched), otherwise a :class:`GuidedPPO` with the start policy's
weights and

* ``critic_warmup_updates``: that many updates train only the critic (:func:`critic_update`) on the
  rollouts of the still unchanged start policy, before any policy update;
* ``anchor`` ``"bc"`` or ``"kl"``: :func:`anchor_loss` to a frozen copy of the start policy, weighted
  by ``anchor_weight`` (``"linear"``: times the remaining progress), added to eq. (21)'s loss;
* ``actor_learning_rate`` / ``critic_learning_rate``: one Adam with two parameter groups;
* ``residual``: the policy of :mod:`workbench.agents.residual` (frozen start, bounded correction).

Why: PPO after the clone unlearns it (``docs/guides/fine-tuning.md``). A critic that does not know the
clone's value gives advantages that are noise, and the first policy updates follow that noise away from
the clone; each option removes one way of losing it.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.utils import explained_variance
from torch.nn import functional

from workbench.agents.ppo import build_ppo
from workbench.agents.residual import ResidualPolicy, load_start
from workbench.config import GuidedConfig, WorkbenchConfig

CRITIC_PREFIXES = ("mlp_extractor.value_net.", "value_net.")


def critic_parameters(policy: ActorCriticPolicy) -> list[torch.nn.Parameter]:
    """The critic's trainable tensors (its hidden layers and value head)."""
    return [p for n, p in policy.named_parameters() if n.startswith(CRITIC_PREFIXES) and p.requires_grad]


def actor_parameters(policy: ActorCriticPolicy) -> list[torch.nn.Parameter]:
    """Every other trainable tensor: the actor's hidden layers, its head, ``log_std`` (and a residual's
    correction)."""
    return [p for n, p in policy.named_parameters() if not n.startswith(CRITIC_PREFIXES) and p.requires_grad]


def two_rate_optimizer(policy: ActorCriticPolicy, actor_lr: float, critic_lr: float) -> torch.optim.Optimizer:
    """Adam (SB3's ``eps=1e-5``, fused as :func:`~workbench.agents.ppo.build_model`'s) with the actor's
    group at ``actor_lr`` first and the critic's at ``critic_lr``."""
    groups = [
        {"params": actor_parameters(policy), "lr": actor_lr},
        {"params": critic_parameters(policy), "lr": critic_lr},
    ]
    return torch.optim.Adam(groups, eps=1e-5, fused=True)


def _mean_and_std(policy: ActorCriticPolicy, obs: torch.Tensor) -> torch.distributions.Normal:
    dist = policy.get_distribution(obs)
    if not isinstance(dist, DiagGaussianDistribution):
        raise TypeError(f"the anchor needs a Gaussian policy, got {type(dist).__name__}")
    return dist.distribution


def anchor_loss(
    policy: ActorCriticPolicy, anchor: ActorCriticPolicy, obs: torch.Tensor, kind: str
) -> torch.Tensor:
    """The anchor term on ``obs`` (before its weight): ``"bc"``, the mean over rows of the squared
    difference between the mean actions of ``policy`` and ``anchor``; ``"kl"``, the mean of
    ``KL(anchor || policy)`` of their Gaussians summed over action dimensions. ``anchor`` is not trained."""
    mine = _mean_and_std(policy, obs)
    with torch.no_grad():
        theirs = _mean_and_std(anchor, obs)
    if kind == "bc":
        return torch.mean((mine.mean - theirs.mean) ** 2)
    if kind == "kl":
        return torch.mean(torch.distributions.kl_divergence(theirs, mine).sum(dim=-1))
    raise ValueError(f"anchor kind must be 'bc' or 'kl', got {kind!r}")


class GuidedPPO(PPO):
    """SB3's PPO with the ``[guided]`` options (module docstring); set up by :meth:`guide`. Its optimizer
    has two parameter groups, the actor's and the critic's (:func:`two_rate_optimizer`); the frozen
    anchor copy is training state and is not saved."""

    guided: GuidedConfig = GuidedConfig()
    anchor_policy: ActorCriticPolicy | None = None
    warmup_left: int = 0

    def guide(self, guided: GuidedConfig) -> None:
        """Apply ``guided`` to this model, whose policy holds the start weights: the anchor copy, the
        warm-up count and the rates of the optimizer's two groups."""
        self.guided = guided
        self.warmup_left = guided.critic_warmup_updates
        if guided.anchor != "none":
            self.anchor_policy = copy.deepcopy(self.policy)
            self.anchor_policy.set_training_mode(False)
            for p in self.anchor_policy.parameters():
                p.requires_grad_(False)
        groups = self.policy.optimizer.param_groups
        groups[0]["lr"], groups[1]["lr"] = self._rates(float(self.lr_schedule(1.0)))

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "anchor_policy"]

    def _setup_model(self) -> None:
        super()._setup_model()
        rate = float(self.lr_schedule(1.0))
        self.policy.optimizer = two_rate_optimizer(self.policy, rate, rate)

    def _rates(self, rate: float) -> tuple[float, float]:
        g = self.guided
        actor = rate if g.actor_learning_rate is None else g.actor_learning_rate
        critic = rate if g.critic_learning_rate is None else g.critic_learning_rate
        return actor, critic

    def _update_learning_rate(self, optimizers: list[torch.optim.Optimizer] | torch.optim.Optimizer) -> None:
        del optimizers  # the policy's, whose two groups take the two rates
        groups = self.policy.optimizer.param_groups
        actor, critic = self._rates(float(self.lr_schedule(self._current_progress_remaining)))
        groups[0]["lr"], groups[1]["lr"] = actor, critic
        self.logger.record("train/learning_rate", actor)
        self.logger.record("train/critic_learning_rate", critic)

    def anchor_weight(self) -> float:
        """The anchor's weight now: ``anchor_weight``, times the remaining progress when ``"linear"``."""
        g = self.guided
        scale = self._current_progress_remaining if g.anchor_schedule == "linear" else 1.0
        return g.anchor_weight * scale

    def train(self) -> None:
        if self.warmup_left > 0:
            self.warmup_left -= 1
            critic_update(self)
            return
        if self.anchor_policy is None:
            super().train()
            return
        self._train_anchored(self.anchor_policy)

    def _train_anchored(self, anchor: ActorCriticPolicy) -> None:
        """SB3's ``PPO.train`` (clipped surrogate, value and entropy loss of eq. (21), no value clipping,
        no target KL) plus the anchor term."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip_range = float(self.clip_range(self._current_progress_remaining))  # type: ignore[operator]
        weight = self.anchor_weight()
        logs: dict[str, list[float]] = {k: [] for k in ("pg", "value", "entropy", "anchor", "clip", "kl")}
        loss = torch.zeros(())
        for _ in range(self.n_epochs):
            for batch in self.rollout_buffer.get(self.batch_size):
                values, log_prob, entropy = self.policy.evaluate_actions(batch.observations, batch.actions)
                advantages = batch.advantages
                if self.normalize_advantage and len(advantages) > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
                ratio = torch.exp(log_prob - batch.old_log_prob)
                clipped = torch.clamp(ratio, 1 - clip_range, 1 + clip_range)
                policy_loss = -torch.min(advantages * ratio, advantages * clipped).mean()
                value_loss = functional.mse_loss(batch.returns, values.flatten())
                entropy_loss = -torch.mean(entropy) if entropy is not None else torch.mean(log_prob)
                anchored = anchor_loss(self.policy, anchor, batch.observations, self.guided.anchor)
                loss = (
                    policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss + weight * anchored
                )
                with torch.no_grad():
                    log_ratio = log_prob - batch.old_log_prob
                    logs["kl"].append(float(torch.mean((torch.exp(log_ratio) - 1) - log_ratio)))
                logs["pg"].append(policy_loss.item())
                logs["value"].append(value_loss.item())
                logs["entropy"].append(entropy_loss.item())
                logs["anchor"].append(anchored.item())
                logs["clip"].append(float(torch.mean((torch.abs(ratio - 1) > clip_range).float())))
                self.policy.optimizer.zero_grad()
                loss.backward()  # type: ignore[no-untyped-call]
                torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()
            self._n_updates += 1
        buffer = self.rollout_buffer
        record = self.logger.record
        record("train/entropy_loss", float(np.mean(logs["entropy"])))
        record("train/policy_gradient_loss", float(np.mean(logs["pg"])))
        record("train/value_loss", float(np.mean(logs["value"])))
        record("train/approx_kl", float(np.mean(logs["kl"])))
        record("train/clip_fraction", float(np.mean(logs["clip"])))
        record("train/anchor_loss", float(np.mean(logs["anchor"])))
        record("train/anchor_weight", weight)
        record("train/loss", loss.item())
        record(
            "train/explained_variance",
            float(explained_variance(buffer.values.flatten(), buffer.returns.flatten())),
        )
        record("train/std", torch.exp(self.policy.log_std).mean().item())
        record("train/n_updates", self._n_updates, exclude="tensorboard")
        record("train/clip_range", clip_range)


def critic_update(model: PPO) -> None:
    """One value-function-only update on ``model``'s rollout buffer: ``n_epochs`` passes in minibatches
    of ``vf_coef`` x the value loss; the actor gets no gradient, so no optimizer step moves it."""
    model.policy.set_training_mode(True)
    model._update_learning_rate(model.policy.optimizer)
    losses = []
    for _ in range(model.n_epochs):
        for batch in model.rollout_buffer.get(model.batch_size):
            values = model.policy.predict_values(batch.observations).flatten()
            value_loss = functional.mse_loss(batch.returns, values)
            model.policy.optimizer.zero_grad()
            (model.vf_coef * value_loss).backward()  # type: ignore[no-untyped-call]
            torch.nn.utils.clip_grad_norm_(critic_parameters(model.policy), model.max_grad_norm)
            model.policy.optimizer.step()
            losses.append(value_loss.item())
    buffer = model.rollout_buffer
    model.logger.record("train/value_loss", float(np.mean(losses)))
    model.logger.record("train/critic_warmup", 1.0)
    ev = explained_variance(buffer.values.flatten(), buffer.returns.flatten())
    model.logger.record("train/explained_variance", float(ev))


def is_default(guided: GuidedConfig) -> bool:
    """Whether every ``guided.*`` field is at its default (the paper's PPO)."""
    return guided == GuidedConfig()


def fine_tuner(model: PPO, cfg: WorkbenchConfig, seed: int) -> PPO:
    """The model PPO trains from ``model`` (its start weights loaded, seeded by ``seed``): ``model``
    itself under the defaults, otherwise a :class:`GuidedPPO` of ``cfg`` on ``model``'s env (the
    residual policy with ``guided.residual``) holding those weights."""
    if is_default(cfg.guided):
        return model
    env = model.get_env()
    if env is None:
        raise ValueError("fine_tuner needs a model with an env")
    g = cfg.guided
    policy: type[ActorCriticPolicy] | str = ResidualPolicy if g.residual else "MlpPolicy"
    kwargs: dict[str, Any] = {"residual_bound": g.residual_bound} if g.residual else {}
    tuned = build_ppo(GuidedPPO, cfg.ppo, env, seed, policy, kwargs)
    if isinstance(tuned.policy, ResidualPolicy):
        load_start(tuned.policy, model.policy)
    else:
        tuned.policy.load_state_dict(model.policy.state_dict(), strict=True)
    tuned.guide(g)
    return tuned
