"""Aggregation, the Markdown results table and the plots of an evaluation.

Every number shown comes from :func:`aggregate` once: ``results.json``
stores the groups, :func:`markdown_table` formats them (the layout of the
paper's result tables: model, success, completion time, human
interventions, plus trials, credit, and milliseconds per decision), and the
plots draw the same values (success against k, milliseconds per decision
against k, the paper's planning-budget figure). A group is one method at one
k.

Columns:

* **Success**: the fraction of trials the task's outcome calls a success
  (the strict check, held: :mod:`cortex_sdk.sim.success`), Wilson 95 % interval.
* **Success w/o intervention**: the fraction of trials that succeeded with
  no human intervention at all (a rescued trial is a success, not this one),
  Wilson 95 % interval.
* **Credit**: mean fractional credit (the paper's "mean score" for
  pick-and-place, per-operation success for sorting and screws), t interval.
* **Avg. completion time**: mean robot seconds to success over the
  successful trials (t interval); "-" when no trial succeeded.
* **Human interventions**: the total over all trials, by cause.
* **ms / decision**: mean wall milliseconds of one decision (t interval over
  the trials' means).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from cortex_sdk.contract import InterventionCause
from cortex_sdk.errors import ConfigError
from cortex_sdk.evaluation.records import TrialRecord, count_causes
from cortex_sdk.evaluation.stats import Estimate, mean_interval, wilson_interval

METHOD_LABELS = {"cortex": "Cortex", "cortex_random_select": "Cortex, random candidate", "reactive": "Reactive baseline",
                 "expert": "Scripted expert"}
DIGITS = {"success": 2, "success_without_intervention": 2, "credit": 2, "completion_time_s": 1, "ms_per_decision": 1}
"""Decimal places of each quantity in the table (JSON keeps 4)."""
TABLE_HEADERS = ("Model", "Trials", "Success", "Success w/o intervention", "Credit", "Avg. Completion Time",
                 "Human Interventions", "ms / decision")


def group_label(method: str, k: int | None) -> str:
    base = METHOD_LABELS.get(method, method)
    return base if k is None else f"{base} (k={k})"


def aggregate(trials: list[TrialRecord]) -> list[dict[str, Any]]:
    """One summary per (method, k), in the order the groups first appear."""
    keys: list[tuple[str, int | None]] = []
    for t in trials:
        if (t.method, t.k) not in keys:
            keys.append((t.method, t.k))
    groups = []
    for method, k in keys:
        ts = [t for t in trials if t.method == method and t.k == k]
        wins = [t for t in ts if t.success]
        clean = [t for t in ts if t.success_without_intervention]
        ms = [t.ms_per_decision for t in ts if t.ms_per_decision is not None]
        events = [e for t in ts for e in t.interventions]
        groups.append({
            "label": group_label(method, k), "method": method, "k": k, "trials": len(ts),
            "seeds": [t.seed for t in ts],
            "successes": len(wins),
            "success": wilson_interval(len(wins), len(ts)).to_dict(),
            "successes_without_intervention": len(clean),
            "success_without_intervention": wilson_interval(len(clean), len(ts)).to_dict(),
            "credit": mean_interval([t.credit for t in ts], bounds=(0.0, 1.0)).to_dict(),
            "completion_time_s": mean_interval([t.completion_time_s for t in wins], bounds=(0.0, math.inf)).to_dict(),
            "completion_time_all_s": mean_interval([t.completion_time_s for t in ts], bounds=(0.0, math.inf)).to_dict(),
            "interventions": len(events),
            "interventions_by_cause": count_causes(events),
            "interventions_per_trial": mean_interval([len(t.interventions) for t in ts], bounds=(0.0, math.inf)).to_dict(),
            "trials_with_intervention": sum(1 for t in ts if t.interventions),
            "faults": sum(1 for t in ts if t.fault),  # simulation faults: the simulator broke, not the method
            "ms_per_decision": mean_interval(ms, bounds=(0.0, math.inf)).to_dict(),
            "decisions": sum(t.decisions for t in ts),
            "deadline_misses": sum(t.deadline_misses for t in ts),
            "failed_videos": [t.video for t in ts if t.video],
            "estimate_near_xy_cm": _pooled_mean(ts, "near_samples", "near_xy_cm"),
        })
    return groups


def _pooled_mean(trials: list[TrialRecord], count: str, field: str) -> float | None:
    """The mean of an estimate-error statistic over every decision of ``trials`` (each trial's mean weighted by
    its ``count``); None where no trial logged one (no estimator)."""
    parts = [(t.estimate_error[count], t.estimate_error[field]["mean"]) for t in trials
             if t.estimate_error and t.estimate_error.get(count) and t.estimate_error[field]["mean"] is not None]
    total = sum(n for n, _ in parts)
    return round(sum(n * m for n, m in parts) / total, 3) if total else None


def _fmt(est: dict[str, Any], digits: int, unit: str = "") -> str:
    if est["value"] is None:
        return "-"
    text = f"{est['value']:.{digits}f}{unit}"
    if est["low"] is not None:
        text += f" [{est['low']:.{digits}f}, {est['high']:.{digits}f}]"
    return text


def _causes(group: dict[str, Any]) -> str:
    parts = [f"{c} {n}" for c, n in group["interventions_by_cause"].items() if n]
    return f"{group['interventions']}" + (f" ({', '.join(parts)})" if parts else "")


def table_row(group: dict[str, Any]) -> list[str]:
    return [group["label"], str(group["trials"]),
            _fmt(group["success"], DIGITS["success"]),
            _fmt(group["success_without_intervention"], DIGITS["success_without_intervention"]),
            _fmt(group["credit"], DIGITS["credit"]),
            _fmt(group["completion_time_s"], DIGITS["completion_time_s"], " s"), _causes(group),
            _fmt(group["ms_per_decision"], DIGITS["ms_per_decision"])]


def markdown_table(groups: list[dict[str, Any]]) -> str:
    """The groups as a Markdown table (module docstring), 95 % intervals in brackets."""
    lines = ["| " + " | ".join(TABLE_HEADERS) + " |", "|" + "|".join(["---"] * len(TABLE_HEADERS)) + "|"]
    lines += ["| " + " | ".join(table_row(g)) + " |" for g in groups]
    return "\n".join(lines) + "\n"


def _sweeps(groups: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Each planning method's groups in order of k (one line per method in the plots)."""
    out: dict[str, list[dict[str, Any]]] = {}
    for g in sorted([g for g in groups if g["k"] is not None], key=lambda g: g["k"]):
        out.setdefault(g["method"], []).append(g)
    return out


