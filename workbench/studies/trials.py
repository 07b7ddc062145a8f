"""The real trial functions: expert -> transfer -> evaluation (paper studies), and PPO tuning.

A transfer cell ``(n_source, include_targets, init, target, seed)``: the expert of the source split
(``make_split(pool, n_source, include_targets, seed=split seed)``, both TDC as targets) is fetched from
the expert cache or trained; its zero-shot rollout on the target is recorded as ``expert_*`` metrics; a
student is trained on the target for ``student_episodes`` episodes (``init`` = expert | hidden | scratch;
scratch needs no expert) and evaluated deterministically. The learning-efficiency metrics come from the
student's episode rewards (:func:`workbench.metrics.learning_efficiency`). All of that is one shared
computation per student key (:mod:`workbench.studies.students`): a cell that another study also has
(e.g. source_count's 20-SDC cells and target_inclusion's "include" cells) is computed once and reused.

A tune trial: PPO with the sampled hyperparameters trained on ``tune.n_source`` non-target cycles, one
run per seed, each scored on ``tune.n_validation`` held-out non-target cycles (never the TDC); the mean
over validation cycles so far is reported after every seed, for the median pruner.
"""

from __future__ import annotations

import dataclasses
import math
import random
import time
from collections.abc import Mapping
from typing import Any

from mlflow.entities import Param

from workbench.agents import TrainResult, evaluate, evaluate_cycles, train, transfer
from workbench.config import ConfigError, GuidedConfig, WorkbenchConfig, replace
from workbench.data import Pool, Split, dataset_hash, make_split
from workbench.metrics import LearningEfficiency, learning_efficiency
from workbench.studies import experts as ex
from workbench.studies import mlruns
from workbench.studies import students as sr
from workbench.studies.context import RunSpec, TrialContext, TrialOutcome
from workbench.studies.definition import (
    CLONE_INITS,
    SCRATCH_INITS,
    Cell,
    Profile,
    resolve_target,
    study_pool,
)
from workbench.studies.tuning import apply, suggest, to_env, to_ppo
from workbench.tags import (
    CLAIM,
    CONFIG_FILE,
    EXPERT_KEY,
    PROFILE,
    SEED,
    SPLIT_ID,
    STORAGE,
    STUDENT_KEY,
    STUDENT_RUN_ID,
    STUDENT_SHARED,
    STUDY,
    TUNING,
)
from workbench.tracking import resolve_tracking_uri

EVAL_METRICS = (
    "total_reward",
    "fuel_l_per_100km",
    "soc_corrected_fuel_l_per_100km",
    "final_soc",
    "gap_to_dp_pct",
)


def run_trial(ctx: TrialContext) -> TrialOutcome:
    """The default trial function of every committed study."""
    if ctx.spec.definition.kind == "tune":
        return tune_trial(ctx)
    return transfer_trial(ctx)


def _finite(metrics: dict[str, Any]) -> dict[str, float]:
    out: dict[str, float] = {}
    for k, v in metrics.items():
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out[k] = float(v)
    return out


def expert_key_of(cfg: WorkbenchConfig, prof: Profile, split: Split, seed: int) -> str:
    """The registry key of the expert of ``split`` and ``seed`` under budget ``prof`` and ``cfg``."""
    return ex.expert_key(
        cfg,
        split.split_id,
        seed,
        prof.expert_steps,
        prof.expert_episodes,
        dataset_hash(cfg.data.dataset),
        resolve_tracking_uri(cfg.tracking.mlflow_uri),
    )


def with_vehicle(cfg: WorkbenchConfig, vehicle: str | None) -> WorkbenchConfig:
    """``cfg`` with ``env.vehicle = vehicle`` (None: ``cfg`` as it is)."""
    if vehicle is None or vehicle == cfg.env.vehicle:
        return cfg
    return dataclasses.replace(cfg, env=replace(cfg.env, vehicle=vehicle))


