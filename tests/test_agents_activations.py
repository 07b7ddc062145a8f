"""The stacked trainers' tanh (workbench.agents.activations): float rounding of the exact value, torch's
gradient formula, and an element's value independent of where it lies (an agent's result independent of
its group)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from workbench.agents.activations import activation, tanh, tanh_kernel


def _ulps(y: np.ndarray, exact: np.ndarray) -> np.ndarray:
    return np.abs(y.astype(np.float64) - exact) / np.spacing(np.abs(exact).astype(np.float32)).astype(
        np.float64
    )


def test_values_within_two_ulp_of_the_exact_tanh() -> None:
    x = np.concatenate(
        [
            np.random.default_rng(0).normal(0.0, 3.0, 200_000),
            [0.0, -0.0, 1e-30, -1e-8, 1e-4, 0.5, 8.0, -9.5, 20.0, 1e30, -1e30],
        ]
    ).astype(np.float32)
    y = tanh(torch.from_numpy(x)).numpy()
    assert y.dtype == np.float32
    assert _ulps(y, np.tanh(x.astype(np.float64))).max() <= 2.0
    special = tanh(torch.tensor([np.nan, np.inf, -np.inf])).numpy()
    assert np.isnan(special[0]) and special[1] == 1.0 and special[2] == -1.0  # a NaN still shows divergence


def test_gradient_is_tanh_backward_of_the_output() -> None:
    x0 = torch.from_numpy(np.random.default_rng(1).normal(0.0, 2.0, (3, 7, 5)).astype(np.float32))
    grad = torch.from_numpy(np.random.default_rng(2).normal(0.0, 1.0, (3, 7, 5)).astype(np.float32))
    x = x0.clone().requires_grad_(True)
    y = tanh(x)
    (gx,) = torch.autograd.grad(y, x, grad)
    expected = (grad * (1.0 - y.detach() * y.detach())).numpy()
    np.testing.assert_allclose(gx.numpy(), expected, rtol=1e-6, atol=1e-7)  # torch's own kernel rounds
    ref = x0.clone().requires_grad_(True)
    (gref,) = torch.autograd.grad(torch.tanh(ref), ref, grad)
    torch.testing.assert_close(gx, gref, atol=1e-6, rtol=0)
    with torch.no_grad():
        assert tanh(x).grad_fn is None


def test_an_element_is_the_same_wherever_it_lies() -> None:
    group = torch.from_numpy(np.random.default_rng(3).normal(0.0, 2.0, (5, 256, 64)).astype(np.float32))
    whole = tanh(group).numpy()
    for k in range(5):
        alone = tanh(group[k : k + 1].clone()).numpy()
        np.testing.assert_array_equal(alone, whole[k : k + 1])
    odd = tanh(group.reshape(-1)[3:1003].clone()).numpy()
    np.testing.assert_array_equal(odd, whole.reshape(-1)[3:1003])


def test_kernel_switch_and_names() -> None:
    x = torch.linspace(-3.0, 3.0, 101)
    with tanh_kernel("torch"):
        np.testing.assert_array_equal(tanh(x).numpy(), torch.tanh(x).numpy())
    assert _ulps(tanh(x).numpy(), np.tanh(x.numpy().astype(np.float64))).max() <= 2.0
    with pytest.raises(ValueError, match="'numpy' or 'torch'"), tanh_kernel("mkl"):  # type: ignore[arg-type]
        pass
    assert activation("relu") is torch.relu and activation("tanh") is tanh
    with pytest.raises(ValueError, match="'tanh' or 'relu', got 'gelu'"):
        activation("gelu")


def test_numpy_tanh_swaps_an_sb3_policys_tanh_and_restores_it() -> None:
    import gymnasium as gym
    from stable_baselines3.common.policies import ActorCriticPolicy

    from workbench.agents.activations import Tanh, numpy_tanh

    torch.manual_seed(0)
    policy = ActorCriticPolicy(
        gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-1, 1, (1,)), lambda _: 1e-3, net_arch=[16, 16]
    )
    obs = torch.from_numpy(np.random.default_rng(3).normal(0.0, 2.0, (64, 3)).astype(np.float32))
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    with torch.no_grad():
        expected = policy.mlp_extractor(obs)
    with numpy_tanh(policy):
        assert not any(type(m) is torch.nn.Tanh for m in policy.modules())
        assert sum(type(m) is Tanh for m in policy.modules()) == 4
        with torch.no_grad():
            got = policy.mlp_extractor(obs)
    for g, e in zip(got, expected, strict=True):  # two layers: float rounding, not a different function
        np.testing.assert_allclose(g.numpy(), e.numpy(), rtol=0, atol=1e-6)
    assert sum(type(m) is torch.nn.Tanh for m in policy.modules()) == 4
    assert not any(type(m) is Tanh for m in policy.modules())
    after = policy.state_dict()
    assert list(after) == list(before) and all(torch.equal(after[k], before[k]) for k in before)
