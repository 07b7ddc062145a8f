"""K replay buffers of SB3's ``ReplayBuffer`` layout in one table, for the vectorised off-policy trainer.

Each agent's buffer is SB3's: ``buffer_size // n_envs`` rows of ``n_envs`` transitions, filled row by
row and overwritten from the start when full; a minibatch draws ``batch_size`` rows and then as many
env indices from the agent's own generator, as SB3's ``sample`` draws them from numpy's global one.
All K buffers are one float32 table (one row per transition; columns: obs, next obs, action, reward,
done, timeout), so a minibatch of every agent is one gather.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import torch

FloatArray = npt.NDArray[np.float32]


class StackedReplayBuffer:
    """``n_agents`` replay buffers of ``buffer_size`` transitions over ``n_envs`` envs each."""

    def __init__(self, n_agents: int, buffer_size: int, n_envs: int, obs_dim: int, action_dim: int) -> None:
        self.n_agents, self.n_envs = n_agents, n_envs
        self.rows = max(buffer_size // n_envs, 1)  # SB3's ReplayBuffer.buffer_size
        d_n, a_n = obs_dim, action_dim
        widths = {"obs": d_n, "next_obs": d_n, "actions": a_n, "rewards": 1, "dones": 1, "timeouts": 1}
        self.columns: dict[str, slice] = {}
        start = 0
        for name, width in widths.items():
            self.columns[name] = slice(start, start + width)
            start += width
        self._table = np.zeros((n_agents, self.rows, n_envs, start), dtype=np.float32)
        self.pos = 0
        self.full = False

    def add(
        self,
        obs: FloatArray,
        next_obs: FloatArray,
        actions: FloatArray,
        rewards: FloatArray,
        dones: npt.NDArray[np.bool_],
        timeouts: FloatArray,
    ) -> None:
        """One step of every env of every agent (``[K, n_envs, ...]``; SB3's ``ReplayBuffer.add``)."""
        k_n, e_n = self.n_agents, self.n_envs
        self._table[:, self.pos] = np.concatenate(
            [
                obs,
                next_obs,
                actions,
                rewards.reshape(k_n, e_n, 1),
                np.asarray(dones, dtype=np.float32).reshape(k_n, e_n, 1),
                timeouts.reshape(k_n, e_n, 1),
            ],
            axis=-1,
        )
        self.pos += 1
        if self.pos == self.rows:
            self.full = True
            self.pos = 0

    def view(self, k: int) -> dict[str, FloatArray]:
        """Agent ``k``'s buffer as SB3's ``ReplayBuffer`` arrays (``[rows, n_envs, ...]``; the rewards,
        dones and timeouts ``[rows, n_envs]``), views of the filled rows."""
        upper = self.rows if self.full else self.pos
        rows = self._table[k, :upper]
        out = {name: rows[..., cols] for name, cols in self.columns.items()}
        for name in ("rewards", "dones", "timeouts"):
            out[name] = out[name][..., 0]
        return out

    def sample(
        self, batch_size: int, rngs: Sequence[np.random.RandomState | None]
    ) -> dict[str, torch.Tensor]:
        """SB3's ``ReplayBuffer.sample`` per agent from ``rngs[k]`` (None: an agent that has stopped training,
        given row 0): ``[K, B, ...]`` tensors of obs, actions, next obs, dones (without timeouts,
        ``[K, B, 1]``) and rewards (``[K, B, 1]``)."""
        upper = self.rows if self.full else self.pos
        k_n, e_n = self.n_agents, self.n_envs
        flat = np.zeros((k_n, batch_size), dtype=np.int64)
        for k, rng in enumerate(rngs):
            if rng is not None:
                rows = rng.randint(0, upper, size=batch_size)
                envs = rng.randint(0, high=e_n, size=(batch_size,))
                flat[k] = (k * self.rows + rows) * e_n + envs
        table = self._table.reshape(-1, self._table.shape[-1])
        batch = torch.from_numpy(np.take(table, flat.reshape(-1), axis=0)).view(k_n, batch_size, -1)
        c = self.columns
        return {
            "obs": batch[..., c["obs"]],
            "actions": batch[..., c["actions"]],
            "next_obs": batch[..., c["next_obs"]],
            "dones": batch[..., c["dones"]] * (1 - batch[..., c["timeouts"]]),
            "rewards": batch[..., c["rewards"]],
        }
