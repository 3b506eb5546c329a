"""The paper's data engine: QA conversations written from ground truth with the exact templates and
answer formats of ``drivepi.model.prompts`` — occupancy status, occupancy class + velocity, safe action,
trajectory — and templated scene captions in place of the paper's InternVL3-78B stage.

Positions are drawn half occupied (first a class, uniformly among those present, then one of its voxels)
and half free (half of those right next to something, so "free" is not just "sky").

Example::

    records = generate_qa(truth, np.random.default_rng(0))
    records[0]   # {"scene": "scene_00000", "task": "status", "question": "Is the position ...", "answer": "Yes."}
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from drivepi.clients.wire import CLASSES, FREE_LABEL, GRID_SHAPE, MOVABLE_CLASSES, RANGE_MIN, VOXEL_SIZE
from drivepi.model import prompts
from drivepi.model.world.groundtruth import GroundTruth

TASKS = ("status", "class", "action", "trajectory", "caption")
DIRECTIONS = ("ahead", "ahead-left", "left", "behind-left", "behind", "behind-right", "right", "ahead-right")
LAYOUT_PHRASES = {"straight": "on a straight road", "intersection": "at a four-way intersection", "t_junction": "at a T-junction"}
ACTION_PHRASES = ("go straight", "turn left", "turn right", "stop")  # prompts.ACTIONS, inside a sentence
MOVING_SPEED = 0.2  # m/s above which an agent counts as moving
PLURALS = {"bus": "buses"}


@dataclass(frozen=True)
class QAConfig:
    """How many questions of each kind per scene, and what captions mention.

    Example::

        generate_qa(truth, rng, QAConfig(num_status=32, num_class=32))
    """

    num_status: int = 8
    num_class: int = 8
    hard_free: float = 0.5  # share of free positions drawn next to an occupied voxel
    caption_radius: float = 30.0
    caption_objects: int = 8


# ---------------------------------------------------------------------------------------------- positions


def sample_positions(labels: np.ndarray, rng: np.random.Generator, count: int, hard_free: float = 0.5) -> np.ndarray:
    """Grid indices [count,3]: ``count // 2`` occupied, balanced over the classes present, the rest free."""
    occupied = np.argwhere(labels != FREE_LABEL)  # [M,3]
    num_occupied = count // 2 if len(occupied) else 0
    picks = []
    if num_occupied:
        values = labels[tuple(occupied.T)]
        present = np.unique(values)
        for label in rng.choice(present, size=num_occupied):
            members = occupied[values == label]
            picks.append(members[rng.integers(len(members))])
    num_free = count - num_occupied
    num_hard = int(round(num_free * hard_free)) if len(occupied) else 0
    shape = np.array(GRID_SHAPE)

    def near_occupied() -> np.ndarray:  # within two voxels of an occupied one
        return occupied[rng.integers(len(occupied), size=64)] + rng.integers(-2, 3, size=(64, 3))

    def anywhere() -> np.ndarray:
        return rng.integers(0, shape, size=(64, 3))

    for propose, wanted in ((near_occupied, num_occupied + num_hard), (anywhere, count)):
        for _ in range(1000):  # rejection sampling; bounded so that a full grid cannot hang it
            if len(picks) >= wanted:
                break
            candidates = propose()
            candidates = candidates[((candidates >= 0) & (candidates < shape)).all(axis=1)]
            candidates = candidates[labels[tuple(candidates.T)] == FREE_LABEL]
            picks.extend(candidates[: wanted - len(picks)])
    if len(picks) < count:
        raise ValueError(f"the grid has too few free voxels to sample {num_free} free positions")
    return np.array(picks, dtype=np.int64).reshape(-1, 3)  # [count,3]


