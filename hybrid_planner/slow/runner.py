"""The asynchronous slow-pathway runner and the record/replay cache.

The planner never waits for the slow pathway. :meth:`AsyncSlowRunner.submit` hands the cycle's
scene snapshot and candidates to a worker thread (at most one request in flight; a submit while
busy is skipped and counted in :attr:`AsyncSlowRunner.stats`) and returns at once. The worker
builds the prompt, asks the back end (or the replay cache), parses, validates and checks the
answer against the snapshot. :meth:`AsyncSlowRunner.poll` returns the latest accepted answer as
:class:`~hybrid_planner.types.Feedback` from the cycle after its request until it expires (TTL,
in scene time) or the scene has changed too much since the snapshot. Every failure — back-end
exception or timeout, unparsable or inconsistent answer, stale or outdated answer, replay miss —
becomes a counted discard in :attr:`AsyncSlowRunner.discards`, never an exception in the caller.

``synchronous=True`` waits inside ``submit`` for the answer (deterministic tests and replay),
but never longer than ``timeout_s``: a call still running then is abandoned and counted as a
timeout, as in the asynchronous mode (it finishes on the worker thread, which stays busy until
it returns; submits meanwhile are skipped). The answer still applies only from the next cycle.
A hung back-end call cannot be interrupted (Python threads cannot be killed): its daemon thread
lives until the call returns or the process ends.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from hybrid_planner.config import check_number
from hybrid_planner.slow.backends import BackendError, SlowBackend
from hybrid_planner.slow.consistency import ConsistencyError, DiscardCounter, check_consistency
from hybrid_planner.slow.parsing import parse_answer
from hybrid_planner.slow.prompts import Camera, Prompt, build_prompt
from hybrid_planner.slow.schema import AnswerError, SlowAnswer, to_feedback
from hybrid_planner.types import Candidates, Feedback, Scene, StateIdx

CacheMode = Literal["record", "replay", "off"]

#: Discard reasons the runner itself adds (back ends, parsing and consistency add theirs).
RUNNER_REASONS = (
    "timeout",  # the back end took longer than timeout_s (or raised a timeout itself)
    "backend_error",  # the back end raised something other than BackendError
    "prompt_error",  # the prompt could not be built
    "cache_miss",  # replay mode and no recorded answer for the prompt's hash
    "stale",  # the answer arrived after its TTL had run out
    "scene_changed",  # the ego moved more than max_scene_change since the snapshot
    "key_object_vanished",  # a key object of the answer is no longer in the scene
    "superseded",  # a newer accepted answer arrived before this one was ever applied
    "answer_error",  # checking or converting the answer raised something unforeseen (a bug)
)


@dataclass(frozen=True, slots=True)
class CacheEntry:
    """One recorded back-end call: the raw answer, or the reason the call failed."""

    raw: str | dict[str, Any] | None
    error: str | None = None
    backend: str = ""


class ReplayCache:
    """JSON-lines cache: prompt hash -> raw answer, to replay a VLM run without its server.

    Each line is ``{"hash": str, "raw": str | object | null, "error": str | null,
    "backend": str}``. In ``record`` mode existing lines are loaded and new calls appended (the
    last line for a hash wins); in ``replay`` mode the file is only read; ``off`` does nothing.

    Args:
        path: the ``.jsonl`` file.
        mode: ``"record"``, ``"replay"`` or ``"off"``.
    """

    def __init__(self, path: str | Path, mode: CacheMode = "record") -> None:
        if mode not in ("record", "replay", "off"):
            raise ValueError(f"ReplayCache.mode: expected record, replay or off, got {mode!r}")
        self.path = Path(path)
        self.mode: CacheMode = mode
        self._entries: dict[str, CacheEntry] = {}
        self._lock = threading.Lock()
        if mode == "replay" and not self.path.exists():
            raise FileNotFoundError(f"ReplayCache: {self.path} does not exist (replay mode)")
        if mode != "off" and self.path.exists():
            for n, line in enumerate(self.path.read_text(encoding="utf-8").splitlines()):
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                    self._entries[str(rec["hash"])] = CacheEntry(
                        raw=rec.get("raw"), error=rec.get("error"), backend=rec.get("backend", "")
                    )
                except (json.JSONDecodeError, KeyError, TypeError) as exc:
                    raise ValueError(f"{self.path}:{n + 1}: not a cache line ({exc})") from None

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    def get(self, key: str) -> CacheEntry | None:
        """The entry recorded for ``key`` (a prompt hash), or None."""
        with self._lock:
            return self._entries.get(key)

    def put(self, key: str, entry: CacheEntry) -> None:
        """Record ``entry`` under ``key`` (only in ``record`` mode)."""
        if self.mode != "record":
            return
        line = json.dumps(
            {"hash": key, "raw": entry.raw, "error": entry.error, "backend": entry.backend},
            sort_keys=True,
        )
        with self._lock:
            self._entries[key] = entry
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with self.path.open("a", encoding="utf-8") as f:
                f.write(line + "\n")


@dataclass(slots=True)
class _Request:
    seq: int
    t: float
    scene: Scene
    candidates: Candidates | None
    wall_start: float
    abandoned: bool = False


@dataclass(slots=True)
class _Result:
    request: _Request
    answer: SlowAnswer
    feedback: Feedback


class AsyncSlowRunner:
    """Runs a slow back end beside the planner loop without ever blocking it.

    Args:
        backend: the back end; may be None in replay mode (every answer comes from the cache).
        ttl_s: [s] scene time an answer stays valid after its request's snapshot time.
        max_scene_change: [m] an answer is dropped once the ego is this far from the snapshot.
        timeout_s: [s] wall time a back-end call may take; later answers are discarded.
        cache: record/replay cache, or None.
        synchronous: wait inside :meth:`submit` for the answer, at most ``timeout_s`` (for
            deterministic runs).
        camera: camera for the visual prompt (default :meth:`Camera.default`).
        front_image: callable ``scene -> (H, W, 3) uint8`` RGB camera image, or None to render
            a synthetic front view.
    """

    def __init__(
        self,
        backend: SlowBackend | None,
        ttl_s: float = 3.0,
        max_scene_change: float = 15.0,
        timeout_s: float = 5.0,
        cache: ReplayCache | None = None,
        *,
        synchronous: bool = False,
        camera: Camera | None = None,
        front_image: Callable[[Scene], np.ndarray] | None = None,
    ) -> None:
        for name, value in (
            ("ttl_s", ttl_s),
            ("timeout_s", timeout_s),
            ("max_scene_change", max_scene_change),
        ):
            check_number(f"AsyncSlowRunner.{name}", value)
        if backend is None and (cache is None or cache.mode != "replay"):
            raise ValueError("AsyncSlowRunner: backend may only be None in replay mode")
        self.backend = backend
        self.ttl_s = float(ttl_s)
        self.max_scene_change = float(max_scene_change)
        self.timeout_s = float(timeout_s)
        self.cache = cache
        self.synchronous = bool(synchronous)
        self.camera = camera
        self.front_image = front_image
        self.discards = DiscardCounter()
        #: counts of events: submitted, skipped_busy, answered, accepted, applied, expired
        self.stats: dict[str, int] = {}
        #: the last prompt built (for inspection and saving)
        self.last_prompt: Prompt | None = None
        #: the last accepted answer
        self.last_answer: SlowAnswer | None = None
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._idle = threading.Condition(self._lock)
        self._queued: _Request | None = None
        self._in_flight: _Request | None = None
        self._pending: _Result | None = None
        self._active: _Result | None = None
        self._seq = 0
        self._applied_seq = -1
        self._closed = False
        self._thread: threading.Thread | None = None
        # started here, not in submit(): starting a thread can take milliseconds
        self._ensure_thread()

    # ------------------------------------------------------------------ public

    @property
    def busy(self) -> bool:
        """True while a request is queued or in flight."""
        with self._lock:
            return self._queued is not None or self._in_flight is not None

    def submit(self, scene: Scene, candidates: Candidates | None, t: float | None = None) -> bool:
        """Ask the slow pathway about this cycle; never blocks (``synchronous``: at most
        ``timeout_s``).

        Args:
            scene: the cycle's scene (an immutable snapshot).
            candidates: the cycle's candidates, drawn into the prompt, or None.
            t: [s] scene time of the request (default ``scene.t``).

        Returns:
            True if the request was accepted, False if one is still in flight (skipped).
        """
        t_req = float(scene.t if t is None else t)
        with self._lock:
            if self._closed:
                raise RuntimeError("AsyncSlowRunner: submit after close()")
            if self._queued is not None or self._in_flight is not None:
                self._count("skipped_busy")
                return False
            self._seq += 1
            req = _Request(self._seq, t_req, scene, candidates, time.perf_counter())
            self._count("submitted")
            self._queued = req
            self._ensure_thread()
            self._wake.notify()
            if self.synchronous:  # wait for the worker, at most timeout_s
                deadline = req.wall_start + self.timeout_s
                while self._queued is req or self._in_flight is req:
                    left = deadline - time.perf_counter()
                    if left <= 0.0:
                        req.abandoned = True
                        self.discards.add("timeout")
                        break
                    self._idle.wait(left)
        return True

    def poll(self, t: float, scene: Scene) -> Feedback | None:
        """The feedback that applies at time ``t``, or None.

        An answer applies from the first poll with ``t`` after its request's time until
        ``t >= request time + ttl_s``; it is dropped (and counted) when the ego moved more than
        ``max_scene_change`` from the snapshot or one of its key objects left the scene.

        Args:
            t: [s] the current scene time.
            scene: the current scene.
        """
        with self._lock:
            req = self._in_flight
            if req is not None and not req.abandoned:
                if time.perf_counter() - req.wall_start > self.timeout_s:
                    req.abandoned = True
                    self.discards.add("timeout")
            pending = self._pending
            if pending is not None and t > pending.request.t:
                self._pending = None
                if t >= pending.feedback.expires_at:
                    self.discards.add("stale")
                else:
                    self._active = pending
            active = self._active
            if active is None:
                return None
            if t >= active.feedback.expires_at:
                self._active = None
                self._count("expired")
                return None
            reason = self._scene_change(active, scene)
            if reason is not None:
                self._active = None
                self.discards.add(reason)
                return None
            self._mark_applied(active)
            return active.feedback

    def wait(self, timeout_s: float = 10.0) -> bool:
        """Block until no request is queued or in flight (for tests and shutdown).

        Returns:
            True if idle, False if ``timeout_s`` [s] passed first.
        """
        deadline = time.perf_counter() + timeout_s
        with self._lock:
            while self._queued is not None or self._in_flight is not None:
                left = deadline - time.perf_counter()
                if left <= 0:
                    return False
                self._idle.wait(left)
            return True

    def close(self, timeout_s: float = 1.0) -> None:
        """Stop the worker thread: an idle one is joined (at most ``timeout_s``); an in-flight
        call is abandoned, not interrupted nor waited for (its thread ends when it returns)."""
        with self._lock:
            self._closed = True
            self._queued = None
            self._wake.notify_all()
            thread = self._thread
            busy = self._in_flight is not None
            if self._in_flight is not None:
                self._in_flight.abandoned = True
        if thread is not None and not busy:
            thread.join(timeout_s)

    def __enter__(self) -> AsyncSlowRunner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ internals

    def _count(self, name: str) -> None:
        self.stats[name] = self.stats.get(name, 0) + 1

    def _mark_applied(self, result: _Result) -> None:
        if result.request.seq != self._applied_seq:
            self._applied_seq = result.request.seq
            self._count("applied")

    def _scene_change(self, result: _Result, scene: Scene) -> str | None:
        snap = result.request.scene.ego.state
        now = scene.ego.state
        moved = float(np.hypot(*(now[: StateIdx.Y + 1] - snap[: StateIdx.Y + 1])))
        if moved > self.max_scene_change:
            return "scene_changed"
        present = {int(i) for i in scene.agents.ids}
        if any(o.id not in present for o in result.answer.key_objects):
            return "key_object_vanished"
        return None

    def _ensure_thread(self) -> None:
        if self._thread is None or not self._thread.is_alive():
            self._thread = threading.Thread(target=self._worker, name="slow-pathway", daemon=True)
            self._thread.start()

    def _worker(self) -> None:
        while True:
            with self._lock:
                while self._queued is None and not self._closed:
                    self._wake.wait()
                if self._closed:
                    return
                req = self._queued
                assert req is not None
                self._queued = None
                self._in_flight = req
            try:
                self._process(req)
            finally:
                with self._lock:
                    self._in_flight = None
                    self._idle.notify_all()

    def _discard(self, req: _Request, reason: str) -> None:
        with self._lock:
            if not req.abandoned:  # an abandoned request was counted as a timeout already
                self.discards.add(reason)

    def _process(self, req: _Request) -> None:
        """Prompt -> raw answer -> validated answer -> pending feedback (or a discard)."""
        try:
            image = None if self.front_image is None else self.front_image(req.scene)
            prompt = build_prompt(req.scene, req.candidates, self.camera, front_image=image)
        except Exception:  # noqa: BLE001 - any failure is a counted discard, by design
            self._discard(req, "prompt_error")
            return
        self.last_prompt = prompt
        raw, backend_name, error = self._raw_answer(prompt, req.scene)
        elapsed = time.perf_counter() - req.wall_start
        if error is None and elapsed > self.timeout_s:
            error = "timeout"
        if error is not None:
            self._discard(req, error)
            return
        if raw is None:  # a back end (or a recorded line) with no answer and no error
            self._discard(req, "not_json")
            return
        try:
            answer = parse_answer(raw, backend=backend_name)
            check_consistency(answer, req.scene)
            feedback = to_feedback(answer, req.t, self.ttl_s)
        except (AnswerError, ConsistencyError) as exc:
            self._discard(req, exc.reason_code)
            return
        except Exception:  # noqa: BLE001 - an answer must never break the planner
            self._discard(req, "answer_error")
            return
        with self._lock:
            self._count("answered")
            if req.abandoned:
                return
            self._count("accepted")
            if self._pending is not None:
                self.discards.add("superseded")
            self._pending = _Result(req, answer, feedback)
            self.last_answer = answer

    def _raw_answer(
        self, prompt: Prompt, scene: Scene
    ) -> tuple[str | dict[str, Any] | None, str, str | None]:
        """(raw answer, back-end name, error reason) from the cache or the back end."""
        cache = self.cache
        if cache is not None and cache.mode == "replay":
            entry = cache.get(prompt.hash)
            if entry is None:
                return None, "", "cache_miss"
            return entry.raw, entry.backend, entry.error
        assert self.backend is not None
        name = str(getattr(self.backend, "name", type(self.backend).__name__))
        try:
            raw = self.backend.ask(prompt, scene)
        except BackendError as exc:
            if cache is not None:
                cache.put(prompt.hash, CacheEntry(raw=None, error=exc.reason_code, backend=name))
            return None, name, exc.reason_code
        except TimeoutError:
            if cache is not None:
                cache.put(prompt.hash, CacheEntry(raw=None, error="timeout", backend=name))
            return None, name, "timeout"
        except Exception:  # noqa: BLE001 - a broken back end must never break the planner
            if cache is not None:
                cache.put(prompt.hash, CacheEntry(raw=None, error="backend_error", backend=name))
            return None, name, "backend_error"
        if cache is not None:
            cache.put(prompt.hash, CacheEntry(raw=raw, backend=name))
        return raw, name, None


__all__ = ["AsyncSlowRunner", "CacheEntry", "DiscardCounter", "ReplayCache", "RUNNER_REASONS"]
