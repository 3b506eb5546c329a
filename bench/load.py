"""Load generator for DrivePI Serve over HTTP, measuring the way ``vllm bench serve`` does.

    .venv/bin/python bench/load.py --spawn --request-rate 4 --num-requests 200     # open loop, Poisson
    .venv/bin/python bench/load.py --url http://host:8000 --concurrency 8          # closed loop
    .venv/bin/python bench/load.py --spawn --sweep 1,2,4,8 --num-requests 120      # docs/load.md + docs/load.png
    .venv/bin/python bench/load.py --spawn --workload data-engine --request-rate 12 --compare-static  # vs static generate()

Arrivals: with ``--request-rate R`` requests start open loop, inter-arrival times drawn from a gamma
distribution of shape ``--burstiness`` and mean 1/R (burstiness 1 is a Poisson process; below 1
burstier, above 1 more regular — as vLLM does), optionally capped by ``--max-concurrency``. With
``--concurrency C`` and no rate, C clients each send their next request when the last one ends.

Each request is one of a mix (``--mix upload=1,answer=6,occupancy=2,trajectory=1``): a scene upload
(a fresh body every time, so each costs a decode, preprocessing and a prefill), a streamed question
(the SSE answer route), an occupancy grid (sparse msgpack) or a trajectory, on a scene uploaded before
the run or during it. Reported: TTFT, TPOT, ITL (streamed answers) and E2E latency (every kind) as
mean / p50 / p90 / p99, request and output-token throughput, goodput under the ``--goodput`` SLOs, and
errors by status. The client runs on the same machine as a spawned server, so it competes for CPU.

``--workload data-engine`` replaces the mix by the data engine's questions: a planned open-loop run
(Poisson by default) whose questions are drawn from ``generate_qa`` on the pool's own scenes, so the
kinds come in ``QAConfig``'s proportions (8 status, 8 class, 1 action, 1 trajectory, 1 caption per
scene), each asking for its real answer's length in tokens (with ``ignore_eos``): status 3–4, class
2–24, action 4, trajectory 80, caption ~230. Scene uploads make ``--upload-share`` of the requests.
Its SLOs default to TTFT ≤ 200 ms and each answer's own ITL p99 ≤ 50 ms. ``--compare-static`` then
replays the same plan in-process through static batches of transformers ``generate()``
(bench/static_batching.py) and prints both side by side with the goodput ratio.

TTFT is measured at the client to the first token event. The server holds each token event until the
next token exists (so the last can carry the whole text, as TGI does): a client-side TTFT includes
one decode step more than the engine's ``drivepi_time_to_first_token_seconds``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import httpx
import numpy as np

from drivepi.clients.wire import Scene, encode_scene

if TYPE_CHECKING:
    from transformers import PreTrainedTokenizerBase

    from drivepi.model.world import GroundTruth

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))  # the one server spawner (tests/support)
from support.server import ServerProcess  # noqa: E402

QUESTIONS = (
    "What is the safe action of the ego car?",
    "Is the position <OCC>(83, 99, 5)</OCC> occupied?",
    "What object is occupying position <OCC>(112, 97, 3)</OCC>? If there is an object, please provide its name "
    "and predict the velocity; otherwise, answer 'free'.",
    "Predict the future 6-frame trajectory of the ego car in the last.",
    "Describe the driving scene.",
)
KINDS = ("upload", "answer", "occupancy", "trajectory")
MSGPACK = {"content-type": "application/msgpack"}
DOCS = Path(__file__).resolve().parent.parent / "docs"


# ------------------------------------------------------------------------------------------ results


@dataclass
class RequestResult:
    kind: str
    status: int  # HTTP status; 0 = transport error (refused, reset, timed out)
    started: float  # seconds since the run began
    e2e: float  # seconds from sending to the last byte
    ttft: float | None = None  # answers: seconds to the first token event
    itl: list[float] = field(default_factory=list)  # answers: gaps between token events
    output_tokens: int = 0
    error: str = ""  # error type from the body, a stream's error_type, or the transport error
    retry_after: str | None = None
    task: str = ""  # data-engine workload: the question's task ("status", …; "upload" for uploads)

    @property
    def ok(self) -> bool:
        return 200 <= self.status < 300 and not self.error

    @property
    def tpot(self) -> float | None:
        """Time per output token after the first, as vLLM defines it."""
        if self.ttft is None or self.output_tokens < 2:
            return None
        return (self.e2e - self.ttft) / (self.output_tokens - 1)

    @property
    def itl99(self) -> float | None:
        """p99 of this answer's own inter-token gaps (None with fewer than two token events)."""
        return float(np.percentile(self.itl, 99)) if self.itl else None