@dataclasses.dataclass(frozen=True)
class CellWork:
    """The shared work a transfer cell needs: its target cycle id, its expert's split and registry key
    (None from scratch), its student registry key, and the configs of the expert and the student: the
    study's config on the cell's source and target vehicle (``design.source_vehicle`` and
    ``target_vehicle``; without them both are the study's config)."""

    cell: Cell
    target: str
    split: Split | None
    expert_key: str | None
    student_key: str
    expert_cfg: WorkbenchConfig
    student_cfg: WorkbenchConfig

    @property
    def init(self) -> str:
        return str(self.cell.params["init"])

    @property
    def agent_init(self) -> str:
        """The init :func:`~workbench.agents.transfer` gets: ``expert`` for a clone level,
        ``scratch`` for ``ppo-scratch``, else the cell's own."""
        return agent_init(self.init)


def agent_init(init: str) -> str:
    """The :func:`~workbench.agents.transfer` init of a design level (:data:`~.definition.Init`)."""
    if init in CLONE_INITS:
        return "expert"
    return "scratch" if init in SCRATCH_INITS else init


def clone_level_configs(cfg: WorkbenchConfig, init: str) -> tuple[WorkbenchConfig, WorkbenchConfig]:
    """The expert's and the student's config of a DP-clone study's level ``init``
    (:data:`~.definition.CLONE_INITS` or ``ppo-scratch``) from the study's ``agent.algo = "dp-clone"``
    config.

    The expert is the clone with ``clone.fine_tune = "none"`` and ``[guided]`` at its defaults (an expert
    reads neither), so both clone levels of a seed share one expert, the same as a board row of that
    clone. ``clone-zero-shot``'s student is that config (no RL), ``clone-fine-tune``'s the study's config
    with ``clone.fine_tune = "ppo"`` (its ``[guided]`` kept: GuidedPPO when set); ``ppo-scratch`` is
    ``agent.algo = "ppo"`` with ``[clone]`` and ``[guided]`` at their defaults (PPO from random on the
    same env and ``[ppo]`` settings)."""
    if cfg.agent.algo != "dp-clone":
        raise ConfigError(
            f"design.init level {init!r} needs a config with agent.algo = 'dp-clone' (the clone-based "
            f"expert), got agent.algo = {cfg.agent.algo!r}; set it in the profile's config or overrides"
        )
    expert = dataclasses.replace(cfg, clone=replace(cfg.clone, fine_tune="none"), guided=GuidedConfig())
    if init == "clone-zero-shot":
        return expert, expert
    if init == "clone-fine-tune":
        return expert, dataclasses.replace(cfg, clone=replace(cfg.clone, fine_tune="ppo"))
    scratch = dataclasses.replace(
        cfg,
        agent=replace(cfg.agent, algo="ppo"),
        clone=type(cfg.clone)(),
        guided=GuidedConfig(),
    )
    return expert, scratch


def cell_work(spec: RunSpec, cfg: WorkbenchConfig, cell: Cell, pool: Pool | None = None) -> CellWork:
    """What transfer cell ``cell`` of ``spec`` needs (see the module docstring); ``pool`` if loaded.

    The expert's config is ``cfg`` on the cell's source vehicle and the student's on its target vehicle,
    so each env, action range, observation box and DP yardstick is its own vehicle's, and each key holds
    its own vehicle's content hash (:func:`~workbench.studies.experts.config_key`)."""
    defn, prof = spec.definition, spec.budget
    lv, seed = cell.params, cell.seed
    pool = pool or study_pool(cfg)
    target = resolve_target(pool, str(lv["target"]))
    expert_base = student_base = cfg
    if lv["init"] in (*CLONE_INITS, "ppo-scratch"):
        expert_base, student_base = clone_level_configs(cfg, str(lv["init"]))
    expert_cfg = with_vehicle(expert_base, lv.get("source_vehicle"))
    student_cfg = with_vehicle(student_base, lv.get("target_vehicle"))
    split: Split | None = None
    ekey: str | None = None
    if lv["init"] not in SCRATCH_INITS:
        split_seed = seed if defn.split_seed is None else defn.split_seed
        split = make_split(pool, int(lv["n_source"]), bool(lv["include_targets"]), pool.targets, split_seed)
        ekey = expert_key_of(expert_cfg, prof, split, seed)
    uri = resolve_tracking_uri(cfg.tracking.mlflow_uri)
    data_hash = dataset_hash(cfg.data.dataset)
    episodes = prof.student_episodes
    key = sr.student_key(student_cfg, ekey, target, str(lv["init"]), episodes, seed, data_hash, uri)
    return CellWork(cell, target, split, ekey, key, expert_cfg, student_cfg)


