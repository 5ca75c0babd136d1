"""The study's analysis: Welch t-tests, Wilcoxon and sign tests of the logs a study
wrote (rsajax.human.study_protocol), its report and figures, and a synthetic study with
planted effects to check the analysis against.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from rsajax.human.study_protocol import (
    ABSOLUTE_ITEMS,
    COMPARATIVE_ITEMS,
    CONDITIONS,
    TASK_TITLES,
    Participant,
    assignment,
    make_plan,
    read_jsonl,
)

__all__ = ["analyze", "synthesize"]


# ----------------------------------------------------------------------------- analysis


def _welch(x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """Welch's t-test (scipy.stats.ttest_ind, equal_var=False); undefined when both groups
    have zero variance (reported as NaN)."""

    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 2 or len(y) < 2 or (np.var(x) == 0 and np.var(y) == 0):
        return {"t": math.nan, "p": math.nan, "df": math.nan}
    r = stats.ttest_ind(x, y, equal_var=False)
    return {"t": float(r.statistic), "p": float(r.pvalue), "df": float(r.df)}


def _wilcoxon(x: Sequence[float], y: Sequence[float]) -> dict[str, float]:

    d = np.asarray(x, float) - np.asarray(y, float)
    if len(d) == 0 or np.all(d == 0):
        return {"statistic": math.nan, "p": math.nan, "n": int(len(d))}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r = stats.wilcoxon(x, y)
    return {"statistic": float(r.statistic), "p": float(r.pvalue), "n": int(len(d))}


def _sign_test(prefs: Sequence[float]) -> dict[str, float]:

    prefs = np.asarray(prefs, float)
    k, n = int(np.sum(prefs > 0)), int(np.sum(prefs != 0))
    p = float(stats.binomtest(k, n, 0.5).pvalue) if n > 0 else math.nan
    return {"prefer_learned": k, "prefer_placebo": n - k, "ties": int(len(prefs) - n), "p": p}


def load_study(folder: str | Path) -> tuple[list[dict], list[dict]]:
    """All participants' (episode records, questionnaire records) under `folder`."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"study folder {folder} does not exist")
    episodes, answers = [], []
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
        episodes += read_jsonl(sub / "episodes.jsonl")
        answers += read_jsonl(sub / "questionnaire.jsonl")
    if not episodes:
        raise ValueError(f"{folder}: no episodes.jsonl records in any participant folder")
    return episodes, answers


def comparative_preference(record: dict) -> int:
    """Comparative answer -> preference for the learned copilot in -2..2 (> 0: learned)."""
    r = int(record["response"])
    toward_a = 3 - r  # +2 = "Copilot A, clearly"
    return toward_a if record["condition_A"] == "learned" else -toward_a


def analyze(folder: str | Path, out: str | Path | None = None) -> dict[str, Any]:
    """Rates, Welch t-tests per participant, questionnaire tests; writes report.md + PNGs."""
    folder = Path(folder)
    episodes, answers = load_study(folder)
    out = Path(out) if out is not None else folder
    out.mkdir(parents=True, exist_ok=True)
    scored = [e for e in episodes if e.get("scored")]
    tasks = sorted({e["task"] for e in scored})
    participants = sorted({e["participant"] for e in scored})

    per_participant = []
    for task in tasks:
        for pid in participants:
            groups = {
                c: [
                    e
                    for e in scored
                    if e["task"] == task and e["participant"] == pid and e["condition"] == c
                ]
                for c in CONDITIONS
            }
            if not all(groups.values()):
                continue
            row: dict[str, Any] = {"task": task, "participant": pid}
            for c in CONDITIONS:
                s = np.array([e["success"] for e in groups[c]], float)
                k = np.array([e["crash"] for e in groups[c]], float)
                row[c] = {
                    "n": len(s),
                    "success_rate": float(s.mean()),
                    "crash_rate": float(k.mean()),
                    "mean_return": float(np.mean([e["return"] for e in groups[c]])),
                }
            for outcome in ("success", "crash"):
                row[f"welch_{outcome}"] = _welch(
                    [e[outcome] for e in groups["learned"]],
                    [e[outcome] for e in groups["placebo"]],
                )
            per_participant.append(row)

    absolute = []
    for task in tasks:
        for item, _ in ABSOLUTE_ITEMS:
            pairs = []
            for pid in participants:
                resp = {
                    a["condition"]: a["response"]
                    for a in answers
                    if a["participant"] == pid
                    and a["task"] == task
                    and a["kind"] == "absolute"
                    and a["item"] == item
                }
                if all(c in resp for c in CONDITIONS):
                    pairs.append((resp["learned"], resp["placebo"]))
            if not pairs:
                continue
            lx, px = [p[0] for p in pairs], [p[1] for p in pairs]
            absolute.append(
                {
                    "task": task,
                    "item": item,
                    "n": len(pairs),
                    "learned_mean": float(np.mean(lx)),
                    "placebo_mean": float(np.mean(px)),
                    "learned_sem": _sem(lx),
                    "placebo_sem": _sem(px),
                    "wilcoxon": _wilcoxon(lx, px),
                }
            )
    comparative = []
    for task in tasks:
        for item, _ in COMPARATIVE_ITEMS:
            prefs = [
                comparative_preference(a)
                for a in answers
                if a["task"] == task and a["kind"] == "comparative" and a["item"] == item
            ]
            if not prefs:
                continue
            comparative.append(
                {
                    "task": task,
                    "item": item,
                    "n": len(prefs),
                    "mean_preference": float(np.mean(prefs)),
                    "sign_test": _sign_test(prefs),
                }
            )
    synthetic = sorted(
        sub.name
        for sub in folder.iterdir()
        if (sub / "assignment.json").exists()
        and json.loads((sub / "assignment.json").read_text()).get("synthetic")
    )
    results = {
        "participants": participants,
        "tasks": tasks,
        "synthetic": synthetic,
        "per_participant": per_participant,
        "absolute": absolute,
        "comparative": comparative,
    }
    (out / "results.json").write_text(json.dumps(results, indent=2, allow_nan=True))
    _figures(results, out)
    (out / "report.md").write_text(_report(results, folder))
    return results


