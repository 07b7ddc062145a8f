"""Each config field that no other test sets reaches the code it names: set to a value other than its
default through the user's override syntax (``section.field=value``), it shows on the object built
from the config (the SB3 model, the exploration noise, the pool a study reads).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
from test_agents_train import creep_cycle

from workbench.agents.algorithms import build_agent
from workbench.config import WorkbenchConfig, load_config
from workbench.envs import BatchedHybridEnv
from workbench.paths import project_root
from workbench.studies.definition import study_pool

TINY = ("ppo.net_arch=8", "ppo.n_steps=64", "ppo.batch_size=32", "ppo.n_envs=2", "offpolicy.buffer_size=1000")


@dataclasses.dataclass(frozen=True)
class Reach:
    """``override`` (a non-default value) for learner ``algo`` and what the built model holds."""

    override: str
    algo: str
    built: Callable[[Any], object]
    expected: object


REACHES = [
    Reach("ppo.max_grad_norm=0.3", "ppo", lambda m: m.max_grad_norm, 0.3),
    Reach("ppo.activation=relu", "ppo", lambda m: m.policy.activation_fn, torch.nn.ReLU),
    Reach("ppo.activation=relu", "sac", lambda m: m.policy.actor.latent_pi[1].__class__, torch.nn.ReLU),
    Reach("offpolicy.train_freq=4", "sac", lambda m: m.train_freq.frequency, 4),
    Reach(
        "offpolicy.ent_coef_value=0.25",  # "auto" (the default) starts learning from it
        "sac",
        lambda m: round(float(torch.exp(m.log_ent_coef.detach()).item()), 6),
        0.25,
    ),
    Reach("offpolicy.policy_delay=3", "td3", lambda m: m.policy_delay, 3),
    Reach("offpolicy.target_policy_noise=0.05", "td3", lambda m: m.target_policy_noise, 0.05),
    Reach("offpolicy.target_noise_clip=0.15", "td3", lambda m: m.target_noise_clip, 0.15),
    Reach("offpolicy.action_noise_std=0.3", "td3", lambda m: m.action_noise._sigma.tolist(), [0.3]),
]


def _default_of(override: str) -> object:
    section, field = override.split("=", 1)[0].split(".")
    return getattr(getattr(WorkbenchConfig(), section), field)


@pytest.mark.parametrize("reach", REACHES, ids=lambda r: f"{r.algo}:{r.override}")
def test_a_field_reaches_the_model_it_configures(reach: Reach) -> None:
    cfg = load_config(None, [*TINY, f"agent.algo={reach.algo}", reach.override])
    default_cfg = load_config(None, [*TINY, f"agent.algo={reach.algo}"])
    env = BatchedHybridEnv.from_pool([creep_cycle()], cfg.ppo.n_envs, cfg.env)
    built = reach.built(build_agent(cfg, env, seed=0))
    default = reach.built(build_agent(default_cfg, env, seed=0))
    assert built == reach.expected, (reach.override, built)
    assert default != reach.expected, f"{reach.override} is the default ({_default_of(reach.override)})"


def test_ent_coef_value_is_sacs_fixed_coefficient() -> None:
    cfg = load_config(
        None, [*TINY, "agent.algo=sac", "offpolicy.ent_coef=fixed", "offpolicy.ent_coef_value=0.25"]
    )
    model = build_agent(cfg, BatchedHybridEnv.from_pool([creep_cycle()], 2, cfg.env), seed=0)
    assert float(model.ent_coef_tensor.item()) == pytest.approx(0.25, rel=1e-6)


def test_action_noise_std_zero_means_no_exploration_noise() -> None:
    cfg = load_config(None, [*TINY, "agent.algo=td3", "offpolicy.action_noise_std=0"])
    model = build_agent(cfg, BatchedHybridEnv.from_pool([creep_cycle()], 2, cfg.env), seed=0)
    assert model.action_noise is None


def test_pool_manifest_names_the_pool_a_study_reads(tmp_path: Path) -> None:
    """``data.pool_manifest`` is the manifest :func:`study_pool` reads (its targets are TDC1 and TDC2)."""
    committed = json.loads((project_root() / WorkbenchConfig().data.pool_manifest).read_text())
    swapped = {
        **committed,
        "targets": {"TDC1": committed["targets"]["TDC2"], "TDC2": committed["targets"]["TDC1"]},
    }
    path = tmp_path / "pool.json"
    path.write_text(json.dumps(swapped))
    pool = study_pool(load_config(None, [f"data.pool_manifest={path}"]))
    assert pool.targets == (committed["targets"]["TDC2"], committed["targets"]["TDC1"])
    assert study_pool(WorkbenchConfig()).targets == (
        committed["targets"]["TDC1"],
        committed["targets"]["TDC2"],
    )
    assert pool.cycle_ids == tuple(committed["cycle_ids"])