def _errorbar(ax, xs, ests, label, **kw):
    ys = [e["value"] for e in ests]
    lo = [0.0 if e["low"] is None else e["value"] - e["low"] for e in ests]
    hi = [0.0 if e["high"] is None else e["high"] - e["value"] for e in ests]
    return ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=label, **kw)


def plot_success_vs_k(groups: list[dict[str, Any]], task: str = ""):
    """Success rate (Wilson 95 %) and mean credit against k; non-planning methods as horizontal lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for method, sweep in _sweeps(groups).items():
        xs, name = [g["k"] for g in sweep], METHOD_LABELS.get(method, method)
        _errorbar(ax, xs, [g["success"] for g in sweep], f"{name} success")
        ax.plot(xs, [g["credit"]["value"] for g in sweep], "s--", label=f"{name} credit")
        ax.set_xscale("log", base=2)
        ax.set_xticks(xs, [str(x) for x in xs])
    for g in groups:
        if g["k"] is None:
            ax.axhline(g["success"]["value"], linestyle=":", color="gray" if g["method"] == "expert" else "red",
                       label=f"{g['label']} success")
    ax.set_xlabel("planning budget k (candidate futures per decision)")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title(f"{task}: success against k" if task else "success against k")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_ms_vs_k(groups: list[dict[str, Any]], task: str = ""):
    """Milliseconds per decision (mean, t 95 %) against k."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for method, sweep in _sweeps(groups).items():
        sweep = [g for g in sweep if g["ms_per_decision"]["value"] is not None]
        if not sweep:
            continue
        xs = [g["k"] for g in sweep]
        _errorbar(ax, xs, [g["ms_per_decision"] for g in sweep], METHOD_LABELS.get(method, method))
        ax.set_xscale("log", base=2)
        ax.set_xticks(xs, [str(x) for x in xs])
    for g in groups:
        if g["k"] is None and g["ms_per_decision"]["value"] is not None:
            ax.axhline(g["ms_per_decision"]["value"], linestyle=":",
                       color="gray" if g["method"] == "expert" else "red", label=g["label"])
    ax.axhline(1e3 / 30, linestyle="--", color="black", alpha=0.4, label="one 30 Hz tick (33.3 ms)")
    ax.set_xlabel("planning budget k (candidate futures per decision)")
    ax.set_ylabel("ms per decision")
    ax.set_title(f"{task}: time per decision against k" if task else "time per decision against k")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


