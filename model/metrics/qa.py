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

from ..prompts import ClassAnswer, parse_action, parse_class, parse_status, parse_trajectory
from .planning import PlanningAccumulator

TASKS = ("status", "class", "action", "trajectory", "exact")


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

    def update(self, task: str, prediction: str, reference: object) -> None:
        """Add one answer; ``task`` is one of ``TASKS``."""
        if task not in self.samples:
            raise ValueError(f"task must be one of {list(TASKS)}, got {task!r}")
        predictions, references = self.samples[task]
        predictions.append(prediction)
        references.append(reference)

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
                out["flow_error"] = flow_error(predictions, references)  # type: ignore[arg-type]
            elif task == "action":
                out["action_accuracy"] = action_accuracy(predictions, references)  # type: ignore[arg-type]
            elif task == "trajectory":
                for key, value in trajectory_l2(predictions, references).items():  # type: ignore[arg-type]
                    out[f"trajectory/{key}"] = value
            else:
                out["exact_match"] = exact_match_accuracy(predictions, references)  # type: ignore[arg-type]
            out[f"num/{task}"] = float(len(predictions))
        return out
