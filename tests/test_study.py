"""rsajax.study: counterbalancing, blinding, logs/resume, and the analysis statistics."""

from __future__ import annotations

import json
import os

os.environ["SDL_VIDEODRIVER"] = "dummy"
os.environ["SDL_AUDIODRIVER"] = "dummy"

from collections import Counter

import numpy as np
import pytest
from scipy import stats

from rsajax import study
from rsajax.human import play_loop
from rsajax.human import study_analysis as analysis
from rsajax.human import study_protocol as protocol
from rsajax.human import window as window_lib

pygame = pytest.importorskip("pygame")

from test_play import PushCopilot, ToyWorld, toy_render  # noqa: E402

TASKS = ("lunar_lander", "lunar_reacher")  # both lunar: the toy world stands in for each
SECRETS = ("learned", "placebo", "residual", "a_r", "push", "gain", "sham", "real copilot")


# ----------------------------------------------------------------------------- assignment


def test_participant_number_and_assignment_formula():
    assert protocol.participant_number("P07") == 7
    assert protocol.participant_number("p-12") == 12
    assert protocol.participant_number("anna") == int(
        __import__("hashlib").sha256(b"anna").hexdigest()[:8], 16
    )
    with pytest.raises(ValueError, match="participant id"):
        protocol.participant_number("../x")
    a = protocol.assignment("P05", TASKS)  # n = 5: order (5 // 2) % 2 = 0, task 0 learned if odd+0
    assert a["task_order"] == list(TASKS)
    assert a["labels"]["lunar_lander"] == {"A": "placebo", "B": "learned"}  # 5 + 0 odd
    assert a["labels"]["lunar_reacher"] == {"A": "learned", "B": "placebo"}  # 5 + 1 even


def test_counterbalancing_is_balanced_over_four_participants():
    orders, first = Counter(), Counter()
    for n in range(8):
        a = protocol.assignment(f"P{n:02d}", TASKS)
        orders[tuple(a["task_order"])] += 1
        for task in TASKS:
            first[(task, a["labels"][task]["A"])] += 1
        # each participant meets both orders (learned first in one task, second in the other)
        assert {a["labels"][t]["A"] for t in TASKS} == {"learned", "placebo"}
    assert set(orders.values()) == {4} and len(orders) == 2
    assert set(first.values()) == {4} and len(first) == 4


def test_plan_follows_the_protocol():
    a = protocol.assignment("P02", TASKS)
    plan = protocol.make_plan(a)
    per_task = [b for b in plan if b.task == a["task_order"][0]]
    assert [(b.name, b.n_episodes, b.optional) for b in per_task] == [
        ("practice_alone", 10, False),
        ("practice_alone_extra", 10, True),
        ("practice_copilot", 10, False),
        ("practice_copilot_extra", 10, True),
        ("scored_A", 20, False),
        ("scored_B", 20, False),
    ]
    scored = [b for b in per_task if b.scored]
    assert {b.condition for b in scored} == {"learned", "placebo"}
    assert [b.label for b in scored] == ["Copilot A", "Copilot B"]


# ----------------------------------------------------------------------------- a full session


class Participant:
    """Scripted participant reacting to what the window shows, never to hidden state.

    Holds "down" while flying (alone it crashes; with the toy copilot's +1.5 push the
    applied action is positive and the point reaches the goal). Answers a statement about
    a copilot with 5 if it succeeded more than half the time in that block, else 2, and the
    comparative ones toward the better one; asks for extra practice alone only in the first
    task.
    """

    def __init__(self, quit_after_frames=None):
        self.label = None
        self.results: dict[str, list[bool]] = {}
        self.extra_asked = 0
        self.quit_after = quit_after_frames
        self.frames = 0

    def __call__(self, window):
        self.frames += 1
        if self.quit_after is not None and self.frames >= self.quit_after:
            return [_key(pygame.KEYDOWN, "escape")]
        text = window.screen_text
        joined = " | ".join(text)
        for line in text:
            if line in ("Copilot A", "Copilot B") and line != self.label:
                self.label = line
                self.results[line] = []
        events = []
        if "Press Space to begin" in joined or "Press Space (or A) to start" in joined:
            events += [_key(pygame.KEYDOWN, "space"), _key(pygame.KEYUP, "space")]
            if "Press Space (or A) to start" in joined:
                events.append(_key(pygame.KEYDOWN, "down"))
        elif "more practice episodes?" in joined:
            self.extra_asked += 1
            yes = self.extra_asked == 1
            events.append(_key(pygame.KEYDOWN, "y" if yes else "n"))
        elif "Press a key 1-5" in joined:
            events.append(_key(pygame.KEYDOWN, str(self._answer(text))))
        return events

    def _answer(self, text):
        rate = {k: np.mean(v) if v else 0.0 for k, v in self.results.items()}
        statement = text[1]
        if statement.startswith("Copilot "):
            label = " ".join(statement.split()[:2])
            return 5 if rate.get(label, 0) > 0.5 else 2
        return 1 if rate.get("Copilot A", 0) > rate.get("Copilot B", 0) else 5


