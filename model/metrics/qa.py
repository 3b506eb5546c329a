"""Text-answer metrics of the paper's QA tasks (DESIGN §6), scored from the model's generated text.

Answers are parsed with the ``prompts.parse_*`` functions that the data engine's formats come from; an
answer that does not parse counts as wrong. References may be the reference answer text (as the data
engine writes it) or the typed truth. Accuracies are reported in percent; NaN for an empty set.

- occupancy status: Yes/No equals the truth;
- occupancy class: the parsed label (``free`` included) equals the truth;
- flow error: mean L2 (m/s) of (vx, vy) against the truth, over the questions whose truth is an
  object and whose answer names that object's class (what DrivePI's flow-from-text reports);
- action: the parsed action equals the truth;
- trajectory: per-step (dx, dy) displacements are summed to cumulative waypoints and scored with
  the planning L2 (``planning.py``); an unparseable answer is scored as standing still (all zeros) and
  ``parsed`` reports the share that parsed;
- text vs head agreement: the answer says what the model's own heads say for the same question (the
  occupancy label at the asked voxel, the action the plan implies, the plan's waypoints within 5 cm,
  the flow head's velocity to the written precision) — an answer can be wrong and still agree;
- exact match, nuScenes-QA style: normalised strings are equal. The normalisation follows the VQA
  answer processing that nuScenes-QA's accuracy uses: lower case, punctuation dropped, articles
  removed, number words 0–10 as digits, whitespace collapsed.

Example::

    status_accuracy(["Yes.", "No.", "maybe"], [True, "Yes.", False])   # 33.3
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from drivepi.clients.wire import FREE_LABEL, NUM_WAYPOINTS

from ..prompts import ACTION_NAMES, ClassAnswer, parse_action, parse_class, parse_status, parse_trajectory
from ..world.dataengine import DIRECTIONS, Caption, parse_caption
from .planning import PlanningAccumulator

TASKS = ("status", "class", "action", "trajectory", "caption", "exact")


def _check_lengths(predictions: Sequence[object], references: Sequence[object]) -> None:
    if len(predictions) != len(references):
        raise ValueError(f"{len(predictions)} predictions for {len(references)} references")


def _percent(correct: Sequence[bool]) -> float:
    return 100.0 * float(np.mean(correct)) if len(correct) else math.nan


def _reference(value: object, parse: Callable[[str], Any], kind: str, index: int) -> Any:
    """A typed reference: parse text, pass anything else through; unparseable text is a data error."""
    if not isinstance(value, str):
        return value
    parsed = parse(value)
    if parsed is None:
        raise ValueError(f"reference {index} {value!r} is not a valid {kind} answer")
    return parsed


# ---------------------------------------------------------------------------------------------- tasks


def status_accuracy(predictions: Sequence[str], references: Sequence[str | bool]) -> float:
    """Occupancy-status accuracy (%): ``Yes.``/``No.`` against the truth (text or bool)."""
    _check_lengths(predictions, references)
    truths = [bool(_reference(r, parse_status, "status", i)) for i, r in enumerate(references)]
    return _percent([parse_status(p) is truth for p, truth in zip(predictions, truths)])


def class_accuracy(predictions: Sequence[str], references: Sequence[str | ClassAnswer | int]) -> float:
    """Occupancy-class accuracy (%): the named label (or ``free``) against the truth."""
    _check_lengths(predictions, references)
    truths = [_class_reference(r, i) for i, r in enumerate(references)]
    answers = [parse_class(p) for p in predictions]
    return _percent([a is not None and a.label == t.label for a, t in zip(answers, truths)])


def flow_error(predictions: Sequence[str], references: Sequence[str | ClassAnswer]) -> float:
    """Mean velocity error (m/s) over correctly-classed objects; NaN when there are none."""
    _check_lengths(predictions, references)
    errors = []
    for i, (prediction, reference) in enumerate(zip(predictions, references)):
        truth, answer = _class_reference(reference, i), parse_class(prediction)
        if truth.label != FREE_LABEL and answer is not None and answer.label == truth.label:
            errors.append(math.hypot(answer.vx - truth.vx, answer.vy - truth.vy))
    return float(np.mean(errors)) if errors else math.nan


def class_occupancy_accuracy(predictions: Sequence[str], references: Sequence[str | ClassAnswer | int]) -> float:
    """Occupied-or-free accuracy (%) read from class answers: a named object against an occupied truth."""
    _check_lengths(predictions, references)
    truths = [_class_reference(r, i) for i, r in enumerate(references)]
    answers = [parse_class(p) for p in predictions]
    return _percent([a is not None and (a.label == FREE_LABEL) == (t.label == FREE_LABEL) for a, t in zip(answers, truths)])


def action_accuracy_by_class(predictions: Sequence[str], references: Sequence[str | int]) -> dict[str, float]:
    """Safe-action accuracy (%) per true action (``action/<name>``), NaN for an action never asked."""
    _check_lengths(predictions, references)
    truths = [int(_reference(r, parse_action, "action", i)) for i, r in enumerate(references)]
    return {f"action/{name}": _percent([parse_action(p) == t for p, t in zip(predictions, truths) if t == index])
            for index, name in enumerate(ACTION_NAMES)}


CAPTION_SPEED_TOLERANCE = 0.5  # m/s, for the ego's and an agent's stated speed
CAPTION_DISTANCE_TOLERANCE = 2.0  # m, for an agent's stated distance


def _sector_gap(a: str, b: str) -> int:
    gap = abs(DIRECTIONS.index(a) - DIRECTIONS.index(b)) % len(DIRECTIONS)
    return min(gap, len(DIRECTIONS) - gap)


CAPTION_FACT_KINDS = ("ego_speed", "layout", "action", "objects", "counts", "cones", "barriers")


def caption_facts_by_kind(caption: Caption, truth: Caption) -> dict[str, list[bool]]:
    """Each fact a parsed caption states, true or not against the scene's truth (``truth`` lists every agent), by
    kind (``CAPTION_FACT_KINDS``).

    Facts: the ego's speed (within 0.5 m/s; standing still is 0), the road layout, the safe action, each
    agent named (an agent of that class within 2 m of the stated distance, in the stated or a
    neighbouring direction sector, moving or not as stated), each class count (of a class either side
    names), traffic cones, barriers.
    """
    objects = [any(other.name == item.name and abs(other.distance - item.distance) <= CAPTION_DISTANCE_TOLERANCE
                   and _sector_gap(other.direction, item.direction) <= 1 and (other.speed > 0) == (item.speed > 0)
                   for other in truth.objects)
               for item in caption.objects]
    counts = [caption.counts.get(name, 0) == truth.counts.get(name, 0)
              for name in sorted(set(caption.counts) | set(truth.counts))]
    return {"ego_speed": [abs(caption.ego_speed - truth.ego_speed) <= CAPTION_SPEED_TOLERANCE],
            "layout": [caption.layout == truth.layout], "action": [caption.action == truth.action],
            "objects": objects, "counts": counts, "cones": [caption.cones == truth.cones],
            "barriers": [caption.barriers == truth.barriers]}


def caption_facts(caption: Caption, truth: Caption) -> list[bool]:
    """The facts of :func:`caption_facts_by_kind`, in its order."""
    return [fact for facts in caption_facts_by_kind(caption, truth).values() for fact in facts]


def caption_scores(predictions: Sequence[str], references: Sequence[Caption]) -> dict[str, float]:
    """``caption/parsed`` (%): captions that parse back to facts; ``caption/facts`` (%): stated facts that are true;
    ``caption/facts/<kind>`` (%): those of one kind (NaN where none was stated); ``caption/share/<kind>`` (%): the
    kind's part of the facts."""
    _check_lengths(predictions, references)
    parsed = [parse_caption(p) for p in predictions]
    by_kind: dict[str, list[bool]] = {kind: [] for kind in CAPTION_FACT_KINDS}
    for caption, truth in zip(parsed, references):
        if caption is not None:
            for kind, facts in caption_facts_by_kind(caption, truth).items():
                by_kind[kind] += facts
    every = [fact for facts in by_kind.values() for fact in facts]
    scores = {"caption/parsed": _percent([c is not None for c in parsed]), "caption/facts": _percent(every)}
    for kind, facts in by_kind.items():
        scores[f"caption/facts/{kind}"] = _percent(facts)
        scores[f"caption/share/{kind}"] = 100 * len(facts) / len(every) if every else math.nan
    return scores


