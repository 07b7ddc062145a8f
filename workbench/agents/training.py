"""Training and transfer of the PPO agent, each in its own MLflow run that always ends.

:func:`train` (an expert, or any run from scratch on several cycles) and :func:`transfer` (a student on a
target cycle, initialised from an expert or not) share :func:`_run_training`: resolve the cycles and the
budget, open the run, train with the divergence guard and the episode recorder, log the model. PPO
learns from :class:`TrainingReward` when ``cfg.ppo`` shapes or scales the reward. See
:mod:`workbench.agents` for the API and the MLflow conventions.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import signal
import tempfile
import threading
import time
import types
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from mlflow.entities import RunStatus
from mlflow.tracking import MlflowClient
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from workbench.agents.artifacts import (
    MODEL_ARTIFACT,
    CycleRef,
    client_and_experiment,
    data_provenance,
    load_model,
    load_spec,
    local_artifact_path,
    log_params,
    model_spec,
    resolve_cycle,
)
from workbench.agents.callbacks import (
    DivergenceGuard,
    EpisodeRecorder,
    ProgressBarCallback,
    TrainingDivergedError,
    divergence_in_update,
)
from workbench.agents.mlflow_logging import MetricBuffer, MlflowOutput
from workbench.agents.ppo import build_model, init_from_expert
from workbench.config import EnvConfig, PPOConfig, WorkbenchConfig, to_dict
from workbench.cycles import Cycle
from workbench.data import Split
from workbench.envs import BatchedHybridEnv
from workbench.metrics import learning_efficiency
from workbench.progress import show_progress
from workbench.redact import mask_text
from workbench.tags import CYCLE, EXPERT_RUN_ID, FAILURE_REASON, INIT, PARENT_RUN_ID, ROLE, SEED, SPLIT_ID
from workbench.tracking import provenance, provenance_params

Role = Literal["expert", "student", "scratch"]
Init = Literal["expert", "scratch", "hidden"]

_BAR_INTERVAL_S = 0.2  # the progress bar is redrawn at most this often (PPO takes thousands of steps/s)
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


# --- the env PPO trains on ------------------------------------------------------------------------


class TrainingReward(VecEnvWrapper):
    """The reward PPO learns from: ``(r + F) * scale``; observations and infos untouched.

    ``r`` is the env's eq. (7) reward and ``F`` the charge credit of ``cfg.ppo.charge_shaping``
    (:class:`~workbench.config.PPOConfig`), with ``k = charge_value_g_per_soc``:

    * ``"potential"``: ``F = gamma * Phi(s') - Phi(s)``, ``Phi(s) = k * SOC`` (Ng, Harada and Russell
      1999). After an episode's last step ``Phi(s') = 0``: the env ends every episode at the cycle's end
      as a termination (``TimeLimit.truncated`` is False), so SB3 does not bootstrap past it and the
      return PPO estimates is the finite sum up to there. With ``Phi = 0`` at the end the shaped return
      from any state ``s_t`` is eq. (7)'s minus ``Phi(s_t)`` (the sum telescopes), a term the actions
      cannot change, so every policy ranks as under eq. (7). The last step pays ``-k * SOC_{T-1}``.
    * ``"difference"``: ``F = k * dSOC`` (:attr:`BatchedHybridEnv.last_soc_change`): over an episode
      ``k * (SOC_T - SOC_0)`` undiscounted, but under ``gamma < 1`` it pays about ``(1 - gamma) / gamma *
      k * SOC`` per step for holding charge, which changes the optimum. Kept to reproduce earlier runs.

    The episode infos (``episode["r"]``, fuel, final SOC) keep the env's unshaped, unscaled eq. (7), so
    the recorded learning curves and every evaluation are in the paper's units.
    """

    def __init__(
        self,
        venv: BatchedHybridEnv,
        scale: float,
        charge_value_g_per_soc: float,
        charge_shaping: Literal["potential", "difference"],
        gamma: float,
    ) -> None:
        super().__init__(venv)
        self.env = venv
        self.scale = scale
        self.charge_value_g_per_soc = charge_value_g_per_soc
        self.charge_shaping = charge_shaping
        self.gamma = gamma
        self._soc = venv.soc  # SOC_t of each env's current step, for Phi(s)

    def reset(self) -> Any:
        obs = self.venv.reset()
        self._soc = self.env.soc
        return obs

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        k = self.charge_value_g_per_soc
        if k != 0.0:
            if self.charge_shaping == "difference":
                credit = k * self.env.last_soc_change
            else:  # after a done step the env has reset: its SOC is the next episode's initial SOC
                next_soc = self.env.soc
                phi_next = np.where(dones, 0.0, k * next_soc)  # Phi = 0 past the episode's end
                credit = self.gamma * phi_next - k * self._soc
            rewards = (rewards + credit).astype(np.float32)
        self._soc = self.env.soc
        return obs, rewards * np.float32(self.scale), dones, infos


def _env_for(cycles: Sequence[Cycle], cfg: WorkbenchConfig) -> VecEnv:
    """``cfg.ppo.n_envs`` envs that each draw their episodes from all ``cycles``.

    PPO's ``seed`` seeds them (SB3's ``VecEnv.seed``: env ``i`` gets ``seed + i``). With
    ``cfg.ppo.reward_scale != 1`` or ``cfg.ppo.charge_value_g_per_soc != 0`` they are wrapped in
    :class:`TrainingReward` (training only; evaluation rolls out the bare env and reports eq. (7)).
    """
    return with_training_reward(BatchedHybridEnv.from_pool(list(cycles), cfg.ppo.n_envs, cfg.env), cfg.ppo)


def with_training_reward(env: BatchedHybridEnv, ppo: PPOConfig) -> VecEnv:
    """``env`` in :class:`TrainingReward` when ``ppo`` scales or shapes the reward, else ``env`` itself."""
    if ppo.reward_scale != 1.0 or ppo.charge_value_g_per_soc != 0.0:
        return TrainingReward(
            env, ppo.reward_scale, ppo.charge_value_g_per_soc, ppo.charge_shaping, ppo.gamma
        )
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


# --- the run lifecycle ----------------------------------------------------------------------------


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


@dataclasses.dataclass(frozen=True)
class TrainingRequest:
    """One training run as :func:`_run_training` resolved it, handed to :func:`_train_in_run` in its run.

    ``cycles`` are the resolved cycles, ``data`` their :func:`~workbench.agents.artifacts.data_provenance`,
    ``total_timesteps`` and ``max_episodes`` the budget in SB3's terms (see :func:`_total_timesteps`),
    ``expert`` the loaded expert for ``init`` expert or hidden, ``extra_params`` more params to log;
    ``run_name`` names the progress bar drawn with ``progress_bar`` (see :mod:`workbench.progress`).
    """

    cfg: WorkbenchConfig
    cycles: tuple[Cycle, ...]
    seed: int
    episodes: int | None
    steps: int | None
    total_timesteps: int
    max_episodes: int | None
    role: str
    split: Split | None
    data: Mapping[str, str]
    expert: PPO | None
    init: Init
    extra_params: Mapping[str, str]
    run_name: str = ""
    progress_bar: bool = False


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
    progress_bar: bool = False,
) -> TrainResult:
    """Train one PPO agent in its own MLflow run; the run always ends FINISHED, FAILED or KILLED."""
    if not refs:
        raise ValueError("training needs at least one cycle id")
    cycles = [resolve_cycle(r, cfg) for r in refs]
    data = data_provenance(refs, cycles, cfg)
    total_timesteps, max_episodes = _total_timesteps(cfg.ppo, cycles, episodes, steps)
    client, experiment_id = client_and_experiment(cfg)
    all_tags = {ROLE: role, SEED: str(seed), INIT: init, **dict(tags)}
    if split is not None:
        all_tags[SPLIT_ID] = split.split_id
    if parent_run_id is not None:
        all_tags[PARENT_RUN_ID] = parent_run_id
    request = TrainingRequest(
        cfg=cfg,
        cycles=tuple(cycles),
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
        extra_params=dict(extra_params or {}),
        run_name=run_name,
        progress_bar=progress_bar,
    )
    with _sigterm_raises():
        run_id = client.create_run(experiment_id, run_name=run_name, tags=all_tags).info.run_id
        return _train_in_run(request, client, run_id)


def _train_in_run(request: TrainingRequest, client: MlflowClient, run_id: str) -> TrainResult:
    """The body of :func:`_run_training` inside the open run ``run_id``, which it always terminates."""
    cfg, cycles, seed, split, init = request.cfg, request.cycles, request.seed, request.split, request.init
    status = RunStatus.to_string(RunStatus.FAILED)
    failure: str | None = None
    buffer = MetricBuffer(client, run_id)
    recorder = EpisodeRecorder(buffer, request.max_episodes)
    model_path = Path(MODEL_ARTIFACT)
    metrics: dict[str, float] = {}
    try:
        model_path = local_artifact_path(client, run_id, MODEL_ARTIFACT, download=False)
        split_record = None
        if split is not None:
            split_record = {k: v for k, v in dataclasses.asdict(split).items() if not k.startswith("_")}
        record = provenance(
            to_dict(cfg),
            seed=seed,
            data_hash=request.data["data_hash"],
            split=split_record,
            extra={"cycle_ids": [c.cycle_id for c in cycles], "role": request.role, "init": init},
        )
        params = provenance_params(record)
        params.update(
            {
                "cycle_ids": ",".join(c.cycle_id for c in cycles)[:6000],
                "n_cycles": str(len(cycles)),
                "cycles_hash": request.data["cycles_hash"],
                "budget.episodes": str(request.episodes),
                "budget.steps": str(request.steps),
                "budget.total_timesteps": str(request.total_timesteps),
                **request.extra_params,
            }
        )
        log_params(client, run_id, params)
        client.log_text(run_id, json.dumps(record, indent=2, default=str), "provenance.json")

        env = _env_for(cycles, cfg)
        model = build_model(cfg.ppo, env, seed)
        if request.expert is not None and init != "scratch":
            init_from_expert(model, request.expert, init)
        output = MlflowOutput(buffer)
        model.set_logger(Logger(folder=None, output_formats=[output]))
        guard = DivergenceGuard()
        by_episodes = request.max_episodes is not None
        total = request.max_episodes if request.max_episodes is not None else request.total_timesteps
        t0 = time.perf_counter()
        try:
            with show_progress(
                request.run_name, total, enabled=request.progress_bar, min_interval_s=_BAR_INTERVAL_S
            ) as bar:
                callbacks = [guard, recorder]
                if bar.drawn:
                    callbacks.append(ProgressBarCallback(bar, recorder, by_episodes))
                model.learn(request.total_timesteps, callback=CallbackList(callbacks), log_interval=1)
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
                spec_path.write_text(json.dumps(model_spec(cfg, cycles, seed, model), indent=2))
                client.log_artifact(run_id, str(zip_path), "model")
                client.log_artifact(run_id, str(spec_path), "model")
            model_path = local_artifact_path(client, run_id, MODEL_ARTIFACT, download=True)
    except (KeyboardInterrupt, SystemExit) as exc:
        status = RunStatus.to_string(RunStatus.KILLED)
        failure = "interrupted (Ctrl-C)" if isinstance(exc, KeyboardInterrupt) else f"terminated ({exc.code})"
        raise
    except BaseException as exc:
        failure = mask_text(f"{type(exc).__name__}: {exc}")  # an MLflow error can carry a URI's password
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
    progress_bar: bool = False,
) -> TrainResult:
    """Train PPO from scratch on ``cycle_ids`` through the batched env for ``episodes`` or ``steps``.

    ``split`` (optional) is recorded: its id as the ``workbench.split_id`` tag, its fields as
    ``split.*`` params. A divergence returns a FAILED result; any other error marks the run FAILED and
    is raised. ``progress_bar`` draws a bar (timesteps or episodes, steps/s, the latest episode's reward,
    ETA) while PPO learns, when stdout is a terminal (:mod:`workbench.progress`).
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
        progress_bar=progress_bar,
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
    progress_bar: bool = False,
) -> TrainResult:
    """Train a fresh agent on the target cycle for ``episodes`` episodes, initialised per ``init``.

    ``init="expert"`` (the paper) replaces every actor and critic parameter by the expert's (role
    ``student``); ``"hidden"`` only the hidden layers (role ``student``); ``"scratch"`` keeps the random
    initialisation and ignores ``from_run_id`` (role ``scratch``). With an expert, ``cfg.ppo`` and
    ``cfg.env`` must equal the expert's (a ``ValueError`` names any difference); the optimizer state
    starts empty (see :func:`init_from_expert`). ``progress_bar`` as in :func:`train`.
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
        progress_bar=progress_bar,
    )