def percentiles(values: list[float]) -> dict[str, float | None]:
    """mean / p50 / p90 / p99 in milliseconds (None when there is nothing to summarise)."""
    if not values:
        return {"mean": None, "p50": None, "p90": None, "p99": None}
    array = np.asarray(values) * 1000
    return {"mean": float(array.mean()), **{f"p{q}": float(np.percentile(array, q)) for q in (50, 90, 99)}}


SLO_NAMES = ("ttft", "tpot", "itl99", "e2el")
DATA_ENGINE_SLOS = ["ttft:200", "itl99:50"]
FIXED_SLOS = ["ttft:1000", "tpot:100", "e2el:5000"]


def parse_goodput(specs: list[str]) -> dict[str, float]:
    """``["ttft:500", "e2el:5000"]`` → SLOs in seconds; keys ttft, tpot, itl99 (an answer's own ITL p99), e2el
    (milliseconds on the command line)."""
    slos = {}
    for spec in specs:
        name, _, value = spec.partition(":")
        if name not in SLO_NAMES or not value:
            raise argparse.ArgumentTypeError(f"--goodput: {spec!r} is not NAME:MS with NAME one of {', '.join(SLO_NAMES)}")
        slos[name] = float(value) / 1000
    return slos


def meets(result: RequestResult, slos: dict[str, float]) -> bool:
    """A good request: succeeded and within every SLO that applies to its kind (TTFT/TPOT/ITL for answers only)."""
    if not result.ok:
        return False
    if "e2el" in slos and result.e2e > slos["e2el"]:
        return False
    if "ttft" in slos and result.ttft is not None and result.ttft > slos["ttft"]:
        return False
    measured = {"tpot": result.tpot, "itl99": result.itl99}
    return not any(name in slos and value is not None and value > slos[name] for name, value in measured.items())


def summarise(results: list[RequestResult], duration: float, slos: dict[str, float]) -> dict:
    done = [r for r in results if r.ok]
    answers = [r for r in done if r.kind == "answer"]
    errors = Counter(f"{r.status} {r.error}".strip() for r in results if not r.ok)
    tokens = sum(r.output_tokens for r in done)
    good = [r for r in results if meets(r, slos)]
    tasks = sorted({r.task for r in results if r.task})
    return {
        "requests": len(results),
        "completed": len(done),
        "duration_s": duration,
        "request_throughput": len(done) / duration if duration else 0.0,
        "output_token_throughput": tokens / duration if duration else 0.0,
        "output_tokens": tokens,
        "goodput": len(good) / duration if duration else 0.0,
        "goodput_token_throughput": sum(r.output_tokens for r in good) / duration if duration else 0.0,
        "goodput_slos_ms": {name: value * 1000 for name, value in slos.items()},
        "errors": dict(sorted(errors.items())),
        "ttft_ms": percentiles([r.ttft for r in answers if r.ttft is not None]),
        "tpot_ms": percentiles([r.tpot for r in answers if r.tpot is not None]),
        "itl_ms": percentiles([gap for r in answers for gap in r.itl]),
        "e2el_ms": percentiles([r.e2e for r in done]),
        "e2el_ms_by_kind": {kind: percentiles([r.e2e for r in done if r.kind == kind]) for kind in KINDS},
        "count_by_kind": dict(Counter(r.kind for r in results)),
        "by_task": {task: {"requests": sum(r.task == task for r in results), "good": sum(r.task == task for r in good),
                           "ttft_ms": percentiles([r.ttft for r in done if r.task == task and r.ttft is not None]),
                           "e2el_ms": percentiles([r.e2e for r in done if r.task == task])} for task in tasks},
    }


# ------------------------------------------------------------------------------------------ workload


