"""`python -m rsajax.study`: the paper's blinded user study, and its analysis.

    python -m rsajax.study run --participant P01 --out study/ --copilot RUN_OR_PT \
        [--tasks lunar_lander,drone_reacher] [--extra-practice ask|yes|no] \
        [--questions window|terminal]
    python -m rsajax.study analyze study/            # -> study/report.md + PNG figures
    python -m rsajax.study synth study_demo/          # a synthetic study with planted effects

Protocol (spec-training.md, "Human evaluation protocol"), per task:
  practice alone 10 episodes (optionally 10 more), practice with the copilot 10 (optionally
  10 more), then 20 scored episodes with each of two copilots, the learned one and a
  placebo (a_r = 0), shown only as "Copilot A" (flown first) and "Copilot B" (second).
  After each scored block: 5 absolute statements about that copilot; after both: 5
  comparative ones. Five-point Likert answers (keys 1-5).

Counterbalancing (deterministic from the participant id, so a crashed session resumes
with the same assignment): n = the integer formed by the id's digits ("P07" -> 7; an id
without digits uses the first 8 hex digits of its SHA-256). With k tasks, the task order is
the permutation number (n // 2) mod k! of the tasks in itertools.permutations order; in the
task at position j, the learned copilot is "A" (flown first) when (n + j) is even, else
the placebo is. With two tasks, every 4 consecutive participant numbers cover both task
orders twice and give each task learned-first and placebo-first twice; each participant
sees both copilot orders.

Blinding: the participant sees the block's label ("Practice alone", "Practice with the
copilot", "Copilot A", "Copilot B") and nothing else about it; the placebo runs the same
compiled step with the residual multiplied out (`Stepper.residual_gain = 0`), so even the
frame timing matches. The hidden identity is written only to the logs.

Files per participant, all append-only JSON Lines, flushed and fsync'd per record:
  DIR/<id>/assignment.json   the counterbalanced assignment (written once)
  DIR/<id>/episodes.jsonl    one record per finished episode (with the hidden condition)
  DIR/<id>/questionnaire.jsonl  one record per answered statement
  DIR/<id>/events.jsonl      session start/end, extra-practice decisions
Re-running `run` with the same id resumes: finished blocks and answered statements are
skipped, a partly flown block continues with its remaining episodes.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import hashlib
import itertools
import json
import math
import os
import re
import sys
import warnings
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "CONDITIONS",
    "ABSOLUTE_ITEMS",
    "COMPARATIVE_ITEMS",
    "ABSOLUTE_SCALE",
    "COMPARATIVE_SCALE",
    "participant_number",
    "assignment",
    "Block",
    "make_plan",
    "append_jsonl",
    "read_jsonl",
    "WindowAsker",
    "TerminalAsker",
    "run_study",
    "analyze",
    "synthesize",
    "main",
]

CONDITIONS = ("learned", "placebo")
TASK_TITLES = {
    "lunar_lander": "Lunar Lander",
    "lunar_reacher": "Lunar Reacher",
    "drone_reacher": "Drone Reacher",
}

# (key, statement). Absolute statements name the copilot by its label only.
ABSOLUTE_ITEMS: tuple[tuple[str, str], ...] = (
    ("helpful", "Copilot {label} was helpful."),
    ("responsive", "Copilot {label} was responsive."),
    ("trustworthy", "Copilot {label} was trustworthy."),
    ("collaborated", "Copilot {label} and I collaborated well."),
    ("consistent", "Copilot {label} performed consistently."),
)
COMPARATIVE_ITEMS: tuple[tuple[str, str], ...] = (
    ("easier_task", "Which copilot made the task easier?"),
    ("easier_to_learn", "Which copilot was easier to learn?"),
    ("more_helpful", "Which copilot was more helpful?"),
    ("preferred", "Which copilot did you prefer?"),
    ("trusted_more", "Which copilot did you trust more?"),
)
ABSOLUTE_SCALE = {
    1: "strongly disagree",
    2: "disagree",
    3: "neither agree nor disagree",
    4: "agree",
    5: "strongly agree",
}
COMPARATIVE_SCALE = {
    1: "Copilot A, clearly",
    2: "Copilot A, slightly",
    3: "no difference",
    4: "Copilot B, slightly",
    5: "Copilot B, clearly",
}


# ----------------------------------------------------------------------------- assignment


def participant_number(participant: str) -> int:
    """The integer that counterbalancing uses: the id's digits, else a SHA-256 prefix."""
    if not participant or not re.fullmatch(r"[A-Za-z0-9_.-]+", participant):
        raise ValueError(
            f"participant id {participant!r} must be non-empty letters, digits, '_', '-', '.'"
        )
    digits = "".join(ch for ch in participant if ch.isdigit())
    if digits:
        return int(digits)
    return int(hashlib.sha256(participant.encode()).hexdigest()[:8], 16)


