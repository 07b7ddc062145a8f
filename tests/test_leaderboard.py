"""The leaderboard: its held-out rule, its verdicts on known numbers, and the quick profile end to end.

The end-to-end test runs the committed ``studies/leaderboard.toml`` with its quick profile shrunk further
(tiny networks, 256 expert steps, one student episode, TDC2, one held-out and one certification cycle),
through the real study runner, PPO agents, baselines, Optuna journal and SQLite MLflow store.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from pathlib import Path

import mlflow
import optuna
import polars as pl
import pytest
from optuna.trial import TrialState
from typer.testing import CliRunner

from workbench.bench import leaderboard as bench_leaderboard
from workbench.cli import app
from workbench.config import ConfigError
from workbench.data import CERT_IDS, DataError, load_pool, make_split
from workbench.stats import MeanCI, below
from workbench.studies import runner
from workbench.studies.board_spec import (
    BoardProfile,
    BoardProfiles,
    CycleSet,
    Strategy,
    board_cycles,
    check_sources,
    checked_specs,
    leaderboard_path,
    load_leaderboard,
    parse_leaderboard,
    strategy_spec,
)
from workbench.studies.board_verdicts import Row, learned_row, verdicts
from workbench.studies.groups import grouped
from workbench.studies.leaderboard import collect
from workbench.studies.storage import open_storage
from workbench.tags import PROFILE, ROLE, STORAGE

# --- the held-out rule ---------------------------------------------------------------------------------


@pytest.mark.realdata
def test_held_out_rule_is_deterministic_and_the_committed_list() -> None:
    from workbench.data.held_out import check_held_out, load_held_out, select_held_out
    from workbench.data.store import load_catalog

    catalog, pool = load_catalog("cmap"), load_pool()
    ids = select_held_out(catalog, pool)
    assert select_held_out(catalog.sample(fraction=1.0, shuffle=True, seed=3), pool) == ids  # row order
    assert len(ids) == 10 == len(set(ids))
    assert tuple(ids) == load_held_out()
    assert check_held_out() == []
    speeds = dict(zip(catalog["cycle_id"].to_list(), catalog["mean_speed_m_per_s"].to_list(), strict=True))
    assert [speeds[c] for c in ids] == sorted(speeds[c] for c in ids)  # one per stratum, slowest first


@pytest.mark.realdata
def test_no_evaluated_cycle_is_a_source_of_any_leaderboard_expert() -> None:
    from workbench.data.held_out import load_held_out

    board = load_leaderboard()
    held = set(load_held_out())
    pool = load_pool()
    evaluated = held | set(pool.targets) | {"udds", "hwfet", "us06", "wltc3b"}
    assert evaluated - held - set(pool.targets) <= CERT_IDS
    for profile in ("quick", "paper"):
        specs = [strategy_spec(board, s, profile) for s in board.strategies]
        check_sources(board, specs, profile)  # raises when a source is evaluated
        for spec in specs:
            assert spec.definition.design.include_targets == (False,)
            for seed in range(spec.budget.seeds):
                split = make_split(pool, board.n_source, False, pool.targets, seed)
                assert len(split.source_ids) == 20 and not evaluated & set(split.source_ids)
    assert {c for c, s in board_cycles(board, "paper") if s == "held_out"} == held
    assert [c for c, s in board_cycles(board, "paper") if s == "certification"] == [
        "udds",
        "hwfet",
        "us06",
        "wltc3b",
    ]


@pytest.mark.realdata
def test_a_held_out_file_with_a_pool_cycle_is_refused(tmp_path: Path) -> None:
    from workbench.data.held_out import load_held_out

    path = tmp_path / "held.json"
    path.write_text(json.dumps({"cycle_ids": ["4107032_1_008", load_pool().cycle_ids[3]]}))
    with pytest.raises(DataError, match=r"held\.json.*pool cycles"):
        load_held_out(path)


def test_the_definition_rejects_bad_entries() -> None:
    data = tomllib.loads(leaderboard_path().read_text())
    assert [s.key for s in parse_leaderboard(data).strategies] == [
        "ppo_paper",
        "ppo_tuned",
        "ppo_tuned_power_map",
        "ppo_tuned_soc_band",
        "ppo_tuned_power_map_dp_bc",
        "dp_bc_clone_only",
        "dp_bc_l1_clone_only",
        "dp_bc_l1_dagger_clone_only",
        "td3_tuned_power_map",
        "dp_bc_l1_fuel_dagger_clone_only",
        "dp_bc_l1_soft_dagger_clone_only",
        "dp_bc_l1_soft003_dagger4_clone_only",
        "sac_tuned_power_map",
    ]
    bad_key = {**data, "strategies": [*data["strategies"], {**data["strategies"][0], "colour": "red"}]}
    with pytest.raises(ConfigError, match=rf"strategies\[{len(data['strategies'])}\]: unknown key 'colour'"):
        parse_leaderboard(bad_key)
    dupe = {**data, "strategies": [*data["strategies"], data["strategies"][0]]}
    with pytest.raises(ConfigError, match="duplicate keys"):
        parse_leaderboard(dupe)
    cert = {
        **data,
        "profiles": {**data["profiles"], "quick": {**data["profiles"]["quick"], "certification": ["ftp"]}},
    }
    with pytest.raises(ConfigError, match=r"profiles\.quick\.certification \['ftp'\]"):
        parse_leaderboard(cert)
    missing = {**data, "strategies": [{**data["strategies"][0], "config": "configs/nope.toml"}]}
    with pytest.raises(ConfigError, match=r"strategies\[0\]\.config 'configs/nope\.toml' is not a file"):
        parse_leaderboard(missing)
    assert parse_leaderboard(data).charge_tolerance_soc == 0.01
    with pytest.raises(
        ConfigError, match=r"charge_tolerance_soc must be a SOC difference in \[0, 1\), got -0\.02"
    ):
        parse_leaderboard({**data, "charge_tolerance_soc": -0.02})


def test_the_board_trainer_sets_ppo_sac_and_td3_rows() -> None:
    """``--trainer vectorised`` serves a board with off-policy rows; ``--set`` would reach every row."""
    board = load_leaderboard()
    ppo = board.strategies[1]
    off = [
        Strategy(f"x_{a}", a, ppo.config, overrides=(*ppo.overrides, f"agent.algo={a}"))
        for a in ("sac", "td3")
    ]
    board = dataclasses.replace(board, strategies=(ppo, *off))
    specs = [strategy_spec(board, s, "quick", trainer="vectorised") for s in board.strategies]
    assert [(s.config().agent.algo, s.config().ppo.trainer) for s in specs] == [
        ("ppo", "vectorised"),
        ("sac", "vectorised"),
        ("td3", "vectorised"),
    ]
    # the study workers train the off-policy rows' experts and students in groups too
    assert all(grouped(spec, spec.config()) for spec in specs)
    by_set = strategy_spec(board, ppo, "quick", overrides=("ppo.trainer=vectorised",))
    assert by_set.config() == specs[0].config() and by_set.config_hash() == specs[0].config_hash()
    # --set is the user's last word on every row, under the trainer option too
    assert (
        strategy_spec(board, ppo, "quick", overrides=("ppo.trainer=sb3",), trainer="vectorised")
        .config()
        .ppo.trainer
        == "sb3"
    )
    assert strategy_spec(board, off[0], "quick", overrides=("ppo.trainer=vectorised",)).config() == (
        specs[1].config()
    )
    with pytest.raises(ConfigError, match=r"ppo\.trainer"):
        strategy_spec(board, ppo, "quick", trainer="jax").config()


# --- verdicts on known numbers ------------------------------------------------------------------------

GOOD = Strategy("good", "good PPO", "configs/paper.toml")
BAD = Strategy("bad", "bad PPO", "configs/paper.toml")
ORACLE = Strategy("oracle", "non-causal learner", "configs/paper.toml", causal=False)


def _baseline(key: str, cycle: str, cycle_set: CycleSet, gap: float) -> Row:
    from workbench.studies.board_verdicts import baseline_row

    return baseline_row(key, cycle, cycle_set, {"gap_to_dp_pct": gap})


def _learned(s: Strategy, cycle: str, cycle_set: CycleSet, gaps: list[float]) -> Row:
    return learned_row(s, cycle, cycle_set, {"gap_to_dp_pct": gaps})


def test_verdicts_on_known_numbers() -> None:
    rows = [
        # TDC1: the good strategy is clearly below A-ECMS (1.35) and the rule (4.2)
        _learned(GOOD, "TDC1", "target", [0.50, 0.60, 0.55, 0.52, 0.58]),
        _learned(BAD, "TDC1", "target", [3.0, 3.4, 3.2, 3.1, 3.3]),
        _learned(ORACLE, "TDC1", "target", [0.01, 0.02, 0.01, 0.02, 0.01]),  # not causal: never "best"
        _baseline("aecms", "TDC1", "target", 1.35),
        _baseline("rule", "TDC1", "target", 4.2),
        # TDC2: every learned strategy is clearly above both
        _learned(GOOD, "TDC2", "target", [2.3, 2.5, 2.4, 2.2, 2.6]),
        _learned(BAD, "TDC2", "target", [3.0, 3.1, 2.9, 3.2, 3.0]),
        _baseline("aecms", "TDC2", "target", 0.36),
        _baseline("rule", "TDC2", "target", 2.05),
        # TDC3: one seed only
        _learned(GOOD, "TDC3", "target", [0.1]),
        _baseline("aecms", "TDC3", "target", 1.0),
        _baseline("rule", "TDC3", "target", 3.0),
    ]
    # held-out: good is 1.0-1.4 points below the rule and 0.4-0.8 above A-ECMS on each of 4 cycles
    for i, (aecms, rule) in enumerate([(1.0, 3.0), (2.0, 3.5), (0.5, 2.4), (1.5, 3.2)]):
        c = f"h{i}"
        rows += [
            _learned(GOOD, c, "held_out", [aecms + 0.5 + 0.1 * i, aecms + 0.6 + 0.1 * i]),
            _learned(BAD, c, "held_out", [rule + 2.0, rule + 2.2]),
            _baseline("aecms", c, "held_out", aecms),
            _baseline("rule", c, "held_out", rule),
        ]
    got = {(v.claim, v.cycle): v for v in verdicts(rows)}
    assert list(got) == [
        ("best learned < A-ECMS", "TDC1"),
        ("best learned < rule", "TDC1"),
        ("best learned < A-ECMS", "TDC2"),
        ("best learned < rule", "TDC2"),
        ("best learned < A-ECMS", "TDC3"),
        ("best learned < rule", "TDC3"),
        ("best learned < A-ECMS", "held_out"),
        ("best learned < rule", "held_out"),
    ]
    for cycle in ("TDC1", "TDC2", "held_out"):
        assert got["best learned < A-ECMS", cycle].strategy == "good PPO"
    assert got["best learned < A-ECMS", "TDC1"].supported is True
    assert got["best learned < rule", "TDC1"].supported is True
    p_tdc1 = got["best learned < A-ECMS", "TDC1"].p_value
    assert p_tdc1 is not None and p_tdc1 < 1e-4
    assert got["best learned < A-ECMS", "TDC2"].supported is False
    assert got["best learned < rule", "TDC2"].supported is False
    p_tdc2 = got["best learned < rule", "TDC2"].p_value
    assert p_tdc2 is not None and p_tdc2 > 0.95
    assert got["best learned < A-ECMS", "TDC3"].to_json() == {
        "claim": "best learned < A-ECMS",
        "cycle": "TDC3",
        "supported": None,
        "p_value": None,
    }
    assert got["best learned < rule", "held_out"].supported is True
    assert got["best learned < rule", "held_out"].n == 4  # paired over the four cycles
    # the best of two causal strategies is tested: its p-value is doubled (Bonferroni)
    raw = below("x", [0.50, 0.60, 0.55, 0.52, 0.58], 1.35).p_value
    assert p_tdc1 == pytest.approx(2 * raw)
    assert got["best learned < A-ECMS", "held_out"].supported is False
    assert got["best learned < rule", "held_out"].learned == pytest.approx(
        sum(a + 0.55 + 0.1 * i for i, a in enumerate([1.0, 2.0, 0.5, 1.5])) / 4
    )


def test_a_verdict_prints_the_final_soc_its_best_strategy_and_the_baseline_ended_at() -> None:
    """gap_to_dp_pct is at each rollout's own final SOC, so a claim won by a strategy that drains the
    battery says so in its text; the JSON keeps its four keys."""
    from workbench.studies.board_verdicts import baseline_row

    drains = [0.50, 0.52, 0.54]
    rows = [
        learned_row(GOOD, "TDC1", "target", {"gap_to_dp_pct": [0.6, 0.7, 0.65], "final_soc": drains}),
        baseline_row("aecms", "TDC1", "target", {"gap_to_dp_pct": 1.84, "final_soc": 0.65}),
        baseline_row("rule", "TDC1", "target", {"gap_to_dp_pct": 4.77, "final_soc": 0.652}),
    ]
    for i, soc in enumerate((0.60, 0.64)):
        rows += [
            learned_row(GOOD, f"h{i}", "held_out", {"gap_to_dp_pct": [0.2, 0.3], "final_soc": [soc, soc]}),
            baseline_row("aecms", f"h{i}", "held_out", {"gap_to_dp_pct": 0.8, "final_soc": 0.66}),
            baseline_row("rule", f"h{i}", "held_out", {"gap_to_dp_pct": 2.3, "final_soc": 0.65}),
        ]
    got = {(v.claim, v.cycle): v for v in verdicts(rows)}
    tdc1 = got["best learned < A-ECMS", "TDC1"]
    assert tdc1.supported is True
    assert "good PPO: 0.65 % (final SOC 0.520) vs 1.84 % (final SOC 0.650)" in tdc1.text
    assert list(tdc1.to_json()) == ["claim", "cycle", "supported", "p_value"]
    held = got["best learned < rule", "held_out"]
    assert "(final SOC 0.620) vs 2.3 % (final SOC 0.650)" in held.text
    # rows without a final SOC (as in the test above) print the gaps alone
    bare = verdicts([learned_row(GOOD, "TDC1", "target", {"gap_to_dp_pct": [0.6, 0.7]}), *rows[1:3]])
    assert "final SOC" not in bare[0].text and "good PPO: 0.65 % vs 1.84 %" in bare[0].text


def test_charge_sustaining_verdicts_test_only_the_strategies_that_hold_the_charge() -> None:
    """A strategy that wins by ending low is left out of the charge-sustaining claims (per target: its
    mean final SOC; over the held-out set: on every cycle), and the factor of Bonferroni stays the number
    of all causal learned strategies."""
    from workbench.studies.board_verdicts import ChargeRule, baseline_row

    def row(s: Strategy, cycle: str, cycle_set: CycleSet, gaps: list[float], socs: list[float]) -> Row:
        return learned_row(s, cycle, cycle_set, {"gap_to_dp_pct": gaps, "final_soc": socs})

    holds = [1.0, 1.1, 1.05, 0.95, 1.02]  # below A-ECMS's 1.84 with every seed
    rows = [
        row(GOOD, "TDC1", "target", [0.6, 0.7, 0.65, 0.62, 0.68], [0.50, 0.52, 0.54, 0.51, 0.53]),
        row(BAD, "TDC1", "target", holds, [0.645, 0.642, 0.65, 0.648, 0.66]),  # mean 0.649
        baseline_row("aecms", "TDC1", "target", {"gap_to_dp_pct": 1.84, "final_soc": 0.65}),
        baseline_row("rule", "TDC1", "target", {"gap_to_dp_pct": 4.77, "final_soc": 0.652}),
    ]
    for i, (good_soc, bad_soc) in enumerate([(0.66, 0.65), (0.60, 0.66), (0.65, 0.645)]):
        c = f"h{i}"
        rows += [
            row(GOOD, c, "held_out", [0.2, 0.3], [good_soc, good_soc]),  # drains on h1 only
            row(BAD, c, "held_out", [2.5 + 0.1 * i, 2.6 + 0.1 * i], [bad_soc, bad_soc]),
            baseline_row("aecms", c, "held_out", {"gap_to_dp_pct": 0.8, "final_soc": 0.66}),
            baseline_row("rule", c, "held_out", {"gap_to_dp_pct": 2.3, "final_soc": 0.65}),
        ]
    rule = ChargeRule(initial_soc=0.65, tolerance_soc=0.01)
    got = {(v.claim, v.cycle): v for v in verdicts(rows, rule)}
    assert list(got) == [
        (f"best {cs}learned < {b}", cycle)
        for cycle in ("TDC1", "held_out")
        for cs in ("", "charge-sustaining ")
        for b in ("A-ECMS", "rule")
    ]
    assert got["best learned < A-ECMS", "TDC1"].strategy == "good PPO"
    cs = got["best charge-sustaining learned < A-ECMS", "TDC1"]
    assert cs.strategy == "bad PPO" and cs.supported is True
    assert cs.learned_soc == pytest.approx(0.649)
    assert cs.p_value == pytest.approx(2 * below("x", holds, 1.84).p_value)  # chosen from both
    assert "mean final SOC >= 0.640" in cs.text
    # held out: good drains on h1, so bad (above the rule on every cycle) is the only candidate
    assert got["best learned < rule", "held_out"].strategy == "good PPO"
    held = got["best charge-sustaining learned < rule", "held_out"]
    assert held.strategy == "bad PPO" and held.supported is False
    # nothing holds the charge: undecidable, with the rule named
    tight = ChargeRule(initial_soc=0.70, tolerance_soc=0.0)
    none = {(v.claim, v.cycle): v for v in verdicts(rows, tight)}[
        "best charge-sustaining learned < A-ECMS", "TDC1"
    ]
    assert none.supported is None and none.strategy is None and ">= 0.700" in none.text
    assert none.to_json() == {
        "claim": "best charge-sustaining learned < A-ECMS",
        "cycle": "TDC1",
        "supported": None,
        "p_value": None,
    }
    assert len(verdicts(rows)) == 4  # without a charge rule: the plain claims alone


def test_goal_verdicts_test_the_best_rows_seeds_against_the_goal() -> None:
    """The goal "within 1 % of DP": the best row's seeds against 1.0, Bonferroni over all causal
    learned rows; charge-sustaining, the best of the rows that hold the charge. A mean at 0.98 on noisy
    seeds is below the goal as a point estimate but not at 95 %."""
    from workbench.studies.board_spec import parse_leaderboard
    from workbench.studies.board_verdicts import ChargeRule, baseline_row

    def row(s: Strategy, gaps: list[float], socs: list[float]) -> Row:
        return learned_row(s, "TDC1", "target", {"gap_to_dp_pct": gaps, "final_soc": socs})

    drains = [0.6, 0.7, 0.65, 0.62, 0.68]
    holds = [0.8, 1.2, 0.9, 1.1, 0.9]  # mean 0.98
    rows = [
        row(GOOD, drains, [0.50, 0.52, 0.54, 0.51, 0.53]),
        row(BAD, holds, [0.645, 0.642, 0.65, 0.648, 0.66]),
        baseline_row("aecms", "TDC1", "target", {"gap_to_dp_pct": 1.84, "final_soc": 0.65}),
        baseline_row("rule", "TDC1", "target", {"gap_to_dp_pct": 4.77, "final_soc": 0.652}),
    ]
    rule = ChargeRule(initial_soc=0.65, tolerance_soc=0.01)
    got = {(v.claim, v.cycle): v for v in verdicts(rows, rule, goal_pct=1.0)}
    assert list(got)[4:] == [
        ("best learned < 1 % above DP", "TDC1"),
        ("best charge-sustaining learned < 1 % above DP", "TDC1"),
    ]
    plain = got["best learned < 1 % above DP", "TDC1"]
    assert plain.strategy == "good PPO" and plain.supported is True
    assert plain.p_value == pytest.approx(2 * below("x", drains, 1.0).p_value)
    assert plain.baseline == 1.0 and "against 1 %" in plain.test
    held = got["best charge-sustaining learned < 1 % above DP", "TDC1"]
    assert held.strategy == "bad PPO" and held.learned == pytest.approx(0.98) and held.supported is False
    assert held.p_value == pytest.approx(min(1.0, 2 * below("x", holds, 1.0).p_value))
    assert len(verdicts(rows, rule)) == 4  # no goal given: none of its claims
    half = {(v.claim, v.cycle): v for v in verdicts(rows, goal_pct=0.5)}
    assert half["best learned < 0.5 % above DP", "TDC1"].supported is False
    board = tomllib.loads(leaderboard_path().read_text())
    assert parse_leaderboard(board).goal_gap_pct == 1.0
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ConfigError, match=rf"goal_gap_pct must be a positive percentage, got {bad}"):
            parse_leaderboard({**board, "goal_gap_pct": bad})


def test_choosing_the_best_of_several_strategies_is_paid_for_in_the_p_value() -> None:
    seeds = [1.0, 1.2, 1.1, 1.3, 0.9]  # one-sided p = 0.0318 against A-ECMS at 1.28: supported alone
    rows = [_learned(GOOD, "TDC1", "target", seeds), _baseline("aecms", "TDC1", "target", 1.28)]
    alone = {v.claim: v for v in verdicts(rows)}["best learned < A-ECMS"]
    assert alone.supported is True and alone.p_value == pytest.approx(0.0318, abs=1e-4)
    rows.append(_learned(BAD, "TDC1", "target", [3.0, 3.4, 3.2, 3.1, 3.3]))
    two = {v.claim: v for v in verdicts(rows)}["best learned < A-ECMS"]
    assert two.strategy == "good PPO" and two.supported is False
    assert two.p_value == pytest.approx(2 * 0.0318, abs=2e-4) and "Bonferroni" in two.test


def test_rows_carry_n_and_the_ci_of_their_seeds() -> None:
    row = _learned(GOOD, "TDC1", "target", [1.0, 2.0, 3.0])
    j = row.to_json()
    assert j["n"] == 3 and j["gap_to_dp_pct"]["mean"] == pytest.approx(2.0)
    assert j["gap_to_dp_pct"]["low"] < 2.0 < j["gap_to_dp_pct"]["high"]
    assert j["final_soc"] == {"mean": None, "low": None, "high": None}
    base = _baseline("rule", "TDC1", "target", 4.2).to_json()
    assert base["n"] == 1 and base["causal"] is True and base["strategy"] == "rule"
    assert base["gap_to_dp_pct"] == {"mean": 4.2, "low": 4.2, "high": 4.2}
    assert _baseline("ecms", "TDC1", "target", 0.7).to_json()["causal"] is False
    assert isinstance(row.stats["gap_to_dp_pct"], MeanCI)


# --- the quick profile end to end ---------------------------------------------------------------------

TINY = ("ppo.net_arch=8,8", "ppo.n_steps=64", "ppo.batch_size=64", "ppo.n_epochs=2", "ppo.n_envs=2")


def _tiny_board_file(tmp_path: Path) -> Path:
    """The committed leaderboard with its quick profile shrunk further, as a file for the CLI."""
    data = tomllib.loads(leaderboard_path().read_text())
    data["targets"] = ["TDC2"]
    # one learned strategy: a second only repeats the machinery (about 60 s more); several strategies
    # are ranked in test_verdicts_on_known_numbers
    data["strategies"] = [s for s in data["strategies"] if s["key"] == "ppo_tuned"]
    data["held_out_file"] = str(leaderboard_path().parent.parent / "data" / "leaderboard_held_out.json")
    for s in data["strategies"]:
        s["config"] = str(leaderboard_path().parent / s["config"])
    data["profiles"]["quick"] = {
        "seeds": 1,
        "expert_steps": 256,
        "student_episodes": 1,
        "held_out": 1,
        "certification": ["hwfet"],
    }
    lines = [f"title = {json.dumps(data['title'])}", f"n_source = {data['n_source']}"]
    lines += [
        f"targets = {json.dumps(data['targets'])}",
        f"held_out_file = {json.dumps(data['held_out_file'])}",
    ]
    for s in data["strategies"]:
        lines += ["[[strategies]]", *(f"{k} = {json.dumps(v)}" for k, v in s.items())]
    for name, prof in data["profiles"].items():
        lines += [f"[profiles.{name}]", *(f"{k} = {json.dumps(v)}" for k, v in prof.items())]
    path = tmp_path / "leaderboard.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.slow
@pytest.mark.realdata
def test_quick_leaderboard_end_to_end_and_resume(tmp_path: Path) -> None:
    board_file = _tiny_board_file(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    opts = [
        "leaderboard",
        "--profile",
        "quick",
        "--file",
        str(board_file),
        "--storage",
        str(tmp_path / "journal.log"),
        "--results-dir",
        str(tmp_path / "results"),
        "--page",
        str(tmp_path / "page"),
        "--no-png",
        *(x for s in (*TINY, f"tracking.mlflow_uri={uri}", "tracking.experiment=lb") for x in ("--set", s)),
    ]
    cli = CliRunner()
    # --no-train before anything ran: read-only, every learned row empty, no baseline rows, exit 0
    empty = cli.invoke(app, [*opts, "--no-train", "--json"])
    assert empty.exit_code == 0, empty.output
    assert {(r["strategy"], r["n"]) for r in json.loads(empty.stdout)["rows"]} == {("PPO (tuned)", 0)}
    journal = str(tmp_path / "journal.log")
    assert not optuna.get_all_study_names(open_storage(journal))  # no study was created
    first = cli.invoke(app, [*opts, "--json"])
    assert first.exit_code == 0, first.output
    payload = json.loads(first.stdout)
    assert list(payload) == ["rows", "verdicts", "vehicle"]
    assert payload["vehicle"]["name"] == "paper"
    strategies = ["PPO (tuned)", "DP", "ECMS", "A-ECMS", "rule"]
    cycles = {"TDC2": "target", "4107032_1_008": "held_out", "hwfet": "certification"}
    assert len(payload["rows"]) == len(strategies) * len(cycles)
    seen = set()
    for row in payload["rows"]:
        assert list(row) == [
            "strategy",
            "causal",
            "cycle",
            "cycle_set",
            "n",
            "gap_to_dp_pct",
            "reward_gap_to_dp_pct",
            "final_soc",
        ]
        assert row["cycle_set"] == cycles[row["cycle"]]
        assert row["causal"] is (row["strategy"] not in ("DP", "ECMS"))
        assert row["n"] == 1
        for metric in ("gap_to_dp_pct", "reward_gap_to_dp_pct", "final_soc"):
            stats = row[metric]
            assert list(stats) == ["mean", "low", "high"]
            assert math.isfinite(stats["mean"]), (row["strategy"], row["cycle"], metric)
            if row["strategy"] in ("DP", "ECMS", "A-ECMS", "rule"):
                assert stats["low"] == stats["high"] == stats["mean"]
            else:
                assert stats["low"] is None and stats["high"] is None  # one seed: no interval
        assert 0.0 <= row["final_soc"]["mean"] <= 1.0
        seen.add((row["strategy"], row["cycle"]))
    assert seen == {(s, c) for s in strategies for c in cycles}
    dp = [r for r in payload["rows"] if r["strategy"] == "DP"]
    assert all(r["reward_gap_to_dp_pct"]["mean"] == pytest.approx(0.0, abs=1e-9) for r in dp)
    for cycle in cycles:  # ranked within each cycle by gap_to_dp_pct
        gaps = [r["gap_to_dp_pct"]["mean"] for r in payload["rows"] if r["cycle"] == cycle]
        assert gaps == sorted(gaps)
    assert [(v["claim"], v["cycle"]) for v in payload["verdicts"]] == [
        (f"best {cs}learned < {b}", cycle)
        for cycle in ("TDC2", "held_out")
        for cs in ("", "charge-sustaining ")
        for b in ("A-ECMS", "rule")
    ] + [(f"best {cs}learned < 1 % above DP", "TDC2") for cs in ("", "charge-sustaining ")]
    for v in payload["verdicts"]:
        assert list(v) == ["claim", "cycle", "supported", "p_value"]
        assert v["supported"] is None and v["p_value"] is None  # one seed, one held-out cycle

    client = mlflow.MlflowClient(uri)
    (exp,) = [e for e in client.search_experiments() if e.name == "lb"]
    runs = client.search_runs([exp.experiment_id], max_results=5000)
    assert runs and all(r.info.status == "FINISHED" for r in runs), [
        (r.info.run_name, r.info.status) for r in runs if r.info.status != "FINISHED"
    ]
    roles = pl.Series([r.data.tags.get("workbench.role") for r in runs]).value_counts()
    assert dict(zip(roles[:, 0].to_list(), roles[:, 1].to_list(), strict=True)) == {
        "leaderboard": 1,
        "study": 1,
        "trial": 2,  # TDC2 and HWFET: the held-out cycle is no study cell
        "expert": 1,
        "student": 2,
        "baseline": 12,  # 4 per cycle and study
    }
    # no agent trains on the held-out cycle: its row is the expert's zero-shot rollout, logged on it
    held = "4107032_1_008"
    trained = [r for r in runs if r.data.tags.get("workbench.role") in ("expert", "student", "scratch")]
    assert not [r for r in trained if r.data.tags.get("workbench.cycle") == held]
    (expert,) = [r for r in runs if r.data.tags.get("workbench.role") == "expert"]
    (held_row,) = [r for r in payload["rows"] if r["cycle"] == held and r["strategy"] == "PPO (tuned)"]
    assert held_row["gap_to_dp_pct"]["mean"] == pytest.approx(
        expert.data.metrics[f"eval/{held}/gap_to_dp_pct"]
    )
    (board_run,) = [r for r in runs if r.data.tags.get("workbench.role") == "leaderboard"]
    # the studies' stale-run sweep leaves the leaderboard's own run alone (it once tagged it interrupted)
    assert "workbench.trial_status" not in board_run.data.tags
    studies = [r for r in runs if r.data.tags.get("workbench.role") == "study"]
    assert all(r.data.tags["mlflow.parentRunId"] == board_run.info.run_id for r in studies)
    assert "leaderboard/ppo_tuned/TDC2/gap_to_dp_pct" in board_run.data.metrics
    assert (tmp_path / "page" / "index.html").exists()
    assert (tmp_path / "page" / "held_out-gap_to_dp_pct.html").exists()
    assert "best learned &lt; A-ECMS" in (tmp_path / "page" / "index.html").read_text()

    # resume: the same command trains, evaluates and logs nothing new, and ranks the same numbers
    board = load_leaderboard(board_file)
    trials = {
        s.key: len(runner.load_study(strategy_spec(board, s, "quick", str(tmp_path / "journal.log"))).trials)
        for s in board.strategies
    }
    again = cli.invoke(app, opts)
    assert again.exit_code == 0, again.output
    assert "held-out CMAP cycles" in again.stdout and "best learned < rule on held_out" in again.stdout
    after = client.search_runs([exp.experiment_id], max_results=5000)
    assert sorted(r.info.run_id for r in after) == sorted(r.info.run_id for r in runs)
    assert all(r.info.status == "FINISHED" for r in after)
    for s in board.strategies:
        study = runner.load_study(strategy_spec(board, s, "quick", str(tmp_path / "journal.log")))
        assert len(study.trials) == trials[s.key]
        assert all(t.state == TrialState.COMPLETE for t in study.trials)
    third = cli.invoke(app, [*opts, "--json"])
    assert json.loads(third.stdout) == payload
    # --no-train ranks the same numbers from the stores and logs nothing
    looked = cli.invoke(app, [*opts, "--no-train", "--json"])
    assert looked.exit_code == 0, looked.output
    assert json.loads(looked.stdout) == payload
    assert len(client.search_runs([exp.experiment_id], max_results=5000)) == len(runs)

    # `python -m workbench.bench leaderboard --report` on these stores: each row and the totals of the
    # finished invocation; with a later invocation that did not finish, each row's work and no totals
    sets = [*TINY, f"tracking.mlflow_uri={uri}", "tracking.experiment=lb"]
    specs = checked_specs(board, "quick", journal, sets, None)
    done = bench_leaderboard.report(board, "quick", specs)
    assert done.splitlines()[2].split()[0] == "ppo_tuned" and "board wall-clock" in done
    tags = {k: board_run.data.tags[k] for k in (ROLE, PROFILE, STORAGE)}
    stopped = client.create_run(exp.experiment_id, tags=tags)
    client.set_terminated(stopped.info.run_id, "KILLED")
    partial = bench_leaderboard.report(board, "quick", specs)
    # the row's work is the stores' (its wall_s leaves out the finishing phase the timings record)
    assert partial.splitlines()[2].split()[2:] == done.splitlines()[2].split()[2:]
    assert "board wall-clock" not in partial and "no invocation of this board finished" in partial


def test_strategies_not_run_yet_rank_as_empty_rows_with_a_note(tmp_path: Path) -> None:
    """An interrupted leaderboard's later strategies have no study yet: empty rows, named, no traceback."""
    board = load_leaderboard()
    storage = str(tmp_path / "journal.log")
    specs = [strategy_spec(board, s, "quick", storage) for s in board.strategies]
    rows, notes = collect(board, "quick", specs)
    assert rows and all(r.n == 0 for r in rows)
    assert {r.strategy for r in rows} == {s.name for s in board.strategies}  # no baseline rows yet
    assert [n for n in notes if n.endswith("not run yet")] == [f"{spec.name}: not run yet" for spec in specs]
    assert any(n.startswith("no baselines yet") for n in notes)


