"""PPO training, transfer and evaluation of the energy-management agent, tracked in MLflow.

See the package docstring (:mod:`workbench.agents`) for the API and the MLflow conventions.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import signal
import tempfile
import threading
import time
import types
import urllib.parse
import urllib.request
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import polars as pl
import stable_baselines3
import torch
from mlflow.entities import Param, RunStatus, RunTag
from mlflow.tracking import MlflowClient
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from workbench.agents.callbacks import (
    DivergenceGuard,
    EpisodeRecorder,
    TrainingDivergedError,
    divergence_in_update,
)
from workbench.agents.mlflow_logging import MetricBuffer, MlflowOutput
from workbench.baselines.dp import dp_reference
from workbench.config import (
    EnvConfig,
    PPOConfig,
    WorkbenchConfig,
    from_mapping,
    load_config,
    to_dict,
)
from workbench.cycles import Cycle
from workbench.data import Split, dataset_hash, load_cycle
from workbench.data.store import resolve_dataset
from workbench.envs import BatchedHybridEnv, rollout
from workbench.metrics import dp_gaps as shared_dp_gaps
from workbench.metrics import learning_efficiency, summarize
from workbench.tags import (
    CYCLE,
    EXPERT_RUN_ID,
    FAILURE_REASON,
    INIT,
    PARENT_RUN_ID,
    ROLE,
    SEED,
    SPLIT_ID,
    evaluated_tag,
)
from workbench.tracking import provenance, provenance_params, quiet_mlflow, resolve_tracking_uri, setup_mlflow

Role = Literal["expert", "student", "scratch"]
Init = Literal["expert", "scratch", "hidden"]

MODEL_ARTIFACT = "model/model.zip"
SPEC_ARTIFACT = "model/model.json"
SPEC_FORMAT = 1
_UPDATE_METRICS = (  # SB3's per-update train/* values that are also reported as final_<name>
    "policy_gradient_loss",
    "value_loss",
    "entropy_loss",
    "loss",
    "approx_kl",
    "clip_fraction",
    "explained_variance",
    "std",
)
_MLFLOW_BATCH_PARAMS = 100  # MLflow's limit of params per log_batch


@dataclasses.dataclass(frozen=True)
class TrainResult:
    """What one training run (expert, student or scratch) produced.

    ``metrics`` holds the final per-run metrics: the learning-efficiency ones of
    :func:`workbench.metrics.learning_efficiency` (``jumpstart_reward``, ``final_reward``,
    ``episodes_to_95pct``, ``seconds_to_95pct``, ``normalized_auc``; NaN where undefined) and the budget
    actually used (``episodes``, ``timesteps``, ``train_wall_s``, ``steps_per_s``) and the last update's
    losses (``final_value_loss``, ...). ``model_path`` is the local path of the logged SB3 zip (no file
    for a FAILED run: a diverged model is not saved).
    """

    run_id: str
    model_path: Path
    status: Literal["FINISHED", "FAILED"]
    failure_reason: str | None
    metrics: dict[str, float]
    episode_rewards: list[float]
    episode_end_wall_s: list[float]


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """A deterministic rollout of a trained model on one cycle: per-second trajectory and metrics."""

    run_id: str
    cycle_id: str
    trajectory: pl.DataFrame
    metrics: dict[str, float]


# --- MLflow plumbing ------------------------------------------------------------------------------


def _client(cfg: WorkbenchConfig) -> tuple[MlflowClient, str]:
    """The tracking client of ``cfg`` and the id of its experiment (created if needed)."""
    experiment_id = setup_mlflow(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
    return MlflowClient(resolve_tracking_uri(cfg.tracking.mlflow_uri)), experiment_id


def _tracking_client(cfg: WorkbenchConfig) -> MlflowClient:
    """A client of ``cfg``'s store for reading runs (no progress bars on artifact downloads)."""
    quiet_mlflow()
    return MlflowClient(resolve_tracking_uri(cfg.tracking.mlflow_uri))


def _log_params(client: MlflowClient, run_id: str, params: Mapping[str, str]) -> None:
    items = [Param(k, v) for k, v in params.items()]
    for i in range(0, len(items), _MLFLOW_BATCH_PARAMS):
        client.log_batch(run_id, params=items[i : i + _MLFLOW_BATCH_PARAMS])