def expert_tags(
    base: Mapping[str, str], key: str, split: Split, seed: int, claim_number: int
) -> dict[str, str]:
    """The tags of the expert run trained for registry key ``key`` under registry claim ``claim_number``."""
    return {
        **base,
        CLAIM: mlruns.claim_tag(ex.REGISTRY_STUDY, claim_number),
        EXPERT_KEY: key,
        SPLIT_ID: split.split_id,
        SEED: str(seed),
    }


def expert_run(
    ctx: TrialContext,
    split: Split,
    seed: int,
    key: str | None = None,
    cfg: WorkbenchConfig | None = None,
) -> str:
    """The expert of ``split`` and ``seed`` under this study's budget: cached, awaited or trained here
    (with ``cfg``, default the trial's: a cross-vehicle cell's expert trains on its source vehicle)."""
    cfg, prof = cfg or ctx.cfg, ctx.spec.budget
    key = key or expert_key_of(cfg, prof, split, seed)
    keep = (STUDY, PROFILE, STORAGE, CONFIG_FILE)
    base_tags = {k: v for k, v in ctx.tags.items() if k in keep}

    def train_it(claim_tid: int) -> str:
        number = ctx.experts._storage.get_trial(claim_tid).number
        tags = expert_tags(base_tags, key, split, seed, number)
        res = train(
            cfg,
            list(split.source_ids),
            seed=seed,
            steps=prof.expert_steps,
            episodes=prof.expert_episodes,
            split=split,
            role="expert",
            tags=tags,
            parent_run_id=ctx.run_id,
        )
        if res.status != "FINISHED":
            raise ex.ExpertFailedError(f"expert {res.run_id} failed: {res.failure_reason}")
        return res.run_id

    t0 = time.perf_counter()
    run_id, trained = ex.get_or_train(
        ctx.experts, key, train_it, {"split_id": split.split_id, "seed": str(seed)}
    )
    ctx.timings["expert_s" if trained else "expert_wait_s"] = time.perf_counter() - t0
    ctx.info.update({"expert_run_id": run_id, "expert_trained_here": trained, "expert_key": key})
    return run_id


def zero_shot_metrics(cfg: WorkbenchConfig, expert_run_id: str, target: str) -> dict[str, float]:
    """The expert's deterministic rollout on the target with the student's vehicle (``cfg.env.vehicle``,
    which may be another than the expert's), as ``expert_<metric>`` (not logged)."""
    zero = evaluate(expert_run_id, target, cfg=cfg, log=False, vehicle=cfg.env.vehicle)
    return {f"expert_{k}": v for k, v in _finite(zero.metrics).items()}


def student_tags(base: Mapping[str, str], key: str, claim_number: int | None) -> dict[str, str]:
    """The tags of the student (or scratch) run of registry key ``key`` (claim: its registry trial)."""
    tags = {**base, STUDENT_KEY: key}
    if claim_number is not None:
        tags[CLAIM] = mlruns.claim_tag(sr.REGISTRY_STUDY, claim_number)
    return tags


