"""Prompt templates and answer formats of the paper's data engine (DESIGN §6), and their parsers.

The model's chat layout, the data engine and the metrics all use these, so a question asked through the
API, a training sample and a scored answer agree to the character.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from drivepi.clients.wire import CLASSES, FREE_LABEL, GRID_SHAPE, NUM_WAYPOINTS, VOXEL_SIZE

SYSTEM_PREAMBLE = (
    "You are DrivePI, a driving assistant that sees the scene around the ego car. "
    f"The 3D occupancy grid has {GRID_SHAPE[0]}x{GRID_SHAPE[1]}x{GRID_SHAPE[2]} voxels of {VOXEL_SIZE} m; "
    "a position is written <OCC>(i, j, k)</OCC> with i forward, j left and k up, "
    "and the ego car is at <OCC>(100, 100, 2)</OCC>."
)

VISION_TOKEN = "<|vision|>"
IM_START, IM_END, END_OF_TEXT = "<|im_start|>", "<|im_end|>", "<|endoftext|>"
OCC_OPEN, OCC_CLOSE = "<OCC>", "</OCC>"
SPECIAL_TOKENS = (END_OF_TEXT, IM_START, IM_END, VISION_TOKEN, OCC_OPEN, OCC_CLOSE)

ACTIONS = ("Go straight.", "Turn left.", "Turn right.", "Stop.")
ACTION_NAMES = ("straight", "left", "right", "stop")

STATUS_QUESTION = "Is the position {pos} occupied?"
CLASS_QUESTION = (
    "What object is occupying position {pos}? If there is an object, please provide its name and "
    "predict the velocity; otherwise, answer 'free'."
)
ACTION_QUESTION = "What is the safe action of the ego car?"
TRAJECTORY_QUESTION = "Predict the future 6-frame trajectory of the ego car in the last."
CAPTION_QUESTION = "Describe the driving scene."


def chat_prefix(num_vision_tokens: int) -> str:
    """System turn and the start of the user turn up to the vision tokens: identical for every scene."""
    return f"{IM_START}system\n{SYSTEM_PREAMBLE}{IM_END}\n{IM_START}user\n" + VISION_TOKEN * num_vision_tokens


def chat_question(question: str) -> str:
    """What follows the vision tokens: the question and the opening of the assistant turn."""
    return f"\n{question}{IM_END}\n{IM_START}assistant\n"


def format_position(i: int, j: int, k: int) -> str:
    return f"{OCC_OPEN}({i}, {j}, {k}){OCC_CLOSE}"


_POSITION = re.compile(r"<OCC>\((\d+), (\d+), (\d+)\)</OCC>")


def parse_positions(text: str) -> list[tuple[int, int, int]]:
    """Every grid position ``<OCC>(i, j, k)</OCC>`` in a text, in order."""
    return [(int(i), int(j), int(k)) for i, j, k in _POSITION.findall(text)]


# ---------------------------------------------------------------------------------------------- answers


def format_status(occupied: bool) -> str:
    return "Yes." if occupied else "No."


def parse_status(text: str) -> bool | None:
    head = text.strip().lower()
    if head.startswith("yes"):
        return True
    if head.startswith("no"):
        return False
    return None


@dataclass(frozen=True)
class ClassAnswer:
    """A parsed occupancy-class answer: ``label`` index (16 = free) and velocity (m/s) for objects."""

    label: int
    vx: float = 0.0
    vy: float = 0.0


def format_class(label: int, vx: float = 0.0, vy: float = 0.0) -> str:
    if label == FREE_LABEL:
        return "free"
    return f"{{label: {CLASSES[label]}}}, {{vx: {vx:.2f}, vy: {vy:.2f}}}"


_CLASS = re.compile(r"\{label: ([a-z_]+)\}, \{vx: (-?\d+(?:\.\d+)?), vy: (-?\d+(?:\.\d+)?)\}")


def parse_class(text: str) -> ClassAnswer | None:
    stripped = text.strip()
    if stripped.lower().startswith("free"):
        return ClassAnswer(FREE_LABEL)
    match = _CLASS.search(stripped)
    if match is None or match.group(1) not in CLASSES:
        return None
    return ClassAnswer(CLASSES.index(match.group(1)), float(match.group(2)), float(match.group(3)))


def format_action(action: int) -> str:
    return ACTIONS[action]


def parse_action(text: str) -> int | None:
    stripped = text.strip()
    for index, action in enumerate(ACTIONS):
        if stripped.startswith(action.rstrip(".")):
            return index
    return None


def format_trajectory(displacements: list[tuple[float, float]]) -> str:
    """Per-step (dx, dy) displacements, as the paper's examples write them."""
    steps = ", ".join(f"({dx:.2f}, {dy:.2f})" for dx, dy in displacements)
    return f"Future {NUM_WAYPOINTS}-frame trajectory: [{steps}]"


_PAIR = re.compile(r"\((-?\d+(?:\.\d+)?), (-?\d+(?:\.\d+)?)\)")


def parse_trajectory(text: str) -> list[tuple[float, float]] | None:
    """Per-step displacements from a trajectory answer; None unless exactly six pairs are present."""
    pairs = [(float(x), float(y)) for x, y in _PAIR.findall(text)]
    return pairs if len(pairs) == NUM_WAYPOINTS else None
