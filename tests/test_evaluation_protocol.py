"""cortex eval end to end on real simulation: outputs agree, interventions counted by cause, seeds checked."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from cortex_sdk import registry
from cortex_sdk.contract import ACTION_DIM, ARM_ACTION_DIM
from cortex_sdk.errors import ConfigError
from cortex_sdk.evaluation import (
    EvalConfig, TrialRecord, aggregate, combine, markdown_table, plot_ms_vs_k, plot_success_vs_k, run_evaluation,
    table_row, training_seeds, wilson_interval,
)
from cortex_sdk.evaluation.report import TABLE_HEADERS
from cortex_sdk.sim.env import Simulation
from cortex_sdk.sim.trial import run_trial
from cortex_sdk.sim.scene import SimConfig

DEMO = Path(__file__).resolve().parents[1] / "scripts" / "demo_checkpoint" / "pick_place_single_ur_state"


def _cells(table: str) -> list[list[str]]:
    rows = [line.strip("|").split("|") for line in table.strip().splitlines()[2:]]
    return [[c.strip() for c in row] for row in rows]


def _numbers(cell: str) -> list[float]:
    return [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?", cell)]


def _check_agreement(results: dict, out: Path) -> None:
    """results.json, table.md and the plots carry the same numbers."""
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["groups"] == json.loads(json.dumps(results["groups"]))
    # Groups are recomputed identically from the per-trial records.
    regrouped = aggregate([TrialRecord.from_dict(t) for t in on_disk["trials"]])
    assert json.loads(json.dumps(regrouped)) == on_disk["groups"]
    table = (out / "table.md").read_text()
    assert table == markdown_table(on_disk["groups"])
    for group, cells in zip(on_disk["groups"], _cells(table)):
        assert cells == table_row(group)
        assert cells[0] == group["label"] and int(cells[1]) == group["trials"]
        col = {name: cells[TABLE_HEADERS.index(name)] for name in TABLE_HEADERS}
        for key, name in (("success", "Success"), ("success_without_intervention", "Success w/o intervention")):
            s = group[key]
            assert _numbers(col[name]) == [round(s["value"], 2), round(s["low"], 2), round(s["high"], 2)]
        assert group["successes_without_intervention"] <= group["successes"]
        assert _numbers(col["Credit"])[0] == round(group["credit"]["value"], 2)
        assert (_numbers(col["Human Interventions"])[0] == group["interventions"]
                == sum(group["interventions_by_cause"].values()))
        if group["ms_per_decision"]["value"] is not None:
            assert _numbers(col["ms / decision"])[0] == round(group["ms_per_decision"]["value"], 1)
    for name in on_disk["files"]["plots"]:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The plotted points are the JSON's values.
    sweep = sorted([g for g in on_disk["groups"] if g["k"] is not None], key=lambda g: g["k"])
    fig = plot_success_vs_k(on_disk["groups"])
    lines = fig.axes[0].get_lines()
    if sweep:
        assert list(lines[0].get_xdata()) == [g["k"] for g in sweep]
        assert list(lines[0].get_ydata()) == [g["success"]["value"] for g in sweep]
    flat = [g["success"]["value"] for g in on_disk["groups"] if g["k"] is None]
    assert sorted(line.get_ydata()[0] for line in lines if len(set(line.get_ydata())) == 1 and
                  len(line.get_xdata()) == 2 and line.get_linestyle() == ":") == sorted(flat)
    fig = plot_ms_vs_k(on_disk["groups"])
    if sweep:
        assert list(fig.axes[0].get_lines()[0].get_ydata()) == [g["ms_per_decision"]["value"] for g in sweep]


def test_expert_eval_two_trials_in_two_workers_writes_agreeing_outputs(tmp_path):
    config = EvalConfig(task="pick_place", embodiment="single_ur", out=str(tmp_path), method="expert", trials=2,
                        workers=2, time_limit_s=12.0)
    results = run_evaluation(config, progress=False)
    assert [t["seed"] for t in results["trials"]] == [100000, 100001]
    assert results["workers"] == 2
    (group,) = results["groups"]
    assert group["trials"] == 2 and group["successes"] == sum(t["success"] for t in results["trials"])
    assert group["credit"]["value"] == pytest.approx(np.mean([t["credit"] for t in results["trials"]]), abs=1e-4)
    # The scripted expert solves pick_place within the limit: a real physics success, not a constant.
    assert group["successes"] == 2 and all(0 < t["completion_time_s"] < 12.0 for t in results["trials"])
    _check_agreement(results, tmp_path)
    # Successful trials keep no video.
    assert group["failed_videos"] == [] and not list((tmp_path / "videos").glob("*.mp4"))


def test_policy_k_sweep_through_the_runtime_agrees_and_keeps_failed_videos(tmp_path):
    config = EvalConfig(task="pick_place", embodiment="single_ur", out=str(tmp_path), checkpoint=str(DEMO),
                        trials=1, ks=(1, 2), time_limit_s=2.0, workers=1)
    results = run_evaluation(config, progress=False)
    assert [g["k"] for g in results["groups"]] == [1, 2]
    for group, trial in zip(results["groups"], results["trials"]):
        assert trial["decisions"] >= 2 and trial["ms_per_decision"] > 0
        log = [json.loads(line) for line in Path(trial["log"]).read_text().splitlines()]
        assert log[0]["k"] == group["k"]  # the runtime planned with the k under evaluation
        latencies = [r["latency_ms"] for r in log if r.get("type") == "decision"]
        assert trial["ms_per_decision"] == pytest.approx(np.mean(latencies), abs=1e-3)
        if not trial["success"]:
            assert trial["video"] and Path(trial["video"]).stat().st_size > 0
    _check_agreement(results, tmp_path)
    # Merged with an expert evaluation, the regrouped table keeps every group.
    expert = tmp_path / "expert"
    run_evaluation(EvalConfig(task="pick_place", embodiment="single_ur", out=str(expert), method="expert", trials=1,
                              time_limit_s=2.0, videos=False), progress=False)
    merged = combine([tmp_path, expert], out=tmp_path / "combined")
    assert [g["label"] for g in merged["groups"]] == ["Cortex (k=1)", "Cortex (k=2)", "Scripted expert"]
    _check_agreement(merged, tmp_path / "combined")


def test_cortex_random_select_acts_on_a_random_candidate(tmp_path):
    """The planning ablation: the same checkpoint through the same runtime, logging PRO's scores, with
    a chosen candidate that is not PRO's best at some decisions (k = 4: all of about ten would match
    with probability 4^-10)."""
    config = EvalConfig(task="pick_place", embodiment="single_ur", out=str(tmp_path), checkpoint=str(DEMO),
                        method="cortex_random_select", trials=1, ks=(4,), time_limit_s=2.0, videos=False)
    results = run_evaluation(config, progress=False)
    assert [g["label"] for g in results["groups"]] == ["Cortex, random candidate (k=4)"]
    log = [json.loads(line) for line in Path(results["trials"][0]["log"]).read_text().splitlines()]
    decisions = [r for r in log if r.get("type") == "decision"]
    assert len(decisions) >= 5
    assert any(r["chosen"] != int(np.argmax(r["scores"])) for r in decisions)
    _check_agreement(results, tmp_path)


def _into_the_table(sim: Simulation):
    """A controller that drives every arm straight down, gripper open: it must hit the table."""

    def act(obs):
        chunk = np.zeros((12, ACTION_DIM))
        for a in range(sim.n_arms):
            s = a * ARM_ACTION_DIM
            chunk[:, s + 2] = -0.03 * np.arange(1, 13)
            chunk[:, s + 3:s + 9] = (1, 0, 0, 0, 1, 0)
        return chunk

    return act


def test_an_intervention_is_counted_under_its_cause():
    task, embodiment = registry.load_task("pick_place"), registry.load_embodiment("single_ur")
    sim = Simulation(embodiment, task, SimConfig(render=False))
    try:
        record = run_trial(sim, _into_the_table, seed=100000, time_limit_s=6.0, method="expert")
    finally:
        sim.close()
    assert record.interventions, "driving into the table must trigger an intervention"
    assert {e.cause.value for e in record.interventions} == {"collision"}
    assert all("re-homed" in e.remedy for e in record.interventions)
    clean = TrialRecord(method="expert", k=None, seed=1, success=True, credit=1.0, completion_time_s=5.0,
                        interventions=[], decisions=3, ms_per_decision=1.0, deadline_misses=0, detail="", wall_time_s=1.0)
    (group,) = aggregate([record, clean])
    n = len(record.interventions)
    assert group["interventions"] == n
    assert group["interventions_by_cause"] == {"collision": n, "deadlock": 0, "unrecoverable": 0}
    assert group["trials_with_intervention"] == 1
    assert group["interventions_per_trial"]["value"] == pytest.approx(n / 2)
    assert table_row(group)[TABLE_HEADERS.index("Human Interventions")] == f"{n} (collision {n})"


def test_a_rescued_success_is_a_success_but_not_one_without_intervention():
    """The report keeps success and success without intervention apart, each with its Wilson interval."""
    task, embodiment = registry.load_task("pick_place"), registry.load_embodiment("single_ur")
    sim = Simulation(embodiment, task, SimConfig(render=False))
    try:
        rescued = run_trial(sim, _into_the_table, seed=100001, time_limit_s=4.0, method="expert")
    finally:
        sim.close()
    assert rescued.interventions
    rescued.success = True  # as if the task had been finished after the re-home: its interventions stay
    clean = TrialRecord(method="expert", seed=2, success=True, credit=1.0, completion_time_s=5.0, interventions=[],
                        decisions=3)
    failed = TrialRecord(method="expert", seed=3, success=False, credit=0.0, completion_time_s=9.0, interventions=[],
                         decisions=3)
    assert rescued.to_dict()["success_without_intervention"] is False
    assert clean.to_dict()["success_without_intervention"] is True
    (group,) = aggregate([rescued, clean, failed])
    assert group["success"] == wilson_interval(2, 3).to_dict()
    assert group["successes_without_intervention"] == 1
    assert group["success_without_intervention"] == wilson_interval(1, 3).to_dict()
    row = table_row(group)
    assert row[TABLE_HEADERS.index("Success")].startswith("0.67 [")
    assert row[TABLE_HEADERS.index("Success w/o intervention")].startswith("0.33 [")


def test_eval_seeds_must_be_disjoint_from_training_seeds(tmp_path):
    train = training_seeds(DEMO)
    assert train["start"] == 0 and train["stop"] == 200  # the demo dataset: 200 episodes from seed 0
    config = EvalConfig(task="pick_place", embodiment="single_ur", out=str(tmp_path), checkpoint=str(DEMO),
                        trials=4, seed_start=198)
    with pytest.raises(ConfigError, match=r"overlap the training episodes' seeds \[0, 200\).*--seed-start >= 200"):
        run_evaluation(config, progress=False)


def test_bad_configurations_name_the_fix(tmp_path):
    with pytest.raises(ConfigError, match="without a checkpoint"):
        EvalConfig(task="pick_place", embodiment="single_ur", out=str(tmp_path), method="expert", checkpoint="x")
    with pytest.raises(ConfigError, match="k does not apply"):
        EvalConfig(task="pick_place", embodiment="single_ur", out=str(tmp_path), method="reactive", checkpoint="x",
                   ks=(2,))
    with pytest.raises(ConfigError, match="repeats"):
        EvalConfig(task="pick_place", embodiment="single_ur", out=str(tmp_path), checkpoint="x", ks=(2, 2))
    with pytest.raises(ConfigError, match="plan-and-act checkpoint, not the reactive baseline"):
        run_evaluation(EvalConfig(task="pick_place", embodiment="single_ur", out=str(tmp_path), method="reactive",
                                  checkpoint=str(DEMO)), progress=False)
    with pytest.raises(ConfigError, match="no failure mode"):
        run_evaluation(EvalConfig(task="pick_place", embodiment="single_ur", out=str(tmp_path), method="expert",
                                  failure="nope"), progress=False)
    with pytest.raises(ConfigError, match="applies to planning methods"):
        EvalConfig(task="pick_place", embodiment="single_ur", out=str(tmp_path), method="expert", goal_guidance=0.5)
    import shutil

    plain = tmp_path / "no_dropout"  # the demo's weights, recorded as a head that never saw the null token
    shutil.copytree(DEMO, plain)
    record = json.loads((plain / "record.json").read_text())
    record["model"]["goal_dropout"] = 0.0
    (plain / "record.json").write_text(json.dumps(record))
    out = tmp_path / "guided"
    with pytest.raises(ConfigError, match="never saw the null rollout token"):
        run_evaluation(EvalConfig(task="pick_place", embodiment="single_ur", out=str(out), checkpoint=str(plain),
                                  goal_guidance=0.5), progress=False)
    assert not out.exists()  # refused before any trial, nothing written


def test_cli_eval_json_and_typed_errors(tmp_path, capsys):
    from cortex_cli.main import main

    out = tmp_path / "cli"
    code = main(["eval", "--task", "pick_place", "--embodiment", "single_ur", "--baseline", "expert", "--trials", "1",
                 "--time-limit", "2", "--no-videos", "--quiet", "--out", str(out), "--json"])
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["groups"] == json.loads((out / "results.json").read_text())["groups"]
    assert main(["eval", "--task", "pick_place", "--embodiment", "single_ur", "--baseline", "expert", "--k", "2",
                 "--out", str(out)]) == 2
    assert "does not plan" in capsys.readouterr().err
    assert main(["eval", "combine", str(out), "--out", str(tmp_path / "merged")]) == 0
    assert (tmp_path / "merged" / "table.md").read_text() == (out / "table.md").read_text()
