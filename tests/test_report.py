"""Published results: snapshots written from a real stored board, rendered into pages and the README.

The guard: the committed snapshots (``studies/published/``) render to exactly the committed README table
and ``docs/results/`` pages, so no number there is typed in. The tiny-board test trains the committed
leaderboard's first strategy at tiny budgets (as ``tests/test_leaderboard.py`` does) on temp Optuna and
SQLite MLflow stores and snapshots it; the fixtures under ``tests/fixtures/report/`` are snapshots of such a
board, for the renderer's tests.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import mlflow
import optuna
import pytest
from typer.testing import CliRunner

from workbench.cli import app
from workbench.paths import project_root
from workbench.studies.published import SnapshotError, load_snapshot
from workbench.studies.report import (
    END,
    START,
    ReadmeError,
    differing,
    fmt,
    fmt_ci,
    fmt_p,
    readme_table,
    render_leaderboard,
    rendered,
    write_report,
)
from workbench.studies.storage import open_storage
from workbench.tracking import cpu_info, provenance, provenance_params, setup_mlflow

FIXTURES = Path(__file__).parent / "fixtures" / "report"
BOARD = FIXTURES / "leaderboard-quick.json"
STUDY = FIXTURES / "study-leaderboard_ppo_tuned-quick.json"
README = f"# A project\n\nIntro.\n\n{START}\n{END}\n\nMore text.\n"


def _root(tmp_path: Path, *snapshots: Path | tuple[str, dict[str, Any]]) -> Path:
    """A project root with a README holding the markers and ``snapshots`` published."""
    root = tmp_path / "root"
    (root / "studies" / "published").mkdir(parents=True, exist_ok=True)
    (root / "README.md").write_text(README)
    for snap in snapshots:
        if isinstance(snap, Path):
            (root / "studies" / "published" / snap.name).write_text(snap.read_text())
        else:
            name, data = snap
            (root / "studies" / "published" / name).write_text(json.dumps(data))
    return root


# --- the guard -------------------------------------------------------------------------------------------


def test_the_committed_snapshots_render_to_the_committed_readme_and_results_pages() -> None:
    """Fails when README.md's marked table or a docs/results page differs from the rendering of
    studies/published/*.json (run `make report` and commit)."""
    assert differing(project_root()) == []


# --- numbers -------------------------------------------------------------------------------------------


def test_numbers_have_three_significant_digits_in_fixed_point() -> None:
    assert [fmt(x) for x in (0.6240665, 38.19429, 1.0, -0.0994, 0.000123456, 52934.2, -250414.4)] == [
        "0.624",
        "38.2",
        "1.00",
        "-0.0994",
        "0.000123",
        "52934",
        "-250414",
    ]
    assert fmt(0.0) == "0" and fmt(-0.0001) == "-0.000100" and fmt(-0.0004) == "-0.000400"
    assert fmt(None) == fmt(float("nan")) == "-"
    assert fmt_ci(1.234, 0.9876, 1.48) == "1.23 [0.988, 1.48]"
    assert fmt_ci(1.234, None, None) == fmt_ci(1.234, 1.234, 1.234) == "1.23"
    assert fmt_p(0.0004) == "p < 0.001" and fmt_p(0.01234) == "p = 0.0123"


# --- rendering ---------------------------------------------------------------------------------------


def test_rendering_is_deterministic_and_shows_the_snapshots_numbers(tmp_path: Path) -> None:
    root = _root(tmp_path, BOARD, STUDY)
    first = rendered(root)
    assert rendered(root) == first
    code = (
        "import json, sys; from pathlib import Path; from workbench.studies.report import rendered; "
        "print(json.dumps({str(k): v for k, v in rendered(Path(sys.argv[1])).items()}))"
    )
    env = {**os.environ, "PYTHONPATH": str(project_root())}
    other = subprocess.run(
        [sys.executable, "-c", code, str(root)], capture_output=True, text=True, check=True, env=env
    )
    assert json.loads(other.stdout) == {str(k): v for k, v in first.items()}  # same bytes in another process
    assert sorted(p.relative_to(root).as_posix() for p in first) == [
        "README.md",
        "docs/results/index.md",
        "docs/results/leaderboard-quick.md",
        "docs/results/study-leaderboard_ppo_tuned-quick.md",
    ]
    snap = json.loads(BOARD.read_text())
    page = first[root / "docs" / "results" / "leaderboard-quick.md"]
    for row in snap["rows"]:
        gap = row["gap_to_dp_pct"]["mean"]
        line = f"| {row['cycle']} | {row['rank']} | {row['strategy']} |"
        assert any(x.startswith(line) and f"| {fmt(gap)} |" in x for x in page.splitlines()), line
    assert page.index("## Claims") < page.index("## Targets") < page.index("## Provenance")
    cpu = snap["provenance"]["cpu"][0]
    assert f"| CPU | {cpu['model']}, {cpu['cores']} cores |" in page
    assert f"| leaderboard run | `{snap['provenance']['leaderboard_run_ids'][0]}` |" in page
    readme = first[root / "README.md"]
    assert readme.startswith("# A project\n\nIntro.\n\n" + START + "\n| strategy |")
    assert readme.endswith(END + "\n\nMore text.\n")
    dp = next(r for r in snap["rows"] if r["strategy"] == "DP" and r["cycle_set"] == "target")
    assert f"| DP | no | {fmt(dp['gap_to_dp_pct']['mean'])}; SOC {fmt(dp['final_soc']['mean'])} |" in readme
    assert "leaderboard-quick.json`: profile quick, " in readme
    index = first[root / "docs" / "results" / "index.md"]
    assert "(leaderboard-quick.md)" in index and "(study-leaderboard_ppo_tuned-quick.md)" in index


def test_verdict_lines_carry_the_p_value_and_held_out_sets_average_over_cycles(tmp_path: Path) -> None:
    snap = json.loads(BOARD.read_text())
    snap["verdicts"][0].update({"supported": True, "p_value": 0.0004})
    snap["verdicts"][1].update({"supported": False, "p_value": 0.5123})
    held = [r for r in snap["rows"] if r["cycle_set"] == "held_out"]
    for i, extra in enumerate(("h1", "h2")):  # three held-out cycles: one column, mean over cycles
        for r in held:
            more = copy.deepcopy(r)
            more["cycle"] = extra
            more["gap_to_dp_pct"]["mean"] = r["gap_to_dp_pct"]["mean"] + i + 1
            snap["rows"].append(more)
    root = _root(tmp_path, ("leaderboard-quick.json", snap))
    files = rendered(root)
    page = files[root / "docs" / "results" / "leaderboard-quick.md"]
    assert "- **best learned < A-ECMS** on TDC2: supported, p < 0.001; PPO (tuned)" in page
    assert "- **best learned < rule** on TDC2: not supported, p = 0.512; PPO (tuned)" in page
    readme = files[root / "README.md"]
    assert "held-out cycles: mean of 3, CI over cycles" in readme
    rule = next(r for r in held if r["strategy"] == "rule")["gap_to_dp_pct"]["mean"]
    # rule's three held-out means are g, g + 1, g + 2: mean g + 1, t-interval +- 4.303 * 1 / sqrt(3)
    half = 4.302652729911275 / 3**0.5
    assert fmt_ci(rule + 1, rule + 1 - half, rule + 1 + half) in readme.split("| rule |")[1].split("\n")[0]


def test_no_snapshot_yet_renders_an_index_and_a_readme_table_saying_so(tmp_path: Path) -> None:
    root = _root(tmp_path)
    files = rendered(root)
    assert list(files) == [root / "docs" / "results" / "index.md", root / "README.md"]
    assert "No snapshot is published yet" in files[root / "docs" / "results" / "index.md"]
    assert "No leaderboard snapshot is published yet" in readme_table({})
    assert "No leaderboard snapshot is published yet" in files[root / "README.md"]


def test_check_names_each_differing_file_writes_nothing_and_render_removes_stale_pages(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = _root(tmp_path, BOARD)
    monkeypatch.setenv("WORKBENCH_ROOT", str(root))
    cli = CliRunner()
    checked = cli.invoke(app, ["report", "--check"])
    assert checked.exit_code == 1, checked.output
    for name in ("README.md", "docs/results/index.md", "docs/results/leaderboard-quick.md"):
        assert f"differs: {name}" in checked.output
    assert not (root / "docs").exists() and (root / "README.md").read_text() == README
    wrote = cli.invoke(app, ["report"])
    assert wrote.exit_code == 0, wrote.output
    again = cli.invoke(app, ["report", "render", "--check"])
    assert again.exit_code == 0, again.output
    (root / "studies" / "published" / BOARD.name).unlink()  # a withdrawn snapshot: its page is stale
    stale = cli.invoke(app, ["report", "render", "--check"])
    assert stale.exit_code == 1 and "differs: docs/results/leaderboard-quick.md" in stale.output
    assert write_report(root) == sorted(
        [root / "README.md", root / "docs/results/index.md", root / "docs/results/leaderboard-quick.md"]
    )
    assert not (root / "docs" / "results" / "leaderboard-quick.md").exists()
    assert differing(root) == []


def test_a_readme_without_the_markers_is_an_error_naming_it_and_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = _root(tmp_path)
    (root / "README.md").write_text("# A project\n")
    with pytest.raises(ReadmeError, match=r"README\.md: .*<!-- results:start --> and <!-- results:end -->"):
        rendered(root)
    monkeypatch.setenv("WORKBENCH_ROOT", str(root))
    got = CliRunner().invoke(app, ["report"])
    assert got.exit_code == 2 and "README.md" in got.output and "results:start" in got.output


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s["rows"][0].pop("n"), r"missing field 'rows\[0\]\.n'"),
        (
            lambda s: s["rows"][2]["gap_to_dp_pct"].update(mean="0.6"),
            r"field 'rows\[2\]\.gap_to_dp_pct\.mean' must be a number or null, got '0\.6'",
        ),
        (
            lambda s: s["rows"][1].update(learned=1),
            r"field 'rows\[1\]\.learned' must be true or false, got 1",
        ),
        (lambda s: s["verdicts"][3].update(n=2.5), r"field 'verdicts\[3\]\.n' must be an integer, got 2\.5"),
        (lambda s: s["provenance"].pop("git_shas"), r"missing field 'provenance\.git_shas'"),
        (
            lambda s: s["provenance"]["seeds"].append("1"),
            r"field 'provenance\.seeds\[1\]' must be an integer",
        ),
        (lambda s: s["rows"][0].update(cycle_set="train"), r"rows\[0\]\.cycle_set must be one of .*'train'"),
        (
            lambda s: s.update(kind="board"),
            r"field 'kind' must be 'leaderboard', 'study' or 'vehicles', got 'board'",
        ),
        (lambda s: s.update(format=2), r"field 'format' must be 1, got 2"),
        (lambda s: s.update(vehicle={"name": 3}), r"field 'vehicle\.name' must be a string, got 3"),
        (lambda s: s.update(profile="paper"), r"is named leaderboard-paper\.json"),
    ],
)
def test_a_bad_snapshot_is_an_error_naming_the_file_and_the_field(
    tmp_path: Path, edit: Any, message: str
) -> None:
    snap = json.loads(BOARD.read_text())
    edit(snap)
    root = _root(tmp_path, ("leaderboard-quick.json", snap))
    path = root / "studies" / "published" / "leaderboard-quick.json"
    with pytest.raises(SnapshotError, match=rf"^{path}: .*{message}"):
        rendered(root)


def test_a_bad_study_snapshot_names_its_field_and_json_that_does_not_parse_its_file(tmp_path: Path) -> None:
    snap = json.loads(STUDY.read_text())
    snap["claims"][1]["p_values"] = ["small"]
    root = _root(tmp_path, (STUDY.name, snap))
    with pytest.raises(SnapshotError, match=r"field 'claims\[1\]\.p_values\[0\]' must be a number or null"):
        rendered(root)
    (root / "studies" / "published" / STUDY.name).write_text("{ not json")
    with pytest.raises(SnapshotError, match=rf"{STUDY.name}: not a readable JSON file"):
        rendered(root)
    assert load_snapshot(STUDY)["kind"] == "study"


# --- provenance: the CPU of every run ----------------------------------------------------------------


def test_every_runs_provenance_names_its_cpu(tmp_path: Path) -> None:
    cpu = cpu_info()
    assert cpu["model"] and cpu["cores"] == os.cpu_count()
    record = provenance({"env": {"preset": "paper"}}, seed=1, data_hash="h")
    assert record["cpu"] == cpu
    params = provenance_params(record)
    assert params["cpu_model"] == cpu["model"] and params["cpu_cores"] == str(os.cpu_count())
    setup_mlflow(f"sqlite:///{tmp_path / 'mlflow.db'}", "t")
    with mlflow.start_run() as run:
        mlflow.log_params(params)
    got = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}").get_run(run.info.run_id)
    assert got.data.params["cpu_cores"] == str(os.cpu_count())


# --- a snapshot of a tiny stored board ---------------------------------------------------------------

TINY = ("ppo.net_arch=8,8", "ppo.n_steps=64", "ppo.batch_size=64", "ppo.n_epochs=2", "ppo.n_envs=2")


def _tiny_board(tmp_path: Path) -> Path:
    """The committed leaderboard cut to its first strategy, TDC2, one held-out and one certification
    cycle, one seed and tiny budgets (its quick profile)."""
    root = project_root()
    data = tomllib.loads((root / "studies" / "leaderboard.toml").read_text())
    strategy = {**data["strategies"][0], "config": str(root / "studies" / data["strategies"][0]["config"])}
    quick = {
        "seeds": 1,
        "expert_steps": 256,
        "student_episodes": 1,
        "held_out": 1,
        "certification": ["hwfet"],
    }
    lines = [
        f"title = {json.dumps(data['title'])}",
        f"n_source = {data['n_source']}",
        'targets = ["TDC2"]',
        f"held_out_file = {json.dumps(str(root / 'data' / 'leaderboard_held_out.json'))}",
        "[[strategies]]",
        *(f"{k} = {json.dumps(v)}" for k, v in strategy.items()),
        "[profiles.quick]",
        *(f"{k} = {json.dumps(v)}" for k, v in quick.items()),
        "[profiles.paper]",
        *(f"{k} = {json.dumps(v)}" for k, v in data["profiles"]["paper"].items()),
    ]
    path = tmp_path / "leaderboard.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.slow
@pytest.mark.realdata
def test_a_snapshot_of_a_tiny_stored_board_holds_its_numbers_and_provenance(tmp_path: Path) -> None:
    from workbench.studies.board_spec import load_leaderboard, strategy_spec
    from workbench.studies.snapshot import dumps, study_snapshot

    board_file = _tiny_board(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    journal = str(tmp_path / "journal.log")
    sets = [x for s in (*TINY, f"tracking.mlflow_uri={uri}", "tracking.experiment=lb") for x in ("--set", s)]
    common = ["--profile", "quick", "--file", str(board_file), "--storage", journal, *sets]
    cli = CliRunner()
    ran = cli.invoke(
        app, ["leaderboard", *common, "--no-page", "--results-dir", str(tmp_path / "r"), "--json"]
    )
    assert ran.exit_code == 0, ran.output
    board_json = json.loads(ran.stdout)
    client = mlflow.MlflowClient(uri)
    (exp,) = [e for e in client.search_experiments() if e.name == "lb"]
    runs = {r.info.run_id: r for r in client.search_runs([exp.experiment_id], max_results=5000)}
    storage = open_storage(journal)
    trials = {
        n: len(optuna.load_study(study_name=n, storage=storage).trials)
        for n in optuna.get_all_study_names(storage)
    }

    out = tmp_path / "published" / "leaderboard-quick.json"
    snapped = cli.invoke(app, ["report", "snapshot", "leaderboard", *common, "--out", str(out)])
    assert snapped.exit_code == 0, snapped.output
    text = out.read_text()
    snap = load_snapshot(out)
    # read-only: no run, no trial was added
    assert len(client.search_runs([exp.experiment_id], max_results=5000)) == len(runs)
    storage = open_storage(journal)
    assert trials == {n: len(optuna.load_study(study_name=n, storage=storage).trials) for n in trials}
    # the numbers are the board's, with a rank per cycle and the run behind each row
    keys = (
        "strategy",
        "causal",
        "cycle",
        "cycle_set",
        "n",
        "gap_to_dp_pct",
        "reward_gap_to_dp_pct",
        "final_soc",
    )
    assert [{k: r[k] for k in keys} for r in snap["rows"]] == board_json["rows"]
    assert [{k: v[k] for k in ("claim", "cycle", "supported", "p_value")} for v in snap["verdicts"]] == (
        board_json["verdicts"]
    )
    for cycle in {r["cycle"] for r in snap["rows"]}:
        assert [r["rank"] for r in snap["rows"] if r["cycle"] == cycle] == [1, 2, 3, 4, 5]
    for r in snap["rows"]:  # learned rows: their study's parent run; baseline rows: the baseline's run
        assert runs[r["run_id"]].data.tags["workbench.role"] == ("study" if r["learned"] else "baseline")
    # the vehicle the board ran on, its file relative to the checkout (no machine's path in a snapshot)
    assert snap["vehicle"] == {**board_json["vehicle"], "file": "data/vehicles/paper.toml"}
    assert Path(board_json["vehicle"]["file"]).is_absolute()
    assert "Vehicle: `paper` (`data/vehicles/paper.toml`" in render_leaderboard(snap, "x.json")
    prov = snap["provenance"]
    (board_run,) = [r for r in runs.values() if r.data.tags.get("workbench.role") == "leaderboard"]
    assert prov["leaderboard_run_ids"] == [board_run.info.run_id]
    assert prov["wall_clock_s"] == (board_run.info.end_time - board_run.info.start_time) / 1000
    assert list(prov["study_run_ids"].values()) == [
        r.info.run_id for r in runs.values() if r.data.tags.get("workbench.role") == "study"
    ]
    recorded = {r.data.params["git_sha"] for r in runs.values() if "git_sha" in r.data.params}
    assert prov["git_shas"] == sorted(recorded) and len(recorded) == 1
    assert prov["cpu"] == [cpu_info()] and prov["runs_without_cpu"] == 0 and prov["cpu_at_snapshot"] is None
    assert {h.split(":")[0] for h in prov["data_hash"]} == {"cmap", "cert"}  # the pool and HWFET
    assert prov["seeds"] == [0] and prov["profile"] == "quick"
    assert prov["commands"] and prov["snapshot_command"].startswith("workbench report snapshot leaderboard")
    assert prov["date"] == prov["last_run_end"][:10]
    # the same stores give the same bytes
    assert cli.invoke(app, ["report", "snapshot", "leaderboard", *common, "--out", str(out)]).exit_code == 0
    assert out.read_text() == text
    # the strategy's study, snapshotted from the same stores, renders beside it
    board = load_leaderboard(board_file)
    spec = strategy_spec(
        board,
        board.strategies[0],
        "quick",
        journal,
        (*TINY, f"tracking.mlflow_uri={uri}", "tracking.experiment=lb"),
    )
    study = study_snapshot(spec, "study_snapshot(strategy_spec(...))")
    assert study["provenance"]["study_run_id"] == prov["study_run_ids"][board.strategies[0].key]
    assert {c["target"] for c in study["conditions"]} == {"TDC2", "hwfet"}
    root = _root(tmp_path, out, (f"study-{study['study']}-quick.json", json.loads(dumps(study))))
    files = write_report(root)
    assert len(files) == 4 and differing(root) == []
    # a study that is not in the storage: a clear error naming the profile
    missing = cli.invoke(
        app,
        ["report", "snapshot", "study", "source_count", "--profile", "quick", "--storage", journal, *sets],
    )
    assert missing.exit_code == 2 and "under profile 'quick'" in missing.output


def test_a_not_less_claim_reads_not_contradicted_and_a_bad_relation_is_named(tmp_path: Path) -> None:
    snap = json.loads(STUDY.read_text())
    claim = snap["claims"][0]

    def page(folder: str) -> str:
        pages = rendered(_root(tmp_path / folder, (STUDY.name, snap)))
        (text,) = [t for path, t in pages.items() if path.name.startswith("study-")]
        return text

    claim.update(relation="not_less", supported=True)
    assert f"**{claim['statement']}** on {claim['target']}: not contradicted" in page("a")
    claim.update(supported=False)
    assert f"**{claim['statement']}** on {claim['target']}: contradicted" in page("b")
    claim.update(relation="less")
    with pytest.raises(SnapshotError, match=r"field 'claims\[0\]\.relation' must be 'greater' or 'not_less'"):
        page("c")
