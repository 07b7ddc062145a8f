"""What a training run leaves in MLflow and how it is read back: the store's client, params in batches,
the model artifacts (``model/model.zip``, ``model/model.json``), the cycles' data provenance, and the
loaders of a run's model, spec and config.

See :mod:`workbench.agents` for the MLflow conventions.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tempfile
import urllib.parse
import urllib.request
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import stable_baselines3
import torch
from mlflow.entities import Param
from mlflow.tracking import MlflowClient

from workbench.agents.algorithms import Agent, algorithm_class
from workbench.agents.ppo import probe_observations
from workbench.config import (
    MOVED_KEYS,
    AgentConfig,
    CloneConfig,
    EnvConfig,
    GuidedConfig,
    OfflineConfig,
    OffPolicyConfig,
    PPOConfig,
    WorkbenchConfig,
    from_mapping,
    to_dict,
)
from workbench.cycles import Cycle
from workbench.data import dataset_hash, load_cycle
from workbench.data.store import resolve_dataset
from workbench.data.vehicles import vehicle_hash
from workbench.redact import mask_uri
from workbench.tracking import quiet_mlflow, resolve_tracking_uri, setup_mlflow

MODEL_ARTIFACT = "model/model.zip"
SPEC_ARTIFACT = "model/model.json"
SPEC_FORMAT = 1
_MLFLOW_BATCH_PARAMS = 100  # MLflow's limit of params per log_batch


# --- MLflow plumbing ------------------------------------------------------------------------------


def client_and_experiment(cfg: WorkbenchConfig) -> tuple[MlflowClient, str]:
    """The tracking client of ``cfg`` and the id of its experiment (created if needed)."""
    experiment_id = setup_mlflow(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
    return MlflowClient(resolve_tracking_uri(cfg.tracking.mlflow_uri)), experiment_id


def tracking_client(cfg: WorkbenchConfig) -> MlflowClient:
    """A client of ``cfg``'s store for reading runs (no progress bars on artifact downloads)."""
    quiet_mlflow()
    return MlflowClient(resolve_tracking_uri(cfg.tracking.mlflow_uri))


def log_params(client: MlflowClient, run_id: str, params: Mapping[str, str]) -> None:
    items = [Param(k, v) for k, v in params.items()]
    for i in range(0, len(items), _MLFLOW_BATCH_PARAMS):
        client.log_batch(run_id, params=items[i : i + _MLFLOW_BATCH_PARAMS])


def local_artifact_path(client: MlflowClient, run_id: str, artifact: str, *, download: bool) -> Path:
    """Local path of a run's artifact: in place for a file store; else a downloaded copy (``download``)
    or, before the artifact exists, its path relative to the run's artifact root."""
    uri = client.get_run(run_id).info.artifact_uri
    parsed = urllib.parse.urlparse(uri)
    if parsed.scheme == "file":
        return Path(urllib.request.url2pathname(parsed.path)) / artifact
    if not download:
        return Path(artifact)
    return Path(client.download_artifacts(run_id, artifact, tempfile.mkdtemp(prefix="workbench-model-")))


# --- cycles and data provenance -------------------------------------------------------------------

CycleRef = str | Cycle  # a cycle id of the data layer, or a Cycle built in memory (tests, custom traces)


def resolve_cycle(ref: CycleRef, cfg: WorkbenchConfig) -> Cycle:
    return ref if isinstance(ref, Cycle) else load_cycle(ref, cfg.data.dataset)


def data_provenance(
    refs: Sequence[CycleRef], cycles: Sequence[Cycle], cfg: WorkbenchConfig
) -> dict[str, str]:
    """``data_hash`` (content hash of every dataset a cycle id came from), ``cycles_hash`` and
    ``vehicle_hash`` (:func:`~workbench.data.vehicles.vehicle_hash` of ``cfg.env.vehicle``).

    ``cycles_hash`` hashes the exact speed traces used, so in-memory cycles are covered too.
    """
    datasets = sorted({resolve_dataset(r, cfg.data.dataset) for r in refs if isinstance(r, str)})
    data_hash = ",".join(f"{ds}:{dataset_hash(ds)}" for ds in datasets) or "in-memory cycles"
    digest = hashlib.sha256("".join(c.content_hash() for c in cycles).encode()).hexdigest()[:16]
    return {"data_hash": data_hash, "cycles_hash": digest, "vehicle_hash": vehicle_hash(cfg.env.vehicle)}


# --- model artifacts ------------------------------------------------------------------------------


