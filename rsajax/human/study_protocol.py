"""The paper's blinded user study: the protocol, the counterbalanced assignment, the
blocks and questionnaires, and the append-only logs of a session.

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

The analysis: rsajax.human.study_analysis; the command: rsajax.study.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import itertools
import json
import os
import re
import warnings
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from rsajax.human import input as rinput
from rsajax.human.play_loop import EpisodeRecorder, PlayLoop
from rsajax.human.window import KeyboardSource
from rsajax.io.atomic import write_atomically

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


class Participant:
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
            record = {**assign, **meta, "created": _now()}
            write_atomically(assign_path, json.dumps(record, indent=2))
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

    `make_stepper(task)` gives a `rsajax.human.play_loop.Stepper` holding the learned copilot (the
    placebo and practice-alone blocks set its residual_gain to 0). `window` is a
    `rsajax.human.window.Window`; `asker` answers questions (default: on the window).
    `say` is the only thing that prints, and it is given participant-safe text only.
    """

    if extra_practice not in ("ask", "yes", "no"):
        raise ValueError(f"extra_practice must be ask, yes or no, got {extra_practice!r}")
    assign = assignment(participant, tasks)
    person = Participant(Path(out), participant, assign, meta or {})
    plan = make_plan(assign, practice_episodes, scored_episodes)
    asker = asker or WindowAsker(window)
    steppers: dict[str, Any] = {}
    person.log_event({"event": "session_start"})
    recorder_cls = None if record is None else EpisodeRecorder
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


def _questionnaire(person: Participant, block: Block, plan: list[Block], asker) -> bool:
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