def _local_artifact_path(client: MlflowClient, run_id: str, artifact: str, *, download: bool) -> Path:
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


def _resolve_cycle(ref: CycleRef, cfg: WorkbenchConfig) -> Cycle:
    return ref if isinstance(ref, Cycle) else load_cycle(ref, cfg.data.dataset)


def _data_provenance(
    refs: Sequence[CycleRef], cycles: Sequence[Cycle], cfg: WorkbenchConfig
) -> dict[str, str]:
    """``data_hash`` (content hash of every dataset a cycle id came from) and ``cycles_hash``.

    ``cycles_hash`` hashes the exact speed traces used, so in-memory cycles are covered too.
    """
    datasets = sorted({resolve_dataset(r, cfg.data.dataset) for r in refs if isinstance(r, str)})
    data_hash = ",".join(f"{ds}:{dataset_hash(ds)}" for ds in datasets) or "in-memory cycles"
    digest = hashlib.sha256("".join(c.content_hash() for c in cycles).encode()).hexdigest()[:16]
    return {"data_hash": data_hash, "cycles_hash": digest}


# --- model construction ---------------------------------------------------------------------------


def _activation(name: str) -> type[torch.nn.Module]:
    return {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[name]


def build_model(ppo: PPOConfig, env: VecEnv, seed: int) -> PPO:
    """A fresh SB3 PPO with ``ppo``'s hyperparameters on ``env`` (CPU, one torch thread, seeded).

    The optimizer is SB3's default, Adam with ``eps=1e-5``, in torch's fused CPU implementation: the
    same algorithm in one kernel instead of a Python loop over tensors, about 25 % faster updates.
    """
    torch.set_num_threads(1)
    arch = list(ppo.net_arch)
    return PPO(
        "MlpPolicy",
        env,
        learning_rate=ppo.learning_rate,
        n_steps=ppo.n_steps,
        batch_size=ppo.batch_size,
        n_epochs=ppo.n_epochs,
        gamma=ppo.gamma,
        gae_lambda=ppo.gae_lambda,
        clip_range=ppo.clip_range,
        ent_coef=ppo.ent_coef,
        vf_coef=ppo.vf_coef,
        max_grad_norm=ppo.max_grad_norm,
        policy_kwargs={
            "net_arch": {"pi": arch, "vf": arch},
            "activation_fn": _activation(ppo.activation),
            "log_std_init": ppo.log_std_init,
            "optimizer_kwargs": {"eps": 1e-5, "fused": True},
        },
        seed=seed,
        device="cpu",
        verbose=0,
    )


def init_from_expert(student: PPO, expert: PPO, init: Literal["expert", "hidden"]) -> list[str]:
    """Copy the expert's parameters into ``student`` through SB3's API; returns the copied tensor names.

    ``init="expert"`` (the paper): every actor and critic tensor, ``policy.load_state_dict`` strict, so an
    architecture mismatch is an error. ``init="hidden"``: only the hidden layers (``mlp_extractor.*``),
    ``policy.load_state_dict(strict=False)`` checked to have missed nothing else; the action and value
    heads and ``log_std`` stay freshly initialised. Either way the student's Adam optimizer keeps its
    fresh, empty state (the expert's moment estimates belong to another data distribution), so
    optimisation restarts.
    """
    state = expert.policy.state_dict()
    if init == "expert":
        student.policy.load_state_dict(state, strict=True)
        return sorted(state)
    hidden = {k: v for k, v in state.items() if k.startswith("mlp_extractor.")}
    result = student.policy.load_state_dict(hidden, strict=False)
    missed = [k for k in result.missing_keys if k.startswith("mlp_extractor.")]
    if missed or result.unexpected_keys or not hidden:
        raise ValueError(
            f"hidden-layer transfer failed: student lacks {list(result.unexpected_keys)}, "
            f"expert lacks {missed}; expert and student need the same net_arch"
        )
    return sorted(hidden)


class TrainingReward(VecEnvWrapper):
    """The reward PPO learns from: ``(r + charge_value * dSOC) * scale``; observations and infos untouched.

    ``r`` is the env's eq. (7) reward and ``dSOC`` the step's SOC change
    (:attr:`BatchedHybridEnv.last_soc_change`), so over an episode the shaping adds ``charge_value *
    (SOC_T - SOC_0)``. The episode infos (``episode["r"]``, fuel, final SOC) keep the env's unshaped,
    unscaled eq. (7), so the recorded learning curves and every evaluation are in the paper's units.
    """

    def __init__(self, venv: BatchedHybridEnv, scale: float, charge_value_g_per_soc: float) -> None:
        super().__init__(venv)
        self.env = venv
        self.scale = scale
        self.charge_value_g_per_soc = charge_value_g_per_soc

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        if self.charge_value_g_per_soc != 0.0:
            shaped = rewards + self.charge_value_g_per_soc * self.env.last_soc_change
            rewards = shaped.astype(np.float32)
        return obs, rewards * np.float32(self.scale), dones, infos


def _env_for(cycles: Sequence[Cycle], cfg: WorkbenchConfig) -> VecEnv:
    """``cfg.ppo.n_envs`` envs that each draw their episodes from all ``cycles``.

    PPO's ``seed`` seeds them (SB3's ``VecEnv.seed``: env ``i`` gets ``seed + i``). With
    ``cfg.ppo.reward_scale != 1`` or ``cfg.ppo.charge_value_g_per_soc != 0`` they are wrapped in
    :class:`TrainingReward` (training only; evaluation rolls out the bare env and reports eq. (7)).
    """
    env = BatchedHybridEnv.from_pool(list(cycles), cfg.ppo.n_envs, cfg.env)
    if cfg.ppo.reward_scale != 1.0 or cfg.ppo.charge_value_g_per_soc != 0.0:
        return TrainingReward(env, cfg.ppo.reward_scale, cfg.ppo.charge_value_g_per_soc)
    return env


def _total_timesteps(
    cfg: PPOConfig, cycles: Sequence[Cycle], episodes: int | None, steps: int | None
) -> tuple[int, int | None]:
    """SB3's ``total_timesteps`` and the episode cap for a budget of ``episodes`` or ``steps``."""
    if (episodes is None) == (steps is None):
        raise ValueError(
            f"give exactly one budget, episodes or steps; got episodes={episodes}, steps={steps}"
        )
    if steps is not None:
        if steps <= 0:
            raise ValueError(f"steps must be positive, got {steps}")
        return steps, None
    assert episodes is not None
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    # Each env runs whole episodes back to back, so ceil(episodes / n_envs) of the longest cycle per env
    # certainly completes them; the episode recorder stops training at the first rollout after that.
    longest = max(c.duration_s for c in cycles)
    per_env = math.ceil(episodes / cfg.n_envs) * longest + cfg.n_steps
    return per_env * cfg.n_envs, episodes


def probe_observations() -> np.ndarray[Any, np.dtype[np.float32]]:
    """A fixed grid of normalised observations (speed x acceleration x SOC) to fingerprint a policy."""
    grid = np.array(np.meshgrid([-1.0, -0.5, 0.0, 0.5], [-0.4, 0.0, 0.4], [-0.2, 0.3, 0.8]))
    return grid.reshape(3, -1).T.astype(np.float32)


def _spec(cfg: WorkbenchConfig, cycles: Sequence[Cycle], seed: int, model: PPO) -> dict[str, Any]:
    """The JSON logged next to the model: what is needed to rebuild its env and reuse it.

    ``probe`` holds the deterministic actions of the in-memory model on :func:`probe_observations`, so a
    reloaded model can be checked to act identically.
    """
    probe_actions, _ = model.predict(probe_observations(), deterministic=True)
    return {
        "format": SPEC_FORMAT,
        "algorithm": "PPO",
        "policy": "MlpPolicy",
        "stable_baselines3": stable_baselines3.__version__,
        "seed": seed,
        "cycle_ids": [c.cycle_id for c in cycles],
        "cycle_hashes": {c.cycle_id: c.content_hash() for c in cycles},
        "ppo": to_dict(cfg.ppo),
        "env": to_dict(cfg.env),
        "observation_space": repr(model.observation_space),
        "action_space": repr(model.action_space),
        "num_timesteps": int(model.num_timesteps),
        "probe": {"actions": np.asarray(probe_actions, dtype=np.float64).ravel().tolist()},
    }


def _final_metrics(
    recorder: EpisodeRecorder, timesteps: int, wall_s: float, last_losses: Mapping[str, float]
) -> dict[str, float]:
    metrics: dict[str, float] = {
        "episodes": float(len(recorder.rewards)),
        "timesteps": float(timesteps),
        "train_wall_s": wall_s,
        "steps_per_s": timesteps / wall_s if wall_s > 0 else math.nan,
    }
    if recorder.rewards:
        eff = learning_efficiency(recorder.rewards, recorder.end_wall_s)
        for key, value in eff.to_dict().items():
            metrics[key] = math.nan if value is None else float(value)
        metrics["last_episode_fuel_g"] = recorder.fuel_g[-1]
        metrics["last_episode_final_soc"] = recorder.final_soc[-1]
    for key, value in last_losses.items():
        name = key.removeprefix("train/")
        if name in _UPDATE_METRICS:
            metrics[f"final_{name}"] = value
    return metrics


@contextlib.contextmanager
def _sigterm_raises() -> Iterator[None]:
    """While a run is open, SIGTERM raises ``SystemExit(143)`` so that the run is closed (KILLED).

    Only in the main thread and only over the default handler: a caller's own handler is left alone.
    """
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
    ):
        yield
        return

    def handler(signum: int, frame: types.FrameType | None) -> None:
        del frame
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _run_training(
    cfg: WorkbenchConfig,
    refs: Sequence[CycleRef],
    *,
    seed: int,
    episodes: int | None,
    steps: int | None,
    role: str,
    tags: Mapping[str, str],
    run_name: str,
    parent_run_id: str | None,
    split: Split | None,
    expert: PPO | None = None,
    init: Init = "scratch",
    extra_params: Mapping[str, str] | None = None,
) -> TrainResult:
    """Train one PPO agent in its own MLflow run; the run always ends FINISHED, FAILED or KILLED."""
    if not refs:
        raise ValueError("training needs at least one cycle id")
    cycles = [_resolve_cycle(r, cfg) for r in refs]
    data = _data_provenance(refs, cycles, cfg)
    total_timesteps, max_episodes = _total_timesteps(cfg.ppo, cycles, episodes, steps)
    client, experiment_id = _client(cfg)
    all_tags = {ROLE: role, SEED: str(seed), INIT: init, **dict(tags)}
    if split is not None:
        all_tags[SPLIT_ID] = split.split_id
    if parent_run_id is not None:
        all_tags[PARENT_RUN_ID] = parent_run_id
    with _sigterm_raises():
        run_id = client.create_run(experiment_id, run_name=run_name, tags=all_tags).info.run_id
        return _train_in_run(
            cfg,
            client,
            run_id,
            cycles,
            seed=seed,
            episodes=episodes,
            steps=steps,
            total_timesteps=total_timesteps,
            max_episodes=max_episodes,
            role=role,
            split=split,
            data=data,
            expert=expert,
            init=init,
            extra_params=extra_params,
        )


