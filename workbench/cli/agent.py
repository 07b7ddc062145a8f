"""``workbench train``, ``workbench transfer`` and ``workbench evaluate``: the agent on the CLI.

Thin shells over :mod:`workbench.agents` (imported inside the commands, so ``workbench --help`` stays
fast). With ``--json`` each prints ``{"run_id": ..., "status": ..., "metrics": {...}}`` (``evaluate`` on
several cycles: a list of them, one per cycle); a FAILED (diverged) run exits with code 1 after printing, a
bad argument with code 2. On a terminal and without ``--json`` or ``--no-progress`` each draws a progress
bar while it works (:mod:`workbench.progress`).

``--algo ppo|sac|td3|dp-clone`` on ``train`` and ``transfer`` is a shortcut for ``--set agent.algo=...``
(applied last, after the expert's config on ``transfer``, so a student of another algorithm than its
expert's is refused); ``evaluate`` loads the model as the class its run recorded.

``--split`` takes a spec ``n<N>-<incl|excl>-s<SEED>`` (see :mod:`workbench.agents.splits`):
``n20-incl-s0`` is ``make_split(load_pool(), 20, True, seed=0)``.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Annotated, Any, Literal

import typer

from workbench.cli._common import (
    ConfigOption,
    JsonOption,
    ProgressOption,
    SetOption,
    emit_json,
    emit_table,
    fail,
    resolve_config,
)

if TYPE_CHECKING:
    from workbench.agents import EvalResult, TrainResult

TRAIN_INITS = {"scratch": "none", "dp-bc": "dp-bc"}  # train --init -> ppo.pretrain
SeedOption = Annotated[int, typer.Option("--seed", help="Random seed (torch, numpy, env sampling).")]
AlgoOption = Annotated[
    str | None,
    typer.Option(
        "--algo",
        help="Learning algorithm: ppo (the paper), sac or td3 (stable-baselines3), dp-clone (the DP "
        "behaviour clone alone, no RL); a shortcut for --set agent.algo=ALGO.",
    ),
]
_ALGOS = ("ppo", "sac", "td3", "dp-clone")


def _algo_override(algo: str | None) -> list[str]:
    """The ``--set`` value of ``--algo`` (none without it); exits 2 on an unknown algorithm."""
    if algo is None:
        return []
    if algo not in _ALGOS:
        fail(f"--algo must be one of {', '.join(_ALGOS)}, got {algo!r}", code=2)
    return [f"agent.algo={algo}"]


def _user_errors() -> tuple[type[Exception], ...]:
    from workbench.config import ConfigError
    from workbench.data import DataError

    return (ValueError, ConfigError, DataError)


def _payload(result: TrainResult | EvalResult) -> dict[str, Any]:
    """What ``--json`` prints of one result."""
    from workbench.agents import TrainResult

    payload: dict[str, Any] = {"run_id": result.run_id}
    if isinstance(result, TrainResult):
        payload["status"] = result.status
        payload["failure_reason"] = result.failure_reason
        payload["model_path"] = str(result.model_path)
    else:
        payload["cycle_id"] = result.cycle_id
    payload["metrics"] = result.metrics
    return payload


def _report(result: TrainResult | EvalResult, as_json: bool, title: str) -> None:
    from workbench.agents import TrainResult

    payload = _payload(result)
    if as_json:
        emit_json(payload)
    else:
        typer.echo(f"run {result.run_id}" + (f" ({payload['status']})" if "status" in payload else ""))
        emit_table([{"metric": k, "value": v} for k, v in result.metrics.items()], title=title)
    if isinstance(result, TrainResult) and result.status == "FAILED":
        if not as_json:
            typer.echo(f"FAILED: {result.failure_reason}", err=True)
        raise typer.Exit(1)


def train_cmd(
    split: Annotated[
        str | None, typer.Option("--split", help="Split spec n<N>-<incl|excl>-s<SEED>, e.g. n20-incl-s0.")
    ] = None,
    cycles: Annotated[
        str | None, typer.Option("--cycles", help="Comma-separated cycle ids, e.g. udds,hwfet.")
    ] = None,
    episodes: Annotated[int | None, typer.Option("--episodes", help="Budget in episodes.")] = None,
    steps: Annotated[int | None, typer.Option("--steps", help="Budget in env steps (all envs).")] = None,
    seed: SeedOption = 0,
    run_name: Annotated[str | None, typer.Option("--run-name", help="MLflow run name.")] = None,
    init: Annotated[
        str | None,
        typer.Option(
            "--init",
            help="scratch: random initialisation (the paper); dp-bc: behaviour cloning of the DP optimum "
            "on the source cycles, then PPO. Sets ppo.pretrain (none | dp-bc) over --config and --set; "
            "without it ppo.pretrain decides (default none).",
        ),
    ] = None,
    algo: AlgoOption = None,
    config: ConfigOption = None,
    set_: SetOption = None,
    as_json: JsonOption = False,
    progress: ProgressOption = True,
) -> None:
    """Train an expert (PPO, or --algo sac|td3|dp-clone) on source cycles (a split's or a list), logged to
    MLflow; dp-clone needs no budget (it trains no RL)."""
    if (split is None) == (cycles is None):
        fail("give exactly one of --split SPEC or --cycles IDS", code=2)
    if episodes is not None and steps is not None:
        fail("give exactly one budget: --episodes N or --steps N", code=2)
    if init is not None and init not in TRAIN_INITS:
        fail(f"--init must be {' or '.join(TRAIN_INITS)}, got {init!r}", code=2)
    overrides = [
        *(set_ or []),
        *_algo_override(algo),
        *([f"ppo.pretrain={TRAIN_INITS[init]}"] if init is not None else []),
    ]
    cfg = resolve_config(config, overrides)
    if episodes is None and steps is None and cfg.agent.algo != "dp-clone":
        fail("give exactly one budget: --episodes N or --steps N (none for dp-clone: no RL)", code=2)
    from workbench import agents

    try:
        the_split = agents.split_from_spec(split, cfg.data.pool_manifest) if split is not None else None
        ids = list(the_split.source_ids) if the_split is not None else _ids(cycles or "", "--cycles")
        result = agents.train(
            cfg,
            ids,
            seed=seed,
            episodes=episodes,
            steps=steps,
            split=the_split,
            run_name=run_name,
            progress_bar=progress and not as_json,
        )
    except _user_errors() as exc:
        fail(str(exc), code=2)
        return
    _report(result, as_json, "training")


def _ids(text: str, option: str) -> list[str]:
    ids = [t.strip() for t in text.split(",") if t.strip()]
    if not ids:
        fail(f"{option} needs at least one cycle id", code=2)
    return ids


def transfer_cmd(
    from_run: Annotated[
        str | None, typer.Option("--from", help="Run id of the expert (ignored with --init scratch).")
    ] = None,
    cycle: Annotated[str, typer.Option("--cycle", help="Target driving cycle id.")] = "",
    episodes: Annotated[int, typer.Option("--episodes", help="Training episodes on the target.")] = 100,
    init: Annotated[
        str,
        typer.Option(
            "--init",
            help="expert: all actor+critic parameters (the paper); hidden: hidden layers only; "
            "scratch: random initialisation.",
        ),
    ] = "expert",
    seed: SeedOption = 0,
    run_name: Annotated[str | None, typer.Option("--run-name", help="MLflow run name.")] = None,
    algo: AlgoOption = None,
    config: ConfigOption = None,
    set_: SetOption = None,
    as_json: JsonOption = False,
    progress: ProgressOption = True,
) -> None:
    """Train a student on a target cycle from an expert (or from scratch, for the comparison).

    With --from and without --config or a --set of ppo.*/env.*/agent.*/offpolicy.*, the expert's
    configuration (algorithm included) is used, so the hyperparameters stay the same (section 3.3);
    an --algo other than the expert's is refused.
    """
    if not cycle:
        fail("--cycle TDC is required", code=2)
    if init not in ("expert", "hidden", "scratch"):
        fail(f"--init must be expert, hidden or scratch, got {init!r}", code=2)
    if init != "scratch" and from_run is None:
        fail(f"--init {init} needs --from RUN_ID (the expert's run)", code=2)
    algo_set = _algo_override(algo)
    cfg = resolve_config(config, [*(set_ or []), *algo_set])
    from workbench import agents
    from workbench.config import AgentConfig, from_mapping

    mode: Literal["expert", "scratch", "hidden"] = init  # type: ignore[assignment]
    try:
        if from_run is not None and config is None and not _overrides_model(set_):
            cfg = agents.run_config(from_run, cfg)
            if algo_set:  # --algo over the expert's: the same-setup check names the difference
                cfg = dataclasses.replace(cfg, agent=from_mapping(AgentConfig, {"algo": algo}, "--algo"))
        result = agents.transfer(
            cfg,
            from_run,
            cycle,
            episodes=episodes,
            seed=seed,
            init=mode,
            run_name=run_name,
            progress_bar=progress and not as_json,
        )
    except _user_errors() as exc:
        fail(str(exc), code=2)
        return
    _report(result, as_json, f"transfer ({init}) on {cycle}")


def _overrides_model(overrides: list[str] | None) -> bool:
    """Whether ``--set`` values touch the sections a run records (``ppo``, ``env``, ``agent``,
    ``offpolicy``)."""
    return any(o.strip().startswith(("ppo.", "env.", "agent.", "offpolicy.")) for o in overrides or [])


def evaluate_cmd(
    run: Annotated[str, typer.Option("--run", help="Run id of a trained model.")] = "",
    cycle: Annotated[
        str, typer.Option("--cycle", help="Cycle id to evaluate on, or several comma-separated: udds,hwfet.")
    ] = "",
    log: Annotated[
        bool, typer.Option("--log/--no-log", help="Log trajectory and metrics to the run.")
    ] = True,
    config: ConfigOption = None,
    set_: SetOption = None,
    as_json: JsonOption = False,
    progress: ProgressOption = True,
) -> None:
    """Deterministic rollout of a trained model over a cycle (or several): metrics and a per-second
    trajectory each."""
    if not run or not cycle:
        fail("--run RUN_ID and --cycle ID are required", code=2)
    ids = _ids(cycle, "--cycle")
    cfg = resolve_config(config, set_)
    from workbench import agents

    try:
        results = agents.evaluate_cycles(
            run, ids, cfg=cfg, log=log, progress_bar=progress and len(ids) > 1 and not as_json
        )
    except _user_errors() as exc:
        fail(str(exc), code=2)
        return
    if len(results) == 1:
        _report(results[0], as_json, f"evaluation on {results[0].cycle_id}")
    elif as_json:
        emit_json([_payload(r) for r in results])
    else:
        for r in results:
            _report(r, False, f"evaluation on {r.cycle_id}")


def register(root: typer.Typer) -> None:
    root.command("train")(train_cmd)
    root.command("transfer")(transfer_cmd)
    root.command("evaluate")(evaluate_cmd)
