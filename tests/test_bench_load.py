"""bench/load.py's data-engine workload and goodput accounting, and the static baseline's attribution: pure
functions, no server and no model weights (the world generator and the tokenizer only)."""

from __future__ import annotations

import importlib.util
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"drivepi_bench_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


load = _load("load")


@pytest.fixture(scope="module")
def questions():
    tokenizer = load.default_tokenizer()
    return [load.data_engine_questions(truth, tokenizer, seed) for seed, (_, truth) in enumerate(load.base_world(2, 0))]


def test_each_scene_has_the_data_engine_mix_with_real_answer_lengths(questions):
    for scene in questions:
        assert Counter(q.task for q in scene) == {"status": 8, "class": 8, "action": 1, "trajectory": 1, "caption": 1}
        lengths = {task: sorted({q.answer_tokens for q in scene if q.task == task}) for task in ("status", "action",
                                                                                                 "trajectory")}
        assert set(lengths["status"]) <= {3, 4} and lengths["action"] == [4] and lengths["trajectory"] == [80]
        caption = next(q.answer_tokens for q in scene if q.task == "caption")
        assert 150 <= caption <= 260


def test_the_plan_is_deterministic_poisson_and_follows_the_mix(questions):
    plan = load.data_engine_plan(questions, 600, request_rate=4.0, upload_share=0.05, seed=3)
    assert plan == load.data_engine_plan(questions, 600, request_rate=4.0, upload_share=0.05, seed=3)
    assert plan != load.data_engine_plan(questions, 600, request_rate=4.0, upload_share=0.05, seed=4)
    times = [request.at for request in plan]
    assert times == sorted(times) and times[0] == 0.0
    assert times[-1] / (len(times) - 1) == pytest.approx(1 / 4.0, rel=0.15)
    kinds = Counter(request.kind for request in plan)
    assert set(kinds) == {"upload", "status", "class", "action", "trajectory", "caption"}
    assert 0.02 < kinds["upload"] / len(plan) < 0.09
    assert kinds["status"] > 4 * kinds["caption"] and kinds["class"] > 4 * kinds["trajectory"]
    for request in plan:
        if request.kind == "upload":
            assert request.scene == -1 and request.max_new_tokens == 0
        else:
            asked = questions[request.scene]
            assert (request.kind, request.question, request.max_new_tokens) in asked


def test_parse_goodput_knows_itl99():
    assert load.parse_goodput(load.DATA_ENGINE_SLOS) == {"ttft": 0.2, "itl99": 0.05}
    with pytest.raises(Exception, match="itl99"):
        load.parse_goodput(["itl:50"])


def test_goodput_needs_ttft_and_the_answers_own_itl_p99():
    slos = load.parse_goodput(load.DATA_ENGINE_SLOS)

    def answer(ttft: float, itl: list[float], status: int = 200) -> load.RequestResult:
        return load.RequestResult("answer", status, 0.0, ttft + sum(itl), ttft, itl, len(itl) + 1, task="status")

    good = answer(0.1, [0.01] * 10)
    late = answer(0.3, [0.01] * 10)
    stalls = answer(0.1, [0.01] * 48 + [0.2] * 2)  # mean ITL 18 ms, p99 200 ms
    failed = answer(0.1, [0.01], status=500)
    upload = load.RequestResult("upload", 201, 0.0, 0.5, task="upload")  # no TTFT or ITL to hold it to
    assert stalls.itl99 == pytest.approx(0.2) and upload.itl99 is None
    assert [load.meets(r, slos) for r in (good, late, stalls, failed, upload)] == [True, False, False, False, True]
    summary = load.summarise([good, late, stalls, failed, upload], 2.0, slos)
    assert summary["goodput"] == pytest.approx(2 / 2.0)
    assert summary["goodput_token_throughput"] == pytest.approx(11 / 2.0)
    assert summary["output_token_throughput"] == pytest.approx((11 + 11 + 51) / 2.0)
    assert summary["by_task"]["status"] == {**summary["by_task"]["status"], "requests": 4, "good": 1}


def test_static_batches_stamp_each_request_by_the_steps_of_its_own_tokens(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))  # static_batching imports its sibling stock_generate
    static_batching = _load("static_batching")
    batcher = static_batching.StaticBatcher.__new__(static_batching.StaticBatcher)  # no model: steps are faked
    batcher.batch_size, batcher.upload_scenes = 2, ["scene"]
    calls = []

    def generate_batch(rows, max_new_tokens):
        calls.append((rows, max_new_tokens))
        stamps = []
        for _ in range(max_new_tokens):  # 5 ms steps
            time.sleep(0.005)
            stamps.append(time.perf_counter())
        return stamps

    batcher.generate_batch, batcher.encode = generate_batch, lambda scene: None
    plan = [load.PlannedRequest(0.0, "status", 0, "q1", 3), load.PlannedRequest(0.0, "caption", 1, "q2", 6),
            load.PlannedRequest(0.0, "upload"), load.PlannedRequest(0.0, "action", 0, "q3", 4)]
    served, duration = batcher.serve(plan)
    # Oldest first: the first two questions batch (6 steps), then the upload, then the last question alone.
    assert calls == [([(0, "q1"), (1, "q2")], 6), ([(0, "q3")], 4)]
    status, caption, upload, action = served
    assert status.output_tokens == 3 and caption.output_tokens == 6 and action.output_tokens == 4
    assert len(status.itl) == 2 and len(caption.itl) == 5 and min(caption.itl) >= 0.005
    assert status.itl == caption.itl[:2]  # the same steps
    assert status.ttft == pytest.approx(caption.ttft) and status.ttft < status.e2e
    assert status.e2e == pytest.approx(caption.e2e, abs=1e-3)  # both finish when the batch's generate() returns
    assert upload.ttft is None and caption.e2e <= upload.e2e <= action.ttft <= action.e2e <= duration


@pytest.mark.parametrize("name", sorted(path.stem for path in BENCH.glob("*.py")))
def test_every_benchmark_imports(name, monkeypatch):
    """A benchmark that no longer imports (a renamed model API) fails here, not when someone measures."""
    monkeypatch.syspath_prepend(str(BENCH))  # benchmarks import their siblings
    monkeypatch.syspath_prepend(str(BENCH.parent / "tests"))  # and the test support (one server spawner)
    assert callable(getattr(_load(name), "main", None)) or name in {"static_batching", "stock_generate"}