def parse_mix(spec: str) -> dict[str, float]:
    mix = {}
    for part in spec.split(","):
        kind, _, weight = part.partition("=")
        if kind not in KINDS:
            raise argparse.ArgumentTypeError(f"--mix: {kind!r} is not one of {', '.join(KINDS)}")
        mix[kind] = float(weight or 1)
    if not any(mix.values()):
        raise argparse.ArgumentTypeError("--mix: every weight is zero")
    return mix


def base_world(count: int, seed: int) -> list[tuple[Scene, GroundTruth]]:
    """Synthetic-world scenes (six cameras + multi-sweep LiDAR, ~2.4 MB each) and their truth, numpy and PIL only."""
    from drivepi.model.world import generate_scene

    return [generate_scene(seed + i) for i in range(count)]


def base_scenes(count: int, seed: int) -> list[Scene]:
    """The scenes of ``base_world``."""
    return [scene for scene, _ in base_world(count, seed)]


class Workload:
    """Draws request kinds from the mix and makes a fresh scene body per upload (a new timestamp)."""

    def __init__(self, scenes: list[Scene], mix: dict[str, float], max_new_tokens: int, seed: int) -> None:
        self.scenes, self.max_new_tokens = scenes, max_new_tokens
        self.kinds = [kind for kind in KINDS if mix.get(kind)]
        weights = np.asarray([mix[kind] for kind in self.kinds])
        self.weights = weights / weights.sum()
        self.rng = np.random.default_rng(seed)
        self.pool: list[str] = []  # scene ids the server holds (uploaded before or during the run)
        self._uploads = 0

    def next_body(self) -> bytes:
        scene = self.scenes[self._uploads % len(self.scenes)]
        self._uploads += 1
        # A distinct timestamp gives a distinct body, so a distinct content id: real work every time.
        return encode_scene(Scene(scene.lidar_points, scene.cameras, scene.ego, 1e6 + self._uploads + self.rng.random()))

    def next_request(self) -> tuple[str, dict]:
        kind = str(self.rng.choice(self.kinds, p=self.weights))
        if kind == "upload" or not self.pool:
            return "upload", {"body": self.next_body()}
        sid = self.pool[int(self.rng.integers(len(self.pool)))]
        if kind == "answer":
            question = QUESTIONS[int(self.rng.integers(len(QUESTIONS)))]
            # Fixed output lengths, as `vllm bench serve` does (ignore_eos): TPOT and throughput compare across runs.
            return kind, {"sid": sid, "json": {"question": question, "max_new_tokens": self.max_new_tokens, "stream": True,
                                                  "ignore_eos": True}}
        return kind, {"sid": sid}


class DataEngineQuestion(NamedTuple):
    task: str  # dataengine.TASKS: status, class, action, trajectory, caption
    question: str
    answer_tokens: int  # the reference answer's length in the model's tokens, with the closing <|im_end|>


def data_engine_questions(truth: GroundTruth, tokenizer: PreTrainedTokenizerBase, seed: int) -> list[DataEngineQuestion]:
    """One scene's questions as the data engine writes them (``QAConfig()``'s counts of each kind)."""
    from drivepi.model.world import generate_qa

    return [DataEngineQuestion(r["task"], r["question"], len(tokenizer(r["answer"], add_special_tokens=False).input_ids) + 1)
            for r in generate_qa(truth, np.random.default_rng(seed))]


def default_tokenizer() -> PreTrainedTokenizerBase:
    """The embedded default model's tokenizer (no weights loaded): what answer lengths are counted in."""
    from drivepi.model.checkpoint import DEFAULT_DIR
    from drivepi.model.tokenizer import load_tokenizer

    return load_tokenizer(DEFAULT_DIR)


@dataclass(frozen=True)
class PlannedRequest:
    at: float  # seconds after the run starts
    kind: str  # "upload" or the question's data-engine task
    scene: int = -1  # questions: index into the pool of scenes uploaded before the run
    question: str = ""
    max_new_tokens: int = 0