def position_weights(labels: np.ndarray, count: int = 8, hard_free: float = 0.5) -> np.ndarray:
    """float64 [X, Y, Z] summing to 1: how often :func:`sample_positions` asks about each voxel of the truth
    ``labels`` — exactly, over every voxel, not from a few draws. It depends on the truth alone, so a scene's
    weights serve every prediction scored on it (:func:`expected_status_accuracy`, :func:`expected_class_accuracy`).

    Each occupied class present weighs the same, and its voxels alike; a free voxel drawn next to something
    weighs the occupied voxels within two of it (the proposals that reach it); one drawn anywhere is uniform.
    A tuning bench reads these averages rather than the eight questions of a scene, whose noise (±2.5 points
    over 30 scenes) hides a completion rule's point.
    """
    from scipy import ndimage

    occupied = labels != FREE_LABEL
    if not occupied.any() or occupied.all():
        raise ValueError("labels: a grid with both occupied and free voxels is needed to ask about positions")
    num_occupied = count // 2
    num_hard = int(round((count - num_occupied) * hard_free))
    weights = np.zeros(labels.shape)
    classes = np.unique(labels[occupied])
    for label in classes:
        members = labels == label
        weights[members] = num_occupied / (count * len(classes) * members.sum())
    near = ndimage.convolve(occupied.astype(np.int32), np.ones((5, 5, 5), np.int32), mode="constant") * ~occupied
    weights += num_hard / count * near / near.sum()
    weights[~occupied] += (count - num_occupied - num_hard) / (count * (~occupied).sum())
    return weights


def expected_status_accuracy(predicted: np.ndarray, labels: np.ndarray, weights: np.ndarray) -> float:
    """The share (%) of status questions a ``predicted`` grid answers right on average over the positions asked
    about the truth ``labels`` (``weights``, :func:`position_weights`): right where it is occupied as the truth is."""
    return 100.0 * float(weights[(predicted != FREE_LABEL) == (labels != FREE_LABEL)].sum())


def expected_class_accuracy(predicted: np.ndarray, labels: np.ndarray, weights: np.ndarray) -> float:
    """As :func:`expected_status_accuracy` for the class answers: right where the grid names the truth's label
    (``free`` included)."""
    return 100.0 * float(weights[predicted == labels].sum())


# ---------------------------------------------------------------------------------------------- captions


@dataclass(frozen=True)
class CaptionObject:
    """One agent as a caption names it: class, distance (m) and direction from the ego, speed (m/s)."""

    name: str
    distance: float
    direction: str
    speed: float = 0.0


@dataclass(frozen=True)
class Caption:
    """What a caption says, as values: :func:`describe` makes it, :func:`format_caption` writes it and
    :func:`parse_caption` reads it back."""

    ego_speed: float
    layout: str
    action: int
    objects: tuple[CaptionObject, ...] = ()
    counts: dict[str, int] = field(default_factory=dict)
    cones: bool = False
    barriers: bool = False


def _speed(value: float) -> float:
    """Speed as a caption states it: to 0.1 m/s, and 0 for anything not counted as moving."""
    rounded = round(float(value), 1)
    return rounded if rounded > MOVING_SPEED else 0.0


def _direction(x: float, y: float) -> str:
    sector = int(np.round(np.arctan2(y, x) / (np.pi / 4))) % 8
    return DIRECTIONS[sector]


def seen_agents(truth: GroundTruth) -> np.ndarray:
    """bool [M]: the agents the newest LiDAR sweep hits (``truth.box_returns`` ≥ 1), the ones a caption tells of.

    As nuScenes' detection benchmark drops the annotations without a LiDAR (or radar) point: an agent hidden
    behind others leaves no trace in the frame, so no model can count it. On 24 tuning-world scenes 32 % of the agents had
    no return in the newest sweep, and even counting exactly every agent it hits would have matched the count
    of every agent in only 48 % of the classes."""
    return truth.box_returns >= 1