def _key(kind, name):
    return pygame.event.Event(kind, key=pygame.key.key_code(name), mod=0)


def _run_session(tmp_path, participant="P01", person=None, capsys=None, practice=2, scored=3):
    text: list[str] = []
    person = person or Participant()

    world = ToyWorld()

    def make_stepper(task):
        return play_loop.Stepper(
            task, PushCopilot([1.5, 0.0]), 0, world=world, params=world.default_params()
        )

    window = window_lib.Window(
        "lunar_lander",
        render_fn=toy_render,
        caption="rsajax study",
        text_log=text,
        pace=False,
        event_source=person,
    )
    original_draw = window.draw

    def draw(view, params):  # the participant watches outcome messages
        if view.phase is play_loop.Phase.ENDED and person.label in view.hud:
            person.results[person.label].append(
                view.message.startswith(("Landed!", "Target reached!"))
            )
        return original_draw(view, params)

    window.draw = draw
    said: list[str] = []
    try:
        finished = protocol.run_study(
            participant,
            tmp_path,
            TASKS,
            make_stepper,
            window,
            practice_episodes=practice,
            scored_episodes=scored,
            end_hold_s=0.02,
            say=said.append,
        )
    finally:
        window.close()
    return finished, text, said, person


def test_blinded_session_logs_hidden_identity_and_shows_none(tmp_path):
    finished, text, said, person = _run_session(tmp_path)
    assert finished
    shown = "\n".join(text + said).lower()
    for secret in SECRETS:
        assert secret not in shown, f"participant saw {secret!r}"
    assert "copilot a" in shown and "copilot b" in shown

    folder = tmp_path / "P01"
    episodes = protocol.read_jsonl(folder / "episodes.jsonl")
    a = json.loads((folder / "assignment.json").read_text())
    assert a["labels"] == protocol.assignment("P01", TASKS)["labels"]
    counts = Counter((e["task"], e["block"]) for e in episodes)
    first, second = a["task_order"]
    assert counts[(first, "practice_alone_extra")] == 2  # asked for more in task 1 only
    assert (second, "practice_alone_extra") not in counts
    for task in TASKS:
        assert counts[(task, "practice_alone")] == 2 and counts[(task, "scored_A")] == 3
        for e in (e for e in episodes if e["task"] == task and e["scored"]):
            assert e["condition"] == a["labels"][task][e["label"]]
            # the logged identity is the one that flew: only the real copilot rescues "down"
            assert e["success"] == (e["condition"] == "learned")
            assert e["crash"] == (e["condition"] == "placebo")
    alone = [e for e in episodes if e["condition"] == "none"]
    assert alone and all(e["crash"] for e in alone)

    answers = protocol.read_jsonl(folder / "questionnaire.jsonl")
    assert len(answers) == len(TASKS) * (2 * 5 + 5)
    for r in answers:
        if r["kind"] == "absolute":
            assert r["response"] == (5 if r["condition"] == "learned" else 2)
        else:  # the participant preferred whichever copilot flew better: the learned one
            assert analysis.comparative_preference(r) == 2


def test_resume_continues_without_repeating(tmp_path):
    # quit early in the first block (after the participant has flown a little)
    finished, *_ = _run_session(tmp_path, person=Participant(quit_after_frames=16))
    assert not finished
    events = protocol.read_jsonl(tmp_path / "P01" / "events.jsonl")
    assert [e["event"] for e in events] == ["session_start", "quit"]
    before = protocol.read_jsonl(tmp_path / "P01" / "episodes.jsonl")
    assert 0 < len(before) < 2  # stopped inside the first block
    finished, *_ = _run_session(tmp_path)
    assert finished
    episodes = protocol.read_jsonl(tmp_path / "P01" / "episodes.jsonl")
    counts = Counter((e["task"], e["block"]) for e in episodes)
    assert counts[(protocol.assignment("P01", TASKS)["task_order"][0], "practice_alone")] == 2
    assert episodes[: len(before)] == before  # append-only
    n = len(episodes)
    finished, text, *_ = _run_session(tmp_path)  # everything done: nothing is flown again
    assert finished and len(protocol.read_jsonl(tmp_path / "P01" / "episodes.jsonl")) == n
    assert not any("Press a key 1-5" in t for t in text)