def _train_in_run(
    cfg: WorkbenchConfig,
    client: MlflowClient,
    run_id: str,
    cycles: Sequence[Cycle],
    *,
    seed: int,
    episodes: int | None,
    steps: int | None,
    total_timesteps: int,
    max_episodes: int | None,
    role: str,
    split: Split | None,
    data: Mapping[str, str],
    expert: PPO | None,
    init: Init,
    extra_params: Mapping[str, str] | None,
) -> TrainResult:
    """The body of :func:`_run_training` inside the open run ``run_id``, which it always terminates."""
    status = RunStatus.to_string(RunStatus.FAILED)
    failure: str | None = None
    buffer = MetricBuffer(client, run_id)
    recorder = EpisodeRecorder(buffer, max_episodes)
    model_path = Path(MODEL_ARTIFACT)
    metrics: dict[str, float] = {}
    try:
        model_path = _local_artifact_path(client, run_id, MODEL_ARTIFACT, download=False)
        split_record = None
        if split is not None:
            split_record = {k: v for k, v in dataclasses.asdict(split).items() if not k.startswith("_")}
        record = provenance(
            to_dict(cfg),
            seed=seed,
            data_hash=data["data_hash"],
            split=split_record,
            extra={"cycle_ids": [c.cycle_id for c in cycles], "role": role, "init": init},
        )
        params = provenance_params(record)
        params.update(
            {
                "cycle_ids": ",".join(c.cycle_id for c in cycles)[:6000],
                "n_cycles": str(len(cycles)),
                "cycles_hash": data["cycles_hash"],
                "budget.episodes": str(episodes),
                "budget.steps": str(steps),
                "budget.total_timesteps": str(total_timesteps),
                **dict(extra_params or {}),
            }
        )
        _log_params(client, run_id, params)
        client.log_text(run_id, json.dumps(record, indent=2, default=str), "provenance.json")

        env = _env_for(cycles, cfg)
        model = build_model(cfg.ppo, env, seed)
        if expert is not None and init != "scratch":
            init_from_expert(model, expert, init)
        output = MlflowOutput(buffer)
        model.set_logger(Logger(folder=None, output_formats=[output]))
        guard = DivergenceGuard()
        t0 = time.perf_counter()
        try:
            model.learn(total_timesteps, callback=CallbackList([guard, recorder]), log_interval=1)
            guard.check_update()
            status = RunStatus.to_string(RunStatus.FINISHED)
        except TrainingDivergedError as exc:
            failure = f"diverged: {exc}"
        except ValueError as exc:
            reason = divergence_in_update(model, exc)
            if reason is None:
                raise
            failure = f"diverged: {reason}"
        finally:
            model.logger.dump(step=model.num_timesteps)  # the last update's train/* values
        wall_s = time.perf_counter() - t0
        metrics = _final_metrics(recorder, int(model.num_timesteps), wall_s, output.last_values)
        buffer.add_many(metrics, 0)
        if failure is None:
            with tempfile.TemporaryDirectory(prefix="workbench-model-") as tmp:
                zip_path = Path(tmp) / "model.zip"
                model.save(zip_path)
                spec_path = Path(tmp) / "model.json"
                spec_path.write_text(json.dumps(_spec(cfg, cycles, seed, model), indent=2))
                client.log_artifact(run_id, str(zip_path), "model")
                client.log_artifact(run_id, str(spec_path), "model")
            model_path = _local_artifact_path(client, run_id, MODEL_ARTIFACT, download=True)
    except (KeyboardInterrupt, SystemExit) as exc:
        status = RunStatus.to_string(RunStatus.KILLED)
        failure = "interrupted (Ctrl-C)" if isinstance(exc, KeyboardInterrupt) else f"terminated ({exc.code})"
        raise
    except BaseException as exc:
        failure = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        try:
            buffer.flush()
            if failure is not None:
                client.set_tag(run_id, FAILURE_REASON, failure[:5000])
        finally:
            client.set_terminated(run_id, status)
    return TrainResult(
        run_id=run_id,
        model_path=model_path,
        status="FINISHED" if failure is None else "FAILED",
        failure_reason=failure,
        metrics=metrics,
        episode_rewards=list(recorder.rewards),
        episode_end_wall_s=list(recorder.end_wall_s),
    )