def describe(truth: GroundTruth, radius: float = 30.0, max_objects: int = 8) -> Caption:
    """The caption's content: ego state, road, action, of the agents the LiDAR sees (:func:`seen_agents`) the
    nearest ones and the counts per class, and whether it sees traffic cones and barriers (``truth.static_returns``:
    a cone hidden behind a parked car is as unknowable as the car behind a bus)."""
    seen = seen_agents(truth)
    boxes, box_labels = truth.boxes[seen].astype(np.float64), truth.box_labels[seen]
    centres = boxes[:, :2]
    distance = np.linalg.norm(centres, axis=1)
    speed = np.linalg.norm(boxes[:, 7:9], axis=1)
    order = [index for index in np.argsort(distance, kind="stable") if distance[index] <= radius][:max_objects]
    objects = tuple(
        CaptionObject(
            name=CLASSES[box_labels[index]],
            distance=round(float(distance[index]), 1),
            direction=_direction(*centres[index]),
            speed=_speed(speed[index]),
        )
        for index in order
    )
    counts = {name: int((box_labels == label).sum()) for label, name in enumerate(MOVABLE_CLASSES)}
    return Caption(
        ego_speed=_speed(np.linalg.norm(truth.ego_velocity)),
        layout=truth.layout,
        action=int(truth.action),
        objects=objects,
        counts={name: count for name, count in counts.items() if count},
        cones=bool(truth.static_returns[CLASSES.index("traffic_cone")]),
        barriers=bool(truth.static_returns[CLASSES.index("barrier")]),
    )


def _words(name: str) -> str:
    return name.replace("_", " ")


def _plural(name: str, count: int) -> str:
    words = _words(name)
    return words if count == 1 else PLURALS.get(words, words + "s")


def format_caption(caption: Caption) -> str:
    ego = f"driving at {caption.ego_speed:.1f} m/s" if caption.ego_speed > MOVING_SPEED else "standing still"
    sentences = [f"The ego car is {ego} {LAYOUT_PHRASES[caption.layout]}.", f"It should {ACTION_PHRASES[caption.action]}."]
    return " ".join(sentences) + " " + format_contents(caption.objects, caption.counts, caption.cones, caption.barriers)


def format_contents(objects: tuple[CaptionObject, ...], counts: dict[str, int], cones: bool, barriers: bool) -> str:
    """The caption's account of what is around: "Nearby: …. In the grid: …." and the static hazards."""
    sentences, parts = [], []
    for item in objects:
        walker = item.name == "pedestrian"
        if item.speed:
            state = f"{'walking' if walker else 'moving'} at {item.speed:.1f} m/s"
        else:
            state = "standing" if walker else "parked"
        parts.append(f"a {_words(item.name)} {item.distance:.1f} m {item.direction}, {state}")
    sentences.append("Nearby: " + ("; ".join(parts) if parts else "nothing") + ".")
    counted = [f"{count} {_plural(name, count)}" for name, count in counts.items()]
    sentences.append("In the grid: " + (", ".join(counted) if counted else "no agents") + ".")
    statics = [word for word, present in (("Traffic cones", cones), ("barriers", barriers)) if present]
    if statics:
        sentences.append(" and ".join(statics).capitalize() + " are on the road.")
    return " ".join(sentences)


# Barrier voxels a grid must hold for a caption to say barriers are on the road: one short segment's worth
# (2 m × 0.4 m × 1 m is 12–20 voxels). A predicted grid holds stray ones: on 30 tuning-world scenes (seed 2000)
# the shipped model drew 3–22 barrier voxels in 9 of the 13 scenes without any, and 8 or more (all but one
# 21 or more) in every scene with some; at 20 the caption was right in 90 % of them, against 70 % at 1.
BARRIER_MIN_VOXELS = 20


def static_hazards(labels: np.ndarray) -> tuple[bool, bool]:
    """Whether a caption says traffic cones, and barriers, are on the road, from an occupancy grid."""
    return (bool((labels == CLASSES.index("traffic_cone")).any()),
            int((labels == CLASSES.index("barrier")).sum()) >= BARRIER_MIN_VOXELS)