def test_terminal_questions_are_validated_and_blind():
    printed, answers = [], iter(["7", "x", "4"])
    asker = protocol.TerminalAsker(input_fn=lambda prompt: next(answers), print_fn=printed.append)
    lines = protocol._likert_lines(
        "Lunar Lander: Copilot B", "Copilot B was helpful.", protocol.ABSOLUTE_SCALE
    )
    assert asker.ask(lines, protocol._DIGITS) == 4
    assert sum("please answer" in p for p in printed) == 2
    assert not any(s in " ".join(printed).lower() for s in SECRETS)


def test_jsonl_truncated_last_line_is_skipped_but_corruption_elsewhere_is_an_error(tmp_path):
    path = tmp_path / "log.jsonl"
    protocol.append_jsonl(path, {"a": 1})
    protocol.append_jsonl(path, {"a": 2})
    with open(path, "a") as f:
        f.write('{"a": 3')  # a crash mid-write
    with pytest.warns(UserWarning, match="truncated"):
        assert protocol.read_jsonl(path) == [{"a": 1}, {"a": 2}]
    path.write_text('{"a": 1}\nnot json\n{"a": 2}\n')
    with pytest.raises(ValueError, match="log.jsonl:2"):
        protocol.read_jsonl(path)


# ----------------------------------------------------------------------------- analysis


def _planted_study(tmp_path):
    """4 participants with exact, known outcomes and answers (no randomness)."""
    rng = np.random.default_rng(1)
    planted = {}
    for i, pid in enumerate(["P00", "P01", "P02", "P03"]):
        a = protocol.assignment(pid, ("lunar_lander",))
        person = protocol.Participant(tmp_path, pid, a, {})
        k_learned, k_placebo = 14 + i, 5 + i  # successes out of 20
        for block in protocol.make_plan(a, 10, 20):
            if not block.scored:
                continue
            k = k_learned if block.condition == "learned" else k_placebo
            success = np.zeros(20, bool)
            success[rng.permutation(20)[:k]] = True
            crash = ~success & (np.arange(20) % 2 == 0)
            planted[(pid, block.condition)] = (success, crash)
            for e in range(20):
                person.log_episode(
                    {
                        "task": "lunar_lander",
                        "block": block.name,
                        "label": block.copilot_label,
                        "condition": block.condition,
                        "scored": True,
                        "episode": e,
                        "success": bool(success[e]),
                        "crash": bool(crash[e]),
                        "timeout": False,
                        "return": 1.0,
                        "steps": 100,
                    }
                )
            for j, (item, _) in enumerate(protocol.ABSOLUTE_ITEMS):
                r = (4 + (i + j) % 2) if block.condition == "learned" else (2 + (i * j) % 3)
                planted[(pid, block.condition, item)] = r
                person.log_answer(
                    {
                        "task": "lunar_lander",
                        "block": block.name,
                        "kind": "absolute",
                        "item": item,
                        "label": block.copilot_label,
                        "condition": block.condition,
                        "response": r,
                    }
                )
            if block.copilot_label == "B":
                ca = a["labels"]["lunar_lander"]["A"]
                for j, (item, _) in enumerate(protocol.COMPARATIVE_ITEMS):
                    pref = [2, 1, 0, -1, 2][(i + j) % 5] if j != 0 else 1  # item 0: all prefer
                    planted[(pid, "pref", item)] = pref
                    r = 3 - pref if ca == "learned" else 3 + pref
                    person.log_answer(
                        {
                            "task": "lunar_lander",
                            "block": "comparative",
                            "kind": "comparative",
                            "item": item,
                            "condition_A": ca,
                            "condition_B": a["labels"]["lunar_lander"]["B"],
                            "response": r,
                        }
                    )
    return planted


def _welch_by_hand(x, y):
    x, y = np.asarray(x, float), np.asarray(y, float)
    vx, vy = x.var(ddof=1) / len(x), y.var(ddof=1) / len(y)
    t = (x.mean() - y.mean()) / np.sqrt(vx + vy)
    df = (vx + vy) ** 2 / (vx**2 / (len(x) - 1) + vy**2 / (len(y) - 1))
    return t, df


