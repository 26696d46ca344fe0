"""The OpenAI-compatible back end against a loopback chat-completions server."""

from __future__ import annotations

import base64
import json
import socket
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from slow_scenes import make_scene, straight_candidates

from hybrid_planner.slow.backends import BackendError, make_backend
from hybrid_planner.slow.backends.openai import OpenAIBackend
from hybrid_planner.slow.backends.rule_based import RuleBasedBackend
from hybrid_planner.slow.loopback import ChatServer, Reply
from hybrid_planner.slow.prompts import build_prompt
from hybrid_planner.slow.runner import AsyncSlowRunner, ReplayCache
from hybrid_planner.slow.schema import ANSWER_JSON_SCHEMA
from hybrid_planner.types import AgentKind, MetaAction

SCENE = make_scene(ego_v=15.0, specs=[(12, AgentKind.CAR, 25.0, 0.0, 0.0, 2.0)])
CANDS = straight_candidates(SCENE, k=2, dy=2.0)
GOOD = json.dumps(RuleBasedBackend().ask(None, SCENE))


def backend(server: ChatServer, **kw: Any) -> OpenAIBackend:
    opts: dict[str, Any] = dict(
        base_url=server.base_url, model="tiny-vlm", timeout_s=2.0, max_retries=0, backoff_s=0.01
    )
    opts.update(kw)
    b = make_backend("openai", **opts)
    assert isinstance(b, OpenAIBackend)
    return b