def data_engine_plan(questions: list[list[DataEngineQuestion]], num_requests: int, request_rate: float,
                     upload_share: float, seed: int, burstiness: float = 1.0) -> list[PlannedRequest]:
    """Arrival times, kinds and lengths for a run, fixed before it starts (so a baseline can replay them).

    ``questions[i]``: the questions about pool scene ``i``. Each request is an upload with probability
    ``upload_share``, else a question on a uniformly drawn pool scene, drawn uniformly from that scene's
    questions (so the kinds come in the data engine's proportions), asking for its answer's length.
    Inter-arrivals as ``run_load``: gamma of shape ``burstiness`` and mean 1/rate (1 = Poisson).
    """
    rng = np.random.default_rng(seed)
    plan, at = [], 0.0
    for _ in range(num_requests):
        if rng.random() < upload_share:
            plan.append(PlannedRequest(at, "upload"))
        else:
            scene = int(rng.integers(len(questions)))
            task, question, answer_tokens = questions[scene][int(rng.integers(len(questions[scene])))]
            plan.append(PlannedRequest(at, task, scene, question, answer_tokens))
        if request_rate != float("inf"):
            at += rng.gamma(burstiness, 1.0 / (request_rate * burstiness))
    return plan


async def send(client: httpx.AsyncClient, kind: str, spec: dict, t0: float, workload: Workload) -> RequestResult:
    started = time.perf_counter()
    result = RequestResult(kind, 0, started - t0, 0.0)
    try:
        if kind == "upload":
            response = await client.post("/v1/scenes", content=spec["body"], headers=MSGPACK)
            if response.status_code in (200, 201):
                workload.pool.append(response.json()["scene_id"])
        elif kind == "answer":
            await _stream_answer(client, spec, started, result)
            response = None
        elif kind == "occupancy":
            response = await client.get(f"/v1/scenes/{spec['sid']}/occupancy", params={"encoding": "sparse"})
        else:
            response = await client.get(f"/v1/scenes/{spec['sid']}/trajectory")
        if response is not None:
            _record_status(result, response)
        if result.status == 404 and spec.get("sid") in workload.pool:
            workload.pool.remove(spec["sid"])  # evicted from the server's cache: stop asking about it
    except httpx.HTTPError as exc:
        result.status, result.error = 0, type(exc).__name__
    result.e2e = time.perf_counter() - started
    return result


def _record_status(result: RequestResult, response: httpx.Response) -> None:
    result.status = response.status_code
    result.retry_after = response.headers.get("retry-after")
    if not response.is_success:
        try:
            result.error = response.json()["error"]["type"]
        except (ValueError, KeyError, TypeError):
            result.error = "unparsed_error_body"


async def _stream_answer(client: httpx.AsyncClient, spec: dict, started: float, result: RequestResult) -> None:
    async with client.stream("POST", f"/v1/scenes/{spec['sid']}/answer", json=spec["json"]) as response:
        if not response.is_success:
            await response.aread()
            _record_status(result, response)
            return
        result.status = response.status_code
        last = None
        async for line in response.aiter_lines():
            if not line.startswith("data:"):
                continue
            event = json.loads(line[5:])
            now = time.perf_counter()
            if "error" in event:
                result.error = event.get("error_type", "stream_error")
                return
            if result.ttft is None:
                result.ttft = now - started
            elif last is not None:
                result.itl.append(now - last)
            last = now
            details = event.get("details")
            result.output_tokens = details["generated_tokens"] if details else result.output_tokens + 1


async def prepare_pool(client: httpx.AsyncClient, workload: Workload, size: int) -> None:
    """Upload ``size`` scenes and compute their prefixes before the timed run."""
    for _ in range(size):
        response = await client.post("/v1/scenes", content=workload.next_body(), headers=MSGPACK)
        response.raise_for_status()
        sid = response.json()["scene_id"]
        warm = await client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTIONS[0], "max_new_tokens": 1})
        warm.raise_for_status()
        workload.pool.append(sid)