# --- public API -----------------------------------------------------------------------------------


def _short_label(ids: Sequence[str]) -> str:
    return "+".join(ids) if len(ids) <= 2 else f"{len(ids)}cycles"


def train(
    cfg: WorkbenchConfig,
    cycle_ids: Sequence[CycleRef],
    *,
    seed: int,
    episodes: int | None = None,
    steps: int | None = None,
    split: Split | None = None,
    role: str = "expert",
    tags: Mapping[str, str] | None = None,
    run_name: str | None = None,
    parent_run_id: str | None = None,
) -> TrainResult:
    """Train PPO from scratch on ``cycle_ids`` through the batched env for ``episodes`` or ``steps``.

    ``split`` (optional) is recorded: its id as the ``workbench.split_id`` tag, its fields as
    ``split.*`` params. A divergence returns a FAILED result; any other error marks the run FAILED and
    is raised.
    """
    refs = list(cycle_ids)
    ids = [r.cycle_id if isinstance(r, Cycle) else r for r in refs]
    label = split.split_id if split is not None else _short_label(ids)
    return _run_training(
        cfg,
        refs,
        seed=seed,
        episodes=episodes,
        steps=steps,
        role=role,
        tags=dict(tags or {}),
        run_name=run_name or f"{role}-{label}-seed{seed}",
        parent_run_id=parent_run_id,
        split=split,
    )