def test_a_profile_asking_for_more_held_out_cycles_than_listed_is_an_error(tmp_path: Path) -> None:
    board = load_leaderboard()
    many = dataclasses.replace(
        board,
        profiles=BoardProfiles(quick=BoardProfile(expert_steps=10, held_out=11), paper=board.profiles.paper),
    )
    with pytest.raises(ConfigError, match=r"profiles\.quick\.held_out = 11 .* lists only 10"):
        board_cycles(many, "quick")


def test_the_page_draws_every_cycle_set_and_make_figures_links_it(tmp_path: Path) -> None:
    from workbench.figures.build import build_all
    from workbench.figures.leaderboard_page import set_figure, write_leaderboard_page
    from workbench.studies.board_verdicts import Standings, ranked

    rows = ranked(
        [
            _learned(GOOD, "TDC1", "target", [0.5, 0.7, 0.6]),
            _baseline("aecms", "TDC1", "target", 1.35),
            _learned(GOOD, "h0", "held_out", [2.0, 2.4]),
            _baseline("rule", "h0", "held_out", 3.0),
            _learned(GOOD, "hwfet", "certification", [1.0]),
        ]
    )
    standings = Standings("board", "quick", tuple(rows), tuple(verdicts(rows)), run_id="abc")
    fig = set_figure(rows, "target")
    bars = {trace.name: trace for trace in fig.data}
    assert set(bars) == {"good PPO", "A-ECMS"}
    assert bars["good PPO"].y[0] == pytest.approx(0.6)
    assert bars["good PPO"].error_y.array[0] > 0 and bars["A-ECMS"].error_y.array[0] == 0.0
    index = write_leaderboard_page(standings, tmp_path / "dash" / "leaderboard-quick", png=False)
    text = index.read_text()
    assert "best learned &lt; rule" in text and "held_out-gap_to_dp_pct.html" in text
    assert "zoomed" not in text  # no bar above 1.25 x the rule's gap: nothing to zoom
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    build_all(client, tmp_path / "dash", dataset=False)
    assert 'href="leaderboard-quick/index.html"' in (tmp_path / "dash" / "index.html").read_text()