TRAJECTORY_AGREEMENT_M = 0.05  # a text trajectory agrees with the plan when every waypoint is this close
FLOW_AGREEMENT = 0.0051  # m/s: the flow head's velocity written to two decimals


def agreement(task: str, predictions: Sequence[str], heads: Sequence[str]) -> float:
    """Text vs head agreement (%): each answer against the heads' own answer (``grounding.head_answer_text``).

    status, action: the parsed answers are equal; class: the same label; flow: a class answer naming the
    heads' object states their velocity; trajectory: every waypoint within 5 cm of the plan's.
    """
    _check_lengths(predictions, heads)
    agreed = []
    for prediction, head in zip(predictions, heads):
        if task == "status":
            agreed.append(parse_status(prediction) is parse_status(head))
        elif task == "action":
            agreed.append(parse_action(prediction) == parse_action(head))
        elif task in ("class", "flow"):
            answer, truth = parse_class(prediction), parse_class(head)
            if task == "class":
                agreed.append(answer is not None and answer.label == truth.label)
            elif truth.label != FREE_LABEL and answer is not None and answer.label == truth.label:
                agreed.append(math.hypot(answer.vx - truth.vx, answer.vy - truth.vy) <= FLOW_AGREEMENT * math.sqrt(2))
        elif task == "trajectory":
            waypoints, plan = text_waypoints(prediction), text_waypoints(head)
            agreed.append(waypoints is not None and bool(
                np.linalg.norm(waypoints - plan, axis=1).max() <= TRAJECTORY_AGREEMENT_M))
        else:
            raise ValueError(f"no agreement for task {task!r}")
    return _percent(agreed)