def assignment(participant: str, tasks: Sequence[str]) -> dict[str, Any]:
    """Task order and, per task, which condition is "A" (flown first) and which "B"."""
    tasks = tuple(tasks)
    if len(set(tasks)) != len(tasks) or not tasks:
        raise ValueError(f"tasks must be distinct and non-empty, got {tasks}")
    n = participant_number(participant)
    perms = list(itertools.permutations(tasks))
    order = perms[(n // 2) % len(perms)]
    labels = {}
    for j, task in enumerate(order):
        first = "learned" if (n + j) % 2 == 0 else "placebo"
        second = "placebo" if first == "learned" else "learned"
        labels[task] = {"A": first, "B": second}
    return {"participant": participant, "number": n, "task_order": list(order), "labels": labels}


@dataclasses.dataclass(frozen=True)
class Block:
    task: str
    name: str  # practice_alone, practice_alone_extra, practice_copilot, ..., scored_A, scored_B
    n_episodes: int
    condition: str  # "none" (alone), "learned" or "placebo" (hidden)
    label: str  # what the participant is shown
    scored: bool
    optional: bool = False  # flown only if the participant asks for it

    @property
    def copilot_label(self) -> str | None:
        return self.name[-1] if self.scored else None


def make_plan(
    assign: dict[str, Any], practice_episodes: int = 10, scored_episodes: int = 20
) -> list[Block]:
    plan = []
    for task in assign["task_order"]:
        p, s = practice_episodes, scored_episodes
        plan += [
            Block(task, "practice_alone", p, "none", "Practice alone", False),
            Block(task, "practice_alone_extra", p, "none", "Practice alone", False, True),
            Block(task, "practice_copilot", p, "learned", "Practice with the copilot", False),
            Block(
                task,
                "practice_copilot_extra",
                p,
                "learned",
                "Practice with the copilot",
                False,
                True,
            ),
        ]
        for label in ("A", "B"):
            cond = assign["labels"][task][label]
            plan.append(Block(task, f"scored_{label}", s, cond, f"Copilot {label}", True))
    return plan


# ----------------------------------------------------------------------------- logs


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="milliseconds")


def append_jsonl(path: str | Path, record: dict[str, Any]) -> None:
    """Append one JSON record as a line; flush and fsync before returning."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps(record, sort_keys=True) + "\n"
    with open(path, "a+b") as f:
        end = f.seek(0, os.SEEK_END)
        if end:
            f.seek(end - 1)
            if f.read(1) != b"\n":
                # the last record was cut short by a crash (never acknowledged): drop it,
                # or this record would be glued to it and the log unreadable mid-file
                f.seek(0)
                data = f.read()
                f.truncate(data.rfind(b"\n") + 1)
        f.write(line.encode("utf-8"))
        f.flush()
        os.fsync(f.fileno())


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """Records of a JSONL log. A last line cut short by a crash is skipped with a warning;
    a malformed line elsewhere is an error naming the file and line."""
    path = Path(path)
    if not path.exists():
        return []
    text = path.read_text(encoding="utf-8")
    lines = text.split("\n")
    records = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as e:
            if i == len(lines) - 1:  # no trailing newline: the write was interrupted
                warnings.warn(f"{path}: ignoring a truncated last line", stacklevel=2)
                continue
            raise ValueError(f"{path}:{i + 1}: not valid JSON ({e})") from e
    return records


# ----------------------------------------------------------------------------- askers


class WindowAsker:
    """Questions on the study window; the participant answers with keys."""

    def __init__(self, window):
        self.window = window

    def ask(self, lines: Sequence[str], choices: dict[str, Any]):
        return self.window.ask(lines, choices)


class TerminalAsker:
    """Questions in the terminal (input/print injectable for tests)."""

    def __init__(self, input_fn: Callable[[str], str] = input, print_fn: Callable = print):
        self.input_fn = input_fn
        self.print_fn = print_fn

    def ask(self, lines: Sequence[str], choices: dict[str, Any]):
        for line in lines:
            self.print_fn(line)
        keys = "/".join(choices)
        while True:
            answer = self.input_fn(f"[{keys}] > ").strip().lower()
            if answer in choices:
                return choices[answer]
            self.print_fn(f"please answer one of {keys}")


def _likert_lines(header: str, statement: str, scale: dict[int, str]) -> list[str]:
    return (
        [header, statement, ""]
        + [f"{k}  {v}" for k, v in scale.items()]
        + [
            "",
            "Press a key 1-5",
        ]
    )


_DIGITS = {str(k): k for k in range(1, 6)}


# ----------------------------------------------------------------------------- run


class _Participant:
    """The participant's folder: assignment, logs, and what is already done (resume)."""

    def __init__(self, out: Path, participant: str, assign: dict[str, Any], meta: dict):
        self.dir = out / participant
        self.dir.mkdir(parents=True, exist_ok=True)
        self.participant = participant
        self.episodes_path = self.dir / "episodes.jsonl"
        self.questions_path = self.dir / "questionnaire.jsonl"
        self.events_path = self.dir / "events.jsonl"
        assign_path = self.dir / "assignment.json"
        if assign_path.exists():
            old = json.loads(assign_path.read_text())
            if (
                old.get("task_order") != assign["task_order"]
                or old.get("labels") != assign["labels"]
            ):
                raise ValueError(
                    f"{assign_path} holds a different assignment (other --tasks?); use "
                    "another participant id or --out folder"
                )
        else:
            tmp = assign_path.with_suffix(".tmp")
            tmp.write_text(json.dumps({**assign, **meta, "created": _now()}, indent=2))
            with open(tmp) as f:
                os.fsync(f.fileno())
            tmp.replace(assign_path)
        self.done_episodes: dict[tuple[str, str], int] = defaultdict(int)
        for r in read_jsonl(self.episodes_path):
            self.done_episodes[(r["task"], r["block"])] += 1
        self.answered = {
            (r["task"], r["block"], r["item"]) for r in read_jsonl(self.questions_path)
        }
        self.decisions = {
            (r["task"], r["block"]): r["value"]
            for r in read_jsonl(self.events_path)
            if r.get("event") == "decision"
        }

    def log_episode(self, record: dict) -> None:
        append_jsonl(
            self.episodes_path, {"participant": self.participant, "time": _now(), **record}
        )

    def log_answer(self, record: dict) -> None:
        append_jsonl(
            self.questions_path, {"participant": self.participant, "time": _now(), **record}
        )
        self.answered.add((record["task"], record["block"], record["item"]))

    def quit(self, task: str, block: str) -> bool:
        """Log that the session stopped early (resume by running it again); False."""
        self.log_event({"event": "quit", "task": task, "block": block})
        return False

    def log_event(self, record: dict) -> None:
        append_jsonl(self.events_path, {"participant": self.participant, "time": _now(), **record})


def run_study(
    participant: str,
    out: str | Path,
    tasks: Sequence[str],
    make_stepper: Callable[[str], Any],
    window,
    asker=None,
    practice_episodes: int = 10,
    scored_episodes: int = 20,
    extra_practice: str = "ask",
    make_source: Callable[[str], Any] | None = None,
    end_hold_s: float = 1.5,
    record: str | Path | None = None,
    meta: dict | None = None,
    say: Callable[[str], None] = print,
) -> bool:
    """Fly the whole protocol for one participant. Returns False if they quit early.

    `make_stepper(task)` gives a `rsajax.play.Stepper` holding the learned copilot (the
    placebo and practice-alone blocks set its residual_gain to 0). `window` is a
    `rsajax.play.Window`; `asker` answers questions (default: on the window).
    `say` is the only thing that prints, and it is given participant-safe text only.
    """
    from rsajax import input as rinput
    from rsajax.play import KeyboardSource, PlayLoop

    if extra_practice not in ("ask", "yes", "no"):
        raise ValueError(f"extra_practice must be ask, yes or no, got {extra_practice!r}")
    assign = assignment(participant, tasks)
    person = _Participant(Path(out), participant, assign, meta or {})
    plan = make_plan(assign, practice_episodes, scored_episodes)
    asker = asker or WindowAsker(window)
    steppers: dict[str, Any] = {}
    person.log_event({"event": "session_start"})
    recorder_cls = None
    if record is not None:
        from rsajax.play import EpisodeRecorder as recorder_cls

    for block in plan:
        task = block.task
        key = (task, block.name)
        if block.optional:
            if key not in person.decisions:
                if extra_practice == "ask":
                    yes = asker.ask(
                        [
                            TASK_TITLES.get(task, task),
                            f"{block.label}: {block.n_episodes} more practice episodes?",
                            "",
                            "y  yes",
                            "n  no, go on",
                        ],
                        {"y": True, "n": False},
                    )
                    if yes is None:
                        return person.quit(block.task, block.name)
                else:
                    yes = extra_practice == "yes"
                person.log_event(
                    {"event": "decision", "task": task, "block": block.name, "value": bool(yes)}
                )
                person.decisions[key] = bool(yes)
            if not person.decisions[key]:
                continue
        remaining = block.n_episodes - person.done_episodes[key]
        if remaining <= 0:
            if block.scored:
                if not _questionnaire(person, block, plan, asker):
                    return person.quit(block.task, block.name)
            continue
        if task not in steppers:
            steppers[task] = make_stepper(task)
        stepper = steppers[task]
        stepper.residual_gain = 1.0 if block.condition == "learned" else 0.0
        title = (
            f"{TASK_TITLES.get(task, task)}  ({assign['task_order'].index(task) + 1}/"
            f"{len(assign['task_order'])})"
        )
        say(f"{participant}: {title}, {block.label}, {remaining} episodes")
        go = window.ask(  # always on the window: the participant is there, not at the terminal
            [title, block.label, f"{remaining} episodes", "", "Press Space to begin"],
            {"space": True, "return": True},
        )
        if go is None:
            return person.quit(block.task, block.name)
        first_index = person.done_episodes[key]
        rec = None
        if recorder_cls is not None and block.condition == "none":
            rec = recorder_cls(Path(record) / task, task, pilot_name=participant)

        def on_end(outcome, trajectory, block=block, first_index=first_index, rec=rec):
            person.log_episode(
                {
                    "task": block.task,
                    "block": block.name,
                    "label": block.copilot_label,
                    "condition": block.condition,
                    "scored": block.scored,
                    "episode": first_index + outcome.index,
                    "success": bool(outcome.success),
                    "crash": bool(outcome.crash),
                    "timeout": bool(outcome.timeout),
                    "return": float(outcome.episode_return),
                    "steps": int(outcome.steps),
                }
            )
            person.done_episodes[(block.task, block.name)] += 1
            if rec is not None:
                rec(outcome, trajectory)

        loop = PlayLoop(
            stepper,
            remaining,
            label=block.label,
            title=title,
            end_hold_s=end_hold_s,
            on_episode_end=on_end,
        )
        source = make_source(task) if make_source else KeyboardSource(rinput.family_of(task))
        if not window.run(loop, source):
            return person.quit(block.task, block.name)
        if block.scored and not _questionnaire(person, block, plan, asker):
            return person.quit(block.task, block.name)
    window.draw_lines(["Thank you!", "The study is finished."])
    person.log_event({"event": "session_end"})
    say(f"{participant}: finished; logs in {person.dir}")
    return True


def _questionnaire(person: _Participant, block: Block, plan: list[Block], asker) -> bool:
    """Absolute statements after a scored block; comparative ones after the second."""
    task, label = block.task, block.copilot_label
    header = f"{TASK_TITLES.get(task, task)}: Copilot {label}"
    for item, text in ABSOLUTE_ITEMS:
        if (task, block.name, item) in person.answered:
            continue
        statement = text.format(label=label)
        answer = asker.ask(_likert_lines(header, statement, ABSOLUTE_SCALE), _DIGITS)
        if answer is None:
            return False
        person.log_answer(
            {
                "task": task,
                "block": block.name,
                "kind": "absolute",
                "item": item,
                "label": label,
                "condition": block.condition,
                "response": int(answer),
            }
        )
    if label != "B":
        return True
    conditions = {b.copilot_label: b.condition for b in plan if b.task == task and b.scored}
    for item, text in COMPARATIVE_ITEMS:
        if (task, "comparative", item) in person.answered:
            continue
        answer = asker.ask(
            _likert_lines(
                f"{TASK_TITLES.get(task, task)}: Copilot A or B?", text, COMPARATIVE_SCALE
            ),
            _DIGITS,
        )
        if answer is None:
            return False
        person.log_answer(
            {
                "task": task,
                "block": "comparative",
                "kind": "comparative",
                "item": item,
                "condition_A": conditions["A"],
                "condition_B": conditions["B"],
                "response": int(answer),
            }
        )
    return True


# ----------------------------------------------------------------------------- analysis


def _welch(x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """Welch's t-test (scipy.stats.ttest_ind, equal_var=False); undefined when both groups
    have zero variance (reported as NaN)."""
    from scipy import stats

    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 2 or len(y) < 2 or (np.var(x) == 0 and np.var(y) == 0):
        return {"t": math.nan, "p": math.nan, "df": math.nan}
    r = stats.ttest_ind(x, y, equal_var=False)
    return {"t": float(r.statistic), "p": float(r.pvalue), "df": float(r.df)}


def _wilcoxon(x: Sequence[float], y: Sequence[float]) -> dict[str, float]:
    from scipy import stats

    d = np.asarray(x, float) - np.asarray(y, float)
    if len(d) == 0 or np.all(d == 0):
        return {"statistic": math.nan, "p": math.nan, "n": int(len(d))}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r = stats.wilcoxon(x, y)
    return {"statistic": float(r.statistic), "p": float(r.pvalue), "n": int(len(d))}


def _sign_test(prefs: Sequence[float]) -> dict[str, float]:
    from scipy import stats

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
        person = _Participant(out, pid, assign, {"synthetic": True})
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


# ----------------------------------------------------------------------------- CLI


def _copilot_specs(values: Sequence[str], tasks: Sequence[str]) -> dict[str, str]:
    """`--copilot SPEC` (every task) or `--copilot TASK_OR_FAMILY=SPEC` (repeatable)."""
    from rsajax.input import family_of

    specs: dict[str, str] = {}
    for v in values:
        if "=" in v:
            name, spec = v.split("=", 1)
            hit = [t for t in tasks if t == name or family_of(t) == name]
            if not hit:
                raise SystemExit(f"--copilot {v}: {name!r} matches none of the tasks {tasks}")
            for t in hit:
                specs[t] = spec
        else:
            for t in tasks:
                specs.setdefault(t, v)
    missing = [t for t in tasks if t not in specs or specs[t].lower() == "none"]
    if missing:
        raise SystemExit(f"--copilot: no learned copilot given for {missing}")
    return specs


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rsajax.study", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run one participant through the protocol")
    r.add_argument("--participant", required=True)
    r.add_argument("--out", required=True)
    r.add_argument(
        "--copilot",
        action="append",
        required=True,
        help="RUN|path.pt for every task, or TASK_OR_FAMILY=RUN (repeatable)",
    )
    r.add_argument("--tasks", default="lunar_lander,drone_reacher")
    r.add_argument("--extra-practice", choices=("ask", "yes", "no"), default="ask")
    r.add_argument("--questions", choices=("window", "terminal"), default="window")
    r.add_argument("--input", choices=("auto", "keyboard", "gamepad"), default="auto")
    r.add_argument("--gamepad-config", default=None)
    r.add_argument("--practice-episodes", type=int, default=10)
    r.add_argument("--scored-episodes", type=int, default=20)
    r.add_argument("--record", default=None, help="also record practice-alone episodes here")
    r.add_argument("--seed", type=int, default=None)
    r.add_argument("--scale", type=float, default=1.0)
    a = sub.add_parser("analyze", help="rates, tests and figures for a study folder")
    a.add_argument("dir")
    a.add_argument("--out", default=None, help="default: the study folder")
    s = sub.add_parser("synth", help="write a synthetic study with planted effects")
    s.add_argument("dir")
    s.add_argument("--participants", type=int, default=8)
    s.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    if args.cmd == "analyze":
        res = analyze(args.dir, args.out)
        print(
            f"{len(res['participants'])} participants; wrote "
            f"{Path(args.out or args.dir) / 'report.md'}"
        )
        return 0
    if args.cmd == "synth":
        synthesize(args.dir, args.participants, seed=args.seed)
        print(f"wrote a synthetic study with {args.participants} participants to {args.dir}")
        return 0

    import time

    from rsajax.input import family_of
    from rsajax.play import (
        PLAYABLE_WORLDS,
        Stepper,
        Window,
        _make_source,
        enable_compile_cache,
        load_copilot_spec,
    )

    enable_compile_cache()

    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    bad = [t for t in tasks if t not in PLAYABLE_WORLDS]
    if bad:
        raise SystemExit(f"--tasks: unknown {bad}; choose from {PLAYABLE_WORLDS}")
    specs = _copilot_specs(args.copilot, tasks)
    copilots = {t: load_copilot_spec(specs[t], t) for t in tasks}  # fail before the window
    seed = args.seed if args.seed is not None else int(time.time_ns() % (2**31))

    steppers = {}
    for task in tasks:  # compile every task's step before the participant sits down
        print(f"compiling {task} ...", flush=True)
        steppers[task] = Stepper(task, copilots[task], seed + tasks.index(task))
        steppers[task].warm_up()

    window = Window(tasks[0], caption="rsajax study", scale=args.scale)
    asker = TerminalAsker() if args.questions == "terminal" else WindowAsker(window)
    try:
        finished = run_study(
            args.participant,
            args.out,
            tasks,
            steppers.__getitem__,
            window,
            asker,
            practice_episodes=args.practice_episodes,
            scored_episodes=args.scored_episodes,
            extra_practice=args.extra_practice,
            make_source=lambda task: _make_source(args.input, family_of(task), args.gamepad_config),
            record=args.record,
            meta={"copilots": specs, "seed": seed},
        )
    finally:
        window.close()
    if not finished:
        print("session stopped early; run the same command again to resume")
    return 0


if __name__ == "__main__":
    sys.exit(main())