def _check_same_setup(cfg: WorkbenchConfig, spec: Mapping[str, Any], from_run_id: str) -> None:
    """The paper keeps the hyperparameters (and the MDP) the same for expert and student."""
    diffs = []
    for section, mine, defaults in (
        ("ppo", to_dict(cfg.ppo), to_dict(PPOConfig())),
        ("env", to_dict(cfg.env), to_dict(EnvConfig())),
    ):
        theirs = spec[section]
        for key, value in mine.items():
            # a key added after the expert was saved: the expert was trained with its default
            if theirs.get(key, defaults[key]) != value:
                diffs.append(f"{section}.{key}: expert {theirs.get(key)!r}, given {value!r}")
    if diffs:
        raise ValueError(
            f"the student must use the expert's hyperparameters and env (run {from_run_id}); differing: "
            + "; ".join(diffs)
            + ". Use run_config(from_run_id, cfg) (the CLI does so when no --config/--set is given)."
        )


def transfer(
    cfg: WorkbenchConfig,
    from_run_id: str | None,
    cycle_id: CycleRef,
    *,
    episodes: int,
    seed: int,
    init: Init = "expert",
    tags: Mapping[str, str] | None = None,
    run_name: str | None = None,
    parent_run_id: str | None = None,
) -> TrainResult:
    """Train a fresh agent on the target cycle for ``episodes`` episodes, initialised per ``init``.

    ``init="expert"`` (the paper) replaces every actor and critic parameter by the expert's (role
    ``student``); ``"hidden"`` only the hidden layers (role ``student``); ``"scratch"`` keeps the random
    initialisation and ignores ``from_run_id`` (role ``scratch``). With an expert, ``cfg.ppo`` and
    ``cfg.env`` must equal the expert's (a ``ValueError`` names any difference); the optimizer state
    starts empty (see :func:`init_from_expert`).
    """
    if init not in ("expert", "scratch", "hidden"):
        raise ValueError(f"init must be 'expert', 'scratch' or 'hidden', got {init!r}")
    expert: PPO | None = None
    target = cycle_id.cycle_id if isinstance(cycle_id, Cycle) else cycle_id
    all_tags = {CYCLE: target, **dict(tags or {})}
    extra: dict[str, str] = {"init": init}
    if init != "scratch":
        if from_run_id is None:
            raise ValueError(f"init={init!r} needs the expert's run id (from_run_id)")
        _check_same_setup(cfg, load_spec(from_run_id, cfg), from_run_id)
        expert = load_model(from_run_id, cfg)
        all_tags[EXPERT_RUN_ID] = from_run_id
        extra["from_run_id"] = from_run_id
    role = "scratch" if init == "scratch" else "student"
    return _run_training(
        cfg,
        [cycle_id],
        seed=seed,
        episodes=episodes,
        steps=None,
        role=role,
        tags=all_tags,
        run_name=run_name or f"{role}-{init}-{target}-seed{seed}",
        parent_run_id=parent_run_id,
        split=None,
        expert=expert,
        init=init,
        extra_params=extra,
    )