def _class_reference(reference: str | ClassAnswer | int, index: int) -> ClassAnswer:
    if isinstance(reference, (int, np.integer)):
        return ClassAnswer(int(reference))
    return _reference(reference, parse_class, "class", index)


def action_accuracy(predictions: Sequence[str], references: Sequence[str | int]) -> float:
    """Safe-action accuracy (%): the action index (``prompts.ACTIONS``) against the truth."""
    _check_lengths(predictions, references)
    truths = [int(_reference(r, parse_action, "action", i)) for i, r in enumerate(references)]
    return _percent([parse_action(p) == truth for p, truth in zip(predictions, truths)])


def text_waypoints(text: str) -> np.ndarray | None:
    """Cumulative waypoints [6, 2] from a trajectory answer's per-step displacements; None if unparseable."""
    steps = parse_trajectory(text)
    return None if steps is None else np.cumsum(np.array(steps, dtype=np.float64), axis=0)


def trajectory_l2(predictions: Sequence[str], references: Sequence[str | np.ndarray]) -> dict[str, float]:
    """Planning L2 (m) of trajectory answers, both protocols (``L2@1s`` …, ``UniAD/L2@1s`` …), and
    ``parsed`` (%). Text references hold displacements; array references [6, 2] are cumulative
    waypoints, as the API returns them."""
    _check_lengths(predictions, references)
    accumulator = PlanningAccumulator()
    parsed = []
    for i, (prediction, reference) in enumerate(zip(predictions, references)):
        truth = _reference(reference, text_waypoints, "trajectory", i)
        waypoints = text_waypoints(prediction)
        parsed.append(waypoints is not None)
        standing = np.zeros((NUM_WAYPOINTS, 2))  # the penalty for an answer that does not parse
        accumulator.update(standing if waypoints is None else waypoints, np.asarray(truth, dtype=np.float64))
    out = accumulator.compute()
    out.pop("num_samples", None)
    out["parsed"] = _percent(parsed)
    return out