PLOTS = {"success_vs_k.png": plot_success_vs_k, "ms_per_decision_vs_k.png": plot_ms_vs_k}


def write_outputs(meta: dict[str, Any], trials: list[TrialRecord], out: str | Path) -> dict[str, Any]:
    """``results.json`` (meta, per-trial records, groups), ``table.md`` and the plots under ``out``."""
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    groups = aggregate(trials)
    results = {**meta, "causes": [c.value for c in InterventionCause], "groups": groups,
               "trials": [t.to_dict() for t in trials],
               "files": {"table": "table.md", "plots": list(PLOTS)}}
    (out / "results.json").write_text(json.dumps(results, indent=2, default=str) + "\n")
    (out / "table.md").write_text(markdown_table(groups))
    for name, plot in PLOTS.items():
        fig = plot(groups, meta.get("task", ""))
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
    return results


def load_results(path: str | Path) -> dict[str, Any]:
    """``results.json`` of an evaluation (its directory or the file), checked so that a broken file is one
    :class:`ConfigError` naming it, not a traceback from the regrouping."""
    path = Path(path)
    file = path / "results.json" if path.is_dir() else path
    if not file.is_file():
        raise ConfigError(f"no evaluation results at {file}; run `cortex eval ... --out {path}` first")
    try:
        results = json.loads(file.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise ConfigError(f"{file} is not valid JSON ({_first_line(exc)}); rerun `cortex eval ... --out {path}`") from None
    check_results(results, file)
    return results


def _first_line(exc: Exception) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


_TRIAL_FIELDS: dict[str, tuple[type, ...]] = {
    "method": (str,), "seed": (int,), "success": (bool,), "credit": (int, float), "completion_time_s": (int, float),
    "interventions": (list,), "decisions": (int,), "deadline_misses": (int,), "detail": (str,),
    "wall_time_s": (int, float),
}
_OPTIONAL_TRIAL_FIELDS: dict[str, tuple[type, ...]] = {
    "k": (int,), "ms_per_decision": (int, float), "video": (str,), "log": (str,),
}


def _check_trial(trial: Any, file: Path, index: int) -> None:
    where = f"{file}: trials[{index}]"
    if not isinstance(trial, dict):
        raise ConfigError(f"{where} is a {type(trial).__name__}, not an object; rerun the evaluation")
    for name, kinds in (*_TRIAL_FIELDS.items(), *_OPTIONAL_TRIAL_FIELDS.items()):
        value = trial.get(name)
        if value is None and name in _OPTIONAL_TRIAL_FIELDS:
            continue
        numeric = kinds != (str,) and kinds != (list,) and kinds != (bool,)
        if not isinstance(value, kinds) or (numeric and isinstance(value, bool)) or (
                isinstance(value, float) and not math.isfinite(value)):
            raise ConfigError(f"{where}.{name} = {value!r} is not a valid {'/'.join(k.__name__ for k in kinds)}; "
                              "the results file is corrupt, rerun the evaluation")
    causes = {c.value for c in InterventionCause}
    if not all(isinstance(e, dict) and e.get("cause") in causes for e in trial["interventions"]):
        raise ConfigError(f"{where}.interventions must be objects whose 'cause' is one of {', '.join(sorted(causes))}; "
                          "rerun the evaluation")


def check_results(results: Any, file: Path) -> None:
    """Raise :class:`ConfigError` unless ``results`` has a task, an embodiment and well-formed trials."""
    if not isinstance(results, dict):
        raise ConfigError(f"{file} holds a JSON {type(results).__name__}, not an evaluation's results object; "
                          "rerun `cortex eval`")
    for key in ("task", "embodiment"):
        if not isinstance(results.get(key), str):
            raise ConfigError(f"{file} lacks a {key!r} string (found {results.get(key)!r}); rerun `cortex eval`")
    if not isinstance(results.get("trials"), list):
        raise ConfigError(f"{file} lacks its 'trials' list; rerun `cortex eval`")
    for index, trial in enumerate(results["trials"]):
        _check_trial(trial, file, index)


def combine(paths: list[str | Path], out: str | Path | None = None) -> dict[str, Any]:
    """Merge several evaluations of one task and embodiment (e.g. Cortex, reactive, expert) into one set of groups.

    Regroups from the per-trial records, so the merged table and plots are
    computed exactly as a single run's; writes them under ``out`` when given.
    """
    runs = [load_results(p) for p in paths]
    if not runs:
        raise ConfigError("combine needs at least one evaluation directory")
    where = {(r["task"], r["embodiment"]) for r in runs}
    if len(where) != 1:
        raise ConfigError(f"cannot combine evaluations of different tasks/embodiments: {sorted(where)}")
    # Robustness variation is its own axis: rates under different levels do not share a table.
    levels = {str(p): r.get("config", {}).get("randomize", "none") for p, r in zip(paths, runs)}
    if len(set(levels.values())) != 1:
        raise ConfigError(f"cannot combine evaluations under different --randomize levels {levels}; "
                          "combine the runs of one level at a time")
    trials = [TrialRecord.from_dict(t) for r in runs for t in r["trials"]]
    task, embodiment = next(iter(where))
    meta = {"task": task, "embodiment": embodiment, "method": "combined", "sources": [str(p) for p in paths],
            "randomize": next(iter(levels.values()))}
    if out is not None:
        return write_outputs(meta, trials, out)
    return {**meta, "groups": aggregate(trials), "trials": [t.to_dict() for t in trials]}


RESULT_METHODS = ("cortex", "reactive", "cortex_state", "reactive_state", "cortex_random_select", "expert",
                  "lerobot_act", "lerobot_diffusion")
"""Method names of a results twin (DESIGN.md section 9)."""


def results_twin(sources: dict[str, str | Path], train_seeds: list[int] | None = None) -> dict[str, Any]:
    """The machine-readable twin of a report, ``docs/results/<task>.json`` (DESIGN.md section 9).

    ``sources`` maps a method name of :data:`RESULT_METHODS` to an evaluation directory (``cortex eval --out``);
    success is counted on the strict check, and success without intervention beside it. ``train_seeds``
    spans every method's training seeds (each method also records its own); the evaluation seeds must
    lie outside it, which ``cortex eval`` enforces per checkpoint.
    """
    unknown = sorted(set(sources) - set(RESULT_METHODS))
    if unknown:
        raise ConfigError(f"results twin: unknown method names {unknown}; use {list(RESULT_METHODS)}")
    runs = {name: load_results(path) for name, path in sources.items()}
    where = {(r["task"], r["embodiment"]) for r in runs.values()}
    if len(where) != 1:
        raise ConfigError(f"results twin: the evaluations cover different tasks/embodiments {sorted(where)}")
    task, embodiment = next(iter(where))
    methods, codes, eval_seeds = {}, set(), set()
    for name, run in runs.items():
        trials = [TrialRecord.from_dict(t) for t in run["trials"]]
        if not trials:
            raise ConfigError(f"results twin: the {name} evaluation {sources[name]} holds no trials; rerun it")
        code = run.get("code") or {}
        codes.add(code.get("commit", "")[:7] + ("+uncommitted" if code.get("uncommitted") else "")
                  if isinstance(code, dict) else str(code))
        eval_seeds.update(t.seed for t in trials)
        clean = sum(1 for t in trials if t.success_without_intervention)
        ms = [t.ms_per_decision for t in trials if t.ms_per_decision is not None]
        interval = wilson_interval(sum(t.success for t in trials), len(trials)).to_dict()
        clean_interval = wilson_interval(clean, len(trials)).to_dict()
        methods[name] = {
            "trials": len(trials), "success": interval["value"], "success_ci": [interval["low"], interval["high"]],
            "success_without_intervention": clean_interval["value"],
            "success_without_intervention_ci": [clean_interval["low"], clean_interval["high"]],
            "credit": round(float(np.mean([t.credit for t in trials])), 4),
            "interventions": sum(len(t.interventions) for t in trials),
            "ms_per_decision": round(float(np.mean(ms)), 2) if ms else None,
            "source": str(sources[name]), "seeds": [min(t.seed for t in trials), max(t.seed for t in trials) + 1],
            "checkpoint": run.get("checkpoint"),
            "train_seeds": ([run["training_seeds"]["start"], run["training_seeds"]["stop"]]
                            if (run.get("training_seeds") or {}).get("start") is not None else None),
        }
    if train_seeds is None:  # every method's training seeds, [start, stop) ranges
        ranges = sorted({tuple(m["train_seeds"]) for m in methods.values() if m["train_seeds"]})
        train_seeds = [min(r[0] for r in ranges), max(r[1] for r in ranges)] if ranges else None
    return {"task": task, "embodiment": embodiment, "code": sorted(c for c in codes if c),
            "train_seeds": train_seeds, "eval_seeds": [min(eval_seeds), max(eval_seeds) + 1], "methods": methods}