def _download_training_artifact(cfg: WorkbenchConfig, run_id: str, artifact: str, folder: str) -> Path:
    """Download one artifact of a training run into ``folder``; a clear error when the run lacks it."""
    try:
        return Path(_tracking_client(cfg).download_artifacts(run_id, artifact, folder))
    except Exception as exc:
        raise ValueError(
            f"run {run_id} has no {artifact} in {cfg.tracking.mlflow_uri}: is it a FINISHED "
            "training run of this store?"
        ) from exc


def load_spec(run_id: str, cfg: WorkbenchConfig) -> dict[str, Any]:
    """The ``model/model.json`` of a training run (cycle ids, ppo and env config, versions)."""
    with tempfile.TemporaryDirectory(prefix="workbench-spec-") as tmp:
        spec: dict[str, Any] = json.loads(
            _download_training_artifact(cfg, run_id, SPEC_ARTIFACT, tmp).read_text()
        )
    return spec


def load_model(run_id: str, cfg: WorkbenchConfig) -> PPO:
    """The trained SB3 PPO of a run (``model/model.zip``), on CPU, without an env attached."""
    with tempfile.TemporaryDirectory(prefix="workbench-model-") as tmp:
        local = _download_training_artifact(cfg, run_id, MODEL_ARTIFACT, tmp)
        torch.set_num_threads(1)
        return PPO.load(local, device="cpu")