def describe_occupancy(labels: np.ndarray, flow: np.ndarray, radius: float = 30.0, max_objects: int = 8,
                       min_cells: int = 3) -> tuple[tuple[CaptionObject, ...], dict[str, int], bool, bool]:
    """What a caption says about the surroundings, read from an occupancy grid and its flow instead of boxes.

    Each agent is a connected group (8-neighbours in the bird's-eye view) of movable-class voxels of at
    least ``min_cells`` cells, named by its most common class (a predicted car is often part car, part
    truck); it stands at the group's centroid and moves at its voxels' median flow speed. So the model's
    captions can state what its own occupancy and flow heads predict (``grounding.py``).
    Returns (nearest objects, counts per class, traffic cones present, barriers present).
    """
    from scipy import ndimage

    movable = labels < len(MOVABLE_CLASSES)  # (X, Y, Z)
    groups, count = ndimage.label(movable.any(axis=2), structure=np.ones((3, 3)))
    x_centres = (np.arange(labels.shape[0]) + 0.5) * VOXEL_SIZE + RANGE_MIN[0]
    y_centres = (np.arange(labels.shape[1]) + 0.5) * VOXEL_SIZE + RANGE_MIN[1]
    found: list[tuple[float, CaptionObject]] = []
    counts: dict[str, int] = {}
    for group in range(1, count + 1):
        cells = np.argwhere(groups == group)
        if len(cells) < min_cells:
            continue
        voxels = movable & (groups == group)[:, :, None]
        name = MOVABLE_CLASSES[int(np.bincount(labels[voxels], minlength=len(MOVABLE_CLASSES)).argmax())]
        counts[name] = counts.get(name, 0) + 1
        x, y = x_centres[cells[:, 0]].mean(), y_centres[cells[:, 1]].mean()
        distance = float(np.hypot(x, y))
        if distance <= radius:
            # The median voxel speed, not the speed of the mean velocity: a predicted object's edge voxels
            # carry little flow and a vector mean drags walkers below the moving threshold (seed-2000 scenes:
            # 48 → 51 % of named objects right).
            speed = float(np.median(np.linalg.norm(flow[voxels].astype(np.float64), axis=1)))
            found.append((distance, CaptionObject(name, round(distance, 1), _direction(x, y), _speed(speed))))
    return surroundings(found, counts, labels, max_objects)


def surroundings(found: list[tuple[float, CaptionObject]], counts: dict[str, int], labels: np.ndarray,
                 max_objects: int) -> tuple[tuple[CaptionObject, ...], dict[str, int], bool, bool]:
    """The nearest ``max_objects`` of the (distance, agent) pairs ``found``, the counts in the box captions' class
    order, and the grid's static hazards: what :func:`describe_occupancy` and :func:`describe_detections` return."""
    found = sorted(found, key=lambda item: item[0])
    ordered = {name: counts[name] for name in MOVABLE_CLASSES if name in counts}  # as the box captions list them
    return (tuple(item for _, item in found[:max_objects]), ordered, *static_hazards(labels))


def expected_counts(detections: np.ndarray) -> np.ndarray:
    """Agents per movable class [8] that an object head's centres ``detections`` [K, ≥4] (x, y, class, score, …)
    add up to: each class's scores summed and rounded, the expected count when a score is the chance that its
    centre is an agent. Exact more often than counting the centres above one threshold, which must trade a
    missed agent against a false one for every class at once (tuning scenes, seed 2000, run 34 continued:
    33.3 % of the class counts exact against 23.9 % at 0.3)."""
    sums = np.bincount(detections[:, 2].astype(int), weights=detections[:, 3].astype(np.float64),
                       minlength=len(MOVABLE_CLASSES))
    return np.rint(sums).astype(int)


def stated_counts(detections: np.ndarray, counts: np.ndarray | None = None) -> np.ndarray:
    """Agents per movable class [8] a caption states: ``counts`` [C] rounded (``heads.calibrated_counts``) when
    given, else :func:`expected_counts` of the object head's centres ``detections``."""
    return expected_counts(detections) if counts is None else np.rint(np.asarray(counts, dtype=np.float64)).astype(int)