def decode(url: str) -> np.ndarray:
    assert url.startswith("data:image/png;base64,")
    buf = np.frombuffer(base64.b64decode(url.split(",", 1)[1]), dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    assert img is not None
    return img


def test_request_format_with_images_schema_and_key(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SLOW_TEST_KEY", "sk-test")
    prompt = build_prompt(SCENE, CANDS)
    with ChatServer([Reply(GOOD)]) as server:
        raw = backend(server, api_key_env="SLOW_TEST_KEY").ask(prompt, SCENE)
    assert json.loads(raw)["plan"][0] == "DECELERATE"
    (body,) = server.requests
    assert body["model"] == "tiny-vlm"
    assert body["response_format"]["type"] == "json_schema"
    assert body["response_format"]["json_schema"]["schema"] == ANSWER_JSON_SCHEMA
    system, user = body["messages"]
    assert system["role"] == "system" and user["role"] == "user"
    text, bev, front = user["content"]
    assert text == {"type": "text", "text": prompt.text}
    assert decode(bev["image_url"]["url"]).shape == prompt.bev_image.shape
    front_img = cv2.cvtColor(decode(front["image_url"]["url"]), cv2.COLOR_BGR2RGB)
    assert np.array_equal(front_img, prompt.front_image)
    assert server.headers[0]["Authorization"] == "Bearer sk-test"


def test_json_object_mode_and_no_key(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    with ChatServer([Reply(GOOD)]) as server:
        backend(server, response_format="json_object", send_bev_image=False).ask(
            build_prompt(SCENE, CANDS), SCENE
        )
    body = server.requests[0]
    assert body["response_format"] == {"type": "json_object"}
    assert len(body["messages"][1]["content"]) == 2  # text + front view only
    assert "Authorization" not in server.headers[0]


def test_http_500_is_retried_with_backoff_then_raises() -> None:
    with ChatServer([Reply(status=500)]) as server:
        b = backend(server, max_retries=2, backoff_s=0.05, backoff_factor=2.0)
        t0 = time.perf_counter()
        with pytest.raises(BackendError) as err:
            b.ask(build_prompt(SCENE, None), SCENE)
        elapsed = time.perf_counter() - t0
    assert err.value.reason_code == "http_5xx"
    assert len(server.requests) == 3
    assert elapsed >= 0.05 + 0.1


def test_retry_recovers_after_a_server_error() -> None:
    with ChatServer([Reply(status=503), Reply(GOOD)]) as server:
        raw = backend(server, max_retries=1).ask(build_prompt(SCENE, None), SCENE)
    assert json.loads(raw) == json.loads(GOOD) and len(server.requests) == 2


def test_client_error_is_not_retried() -> None:
    with ChatServer([Reply(status=400)]) as server:
        with pytest.raises(BackendError) as err:
            backend(server, max_retries=3).ask(build_prompt(SCENE, None), SCENE)
    assert err.value.reason_code == "http_4xx" and len(server.requests) == 1


def run_one(server: ChatServer, **kw: Any) -> tuple[AsyncSlowRunner, float]:
    """Submit once and poll until the answer is in; returns the worst submit/poll time [s]."""
    runner = AsyncSlowRunner(backend(server, **kw), ttl_s=5.0, timeout_s=0.5)
    worst = 0.0
    t0 = time.perf_counter()
    assert runner.submit(SCENE, CANDS, 0.0)
    worst = max(worst, time.perf_counter() - t0)
    t = 0.0
    while runner.busy:
        t += 0.1
        t0 = time.perf_counter()
        runner.poll(t, SCENE)
        worst = max(worst, time.perf_counter() - t0)
        time.sleep(0.01)
    runner.poll(t + 0.1, SCENE)
    runner.close()
    return runner, worst


CASES = [
    ([Reply("I cannot help with that.")], "not_json"),
    ([Reply('{"plan": ["STOP"], "speed": 0}')], "missing_field"),
    ([Reply(GOOD.replace("DECELERATE", "TELEPORT"))], "unknown_meta_action"),
    ([Reply(status=500)], "http_5xx"),
    ([Reply(raw_body=b"<html>gateway</html>")], "bad_response"),
    ([Reply(GOOD, delay_s=1.5)], "timeout"),
    ([Reply(GOOD.replace('"id": 12', '"id": 77'))], "unknown_object_id"),
]


@pytest.mark.parametrize(("replies", "reason"), CASES, ids=[c[1] for c in CASES])
def test_failures_are_counted_discards_and_never_block(replies: list[Reply], reason: str) -> None:
    with ChatServer(replies) as server:
        runner, worst = run_one(server, timeout_s=0.3)
    assert runner.discards.as_dict() == {reason: 1}
    assert runner.stats.get("accepted", 0) == 0
    assert worst < 5e-3, f"submit/poll took {worst * 1e3:.2f} ms"


def test_good_answer_reaches_the_planner_as_feedback() -> None:
    with ChatServer([Reply(f"Here you go:\n```json\n{GOOD}\n```")]) as server:
        runner, worst = run_one(server)
        fb = runner.poll(0.3, SCENE)
    assert worst < 5e-3
    assert fb is not None and fb.meta_actions[0] == MetaAction.DECELERATE
    assert fb.source == "openai" and runner.discards.total == 0


def test_recorded_vlm_run_replays_without_the_server(tmp_path: Path) -> None:
    path = tmp_path / "vlm.jsonl"
    script = [Reply(GOOD), Reply("garbage"), Reply(status=500), Reply(GOOD.replace("2.0", "1.5"))]

    def cycle(runner: AsyncSlowRunner) -> list[Any]:
        out = []
        for i in range(4):
            scene = make_scene(ego_v=15.0, ego_x=0.5 * i, specs=SCENE_SPECS, t=0.1 * i)
            out.append(runner.poll(scene.t, scene))
            runner.submit(scene, CANDS, scene.t)
        out.append(runner.poll(0.4, make_scene(ego_v=15.0, ego_x=2.0, specs=SCENE_SPECS)))
        return out

    with ChatServer(script) as server:
        rec = AsyncSlowRunner(
            backend(server), ttl_s=5.0, cache=ReplayCache(path, "record"), synchronous=True
        )
        recorded = cycle(rec)
    assert rec.discards.as_dict() == {"not_json": 1, "http_5xx": 1}
    rep = AsyncSlowRunner(None, ttl_s=5.0, cache=ReplayCache(path, "replay"), synchronous=True)
    assert cycle(rep) == recorded
    assert rep.discards.as_dict() == rec.discards.as_dict()
    assert recorded[-1] is not None and recorded[-1].v_target == pytest.approx(1.5)


SCENE_SPECS = [(12, AgentKind.CAR, 25.0, 0.0, 0.0, 2.0)]


def test_a_truncated_body_is_a_retried_connection_error() -> None:
    """A server that closes before sending the whole body (http.client.IncompleteRead) escaped
    as a raw exception: not a BackendError, not retried."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(5)
    hits: list[int] = []

    def serve() -> None:
        while True:
            try:
                conn, _ = sock.accept()
            except OSError:
                return
            hits.append(1)
            conn.recv(1 << 20)
            conn.sendall(
                b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n"
                b'Content-Length: 1000\r\n\r\n{"choices"'
            )
            conn.close()

    threading.Thread(target=serve, daemon=True).start()
    port = sock.getsockname()[1]
    b = make_backend(
        "openai", base_url=f"http://127.0.0.1:{port}/v1", max_retries=2, backoff_s=0.01
    )
    try:
        with pytest.raises(BackendError) as err:
            b.ask(build_prompt(SCENE, None), SCENE)
    finally:
        sock.close()
    assert err.value.reason_code == "connection_error" and len(hits) == 3


def test_total_timeout_bounds_every_attempt_and_wait() -> None:
    """The back end's own retries (10 s per attempt x 3 + back-off by default) outlived the
    runner's timeout, so the slot stayed busy ~30 s after the runner gave up: the planner sets
    total_timeout_s to slow.timeout_s."""
    with ChatServer([Reply(GOOD, delay_s=1.0)]) as server:
        b = backend(server, timeout_s=5.0, max_retries=5, backoff_s=0.05, total_timeout_s=0.4)
        t0 = time.perf_counter()
        with pytest.raises(BackendError) as err:
            b.ask(build_prompt(SCENE, None), SCENE)
        took = time.perf_counter() - t0
    assert err.value.reason_code == "timeout"
    assert took < 0.9


def test_planner_ties_the_openai_retries_to_the_slow_timeout() -> None:
    from hybrid_planner.config import PlannerConfig, SlowConfig
    from hybrid_planner.planner import _make_slow_runner

    cfg = PlannerConfig(slow=SlowConfig(backend="openai", timeout_s=1.5))
    runner = _make_slow_runner(cfg)
    assert runner.backend.config.total_timeout_s == 1.5
    runner.close()
    cfg = PlannerConfig(
        slow=SlowConfig(backend="openai", timeout_s=1.5, options=(("total_timeout_s", 9.0),))
    )
    runner = _make_slow_runner(cfg)
    assert runner.backend.config.total_timeout_s == 9.0  # the user's own choice stands
    runner.close()


@pytest.mark.parametrize(
    "bad",
    [
        {"timeout_s": 0.0},
        {"timeout_s": float("nan")},
        {"total_timeout_s": -1.0},
        {"max_retries": -1},
        {"max_retries": 1.5},
        {"backoff_s": float("inf")},
    ],
)
def test_openai_config_rejects_unusable_values(bad: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):
        OpenAIBackend(**bad)