def run_config(run_id: str, cfg: WorkbenchConfig) -> WorkbenchConfig:
    """``cfg`` with its ``ppo`` and ``env`` sections replaced by those the run was trained with."""
    spec = load_spec(run_id, cfg)
    return dataclasses.replace(
        cfg,
        ppo=from_mapping(PPOConfig, spec["ppo"], f"run {run_id} ppo"),
        env=from_mapping(EnvConfig, spec["env"], f"run {run_id} env"),
    )


def dp_gaps(metrics: Mapping[str, float], cycle: Cycle, env_config: EnvConfig) -> dict[str, float]:
    """The % gaps of an evaluation to the DP optimum of eq. (7) on the same cycle and env config.

    The one place where evaluation meets :func:`workbench.baselines.dp.dp_reference` (objective
    ``reward``, cached on disk), with the shared definitions of :func:`workbench.metrics.dp_gaps` (the
    baseline suite's): ``gap_to_dp_pct`` (soc_corrected_fuel_g), ``fuel_gap_to_dp_pct`` (fuel_g),
    ``reward_gap_to_dp_pct`` (total_reward), ``dp_total_reward``; plus ``soc_corrected_gap_to_dp_pct``,
    the same value as ``gap_to_dp_pct`` under its earlier name.
    """
    gaps = shared_dp_gaps(metrics, dp_reference(cycle, env_config, objective="reward"))
    return {**gaps, "soc_corrected_gap_to_dp_pct": gaps["gap_to_dp_pct"]}


def evaluate(
    run_id: str, cycle_id: CycleRef, *, cfg: WorkbenchConfig | None = None, log: bool = True
) -> EvalResult:
    """Deterministic rollout of run ``run_id``'s model over cycle ``cycle_id``.

    The env is rebuilt from the run's recorded env config; ``cfg`` (default: :func:`load_config`)
    gives the tracking store and the dataset. Metrics: :func:`workbench.metrics.summarize` plus the
    gaps to DP of :func:`dp_gaps`. With ``log``, the per-second trajectory is logged to the
    run as ``trajectories/<cycle_id>.parquet`` and the metrics as ``eval/<cycle_id>/<name>``; the run's
    status is not changed.
    """
    return evaluate_cycles(run_id, [cycle_id], cfg=cfg, log=log)[0]


def evaluate_cycles(
    run_id: str, cycle_ids: Sequence[CycleRef], *, cfg: WorkbenchConfig | None = None, log: bool = True
) -> list[EvalResult]:
    """:func:`evaluate` on each of ``cycle_ids``, loading the run's model and config once."""
    cfg = cfg or load_config()
    model = load_model(run_id, cfg)
    trained = run_config(run_id, cfg)

    def policy(obs: np.ndarray[Any, Any], t_s: int) -> np.ndarray[Any, Any]:
        del t_s
        action, _ = model.predict(obs, deterministic=True)
        return np.asarray(action)

    results = []
    for cycle_id in cycle_ids:
        cycle = _resolve_cycle(cycle_id, cfg)
        trajectory = rollout(cycle, policy, config=trained.env)
        metrics = {k: float(v) for k, v in summarize(trajectory).to_dict().items()}
        metrics.update(dp_gaps(metrics, cycle, trained.env))
        if log:
            _log_evaluation(cfg, run_id, cycle.cycle_id, trajectory, metrics)
        results.append(
            EvalResult(run_id=run_id, cycle_id=cycle.cycle_id, trajectory=trajectory, metrics=metrics)
        )
    return results


def _log_evaluation(
    cfg: WorkbenchConfig, run_id: str, cycle_id: str, trajectory: pl.DataFrame, metrics: dict[str, float]
) -> None:
    """The trajectory artifact, the ``eval/<cycle_id>/*`` metrics and the evaluated tag of one cycle."""
    client = _tracking_client(cfg)
    with tempfile.TemporaryDirectory(prefix="workbench-eval-") as tmp:
        path = Path(tmp) / f"{cycle_id}.parquet"
        trajectory.write_parquet(path)
        client.log_artifact(run_id, str(path), "trajectories")
    buffer = MetricBuffer(client, run_id)
    buffer.add_many({f"eval/{cycle_id}/{k}": v for k, v in metrics.items()}, 0)
    buffer.flush()
    client.log_batch(run_id, tags=[RunTag(evaluated_tag(cycle_id), "true")])