AGENT_COLUMNS = 11  # an agent row as DrivePI.agents gives it (heads.AGENT_FIELDS): x, y, class, score, z, l, w, h, yaw, vx, vy


def describe_detections(detections: np.ndarray, labels: np.ndarray, threshold: float, radius: float = 30.0,
                        max_objects: int = 8, counts: np.ndarray | None = None
                        ) -> tuple[tuple[CaptionObject, ...], dict[str, int], bool, bool]:
    """What a caption says about the surroundings from an object head's agents, with the occupancy grid for the
    static hazards: as :func:`describe_occupancy`, but the agents it names are the detected centres
    (``detections`` [K, 11], ``heads.AGENT_FIELDS``: x, y in metres, class, score, …, vx, vy) scoring
    ``threshold`` or more, each moving at its own velocity; its counts are ``counts`` [C] (expected agents per
    class, rounded; ``heads.calibrated_counts``) when given, else every centre's :func:`expected_counts`."""
    if detections.ndim != 2 or detections.shape[1] != AGENT_COLUMNS:
        raise ValueError(f"detections: want [K, {AGENT_COLUMNS}] agents (x … vx, vy), got {list(detections.shape)}")
    found: list[tuple[float, CaptionObject]] = []
    per_class = {name: int(count) for name, count in zip(MOVABLE_CLASSES, stated_counts(detections, counts)) if count}
    for x, y, label, _, *_, vx, vy in detections[detections[:, 3] >= threshold]:
        distance = float(np.hypot(x, y))
        if distance <= radius:
            speed = _speed(float(np.hypot(vx, vy)))
            found.append((distance, CaptionObject(MOVABLE_CLASSES[int(label)], round(distance, 1), _direction(x, y), speed)))
    return surroundings(found, per_class, labels, max_objects)


# Reading a layout off a grid: a cross road shows as road reaching at least ARM_LENGTH beyond the main road's
# band (its longest unbroken stretch), every metre of it holding ARM_MIN_AREA of road (a kerb's rounded
# corner reaches only its 3–7 m radius). Chosen on the training world's true grids (95 % right there; the
# junction can lie beyond the grid).
ARM_LENGTH = 9  # m
ARM_MIN_AREA = 2.5  # m² of road per metre of offset


def describe_layout(labels: np.ndarray) -> str:
    """The road layout ("straight", "t_junction" or "intersection") as an occupancy grid shows it.

    The road is the driveable surface with the agents on it (a car hides the road below). Its main axis
    is the road cells' principal direction (the ego drives along the main road, but may be mid-turn); a
    side of the main road's band with an unbroken ``ARM_LENGTH`` of road is a cross road's arm there:
    none is a straight road, one a T-junction, two a four-way intersection.
    """
    road = ((labels == CLASSES.index("driveable_surface")) | (labels < len(MOVABLE_CLASSES))).any(axis=2)
    cells = np.argwhere(road)
    if len(cells) < 3:
        return "straight"
    xy = (cells + 0.5) * VOXEL_SIZE + np.asarray(RANGE_MIN[:2])
    _, axes = np.linalg.eigh(np.cov((xy - xy.mean(axis=0)).T))
    across = xy @ axes[:, 0]  # offset from the main road's axis (the eigenvector of the smaller spread)
    edges = np.arange(np.floor(across.min()), np.ceil(across.max()) + 2.0)
    area = np.histogram(across, bins=edges)[0] * VOXEL_SIZE**2  # m² of road per metre of offset
    band = np.flatnonzero(area >= 0.5 * area.max())  # the main road: where the road is densest
    arms = 0
    for side in (area[band.max() + 1:], area[: band.min()]):
        runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], side >= ARM_MIN_AREA, [0]]))))[::2]
        arms += int(runs.max(initial=0) >= ARM_LENGTH)  # the longest stretch of road on that side
    return ("straight", "t_junction", "intersection")[arms]