async def run_load(client: httpx.AsyncClient, workload: Workload, *, num_requests: int, request_rate: float,
                   burstiness: float, max_concurrency: int | None, concurrency: int | None, duration: float | None,
                   seed: int) -> tuple[list[RequestResult], float]:
    """Open loop (``request_rate``) or closed loop (``concurrency``); returns results and the wall time."""
    results: list[RequestResult] = []
    t0 = time.perf_counter()
    stop_at = t0 + duration if duration else float("inf")
    if concurrency:
        remaining = [num_requests]

        async def user() -> None:
            while remaining[0] > 0 and time.perf_counter() < stop_at:
                remaining[0] -= 1
                kind, spec = workload.next_request()
                results.append(await send(client, kind, spec, t0, workload))

        await asyncio.gather(*(user() for _ in range(concurrency)))
    else:
        rng = np.random.default_rng(seed + 1)
        limit = asyncio.Semaphore(max_concurrency) if max_concurrency else None
        tasks = []

        async def limited(kind: str, spec: dict) -> None:
            if limit is None:
                results.append(await send(client, kind, spec, t0, workload))
                return
            async with limit:
                results.append(await send(client, kind, spec, t0, workload))

        next_at = t0
        for _ in range(num_requests):
            if time.perf_counter() >= stop_at:
                break
            kind, spec = workload.next_request()
            tasks.append(asyncio.create_task(limited(kind, spec)))
            if request_rate != float("inf"):
                # Gamma(shape=k, scale=1/(rate·k)): mean 1/rate; k = 1 is Poisson (vLLM's burstiness).
                next_at += rng.gamma(burstiness, 1.0 / (request_rate * burstiness))
                await asyncio.sleep(max(0.0, next_at - time.perf_counter()))
        await asyncio.gather(*tasks)
    return results, time.perf_counter() - t0


async def run_plan(client: httpx.AsyncClient, workload: Workload, pool: list[str],
                   plan: list[PlannedRequest]) -> tuple[list[RequestResult], float]:
    """Open loop on a fixed plan: each request is sent at its time (uploads with a fresh body from ``workload``)."""
    t0 = time.perf_counter()

    async def planned(request: PlannedRequest) -> RequestResult:
        await asyncio.sleep(max(0.0, t0 + request.at - time.perf_counter()))
        if request.kind == "upload":
            result = await send(client, "upload", {"body": workload.next_body()}, t0, workload)
        else:
            body = {"question": request.question, "max_new_tokens": request.max_new_tokens, "stream": True,
                    "ignore_eos": True}
            result = await send(client, "answer", {"sid": pool[request.scene], "json": body}, t0, workload)
        result.task = request.kind
        return result

    results = await asyncio.gather(*(planned(request) for request in plan))
    return list(results), time.perf_counter() - t0


# ------------------------------------------------------------------------------------------ a server