def student_result(
    cfg: WorkbenchConfig,
    res: TrainResult,
    target: str,
    zero_shot: Mapping[str, float],
    info: Mapping[str, Any],
) -> tuple[str, dict[str, Any]]:
    """A trained student's registry result: its evaluation on the target (logged), the zero-shot
    ``expert_*`` metrics, the learning-efficiency metrics (NaN without episodes) and
    ``student_train_wall_s``.

    Returns the student's run id and ``{"metrics", "info"}`` (JSON-able: NaN as None); raises
    :class:`StudentFailedError` when the student failed.
    """
    if res.status != "FINISHED":
        raise sr.StudentFailedError(f"student {res.run_id} failed: {res.failure_reason}")
    metrics = dict(zero_shot)
    ev = evaluate(res.run_id, target, cfg=cfg, log=True)
    metrics.update(_finite(ev.metrics))
    if res.episode_rewards:
        eff = learning_efficiency(res.episode_rewards, res.episode_end_wall_s).to_dict()
    else:  # a student that trains no episode (the DP clone's zero-shot student) has no learning curve
        eff = dict.fromkeys(f.name for f in dataclasses.fields(LearningEfficiency))
    metrics.update({k: (math.nan if v is None else float(v)) for k, v in eff.items()})
    metrics["student_train_wall_s"] = float(res.metrics.get("train_wall_s", math.nan))
    jsonable = {k: (v if math.isfinite(v) else None) for k, v in metrics.items()}
    return res.run_id, {"metrics": jsonable, "info": dict(info)}


def _student_cell(ctx: TrialContext, work: CellWork, claim_tid: int | None) -> tuple[str, dict[str, Any]]:
    """The shared part of a cell: expert, zero-shot rollout, student, evaluation, efficiency metrics.

    Returns the student's run id and ``{"metrics", "info"}`` (JSON-able: NaN as None) for the student
    registry; raises :class:`StudentFailedError` when the student fails. The expert trains with
    ``work.expert_cfg`` (its source vehicle), the student with ``work.student_cfg`` (its target vehicle).
    """

    assert ctx.cell is not None
    prof, cfg = ctx.spec.budget, work.student_cfg
    seed = ctx.cell.seed
    target = work.target
    zero: dict[str, float] = {}
    from_run: str | None = None
    if work.split is not None:
        from_run = expert_run(ctx, work.split, seed, work.expert_key, work.expert_cfg)
        with ctx.timed("eval_s"):
            zero = zero_shot_metrics(cfg, from_run, target)
    number = None
    if claim_tid is not None and ctx.students is not None:
        number = ctx.students._storage.get_trial(claim_tid).number
    tags = student_tags(ctx.tags, work.student_key, number)
    with ctx.timed("student_s"):
        res = transfer(
            cfg,
            from_run,
            target,
            episodes=prof.student_episodes,
            seed=seed,
            init=work.agent_init,  # type: ignore[arg-type]
            tags=tags,
            parent_run_id=ctx.run_id,
            other_vehicle=cfg.env.vehicle != work.expert_cfg.env.vehicle,
        )
    ctx.info["student_run_id"] = res.run_id
    info: dict[str, Any] = {
        k: ctx.info[k] for k in ("expert_run_id", "expert_key", "split_id") if k in ctx.info
    }
    with ctx.timed("eval_s"):
        return student_result(cfg, res, target, zero, info)


