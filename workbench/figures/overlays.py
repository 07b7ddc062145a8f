"""Complete a study's baseline overlays: compute the DP optimum and the baselines it has no run of.

:func:`~workbench.figures.tracked.load_study` reads the baseline runs the store holds for the study's env
config (``make baselines``, or the study runner's own); :func:`complete_baselines` computes the rest with
:mod:`workbench.baselines` on each target and the study's env config, so every trajectory and reward
figure shows DP, A-ECMS, the rule and ECMS without a separate command. The DP is read from (or solved
into) its on-disk cache, keyed by cycle, env config and grid; A-ECMS and the rule take about a second per
cycle, ECMS a few (it tunes its equivalence factor on the whole cycle). Computed traces are drawn, not
tracked: they carry no run id, and the study page says so.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from workbench.baselines import BASELINES, dp_reference, dp_trajectory, run_baseline
from workbench.data import DataError, load_cycle
from workbench.data.vehicles import load_powertrain
from workbench.figures.builders import BaselineTrace, StudyData
from workbench.metrics import reward_gap_to_dp_pct


def complete_baselines(data: StudyData, names: Sequence[str] = BASELINES) -> StudyData:
    """``data`` with a trace of every baseline in ``names`` on every target, computed where missing.

    Needs the study's env config (``data.env``); without it, or for a target whose cycle the data layer
    does not know, nothing is computed and ``data.notes`` says why.
    """
    missing = [(n, t) for t in data.targets for n in names if (n, t) not in data.baselines]
    if not missing:
        return data
    if data.env is None:
        return data  # load_study already noted that the runs log no env config
    env = data.env
    baselines = dict(data.baselines)
    notes = list(data.notes)
    pt = load_powertrain(env.vehicle)
    for target in data.targets:
        wanted = [n for n in names if (n, target) in missing]
        if not wanted:
            continue
        try:
            cycle = load_cycle(target, data.dataset)
        except DataError as exc:
            notes.append(f"no baselines computed on {target}: {exc}")
            continue
        for name in sorted(wanted, key=lambda n: n != "dp"):  # DP first: the others' gaps refer to it
            if name == "dp":
                traj = dp_trajectory(cycle, env)
                metrics = dict(dp_reference(cycle, env))
            else:
                run = run_baseline(name, cycle, env, pt=pt)
                traj, metrics = run.trajectory, dict(run.metrics)
            baselines[(name, target)] = BaselineTrace(name, target, traj, metrics)
        dp = baselines.get(("dp", target))
        for name in wanted:
            trace = baselines[(name, target)]
            if dp is not None and "reward_gap_to_dp_pct" not in trace.metrics:
                gap = reward_gap_to_dp_pct(trace.metrics["total_reward"], dp.metrics["total_reward"])
                baselines[(name, target)] = dataclasses.replace(
                    trace, metrics={**trace.metrics, "reward_gap_to_dp_pct": gap}
                )
    return dataclasses.replace(data, baselines=baselines, notes=tuple(notes))