def _sem(x: Sequence[float]) -> float:
    x = np.asarray(x, float)
    return float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0


def _fmt(v: float, digits: int = 3) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def _report(res: dict[str, Any], folder: Path) -> str:
    warning = (
        [f"**Synthetic data** (made by `rsajax.study synth`): {', '.join(res['synthetic'])}", ""]
        if res["synthetic"]
        else []
    )
    lines = [
        f"# User study results ({folder})",
        "",
        *warning,
        f"{len(res['participants'])} participants; tasks: {', '.join(res['tasks'])}. "
        "Scored blocks only. Welch t-tests compare the learned copilot's per-episode "
        "0/1 outcomes with the placebo's (n/a: both groups constant).",
        "",
        "## Success and crash rates per participant (Figure 5)",
        "",
        "![outcomes](fig5_outcomes.png)",
        "",
        "| task | participant | success learned | success placebo | t | p | "
        "crash learned | crash placebo | t | p |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["per_participant"]:
        ws, wc = r["welch_success"], r["welch_crash"]
        lines.append(
            f"| {r['task']} | {r['participant']} | {r['learned']['success_rate']:.2f} | "
            f"{r['placebo']['success_rate']:.2f} | {_fmt(ws['t'], 2)} | {_fmt(ws['p'])} | "
            f"{r['learned']['crash_rate']:.2f} | {r['placebo']['crash_rate']:.2f} | "
            f"{_fmt(wc['t'], 2)} | {_fmt(wc['p'])} |"
        )
    lines += [
        "",
        "## Questionnaire (Figure 6)",
        "",
        "![questionnaire](fig6_questionnaire.png)",
        "",
        "Absolute statements (1 strongly disagree .. 5 strongly agree); Wilcoxon "
        "signed-rank test of learned vs placebo across participants.",
        "",
        "| task | statement | n | learned mean | placebo mean | W | p |",
        "|---|---|---|---|---|---|---|",
    ]
    for a in res["absolute"]:
        w = a["wilcoxon"]
        lines.append(
            f"| {a['task']} | {a['item']} | {a['n']} | {a['learned_mean']:.2f} | "
            f"{a['placebo_mean']:.2f} | {_fmt(w['statistic'], 1)} | {_fmt(w['p'])} |"
        )
    lines += [
        "",
        "Comparative statements: preference for the learned copilot in -2..2 "
        "(answers re-coded from the A/B scale); two-sided sign test (binomial, p = 0.5, "
        "ties dropped).",
        "",
        "| task | statement | n | mean preference | prefer learned | prefer placebo | ties | p |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in res["comparative"]:
        s = c["sign_test"]
        lines.append(
            f"| {c['task']} | {c['item']} | {c['n']} | {c['mean_preference']:+.2f} | "
            f"{s['prefer_learned']} | {s['prefer_placebo']} | {s['ties']} | "
            f"{_fmt(s['p'])} |"
        )
    return "\n".join(lines) + "\n"


def _figures(res: dict[str, Any], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"learned": "#2b7bba", "placebo": "#bbbbbb"}
    tasks = res["tasks"]
    fig, axes = plt.subplots(2, len(tasks), figsize=(5.5 * len(tasks), 6), squeeze=False)
    for j, task in enumerate(tasks):
        rows = [r for r in res["per_participant"] if r["task"] == task]
        x = np.arange(len(rows))
        for i, metric in enumerate(("success_rate", "crash_rate")):
            ax = axes[i, j]
            for k, c in enumerate(CONDITIONS):
                ax.bar(
                    x + (k - 0.5) * 0.38,
                    [r[c][metric] for r in rows],
                    0.38,
                    color=colors[c],
                    label="copilot" if c == "learned" else "placebo (a_r = 0)",
                )
            ax.set_xticks(x, [r["participant"] for r in rows], rotation=45, fontsize=8)
            ax.set_ylim(0, 1)
            ax.set_ylabel(metric.replace("_", " "))
            ax.set_title(f"{TASK_TITLES.get(task, task)}: {metric.split('_')[0]}")
            if i == 0 and j == 0:
                ax.legend(fontsize=8)
    if res["synthetic"]:
        fig.suptitle("SYNTHETIC DATA (rsajax.study synth)", color="red")
    fig.tight_layout()
    fig.savefig(out / "fig5_outcomes.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(2, len(tasks), figsize=(5.5 * len(tasks), 7), squeeze=False)
    for j, task in enumerate(tasks):
        ab = [a for a in res["absolute"] if a["task"] == task]
        ax = axes[0, j]
        x = np.arange(len(ab))
        for k, c in enumerate(CONDITIONS):
            ax.bar(
                x + (k - 0.5) * 0.38,
                [a[f"{c}_mean"] for a in ab],
                0.38,
                yerr=[a[f"{c}_sem"] for a in ab],
                color=colors[c],
                capsize=3,
                label="copilot" if c == "learned" else "placebo",
            )
        ax.set_xticks(x, [a["item"] for a in ab], rotation=30, fontsize=8)
        ax.set_ylim(1, 5)
        ax.set_ylabel("mean answer (1-5)")
        ax.set_title(f"{TASK_TITLES.get(task, task)}: absolute statements")
        ax.legend(fontsize=8)
        co = [c for c in res["comparative"] if c["task"] == task]
        ax = axes[1, j]
        x = np.arange(len(co))
        ax.bar(x, [c["mean_preference"] for c in co], 0.6, color=colors["learned"])
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(x, [c["item"] for c in co], rotation=30, fontsize=8)
        ax.set_ylim(-2, 2)
        ax.set_ylabel("preference for the copilot (-2..2)")
        ax.set_title(f"{TASK_TITLES.get(task, task)}: comparative statements")
    if res["synthetic"]:
        fig.suptitle("SYNTHETIC DATA (rsajax.study synth)", color="red")
    fig.tight_layout()
    fig.savefig(out / "fig6_questionnaire.png", dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------- synthetic


def synthesize(
    out: str | Path,
    n_participants: int = 8,
    tasks: Sequence[str] = ("lunar_lander", "drone_reacher"),
    success: dict[str, float] | None = None,
    crash: dict[str, float] | None = None,
    likert_shift: float = 1.0,
    episodes: int = 20,
    seed: int = 0,
) -> None:
    """A synthetic study with planted effects, written through the same log code.

    Per episode: success ~ Bernoulli(success[condition]); otherwise crash with probability
    crash[condition] / (1 - success[condition]). Absolute answers: round(3 + shift/2 + noise)
    for the learned copilot and round(3 - shift/2 + noise) for the placebo, clipped to 1..5;
    comparative answers lean toward the learned copilot by `likert_shift`.
    """
    success = success or {"learned": 0.7, "placebo": 0.3}
    crash = crash or {"learned": 0.2, "placebo": 0.6}
    rng = np.random.default_rng(seed)
    out = Path(out)
    for i in range(1, n_participants + 1):
        pid = f"S{i:02d}"
        assign = assignment(pid, tasks)
        person = Participant(out, pid, assign, {"synthetic": True})
        for block in make_plan(assign, 10, episodes):
            if not block.scored:
                continue
            ps, pc = success[block.condition], crash[block.condition]
            for e in range(block.n_episodes):
                u = rng.random()
                ok, bad = u < ps, ps <= u < ps + pc
                person.log_episode(
                    {
                        "task": block.task,
                        "block": block.name,
                        "label": block.copilot_label,
                        "condition": block.condition,
                        "scored": True,
                        "episode": e,
                        "success": bool(ok),
                        "crash": bool(bad),
                        "timeout": not (ok or bad),
                        "return": float(100 * ok - 100 * bad),
                        "steps": 300,
                    }
                )
            sign = 1 if block.condition == "learned" else -1
            for item, _ in ABSOLUTE_ITEMS:
                r = int(np.clip(np.rint(3 + sign * likert_shift / 2 + rng.normal(0, 0.7)), 1, 5))
                person.log_answer(
                    {
                        "task": block.task,
                        "block": block.name,
                        "kind": "absolute",
                        "item": item,
                        "label": block.copilot_label,
                        "condition": block.condition,
                        "response": r,
                    }
                )
            if block.copilot_label == "B":
                ca = assign["labels"][block.task]["A"]
                for item, _ in COMPARATIVE_ITEMS:
                    pref = int(np.clip(np.rint(likert_shift + rng.normal(0, 0.8)), -2, 2))
                    r = 3 - pref if ca == "learned" else 3 + pref
                    person.log_answer(
                        {
                            "task": block.task,
                            "block": "comparative",
                            "kind": "comparative",
                            "item": item,
                            "condition_A": ca,
                            "condition_B": assign["labels"][block.task]["B"],
                            "response": r,
                        }
                    )
