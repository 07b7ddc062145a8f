"""``python -m workbench.bench.equivalence``: does the vectorised trainer learn as SB3's PPO does?

For each config (the paper's defaults and ``studies/configs/ppo_tuned.toml``), ``--seeds`` agents
learn ``--steps`` env steps each on the same short cycles (default: the three shortest pool cycles,
659-688 s, three drivers). Each agent is trained twice: once by SB3's PPO (``build_model`` and
``learn``, as ``workbench.agents.train``) and once by
:func:`workbench.agents.vectorised.train_group`, all seeds in one group. Per agent, two things are
measured, both in units of DP's cost on the same cycle (``reward / |DP reward|``; DP = -1):

* the learning curve: the mean training-episode reward in each fifth of the budget (episodes
  binned by the env step at which they end), each episode divided by its cycle's ``|DP|``;
* the final evaluation: the deterministic policy rolled out once on every cycle
  (:func:`workbench.envs.rollout`), the mean over the cycles.

The test is paired by seed. Both trainers start seed ``s`` from the same parameters and draw the
same random numbers. So the ratio ``vectorised_s / sb3_s`` removes most of the seed-to-seed
spread. What it keeps is what an implementation difference would add, plus float rounding, which
grows chaotically over training. The scores are costs that range from 1 to over 100 times DP's
over budgets and configs, so the margin is a ratio: the FDA's average-bioequivalence rule for
paired designs. "Indistinguishable" means a TOST at the 5 % level: the 90 % t-interval of the
geometric mean ratio lies inside ``[1 / margin, margin]`` (default ``[0.80, 1.25]``). It is made for
the final evaluation and for every fifth of the curve, and holds only if all of them pass. That is
an intersection-union test, so no multiplicity correction is needed. Reported next to it: the
paired t-test p-value of the log ratios and a Welch t-test p-value on the two samples (difference
tests, which should not reject), and the correlation of the pairs.

A rounding control shows what float rounding alone does. The vectorised trainer runs again with
every initial parameter moved 1 ulp up and is compared with the unmoved run by the same test. Where
that also fails, the pairs have decoupled chaotically by then, and 5 seeds cannot show equivalence
at that budget, whatever the implementation.

Negative controls show what the test can tell apart. The vectorised trainer runs again with each
``--control`` change (default: ``ppo.learning_rate`` divided by 10, and ``ppo.n_epochs=1``; same
seeds), and the same test against SB3 must then reject equivalence. The last line is ``PASS`` when
every config is indistinguishable and every control is rejected.

The measured results (tuned config indistinguishable per seed; the paper config chaotic at lr 0.01,
so 5 seeds at 50k steps cannot decide it), with command, date and sha: docs/evidence/performance.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time
from collections.abc import Sequence

import numpy as np
import torch
from scipy import stats as _st
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import Logger

from workbench.agents.callbacks import DivergenceGuard, TrainingDivergedError
from workbench.agents.ppo import build_model
from workbench.agents.training import with_training_reward
from workbench.agents.vectorised import VectorisedPPO
from workbench.baselines.dp import dp_reference
from workbench.config import WorkbenchConfig, from_mapping, load_config, merge, to_dict
from workbench.cycles import Cycle
from workbench.data import load_cycle
from workbench.envs import BatchedHybridEnv, rollout
from workbench.paths import project_root

DEFAULT_CYCLES = ("4105836_2_005", "4107032_1_005", "4108468_1_006")  # the shortest pool cycles
CONFIGS = {"paper": None, "tuned": project_root() / "studies" / "configs" / "ppo_tuned.toml"}
FIFTHS = 5
ALPHA = 0.05
CONTROLS = ("ppo.learning_rate/10", "ppo.n_epochs=1")


class EpisodeLog(BaseCallback):
    """Every finished episode of an SB3 learn: (env step at its end, eq. (7) reward, cycle id)."""

    def __init__(self) -> None:
        super().__init__(verbose=0)
        self.episodes: list[tuple[int, float, str]] = []

    def _on_step(self) -> bool:
        dones = self.locals["dones"]
        if np.any(dones):
            for i in np.flatnonzero(dones):
                info = self.locals["infos"][int(i)]
                cycle = str(info["episode_cycle_id"])
                self.episodes.append((int(self.model.num_timesteps), float(info["episode"]["r"]), cycle))
        return True


@dataclasses.dataclass(frozen=True)
class Agent:
    """One trained agent's measurements, in units of |DP| (NaN where it failed)."""

    seed: int
    status: str
    curve: list[float]  # mean episode reward / |DP| per fifth of training
    final: float  # deterministic evaluation, mean over the cycles of reward / |DP|