def test_analysis_matches_scipy_and_planted_effects(tmp_path):
    planted = _planted_study(tmp_path)
    res = analysis.analyze(tmp_path)
    rows = {r["participant"]: r for r in res["per_participant"]}
    assert set(rows) == {"P00", "P01", "P02", "P03"}
    for i, pid in enumerate(sorted(rows)):
        r = rows[pid]
        assert r["learned"]["success_rate"] == pytest.approx((14 + i) / 20)
        assert r["placebo"]["success_rate"] == pytest.approx((5 + i) / 20)
        sl, cl = planted[(pid, "learned")]
        sp, cp = planted[(pid, "placebo")]
        assert r["learned"]["crash_rate"] == pytest.approx(cl.mean())
        direct = stats.ttest_ind(sl.astype(float), sp.astype(float), equal_var=False)
        assert r["welch_success"]["t"] == pytest.approx(direct.statistic)
        assert r["welch_success"]["p"] == pytest.approx(direct.pvalue)
        t, df = _welch_by_hand(sl, sp)
        assert r["welch_success"]["t"] == pytest.approx(t) and r["welch_success"]["df"] == (
            pytest.approx(df)
        )
        assert r["welch_success"]["t"] > 0  # the planted effect's direction
        direct = stats.ttest_ind(cl.astype(float), cp.astype(float), equal_var=False)
        assert r["welch_crash"]["p"] == pytest.approx(direct.pvalue)
    pids = sorted(rows)
    for a in res["absolute"]:
        lx = [planted[(p, "learned", a["item"])] for p in pids]
        px = [planted[(p, "placebo", a["item"])] for p in pids]
        assert a["learned_mean"] == pytest.approx(np.mean(lx))
        direct = stats.wilcoxon(lx, px)
        assert a["wilcoxon"]["p"] == pytest.approx(direct.pvalue)
        assert a["wilcoxon"]["statistic"] == pytest.approx(direct.statistic)
    for c in res["comparative"]:
        prefs = np.array([planted[(p, "pref", c["item"])] for p in pids])
        assert c["mean_preference"] == pytest.approx(prefs.mean())
        k, n = int((prefs > 0).sum()), int((prefs != 0).sum())
        assert c["sign_test"]["prefer_learned"] == k
        assert c["sign_test"]["p"] == pytest.approx(stats.binomtest(k, n, 0.5).pvalue)
    first = next(c for c in res["comparative"] if c["item"] == "easier_task")
    assert first["sign_test"]["prefer_learned"] == 4 and first["sign_test"]["p"] == (
        pytest.approx(0.125)
    )
    report = (tmp_path / "report.md").read_text()
    assert "| lunar_lander | P00 | 0.70 | 0.25 |" in report
    for png in ("fig5_outcomes.png", "fig6_questionnaire.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_analysis_of_a_synthetic_study_recovers_its_effects(tmp_path):
    analysis.synthesize(
        tmp_path,
        n_participants=8,
        success={"learned": 0.8, "placebo": 0.2},
        crash={"learned": 0.1, "placebo": 0.7},
        likert_shift=2.0,
        seed=3,
    )
    res = analysis.analyze(tmp_path)
    learned = [r["learned"]["success_rate"] for r in res["per_participant"]]
    placebo = [r["placebo"]["success_rate"] for r in res["per_participant"]]
    # 16 participant-task pairs of 20 episodes: the means are within ~3 standard errors
    assert abs(np.mean(learned) - 0.8) < 3 * np.sqrt(0.16 / 320)
    assert abs(np.mean(placebo) - 0.2) < 3 * np.sqrt(0.16 / 320)
    assert all(r["welch_success"]["p"] < 0.05 for r in res["per_participant"])
    assert all(a["wilcoxon"]["p"] < 0.05 for a in res["absolute"])
    assert all(c["mean_preference"] > 0 for c in res["comparative"])


def test_analysis_errors_name_the_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        analysis.analyze(tmp_path / "absent")
    (tmp_path / "P1").mkdir()
    with pytest.raises(ValueError, match="no episodes.jsonl"):
        analysis.analyze(tmp_path)


def test_copilot_specs_per_task_or_family():
    tasks = ("lunar_lander", "lunar_reacher", "drone_reacher")
    specs = study._copilot_specs(["lunar=runs/l", "drone_reacher=d.pt"], tasks)
    assert specs == {"lunar_lander": "runs/l", "lunar_reacher": "runs/l", "drone_reacher": "d.pt"}
    assert study._copilot_specs(["x.pt"], ("lunar_lander",)) == {"lunar_lander": "x.pt"}
    with pytest.raises(SystemExit, match="no learned copilot"):
        study._copilot_specs(["lunar=runs/l"], tasks)
    with pytest.raises(SystemExit, match="matches none"):
        study._copilot_specs(["mars=x"], tasks)