_NAMES = {_words(name): name for name in MOVABLE_CLASSES}
_PLURAL_NAMES = {_plural(name, 2): name for name in MOVABLE_CLASSES}
_EGO = re.compile(r"The ego car is (?:driving at (\d+\.\d) m/s|standing still) (.+?)\. It should (go straight|turn left|turn right|stop)\.")
_OBJECT = re.compile(r"a ([a-z ]+?) (\d+\.\d) m ([a-z-]+), (?:(?:moving|walking) at (\d+\.\d) m/s|parked|standing)")
_COUNT = re.compile(r"(\d+) ([a-z ]+)")


def parse_caption(text: str) -> Caption | None:
    """A caption written by :func:`format_caption` back as values; None when it does not parse."""
    ego = _EGO.search(text)
    layouts = {phrase: name for name, phrase in LAYOUT_PHRASES.items()}
    if ego is None or ego.group(2) not in layouts or "Nearby: " not in text or "In the grid: " not in text:
        return None
    nearby = text.split("Nearby: ", 1)[1].split(". In the grid: ", 1)[0]
    objects = []
    for part in ([] if nearby.startswith("nothing") else nearby.rstrip(".").split("; ")):
        match = _OBJECT.fullmatch(part)
        if match is None or match.group(1) not in _NAMES:
            return None
        objects.append(CaptionObject(_NAMES[match.group(1)], float(match.group(2)), match.group(3),
                                     float(match.group(4)) if match.group(4) else 0.0))
    counts = {}
    grid = text.split("In the grid: ", 1)[1].split(".", 1)[0]
    for count, words in _COUNT.findall(grid):
        name = _PLURAL_NAMES.get(words) or _NAMES.get(words)
        if name is None:
            return None
        counts[name] = int(count)
    tail = text.split("In the grid: ", 1)[1]
    return Caption(
        ego_speed=float(ego.group(1)) if ego.group(1) else 0.0,
        layout=layouts[ego.group(2)],
        action=ACTION_PHRASES.index(ego.group(3)),
        objects=tuple(objects),
        counts=counts,
        cones="Traffic cones" in tail,
        barriers=re.search(r"\b[Bb]arriers are on the road", tail) is not None,
    )


# ---------------------------------------------------------------------------------------------- QA


def trajectory_steps(trajectory: np.ndarray) -> list[tuple[float, float]]:
    """Cumulative waypoints [6,2] → per-step displacements, as the trajectory answers write them."""
    steps = np.diff(np.vstack([[0.0, 0.0], np.asarray(trajectory, dtype=np.float64)]), axis=0)
    return [(float(dx), float(dy)) for dx, dy in steps]


def generate_qa(truth: GroundTruth, rng: np.random.Generator, config: QAConfig = QAConfig()) -> list[dict]:
    """Conversations for one scene: ``{"scene", "task", "question", "answer"}`` records."""
    records: list[dict] = []

    def add(task: str, question: str, answer: str) -> None:
        records.append({"scene": truth.name, "task": task, "question": question, "answer": answer})

    for i, j, k in sample_positions(truth.labels, rng, config.num_status, config.hard_free):
        position = prompts.format_position(int(i), int(j), int(k))
        add("status", prompts.STATUS_QUESTION.format(pos=position), prompts.format_status(truth.labels[i, j, k] != FREE_LABEL))
    for i, j, k in sample_positions(truth.labels, rng, config.num_class, config.hard_free):
        position = prompts.format_position(int(i), int(j), int(k))
        vx, vy = (float(v) for v in truth.flow[i, j, k])
        add("class", prompts.CLASS_QUESTION.format(pos=position), prompts.format_class(int(truth.labels[i, j, k]), vx, vy))
    add("action", prompts.ACTION_QUESTION, prompts.format_action(truth.action))
    add("trajectory", prompts.TRAJECTORY_QUESTION, prompts.format_trajectory(trajectory_steps(truth.trajectory)))
    caption = describe(truth, config.caption_radius, config.caption_objects)
    add("caption", prompts.CAPTION_QUESTION, format_caption(caption))
    return records