_ARTICLES = re.compile(r"\b(a|an|the)\b")
_PUNCTUATION = re.compile(r"[^\w\s]")
_NUMBERS = {
    "zero": "0", "one": "1", "two": "2", "three": "3", "four": "4", "five": "5",
    "six": "6", "seven": "7", "eight": "8", "nine": "9", "ten": "10",
}


def normalize_answer(text: str) -> str:
    """VQA-style answer normalisation: ``"Two cars."`` → ``"2 cars"``, ``"The truck"`` → ``"truck"``."""
    text = _PUNCTUATION.sub(" ", text.lower())
    words = [_NUMBERS.get(word, word) for word in _ARTICLES.sub(" ", text).split()]
    return " ".join(words)


def exact_match_accuracy(predictions: Sequence[str], references: Sequence[str]) -> float:
    """nuScenes-QA-style accuracy (%): normalised prediction equals the normalised reference."""
    _check_lengths(predictions, references)
    return _percent([normalize_answer(p) == normalize_answer(r) for p, r in zip(predictions, references)])


# ---------------------------------------------------------------------------------------------- dataset


class QAAccumulator:
    """Collects (task, prediction, reference) triples and scores every task at the end.

    Example::

        acc = QAAccumulator()
        acc.update("status", "Yes.", True)
        acc.update("action", "Turn left.", "Turn left.")
        acc.compute()    # {"status_accuracy": 100.0, "action_accuracy": 100.0, "num/status": 1.0, ...}
    """

    def __init__(self) -> None:
        self.samples: dict[str, tuple[list[str], list[object]]] = {task: ([], []) for task in TASKS}
        self.heads: dict[str, tuple[list[str], list[str]]] = {task: ([], []) for task in TASKS}

    def update(self, task: str, prediction: str, reference: object, head: str | None = None) -> None:
        """Add one answer; ``task`` is one of ``TASKS``; ``head`` the heads' own answer, for the agreement."""
        if task not in self.samples:
            raise ValueError(f"task must be one of {list(TASKS)}, got {task!r}")
        predictions, references = self.samples[task]
        predictions.append(prediction)
        references.append(reference)
        if head is not None:
            self.heads[task][0].append(prediction)
            self.heads[task][1].append(head)

    def compute(self) -> dict[str, float]:
        """Metrics of the tasks that have answers: ``status_accuracy``, ``class_accuracy``,
        ``flow_error``, ``action_accuracy``, ``trajectory/<L2 key>``, ``exact_match``; ``num/<task>``."""
        out: dict[str, float] = {}
        for task, (predictions, references) in self.samples.items():
            if not predictions:
                continue
            if task == "status":
                out["status_accuracy"] = status_accuracy(predictions, references)  # type: ignore[arg-type]
            elif task == "class":
                out["class_accuracy"] = class_accuracy(predictions, references)  # type: ignore[arg-type]
                out["class_occupied_accuracy"] = class_occupancy_accuracy(predictions, references)  # type: ignore[arg-type]
                out["flow_error"] = flow_error(predictions, references)  # type: ignore[arg-type]
            elif task == "action":
                out["action_accuracy"] = action_accuracy(predictions, references)  # type: ignore[arg-type]
                out.update(action_accuracy_by_class(predictions, references))  # type: ignore[arg-type]
            elif task == "trajectory":
                for key, value in trajectory_l2(predictions, references).items():  # type: ignore[arg-type]
                    out[f"trajectory/{key}"] = value
            elif task == "caption":
                out.update(caption_scores(predictions, references))  # type: ignore[arg-type]
            else:
                out["exact_match"] = exact_match_accuracy(predictions, references)  # type: ignore[arg-type]
            out[f"num/{task}"] = float(len(predictions))
            answers, heads = self.heads[task]
            if answers:
                out[f"agreement/{task}"] = agreement(task, answers, heads)
                if task == "class":
                    out["agreement/flow"] = agreement("flow", answers, heads)
        return out