def rss_mb(pid: int) -> float | None:
    """Resident set size of a local process (Linux), for soak runs."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


# ------------------------------------------------------------------------------------------ reports


def _ms(value: float | None) -> str:
    return "–" if value is None else f"{value:.0f}" if value >= 100 else f"{value:.1f}"


def print_summary(summary: dict, label: str) -> None:
    print(f"\n== {label}: {summary['completed']}/{summary['requests']} ok in {summary['duration_s']:.1f} s")
    print(f"   throughput {summary['request_throughput']:.2f} req/s, {summary['output_token_throughput']:.1f} tok/s, "
          f"goodput {summary['goodput']:.2f} req/s {summary['goodput_token_throughput']:.1f} tok/s "
          f"{summary['goodput_slos_ms'] or ''}")
    for name in ("ttft_ms", "tpot_ms", "itl_ms", "e2el_ms"):
        p = summary[name]
        print(f"   {name[:-3]:>5} ms  mean {_ms(p['mean'])}  p50 {_ms(p['p50'])}  p90 {_ms(p['p90'])}  p99 {_ms(p['p99'])}")
    for kind, p in summary["e2el_ms_by_kind"].items():
        if p["mean"] is not None:
            print(f"   e2e {kind:>10}: p50 {_ms(p['p50'])}  p99 {_ms(p['p99'])} ms")
    for task, t in summary["by_task"].items():
        print(f"   {task:>10}: {t['good']}/{t['requests']} good, TTFT p50 {_ms(t['ttft_ms']['p50'])}, "
              f"e2e p50 {_ms(t['e2el_ms']['p50'])} ms")
    print(f"   errors {summary['errors'] or 'none'}")


def machine_note() -> str:
    load = os.getloadavg()
    return (f"{platform.machine()} · {os.cpu_count()} CPUs · load average {load[0]:.2f} at the start · "
            f"Python {platform.python_version()}")


def write_sweep(rows: list[tuple[float, dict]], command: str, note: str, out_dir: Path) -> None:
    """docs/load.md (a table per offered rate) and docs/load.png (latency against load)."""
    slos = ", ".join(f"{name} ≤ {value:g} ms" for name, value in rows[0][1]["goodput_slos_ms"].items()) or "none"
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    out_dir.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Load sweep",
        "",
        "Written by `bench/load.py --sweep` (the sections after the table by hand); see "
        "[reliability.md](reliability.md) for how to read it.",
        "",
        f"```\n{command}\n```",
        "",
        note,
        "",
        f"Goodput counts requests within every SLO that applies to them: {slos}. TTFT / TPOT / ITL are of the "
        "streamed answers; E2E is over every kind. Latencies in milliseconds.",
        "",
        "| offered req/s | done | req/s | tok/s | goodput req/s | TTFT p50 / p99 ms | TPOT p50 ms | ITL p99 ms "
        "| E2E p50 / p99 ms | upload p50 ms | occupancy p50 ms | trajectory p50 ms | errors |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for rate, s in rows:
        kind = s["e2el_ms_by_kind"]
        errors = ", ".join(f"{k}: {v}" for k, v in s["errors"].items()) or "none"
        lines.append(
            f"| {rate:g} | {s['completed']}/{s['requests']} | {s['request_throughput']:.2f} "
            f"| {s['output_token_throughput']:.0f} | {s['goodput']:.2f} "
            f"| {_ms(s['ttft_ms']['p50'])} / {_ms(s['ttft_ms']['p99'])} | {_ms(s['tpot_ms']['p50'])} "
            f"| {_ms(s['itl_ms']['p99'])} | {_ms(s['e2el_ms']['p50'])} / {_ms(s['e2el_ms']['p99'])} "
            f"| {_ms(kind['upload']['p50'])} | {_ms(kind['occupancy']['p50'])} | {_ms(kind['trajectory']['p50'])} "
            f"| {errors} |")
    page = out_dir / "load.md"
    # Hand-written sections (from the first "## " heading on) stay after the regenerated table.
    text = page.read_text() if page.is_file() else ""
    kept = text[text.find("\n## "):] if "\n## " in text else ""
    page.write_text("\n".join(lines) + "\n" + kept)

    rates = [rate for rate, _ in rows]
    figure, (latency, throughput) = plt.subplots(1, 2, figsize=(11, 4.2))
    for key, label, style in (("ttft_ms", "TTFT", "o-"), ("e2el_ms", "E2E (all kinds)", "s-")):
        for q, alpha in (("p50", 1.0), ("p99", 0.55)):
            values = [s[key][q] if s[key][q] is not None else np.nan for _, s in rows]
            latency.plot(rates, values, style, alpha=alpha, label=f"{label} {q}")
    latency.set(xlabel="offered load (requests/s)", ylabel="latency (ms)", yscale="log", title="Latency vs offered load")
    for axes in (latency, throughput):
        if rates[-1] >= 4 * rates[0]:  # rates that double each step read best on a log axis
            axes.set_xscale("log", base=2)
            axes.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    latency.grid(True, which="both", alpha=0.3)
    latency.legend(fontsize=8)
    throughput.plot(rates, rates, "k:", label="offered")
    throughput.plot(rates, [s["request_throughput"] for _, s in rows], "o-", label="completed")
    throughput.plot(rates, [s["goodput"] for _, s in rows], "s-", label="goodput (SLOs)")
    throughput.set(xlabel="offered load (requests/s)", ylabel="requests/s", title="Throughput")
    throughput.grid(True, alpha=0.3)
    throughput.legend(fontsize=8)
    figure.suptitle("DrivePI Serve, tiny preset, CPU — " + note.split(" · load")[0], fontsize=9)
    figure.tight_layout()
    figure.savefig(out_dir / "load.png", dpi=110)
    plt.close(figure)


# ------------------------------------------------------------------------------------------ main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    target = parser.add_mutually_exclusive_group(required=True)
    target.add_argument("--url", help="a running server, e.g. http://127.0.0.1:8000")
    target.add_argument("--spawn", action="store_true", help="start a server of our own (CPU) for the run")
    parser.add_argument("--server-arg", action="append", default=[], help="extra flag for --spawn (repeat)")
    parser.add_argument("--server-threads", type=int,
                        help="--spawn: OMP_NUM_THREADS for the server (on a shared CPU, 1 beats oversubscribing)")
    parser.add_argument("--api-key", default=os.environ.get("DRIVEPI_API_KEY"))
    parser.add_argument("--request-rate", type=float, default=float("inf"), help="open loop: mean requests/s (inf: all at once)")
    parser.add_argument("--burstiness", type=float, default=1.0, help="gamma shape of inter-arrivals (1 = Poisson)")
    parser.add_argument("--max-concurrency", type=int, help="open loop: most requests in flight")
    parser.add_argument("--concurrency", type=int, help="closed loop: this many clients back to back")
    parser.add_argument("--num-requests", type=int, default=200)
    parser.add_argument("--duration", type=float, help="stop sending after this many seconds")
    parser.add_argument("--mix", type=parse_mix, default=parse_mix("upload=1,answer=6,occupancy=2,trajectory=1"))
    parser.add_argument("--max-new-tokens", type=int, default=32)
    parser.add_argument("--pool", type=int, default=4, help="scenes uploaded and prefilled before the run")
    parser.add_argument("--base-scenes", type=int, default=3, help="distinct synthetic scenes to draw uploads from")
    parser.add_argument("--workload", choices=("fixed", "data-engine"), default="fixed",
                        help="fixed: the --mix of kinds, --max-new-tokens each; data-engine: its questions, lengths and "
                             "proportions, uploads at --upload-share (see the module docstring)")
    parser.add_argument("--upload-share", type=float, default=0.05,
                        help="data-engine: share of uploads (0.05: one per 19 questions, as the data engine asks per scene)")
    parser.add_argument("--compare-static", action="store_true",
                        help="data-engine with --spawn: replay the plan through static transformers generate() batches "
                             "in this process after the server stops, and print the ratios")
    parser.add_argument("--static-batch-size", type=int, default=32)
    parser.add_argument("--goodput", nargs="*", metavar="SLO:MS",
                        help=f"SLOs (default {' '.join(FIXED_SLOS)}; data-engine: {' '.join(DATA_ENGINE_SLOS)})")
    parser.add_argument("--sweep", help="comma-separated request rates: one run each, then docs/load.md and docs/load.png")
    parser.add_argument("--out-dir", type=Path, default=DOCS, help="where --sweep writes load.md and load.png")
    parser.add_argument("--json", type=Path, help="write every summary (and per-request results) here")
    parser.add_argument("--timeout", type=float, default=120.0, help="client timeout per request, seconds")
    parser.add_argument("--seed", type=int, default=0)
    return parser


def slos_of(args: argparse.Namespace) -> dict[str, float]:
    default = DATA_ENGINE_SLOS if args.workload == "data-engine" else FIXED_SLOS
    return parse_goodput(default if args.goodput is None else args.goodput)


def plan_of(args: argparse.Namespace, world: list[tuple[Scene, GroundTruth]], rate: float) -> list[PlannedRequest]:
    """The data-engine plan for a rate: pool scene i is base scene i mod --base-scenes (as ``prepare_pool`` uploads)."""
    tokenizer = default_tokenizer()
    questions = [data_engine_questions(world[i % len(world)][1], tokenizer, args.seed + i) for i in range(args.pool)]
    return data_engine_plan(questions, args.num_requests, rate, args.upload_share, args.seed, args.burstiness)


async def main_async(args: argparse.Namespace, url: str,
                     world: list[tuple[Scene, GroundTruth]]) -> list[tuple[float, dict, list[RequestResult]]]:
    slos = slos_of(args)
    headers = {"Authorization": f"Bearer {args.api_key}"} if args.api_key else {}
    limits = httpx.Limits(max_connections=None, max_keepalive_connections=None)
    workload = Workload([scene for scene, _ in world], args.mix, args.max_new_tokens, args.seed)
    runs = []
    async with httpx.AsyncClient(base_url=url, headers=headers, timeout=args.timeout, limits=limits) as client:
        await prepare_pool(client, workload, args.pool)
        pool = list(workload.pool)  # the data-engine plan's scene indices name these, whatever uploads add later
        rates = [float(r) for r in args.sweep.split(",")] if args.sweep else [args.request_rate]
        for rate in rates:
            if args.workload == "data-engine":
                results, duration = await run_plan(client, workload, pool, plan_of(args, world, rate))
            else:
                results, duration = await run_load(
                    client, workload, num_requests=args.num_requests, request_rate=rate, burstiness=args.burstiness,
                    max_concurrency=args.max_concurrency, concurrency=None if args.sweep else args.concurrency,
                    duration=args.duration, seed=args.seed)
            summary = summarise(results, duration, slos)
            label = f"closed loop, {args.concurrency} clients" if args.concurrency and not args.sweep else f"{rate:g} req/s"
            print_summary(summary, label)
            runs.append((rate, summary, results))
    return runs


def run_static(args: argparse.Namespace, world: list[tuple[Scene, GroundTruth]]) -> tuple[dict, list[RequestResult]]:
    """The same plan through static generate() batches in this process (bench/static_batching.py)."""
    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling bench modules
    from static_batching import StaticBatcher

    from drivepi.model import load_default

    if args.server_threads:
        torch.set_num_threads(args.server_threads)  # as many threads as the server had
    scenes = [scene for scene, _ in world]
    plan = plan_of(args, world, args.request_rate)
    batcher = StaticBatcher(load_default(), [scenes[i % len(scenes)] for i in range(args.pool)], scenes,
                            args.static_batch_size)
    batcher.warm_up(next(request.question for request in plan if request.kind != "upload"))
    served, duration = batcher.serve(plan)
    results = [RequestResult("upload" if request.kind == "upload" else "answer", 200, request.at, outcome.e2e,
                             outcome.ttft, outcome.itl, outcome.output_tokens, task=request.kind)
               for request, outcome in zip(plan, served)]
    return summarise(results, duration, slos_of(args)), results


def print_comparison(engine: dict, static: dict, batch_size: int) -> None:
    print(f"\n== server (continuous batching) vs static generate() batches of {batch_size}")
    for key, label in (("goodput", "goodput req/s"), ("goodput_token_throughput", "goodput tok/s"),
                       ("request_throughput", "throughput req/s"), ("output_token_throughput", "throughput tok/s")):
        ratio = engine[key] / static[key] if static[key] else float("inf")
        print(f"   {label:>17}: server {engine[key]:8.2f}   static {static[key]:8.2f}   ratio {ratio:.2f}×")


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    if args.compare_static and not (args.spawn and args.workload == "data-engine" and not args.sweep):
        raise SystemExit("--compare-static needs --spawn and --workload data-engine, without --sweep (one machine, one plan)")
    note = machine_note()
    if args.spawn:
        note += f" · server OMP_NUM_THREADS={args.server_threads or os.environ.get('OMP_NUM_THREADS', 'unset')}"
    server = None
    if args.spawn:
        server = ServerProcess(*args.server_arg, threads=args.server_threads)
        server.wait_ready()
    world = base_world(args.base_scenes, args.seed)
    try:
        runs = asyncio.run(main_async(args, server.url if server else args.url, world))
        if server is not None:
            rss = rss_mb(server.process.pid)
            note += f" · server RSS {rss:.0f} MB after the runs" if rss else ""
    finally:
        if server is not None:
            server.stop(graceful=True, timeout=60)
    reports = [{"rate": rate, "summary": summary, "results": [asdict(r) for r in results]} for rate, summary, results in runs]
    if args.compare_static:
        static, static_results = run_static(args, world)
        print_summary(static, f"static generate() batches of {args.static_batch_size}, {args.request_rate:g} req/s")
        print_comparison(runs[0][1], static, args.static_batch_size)
        reports.append({"rate": args.request_rate, "static_batch_size": args.static_batch_size, "summary": static,
                        "results": [asdict(r) for r in static_results]})
    if args.json:
        args.json.write_text(json.dumps(reports, indent=1))
    if args.sweep:
        command = "python bench/load.py " + " ".join(argv if argv is not None else sys.argv[1:])
        write_sweep([(rate, summary) for rate, summary, _ in runs], command, note, args.out_dir)
        print(f"\nwrote {args.out_dir / 'load.md'} and {args.out_dir / 'load.png'}")


if __name__ == "__main__":
    main()