def test_the_zoomed_figure_cuts_the_bars_far_above_the_rule_and_labels_them(tmp_path: Path) -> None:
    """One row at 30 % beside the rule at 4 % and DP's neighbours below 1 %: the zoomed figure ends at
    1.25 x 4 = 5 %, draws the 30 % bar hatched at 5 without its error bar and writes its value on it;
    the bars below keep their values and error bars; the held-out set, with nothing above, is not zoomed."""
    from workbench.figures.leaderboard_page import set_figure, write_leaderboard_page, zoom_ceiling
    from workbench.studies.board_verdicts import Standings, ranked

    rows = ranked(
        [
            _learned(GOOD, "TDC1", "target", [0.5, 0.7, 0.6]),
            _learned(BAD, "TDC1", "target", [28.0, 32.0, 30.0]),
            _baseline("rule", "TDC1", "target", 4.0),
            _learned(GOOD, "h0", "held_out", [2.0, 2.4]),
            _baseline("rule", "h0", "held_out", 3.0),
        ]
    )
    assert zoom_ceiling(rows, "target") == pytest.approx(5.0)
    assert zoom_ceiling(rows, "held_out") is None
    bars = {trace.name: trace for trace in set_figure(rows, "target", ceiling=5.0).data}
    bad, good = bars["bad PPO"], bars["good PPO"]
    assert bad.y[0] == pytest.approx(5.0) and bad.error_y.array[0] == 0.0 and bad.text[0] == "30 (cut)"
    assert bad.marker.pattern.shape[0] == "/" and "mean 30" in bad.hovertext[0]
    assert good.y[0] == pytest.approx(0.6) and good.error_y.array[0] > 0 and good.text[0] == ""
    standings = Standings("board", "quick", tuple(rows), tuple(verdicts(rows)))
    folder = tmp_path / "leaderboard-quick"
    text = write_leaderboard_page(standings, folder, png=False).read_text()
    assert "target-gap_to_dp_pct-zoomed.html" in text and "held_out-gap_to_dp_pct-zoomed" not in text
    assert (folder / "target-gap_to_dp_pct-zoomed.html").exists()
