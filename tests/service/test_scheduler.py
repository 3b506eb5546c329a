"""The scheduler alone, without the model: plans, token budget, admission, dropping; the engine config."""

from __future__ import annotations

import time

import pytest

from drivepi.service.engine import (
    Cancelled,
    DeadlineExceeded,
    Draining,
    EngineConfig,
    Overloaded,
)
from drivepi.service.engine.requests import OccupancyItem, PrefillItem, Sequence, TrajectoryItem
from drivepi.service.engine.scheduler import Scheduler


def _sequence(num_tokens: int, **kwargs) -> Sequence:
    return Sequence(question_ids=[0] * num_tokens, **kwargs)


def _running(scheduler: Scheduler, count: int) -> None:
    scheduler.running = [_sequence(1) for _ in range(count)]


def _joiners(scheduler: Scheduler, now: float) -> list[int]:
    return [len(s.question_ids) for s in scheduler.schedule("decode", now).joiners]


def test_scheduler_token_budget_and_slots():
    scheduler = Scheduler(EngineConfig(max_running=4, step_token_budget=64))
    for num_tokens in (40, 40, 10):
        scheduler.admit(_sequence(num_tokens))
    now = time.monotonic()
    # 2 running leave 62 tokens: the first 40 fits, the second does not, and the queue stays in order.
    _running(scheduler, 2)
    assert _joiners(scheduler, now) == [40]
    assert len(scheduler.running) == 3  # a joiner runs from its plan on
    # 3 running leave one slot.
    assert _joiners(scheduler, now) == [40]
    assert _joiners(scheduler, now) == []
    _running(scheduler, 0)
    assert _joiners(scheduler, now) == [10]

    scheduler.admit(_sequence(500))
    _running(scheduler, 1)
    assert _joiners(scheduler, now) == []  # too long while others run…
    _running(scheduler, 0)
    assert _joiners(scheduler, now) == [500]  # …but an idle engine always takes one

    for _ in range(6):
        scheduler.admit(_sequence(1))
    _running(scheduler, 1)
    assert len(_joiners(scheduler, now)) == 3


def test_scheduler_plans_by_lane_and_drops_cancelled_and_expired_work():
    config = EngineConfig(max_queue=2, max_batch_size=2, max_batch_wait_ms=50)
    scheduler = Scheduler(config)
    now = time.monotonic()
    scheduler.admit(PrefillItem(scene_id="a", submitted=now))
    assert scheduler.schedule("background", now).prefills == []  # waits for company…
    assert scheduler.prefill_due_in(now) == pytest.approx(0.05)
    assert [i.scene_id for i in scheduler.schedule("background", now + 0.06).prefills] == ["a"]  # …but not for long
    scheduler.admit(PrefillItem(scene_id="b", submitted=now))
    scheduler.admit(PrefillItem(scene_id="c", submitted=now))
    with pytest.raises(Overloaded, match="prefill queue is full"):
        scheduler.admit(PrefillItem(scene_id="d", submitted=now))
    scheduler.admit(OccupancyItem(scene_id="b"))  # queues are bounded separately
    scheduler.admit(TrajectoryItem(scene_id="b", num_samples=2, seed=0))
    assert scheduler.depths() == {"prefill": 2, "occupancy": 1, "trajectory": 1, "decode": 0}
    scheduler.admit(live_running := _sequence(1))
    # The decode lane's plan takes no background work, and the background lane's no sequence.
    decode = scheduler.schedule("decode", now)
    assert decode.joiners == [live_running] and decode.decode and not decode.prefills and not decode.occupancy
    background = scheduler.schedule("background", now)
    assert [i.scene_id for i in background.prefills] == ["b", "c"]  # a full batch goes at once
    assert [type(i) for i in background.taken] == [PrefillItem, PrefillItem, OccupancyItem, TrajectoryItem]
    assert not background.joiners and not background.decode

    cancelled, expired, live = _sequence(1), _sequence(1, deadline=now - 1), _sequence(1)
    cancelled.cancelled = True
    for item in (cancelled, expired):
        scheduler.admit(item)
    plan = scheduler.schedule("decode", now)
    assert plan.joiners == []
    assert [(item, type(error)) for item, error in plan.dropped] == [(cancelled, Cancelled), (expired, DeadlineExceeded)]
    scheduler.admit(live)
    assert scheduler.schedule("decode", now).joiners == [live]
    # A running sequence that is cancelled leaves the running set at the next plan, with why.
    live_running.cancelled = True
    plan = scheduler.schedule("decode", now)
    assert [(item, type(error)) for item, error in plan.dropped] == [(live_running, Cancelled)]
    assert scheduler.running == [live]
    scheduler.finish([live])
    assert scheduler.running == [] and not scheduler.schedule("decode", now).decode
    assert scheduler.kind_of(live) == "decode" and scheduler.kind_of(OccupancyItem()) == "occupancy"

    scheduler.is_draining = True
    with pytest.raises(Draining):
        scheduler.admit(_sequence(1))


def test_engine_config_is_checked():
    with pytest.raises(ValueError, match="max_running"):
        EngineConfig(max_running=0)
    with pytest.raises(ValueError, match="max_batch_wait_ms"):
        EngineConfig(max_batch_wait_ms=-1)
