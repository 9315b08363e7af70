"""Broken files handed to the CLI (deploy logs, evaluation results) get one `error:` line naming the file."""

from __future__ import annotations

import json

import pytest

from cli_helpers import run_cli

START = {"type": "start", "embodiment": "single_ur", "task": "pick_place", "k": 2, "tick_s": 1 / 30}


@pytest.mark.parametrize("content, words", [
    (bytes(range(256)) * 4, ("not a UTF-8 text file",)),
    (b"[1, 2, 3]\n", ("JSON list, not an object",)),
    (json.dumps({"type": "start", "k": 2}).encode() + b"\n", ("tick_s",)),
    (json.dumps({**START, "tick_s": "fast"}).encode() + b"\n", ("tick_s",)),
    ((json.dumps(START) + "\n" + json.dumps({"type": "decision", "latency_ms": "slow"}) + "\n").encode(),
     ("latency_ms",)),
    ((json.dumps(START) + "\n" + json.dumps({"type": "decision", "outcome": [1]}) + "\n").encode(), ("outcome",)),
])
def test_deploy_summary_refuses_what_is_not_a_deploy_log(tmp_path, content, words):
    log = tmp_path / "run.jsonl"
    log.write_bytes(content)
    run_cli("deploy", "summary", str(log)).assert_clean(str(log), *words)
    assert log.read_bytes() == content


def test_deploy_summary_still_reads_a_good_log(tmp_path):
    log = tmp_path / "run.jsonl"
    lines = [START, {"type": "decision", "latency_ms": 12.0, "tick": 3, "outcome": "loaded"},
             {"type": "end", "ticks": 30, "success": True}]
    log.write_text("".join(json.dumps(r) + "\n" for r in lines) + '{"type": "deci')  # torn last line
    answer = run_cli("deploy", "summary", str(log), "--json")
    assert answer.code == 0, answer.err
    assert json.loads(answer.out)["decisions"] == 1


TRIAL = {"method": "expert", "k": None, "seed": 1, "success": True, "credit": 1.0, "completion_time_s": 3.0,
         "interventions": [], "decisions": 4, "ms_per_decision": None, "deadline_misses": 0, "detail": "ok",
         "wall_time_s": 1.0}


@pytest.mark.parametrize("content, words", [
    ('{"task": "pick_place", ', ("not valid JSON",)),
    ("[]", ("JSON list",)),
    ('{"task": "pick_place", "embodiment": "single_ur"}', ("trials",)),
    (json.dumps({"task": "pick_place", "embodiment": "single_ur", "trials": [{**TRIAL, "seed": "one"}]}),
     ("trials[0].seed",)),
    (json.dumps({"task": "pick_place", "embodiment": "single_ur", "trials": [{**TRIAL, "interventions": [3]}]}),
     ("interventions",)),
])
def test_eval_combine_refuses_broken_results(tmp_path, content, words):
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.json").write_text(content)
    run_cli("eval", "combine", str(run)).assert_clean("results.json", *words)
    assert (run / "results.json").read_text() == content


def test_eval_combine_reads_good_results(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.json").write_text(json.dumps({"task": "pick_place", "embodiment": "single_ur",
                                                  "trials": [TRIAL, {**TRIAL, "seed": 2, "success": False}]}))
    answer = run_cli("eval", "combine", str(run), "--json")
    assert answer.code == 0, answer.err
    assert json.loads(answer.out)["groups"][0]["successes"] == 1
