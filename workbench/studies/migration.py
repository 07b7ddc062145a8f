"""Studies stored before the DP clone's options moved to ``[clone]``: recognised and refused, naming
what moved.

A study keeps the hash of its result-deciding config (:meth:`~workbench.studies.context.RunSpec.config_hash`)
and refuses to resume under another. Two renames change that hash without changing what is trained:
the clone's options ``ppo.bc_*`` became ``clone.*`` (:data:`~workbench.config.MOVED_KEYS`), and the
clone alone, stored as PPO at learning rate 0 after the clone (``ppo.pretrain = "dp-bc"``,
``ppo.learning_rate = 0``), is the learner ``agent.algo = "dp-clone"``. :func:`legacy_config_hashes`
gives the hashes a spec's config had under the old names, so that :func:`workbench.studies.runner.prepare`
says which rename a stored study predates and how to go on, instead of a bare hash mismatch. The
registries' keys (:func:`workbench.studies.experts.config_key`) changed likewise: a new study computes
new keys and trains its experts and students again; the entries under the old keys stay unread.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from typing import Any

from workbench.config import MOVED_KEYS

_RENAMED = {new: old for old, new in MOVED_KEYS.items()}


def flat_hash(flat: Mapping[str, Any]) -> str:
    """The study config hash of a flat ``section.key -> value`` identity (as ``RunSpec.config_hash``)."""
    return hashlib.sha256(json.dumps(dict(flat), sort_keys=True, default=str).encode()).hexdigest()[:12]


def _old_names(flat: Mapping[str, Any]) -> dict[str, Any] | None:
    """``flat`` with ``clone.*`` under their ``ppo.bc_*`` names; None when a key had none
    (``clone.fine_tune``)."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        if key.startswith("clone."):
            if key not in _RENAMED:
                return None
            key = _RENAMED[key]
        out[key] = value
    return out


def legacy_config_hashes(flat: Mapping[str, Any]) -> dict[str, str]:
    """The hashes the identity ``flat`` (a spec's, see ``RunSpec.identity``) had under the old names ->
    what moved, worded for an error message; empty when no rename touches it."""
    renamed = _old_names(flat)
    if renamed is None:
        return {}
    out: dict[str, str] = {}
    if renamed != dict(flat):
        out[flat_hash(renamed)] = "the clone's options ppo.bc_* are clone.* (their own section [clone])"
    if flat.get("agent.algo") == "dp-clone":
        as_ppo = {k: v for k, v in renamed.items() if not k.startswith(("agent.", "offpolicy."))}
        as_ppo.update({"ppo.pretrain": "dp-bc", "ppo.learning_rate": 0.0})
        for trainer in ("sb3", "vectorised"):
            out[flat_hash({**as_ppo, "ppo.trainer": trainer})] = (
                "the clone alone was stored as PPO at learning rate 0 after the clone (ppo.pretrain = "
                "'dp-bc', ppo.learning_rate = 0, the options as ppo.bc_*); it is agent.algo = 'dp-clone' "
                "with the options in [clone]"
            )
    return out