def _score_curve(episodes: Sequence[tuple[int, float, str]], steps: int, dp: dict[str, float]) -> list[float]:
    bins: list[list[float]] = [[] for _ in range(FIFTHS)]
    for t, reward, cycle in episodes:
        j = min(FIFTHS - 1, (t - 1) * FIFTHS // steps)
        bins[j].append(reward / abs(dp[cycle]))
    return [float(np.mean(b)) if b else math.nan for b in bins]


def _evaluate(
    model: BaseAlgorithm, cycles: Sequence[Cycle], cfg: WorkbenchConfig, dp: dict[str, float]
) -> float:
    """The deterministic policy's eq. (7) reward on each cycle over ``|DP|``, mean over the cycles."""
    scores = []
    for cycle in cycles:
        trajectory = rollout(cycle, lambda obs, _t: model.predict(obs, deterministic=True)[0], config=cfg.env)
        scores.append(float(trajectory["reward"].sum()) / abs(dp[cycle.cycle_id]))
    return float(np.mean(scores))


def sb3_agent(
    cfg: WorkbenchConfig, cycles: Sequence[Cycle], seed: int, steps: int, dp: dict[str, float]
) -> Agent:
    """One agent by SB3's PPO on the env ``workbench.agents.train`` builds, with the divergence guard."""
    env = BatchedHybridEnv.from_pool(list(cycles), cfg.ppo.n_envs, cfg.env)
    venv = with_training_reward(env, cfg.ppo)
    model = build_model(cfg.ppo, venv, seed)
    model.set_logger(Logger(folder=None, output_formats=[]))
    log = EpisodeLog()
    try:
        model.learn(steps, callback=CallbackList([DivergenceGuard(), log]))
    except TrainingDivergedError:
        return Agent(seed, "FAILED", [math.nan] * FIFTHS, math.nan)
    return Agent(seed, "FINISHED", _score_curve(log.episodes, steps, dp), _evaluate(model, cycles, cfg, dp))


def vectorised_agents(
    cfg: WorkbenchConfig,
    cycles: Sequence[Cycle],
    seeds: Sequence[int],
    steps: int,
    dp: dict[str, float],
    *,
    nudge: bool = False,
) -> list[Agent]:
    """All seeds' agents in one vectorised group; ``nudge`` moves every initial parameter 1 ulp up."""
    trainer = VectorisedPPO(cfg, [list(cycles)] * len(seeds), seeds)
    if nudge:
        with torch.no_grad():
            for p in trainer.policy.params:
                p.copy_(torch.nextafter(p, torch.full_like(p, math.inf)))
    trainer.learn(steps)
    agents = []
    for r in trainer.results():
        if r.model is None:
            agents.append(Agent(r.seed, "FAILED", [math.nan] * FIFTHS, math.nan))
            continue
        episodes = list(zip(r.episode_end_timesteps, r.episode_rewards, r.episode_cycle_ids, strict=True))
        agents.append(
            Agent(r.seed, r.status, _score_curve(episodes, steps, dp), _evaluate(r.model, cycles, cfg, dp))
        )
    return agents


@dataclasses.dataclass(frozen=True)
class Equivalence:
    """Paired TOST of the geometric mean ratio ``x / y`` within ``[1 / margin, margin]``."""

    what: str
    mean_x: float
    mean_y: float
    ratio: float  # geometric mean of x_s / y_s
    ci90: tuple[float, float]  # of the ratio
    p_tost: float
    p_paired: float  # two-sided paired t-test of log(x / y) = 0
    p_welch: float  # two-sided Welch t-test of mean(x) = mean(y)
    correlation: float
    n: int
    equivalent: bool

    def line(self, margin: float, label: str = "vectorised") -> str:
        word = "equivalent" if self.equivalent else "NOT shown equivalent"
        return (
            f"    {self.what:<11} {label} {self.mean_x:8.2f}  sb3 {self.mean_y:8.2f}  ratio {self.ratio:.3f} "
            f"90% CI [{self.ci90[0]:.3f}, {self.ci90[1]:.3f}]  TOST p={self.p_tost:.2g} ({word} within "
            f"[{1 / margin:.2f}, {margin:.2f}])  paired p={self.p_paired:.2g}  Welch p={self.p_welch:.2g}  "
            f"r={self.correlation:+.2f}  n={self.n}"
        )


def paired_tost(what: str, x: Sequence[float], y: Sequence[float], margin: float) -> Equivalence:
    """TOST at level ALPHA on ``log(x_s / y_s)`` within ``±log(margin)``, over pairs of negative scores.

    Scores are rewards (costs, so negative); a pair with a NaN (an agent failed, a fifth without an
    episode) or a non-negative score is left out and not counted in ``n``.
    """
    xa, ya = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    keep = np.isfinite(xa) & np.isfinite(ya) & (xa < 0) & (ya < 0)
    xa, ya = xa[keep], ya[keep]
    n = int(xa.size)
    if n < 2:
        nan = math.nan
        return Equivalence(what, nan, nan, nan, (nan, nan), nan, nan, nan, nan, n, False)
    d = np.log(xa / ya)
    mean, se = float(d.mean()), float(d.std(ddof=1) / math.sqrt(n))
    bound = math.log(margin)
    df = n - 1
    if se == 0.0:
        p_tost = 0.0 if abs(mean) < bound else 1.0
        p_paired = 1.0 if mean == 0.0 else 0.0
        ci = (mean, mean)
    else:
        p_lower = float(_st.t.sf((mean + bound) / se, df))  # H0: ratio <= 1 / margin
        p_upper = float(_st.t.cdf((mean - bound) / se, df))  # H0: ratio >= margin
        p_tost = max(p_lower, p_upper)
        p_paired = float(2 * _st.t.sf(abs(mean) / se, df))
        half = float(_st.t.ppf(1 - ALPHA, df) * se)
        ci = (mean - half, mean + half)
    if np.std(xa) == 0.0 and np.std(ya) == 0.0:
        p_welch = 1.0 if xa.mean() == ya.mean() else 0.0
    else:
        p_welch = float(_st.ttest_ind(xa, ya, equal_var=False).pvalue)
    corr = float(np.corrcoef(xa, ya)[0, 1]) if np.std(xa) > 0 and np.std(ya) > 0 else math.nan
    return Equivalence(
        what,
        float(xa.mean()),
        float(ya.mean()),
        math.exp(mean),
        (math.exp(ci[0]), math.exp(ci[1])),
        p_tost,
        p_paired,
        p_welch,
        corr,
        n,
        p_tost < ALPHA,
    )


def compare(vec: Sequence[Agent], sb3: Sequence[Agent], margin: float) -> list[Equivalence]:
    """The TOST of the final evaluation and of each fifth of the learning curve."""
    tests = [paired_tost("final eval", [a.final for a in vec], [a.final for a in sb3], margin)]
    for j in range(FIFTHS):
        tests.append(
            paired_tost(
                f"curve {j + 1}/{FIFTHS}", [a.curve[j] for a in vec], [a.curve[j] for a in sb3], margin
            )
        )
    return tests


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m workbench.bench.equivalence", description=__doc__)
    parser.add_argument("--steps", type=int, default=50_000, help="env steps per agent")
    parser.add_argument("--seeds", type=int, default=5, help="agents per trainer and config (seeds 0..n-1)")
    parser.add_argument("--cycles", default=",".join(DEFAULT_CYCLES), help="comma-separated cycle ids")
    parser.add_argument("--configs", default="paper,tuned", help=f"configs among {', '.join(CONFIGS)}")
    parser.add_argument(
        "--margin", type=float, default=1.25, help="equivalence margin of the ratio vectorised / sb3"
    )
    parser.add_argument(
        "--control",
        action="append",
        default=None,
        help=f"a negative control's change, repeatable (default: {' and '.join(CONTROLS)}; 'none': none)",
    )
    args = parser.parse_args(list(argv) if argv is not None else None)
    names = [c.strip() for c in args.configs.split(",") if c.strip()]
    unknown = sorted(set(names) - set(CONFIGS))
    if unknown:
        raise SystemExit(f"--configs: unknown {unknown}; choose among {sorted(CONFIGS)}")
    seeds = list(range(args.seeds))
    t_start = time.perf_counter()
    passed: dict[str, bool] = {}
    control_rejected: dict[str, bool] = {}
    controls = [c for c in (args.control or CONTROLS) if c != "none"]
    for name in names:
        cfg = load_config(CONFIGS[name])
        cycles = [load_cycle(c.strip(), cfg.data.dataset) for c in args.cycles.split(",") if c.strip()]
        dp = {c.cycle_id: float(dp_reference(c, cfg.env, objective="reward")["total_reward"]) for c in cycles}
        print(
            f"config {name}: {len(cycles)} cycles ({', '.join(f'{k} DP {v:.0f}' for k, v in dp.items())}), "
            f"{args.steps} steps per agent, seeds {seeds}"
        )
        t0 = time.perf_counter()
        sb3 = [sb3_agent(cfg, cycles, s, args.steps, dp) for s in seeds]
        t_sb3 = time.perf_counter() - t0
        t0 = time.perf_counter()
        vec = vectorised_agents(cfg, cycles, seeds, args.steps, dp)
        t_vec = time.perf_counter() - t0
        failed = {
            "sb3": sum(a.status == "FAILED" for a in sb3),
            "vectorised": sum(a.status == "FAILED" for a in vec),
        }
        print(
            f"  training + evaluation wall: SB3 {t_sb3:.0f} s, vectorised {t_vec:.0f} s; "
            f"failed agents {failed}"
        )
        for label, agents in (("sb3", sb3), ("vectorised", vec)):
            finals = " ".join(f"{a.final:8.3f}" for a in agents)
            print(f"  final eval per seed, {label:<10} {finals}")
        tests = compare(vec, sb3, args.margin)
        for test in tests:
            print(test.line(args.margin))
        passed[name] = all(t.equivalent for t in tests)
        print(
            f"  {name}: {'indistinguishable' if passed[name] else 'NOT shown indistinguishable'} from SB3 PPO"
        )
        nudged = vectorised_agents(cfg, cycles, seeds, args.steps, dp, nudge=True)
        nudged_tests = compare(nudged, vec, args.margin)
        for test in nudged_tests:
            print(test.line(args.margin, label="1 ulp up  ").replace("sb3", "vec", 1))
        if any(t.n < 2 for t in nudged_tests):
            note = "undecidable (a measure has fewer than 2 pairs: no episode ended in a fifth?)"
        elif all(t.equivalent for t in nudged_tests):
            note = "equivalent"
        else:
            note = (
                "NOT shown equivalent either: float rounding alone decouples the pairs here, so this "
                "budget and seed count cannot show equivalence, whatever the implementation"
            )
        print(f"  rounding control (vectorised, every initial parameter 1 ulp up, vs vectorised): {note}")
        for change in controls:
            control = vectorised_agents(_control(cfg, change), cycles, seeds, args.steps, dp)
            control_tests = compare(control, sb3, args.margin)
            for test in control_tests:
                print(test.line(args.margin, label="control   "))
            rejected = not all(t.equivalent for t in control_tests)
            control_rejected[f"{name}: {change}"] = rejected
            verdict = "rejected, as it must be" if rejected else "NOT rejected: the test cannot tell it apart"
            print(f"  negative control {change}: {verdict}")
    load = os.getloadavg()[0]
    print(
        f"total {time.perf_counter() - t_start:.0f} s, "
        f"1-min load average {load:.1f} on {os.cpu_count()} cores"
    )
    ok = all(passed.values()) and all(control_rejected.values())
    print(
        f"equivalence: {'PASS' if ok else 'FAIL'} "
        f"(indistinguishable: {passed}; controls rejected: {control_rejected})"
    )


def _control(cfg: WorkbenchConfig, change: str) -> WorkbenchConfig:
    """``cfg`` with the negative control's change ``section.key/divisor`` or ``section.key=value``."""
    if "/" in change:
        key, divisor = change.split("/", 1)
        section, field = key.split(".", 1)
        value = getattr(getattr(cfg, section), field) / float(divisor)
        change = f"{key}={value}"
    return from_mapping(WorkbenchConfig, merge(to_dict(cfg), [change]), f"--control {change}")


if __name__ == "__main__":
    main()