def transfer_trial(ctx: TrialContext) -> TrialOutcome:
    """One cell of a paper study (see the module docstring); a cell another study shares is reused."""
    assert ctx.cell is not None, "transfer trials run grid cells"
    defn, cfg = ctx.spec.definition, ctx.cfg
    work = cell_work(ctx.spec, cfg, ctx.cell)
    target, split, key = work.target, work.split, work.student_key
    ctx.info["target_cycle"] = target
    if split is not None:
        ctx.info["split_id"] = split.split_id
    ctx.info["student_key"] = key
    t0 = time.perf_counter()
    try:
        if ctx.students is None:  # no registry (a trial function called directly): compute here
            run_id, result = _student_cell(ctx, work, None)
            trained = True
        else:
            run_id, result, trained = ex.get_or_run(
                ctx.students,
                key,
                lambda tid: _student_cell(ctx, work, tid),
                {"cell": ctx.cell.key, "study": defn.name},
                error=sr.StudentFailedError,
            )
    except sr.StudentFailedError as exc:
        return TrialOutcome(math.nan, {}, str(exc))
    if not trained:
        ctx.timings["student_wait_s"] = time.perf_counter() - t0
        ctx.info["expert_trained_here"] = False
    ctx.info.update(result.get("info", {}))
    ctx.info.update({"student_run_id": run_id, "student_trained_here": trained})
    client, _ = mlruns.client_for(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
    client.set_tag(ctx.run_id, STUDENT_RUN_ID, run_id)
    client.set_tag(ctx.run_id, STUDENT_SHARED, "trained" if trained else "reused")
    metrics = {k: (math.nan if v is None else float(v)) for k, v in result["metrics"].items()}
    return TrialOutcome(metrics.get(defn.metric, math.nan), metrics)


def validation_cycles(pool: Pool, source_ids: tuple[str, ...], n: int, seed: int) -> list[str]:
    """``n`` non-target pool cycles outside the source set, drawn with ``seed``, in pool order."""
    rest = [c for c in pool.non_targets if c not in source_ids]
    if len(rest) < n:
        raise ValueError(
            f"tune needs {n} validation cycles outside the {len(source_ids)} source cycles and the targets, "
            f"but the pool has only {len(rest)}; lower tune.n_source or tune.n_validation"
        )
    chosen = set(random.Random(seed).sample(rest, n))
    return [c for c in rest if c in chosen]


def tune_trial(ctx: TrialContext) -> TrialOutcome:
    """One TPE trial (see the module docstring); the value is the mean validation ``tune.metric``."""
    defn, prof = ctx.spec.definition, ctx.spec.budget
    tune = defn.tune
    params = suggest(ctx.trial, tune.space)
    cfg = apply(ctx.cfg, params)
    real = to_ppo(params)
    env = to_env(params)
    ctx.info["ppo"] = {k: list(v) if isinstance(v, tuple) else v for k, v in real.items()}
    ctx.info["env"] = env
    client, _ = mlruns.client_for(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
    logged = [
        *(Param(f"ppo.{k}", str(v)) for k, v in real.items()),
        *(Param(f"env.{k}", str(v)) for k, v in env.items()),
    ]
    client.log_batch(ctx.run_id, params=logged)
    pool = study_pool(cfg)
    split = make_split(pool, tune.n_source, False, pool.targets, tune.split_seed)
    validation = validation_cycles(pool, split.source_ids, tune.n_validation, tune.split_seed)
    ctx.info.update({"split_id": split.split_id, "validation": validation})
    scores: list[float] = []
    metrics: dict[str, float] = {}
    for step, seed in enumerate(range(prof.seeds)):
        tags = {**ctx.tags, SEED: str(seed), TUNING: "true"}
        with ctx.timed("expert_s"):
            res = train(
                cfg,
                list(split.source_ids),
                seed=seed,
                steps=prof.expert_steps,
                episodes=prof.expert_episodes,
                split=split,
                role="expert",
                tags=tags,
                parent_run_id=ctx.run_id,
            )
        if res.status != "FINISHED":
            return TrialOutcome(
                math.nan, metrics, f"run {res.run_id} (seed {seed}) failed: {res.failure_reason}"
            )
        with ctx.timed("eval_s"):
            values = [ev.metrics[tune.metric] for ev in evaluate_cycles(res.run_id, validation, cfg=cfg)]
        score = sum(values) / len(values)
        scores.append(score)
        metrics[f"validation_{tune.metric}_seed{seed}"] = score
        metrics[f"validation_{tune.metric}"] = sum(scores) / len(scores)
        ctx.report(sum(scores) / len(scores), step)
    return TrialOutcome(sum(scores) / len(scores), metrics)
