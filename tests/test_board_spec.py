"""The board's definition: a profile's strategy selection."""

from __future__ import annotations

import pytest

from workbench.config import ConfigError
from workbench.studies.board_spec import load_leaderboard, parse_leaderboard


def _board(quick_strategies: list[str]) -> dict[str, object]:
    profile = {"seeds": 1, "expert_steps": 64, "student_episodes": 1, "held_out": 0, "certification": []}
    return {
        "strategies": [
            {"key": "a", "name": "A", "config": "configs/paper.toml"},
            {"key": "b", "name": "B", "config": "configs/paper.toml"},
        ],
        "profiles": {"quick": {**profile, "strategies": quick_strategies}, "paper": profile},
    }


def test_a_profile_ranks_only_the_strategies_it_names() -> None:
    board = parse_leaderboard(_board(["b"]))
    assert [s.key for s in board.for_profile("quick").strategies] == ["b"]
    assert [s.key for s in board.for_profile("paper").strategies] == ["a", "b"]


def test_a_profile_naming_an_unknown_strategy_is_an_error_naming_it() -> None:
    with pytest.raises(ConfigError, match=r"profiles\.quick\.strategies \['c'\] are not keys"):
        parse_leaderboard(_board(["b", "c"]), "board.toml")


def test_the_committed_quick_profile_has_one_strategy_per_learner_kind() -> None:
    from workbench.config import load_config

    board = load_leaderboard().for_profile("quick")
    algos = set()
    for s in board.strategies:
        cfg = load_config(s.config_path(), s.overrides, environ={})
        algos.add("off-policy" if cfg.agent.algo in ("sac", "td3") else cfg.agent.algo)
    assert algos == {"ppo", "off-policy", "dp-clone"}
    assert len(board.strategies) < len(load_leaderboard().strategies)


def test_only_restricts_the_board_and_names_an_unknown_key() -> None:
    board = parse_leaderboard(_board([]))
    assert [s.key for s in board.only(["b"]).strategies] == ["b"]
    assert board.only([]) is board
    with pytest.raises(ConfigError, match=r"--only: \['z'\] are not strategies of this board \(a, b\)"):
        board.only(["z"])


def test_a_strategy_budget_replaces_the_profiles_in_its_own_study_only() -> None:
    from workbench.studies.board_spec import row_budget, strategy_definition

    data = _board([])
    data["strategies"][1]["budget"] = {"paper": {"expert_steps": 32, "student_episodes": 2}}  # type: ignore[index]
    board = parse_leaderboard(data)
    a, b = board.strategies
    assert row_budget(board, a, "paper") == {"seeds": 1, "student_episodes": 1, "expert_steps": 64}
    assert row_budget(board, b, "paper") == {"seeds": 1, "student_episodes": 2, "expert_steps": 32}
    assert row_budget(board, b, "quick") == row_budget(board, a, "quick")
    paper = strategy_definition(board, b, "paper").profile("paper")
    assert (paper.expert_steps, paper.expert_episodes, paper.student_episodes) == (32, None, 2)
    data["strategies"][1]["budget"] = {"paper": {"expert_episodes": 3}}  # type: ignore[index]
    board = parse_leaderboard(data)
    episodes = row_budget(board, board.strategies[1], "paper")
    assert episodes == {"seeds": 1, "student_episodes": 1, "expert_episodes": 3}  # the profile's steps go


@pytest.mark.parametrize(
    ("budget", "message"),
    [
        ({"paper": {"expert_steps": 0}}, r"strategies\[1\]\.budget\.paper needs numbers >= 1"),
        (
            {"paper": {"expert_steps": 5, "expert_episodes": 2}},
            r"at most one of expert_steps or expert_episodes",
        ),
        ({"paper": {"steps": 5}}, r"steps"),
        ({"nightly": {"expert_steps": 5}}, r"nightly"),
    ],
)
def test_a_bad_strategy_budget_is_an_error_naming_it(budget: dict[str, object], message: str) -> None:
    data = _board([])
    data["strategies"][1]["budget"] = budget  # type: ignore[index]
    with pytest.raises(ConfigError, match=message):
        parse_leaderboard(data, "board.toml")


def test_a_profile_s_trainer_applies_unless_the_command_gives_one_and_a_bad_one_names_the_field() -> None:
    from workbench.studies.board_spec import strategy_spec

    data = _board([])
    data["strategies"].append(
        {"key": "c", "name": "C", "config": "configs/paper.toml", "overrides": ["agent.algo=dp-clone"]}
    )  # type: ignore[attr-defined]
    data["profiles"]["paper"] = {**data["profiles"]["paper"], "trainer": "vectorised"}  # type: ignore[index]
    board = parse_leaderboard(data)
    a, _, clone = board.strategies
    assert strategy_spec(board, a, "paper").config().ppo.trainer == "vectorised"
    assert strategy_spec(board, a, "paper", trainer="sb3").config().ppo.trainer == "sb3"
    assert strategy_spec(board, a, "quick").config().ppo.trainer == "sb3"  # no trainer: the config's
    assert strategy_spec(board, clone, "paper").config().ppo.trainer == "sb3"  # the clone keeps its own
    assert load_leaderboard().profile("paper").trainer == "vectorised"  # the published board's
    data["profiles"]["paper"] = {**data["profiles"]["paper"], "trainer": "fast"}  # type: ignore[index]
    with pytest.raises(ConfigError, match=r"trainer.*'fast'"):
        parse_leaderboard(data, "board.toml")