def model_spec(cfg: WorkbenchConfig, cycles: Sequence[Cycle], seed: int, model: Agent) -> dict[str, Any]:
    """The JSON logged next to the model: what is needed to rebuild its env and reuse it.

    ``algorithm`` is the SB3 class (``PPO``, ``SAC``, ``TD3``) that loads ``model.zip``; the ``agent``
    and ``offpolicy`` sections are recorded for every algorithm (PPO reads neither).

    ``clone`` is the ``[clone]`` section (the DP clone's options, ``agent.algo = "dp-clone"`` or
    ``ppo.pretrain = "dp-bc"``); ``guided`` and ``offline`` the fine-tuning and TD3+BC options the run
    trained with (a record: :func:`run_config` does not hand them to a student). ``probe`` holds the
    deterministic actions of the in-memory model on :func:`probe_observations`, so a reloaded model can
    be checked to act identically.
    """
    width = int(np.prod(model.observation_space.shape or (3,)))
    probe_actions, _ = model.predict(probe_observations(width), deterministic=True)
    return {
        "format": SPEC_FORMAT,
        "algorithm": type(model).__name__,
        "policy": "MlpPolicy",
        "stable_baselines3": stable_baselines3.__version__,
        "seed": seed,
        "cycle_ids": [c.cycle_id for c in cycles],
        "cycle_hashes": {c.cycle_id: c.content_hash() for c in cycles},
        "ppo": to_dict(cfg.ppo),
        "env": to_dict(cfg.env),
        "agent": to_dict(cfg.agent),
        "offpolicy": to_dict(cfg.offpolicy),
        "clone": to_dict(cfg.clone),
        "guided": to_dict(cfg.guided),
        "offline": to_dict(cfg.offline),
        "observation_space": repr(model.observation_space),
        "action_space": repr(model.action_space),
        "num_timesteps": int(model.num_timesteps),
        "probe": {"actions": np.asarray(probe_actions, dtype=np.float64).ravel().tolist()},
    }


def _download_training_artifact(cfg: WorkbenchConfig, run_id: str, artifact: str, folder: str) -> Path:
    """Download one artifact of a training run into ``folder``; a clear error when the run lacks it."""
    try:
        return Path(tracking_client(cfg).download_artifacts(run_id, artifact, folder))
    except Exception as exc:
        raise ValueError(
            f"run {run_id} has no {artifact} in {mask_uri(cfg.tracking.mlflow_uri)}: is it a FINISHED "
            "training run of this store?"
        ) from exc


def load_spec(run_id: str, cfg: WorkbenchConfig) -> dict[str, Any]:
    """The ``model/model.json`` of a training run (cycle ids, ppo and env config, versions).

    A spec saved before ``agent`` and ``offpolicy`` existed is a PPO's: it gets their defaults."""
    with tempfile.TemporaryDirectory(prefix="workbench-spec-") as tmp:
        spec: dict[str, Any] = json.loads(
            _download_training_artifact(cfg, run_id, SPEC_ARTIFACT, tmp).read_text()
        )
    # a run saved before ppo.charge_shaping existed credited the per-step SOC difference
    spec.get("ppo", {}).setdefault("charge_shaping", "difference")
    spec.setdefault("algorithm", "PPO")
    spec.setdefault("agent", to_dict(AgentConfig()))
    spec.setdefault("offpolicy", to_dict(OffPolicyConfig()))
    # a spec saved before [clone] existed holds the clone's options under [ppo] as bc_*
    ppo = spec.get("ppo", {})
    moved = {new.partition(".")[2]: ppo.pop(old[4:]) for old, new in MOVED_KEYS.items() if old[4:] in ppo}
    spec.setdefault("clone", {**to_dict(CloneConfig()), **moved})
    spec.setdefault("guided", to_dict(GuidedConfig()))
    spec.setdefault("offline", to_dict(OfflineConfig()))
    # a spec saved before vehicle files existed names its vehicle env.preset
    env = spec.get("env", {})
    if "preset" in env:
        env.setdefault("vehicle", env.pop("preset"))
    return spec


def load_model(run_id: str, cfg: WorkbenchConfig) -> Agent:
    """The trained SB3 model of a run (``model/model.zip``) as the class its ``model/model.json``
    records (PPO, SAC or TD3), on CPU, without an env attached."""
    with tempfile.TemporaryDirectory(prefix="workbench-model-") as tmp:
        local = _download_training_artifact(cfg, run_id, MODEL_ARTIFACT, tmp)
        cls = algorithm_class(str(load_spec(run_id, cfg)["algorithm"]))
        torch.set_num_threads(1)
        return cls.load(local, device="cpu")


def run_config(run_id: str, cfg: WorkbenchConfig) -> WorkbenchConfig:
    """``cfg`` with its ``ppo``, ``env``, ``agent`` and ``offpolicy`` sections replaced by those the run
    was trained with."""
    spec = load_spec(run_id, cfg)
    return dataclasses.replace(
        cfg,
        ppo=from_mapping(PPOConfig, spec["ppo"], f"run {run_id} ppo"),
        env=from_mapping(EnvConfig, spec["env"], f"run {run_id} env"),
        agent=from_mapping(AgentConfig, spec["agent"], f"run {run_id} agent"),
        offpolicy=from_mapping(OffPolicyConfig, spec["offpolicy"], f"run {run_id} offpolicy"),
    )
