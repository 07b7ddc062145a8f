"""``workbench env``: run a policy through the HEV env on one cycle and print its metrics."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from workbench.cli._common import (
    ConfigOption,
    JsonOption,
    SetOption,
    emit_json,
    emit_table,
    fail,
    resolve_config,
)

app = typer.Typer(
    help="The HEV environment: roll out simple policies to check the model.", no_args_is_help=True
)


def _parse_policy(text: str, max_torque_nm: float) -> tuple[str, float | None]:
    """``constant:T`` (engine torque request T in [0, max_torque_nm] Nm, 0 = engine off) or ``random``."""
    if text == "random":
        return "random", None
    if text.startswith("constant:"):
        value = text.split(":", 1)[1]
        try:
            torque = float(value)
        except ValueError:
            raise typer.BadParameter(f"constant:T needs a torque in Nm, got {value!r}") from None
        if not 0.0 <= torque <= max_torque_nm:
            raise typer.BadParameter(
                f"constant:T: the torque must lie in [0, {max_torque_nm:g}] Nm (the vehicle's action range), "
                f"got {torque}"
            )
        return "constant", torque
    raise typer.BadParameter(f"unknown policy {text!r}; use constant:T (T in Nm, e.g. constant:60) or random")


@app.command("rollout")
def rollout_cmd(
    cycle: Annotated[str, typer.Option("--cycle", help="Cycle id, e.g. udds or a TSDC cycle id.")],
    policy: Annotated[
        str,
        typer.Option("--policy", help="constant:T (engine torque request in Nm) or random (uniform action)."),
    ] = "random",
    seed: Annotated[int, typer.Option("--seed", help="Seed of the env and the random policy.")] = 0,
    out: Annotated[
        Path | None, typer.Option("--out", help="Write the per-second trajectory (.parquet or .csv).")
    ] = None,
    config: ConfigOption = None,
    set_: SetOption = None,
    as_json: JsonOption = False,
) -> None:
    """Roll out a policy over one cycle; print total reward, fuel, final SOC, distance and more."""
    cfg = resolve_config(config, set_)
    from workbench.data import load_cycle
    from workbench.data.errors import DataError
    from workbench.envs import HybridEnergyEnv, rollout
    from workbench.envs.hev import action_max_torque_nm
    from workbench.metrics import summarize

    kind, torque = _parse_policy(policy, action_max_torque_nm(cfg.env))
    if out is not None and out.suffix.lower() not in {".parquet", ".csv"}:
        fail(f"--out {out}: use a .parquet or .csv file name", code=2)

    try:
        cyc = load_cycle(cycle)
    except DataError as exc:
        fail(str(exc))
        raise
    env = HybridEnergyEnv(cyc, config=cfg.env)
    rng = np.random.default_rng(seed)
    if kind == "random":
        df = rollout(env, lambda obs, t: rng.uniform(-1.0, 1.0, 1), seed=seed)
    else:
        df = rollout(env, lambda obs, t: torque, seed=seed, action_in_nm=True)
    bat = env.powertrain.params.battery
    metrics: dict[str, Any] = summarize(df, bat.capacity_ah, bat.open_circuit_voltage_v).to_dict()
    counts = df["binding_constraint"].value_counts().sort("binding_constraint")
    payload: dict[str, Any] = {
        "cycle_id": cyc.cycle_id,
        "policy": policy,
        "vehicle": cfg.env.vehicle,
        "seed": seed,
        **metrics,
        "friction_brake_kwh": float(df["friction_brake_power_kw"].sum()) / 3600.0,
        "unmet_traction_kwh": float(df["unmet_power_kw"].sum()) / 3600.0,
        "binding_constraints": dict(zip(counts["binding_constraint"], counts["count"], strict=True)),
    }
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        if out.suffix.lower() == ".csv":
            df.write_csv(out)
        else:
            df.write_parquet(out)
        payload["trajectory"] = str(out)
    if as_json:
        emit_json(payload)
        return
    rows = [{"metric": k, "value": v} for k, v in payload.items() if k != "binding_constraints"]
    rows += [{"metric": f"steps bound by {k}", "value": v} for k, v in payload["binding_constraints"].items()]
    emit_table(rows, title=f"rollout of {policy} on {cyc.cycle_id} ({cfg.env.vehicle})")


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="env")
