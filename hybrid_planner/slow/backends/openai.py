"""Back end for any OpenAI-compatible chat-completions endpoint (vLLM, llama.cpp server, Ollama).

Uses only the standard library (:mod:`urllib.request`). The prompt text and both prompt images
(as base64 PNG ``data:`` URLs) go in one user message; with ``structured_output`` the request
carries ``response_format={"type": "json_schema", ...}`` with
:data:`~hybrid_planner.slow.schema.ANSWER_JSON_SCHEMA` (vLLM, llama.cpp and Ollama accept it;
``"json_object"`` asks for plain JSON mode). Timeouts, connection errors, HTTP 429 and 5xx are
retried with exponential back-off; failures raise
:class:`~hybrid_planner.slow.backends.BackendError` with a reason code.
"""

from __future__ import annotations

import base64
import dataclasses
import http.client
import json
import os
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from typing import Any, Literal

from hybrid_planner.config import check_number
from hybrid_planner.slow.backends import BackendError
from hybrid_planner.slow.prompts import Prompt, encode_png
from hybrid_planner.slow.schema import ANSWER_JSON_SCHEMA
from hybrid_planner.types import Scene

DEFAULT_SYSTEM_PROMPT = (
    "You are a careful driving assistant. Answer only with the JSON object requested, using "
    "only object ids that appear in the agent table."
)


@dataclass(frozen=True, slots=True)
class OpenAIConfig:
    """Connection and request settings of :class:`OpenAIBackend`."""

    base_url: str = "http://127.0.0.1:8000/v1"  # server root; /chat/completions is appended
    model: str = "Qwen/Qwen2-VL-2B-Instruct"  # model name the server knows
    api_key_env: str | None = "OPENAI_API_KEY"  # env var holding the key; unset -> no header
    timeout_s: float = 10.0  # [s] per HTTP attempt
    total_timeout_s: float | None = None  # [s] all attempts and back-off waits together (the
    # planner sets it to slow.timeout_s unless given, so that an abandoned call frees the slot
    # in time); None: only the per-attempt limit
    max_retries: int = 2  # extra attempts after the first
    backoff_s: float = 0.5  # [s] wait before the first retry
    backoff_factor: float = 2.0  # [-] each further wait is this times longer
    response_format: Literal["json_schema", "json_object", "none"] = "json_schema"
    send_bev_image: bool = True  # attach the BEV raster
    send_front_image: bool = True  # attach the front view with waypoints
    temperature: float = 0.0  # [-] sampling temperature
    max_tokens: int = 768  # [-] answer length limit
    system_prompt: str = DEFAULT_SYSTEM_PROMPT

    def __post_init__(self) -> None:
        check_number("OpenAIConfig.timeout_s", self.timeout_s)
        if self.total_timeout_s is not None:
            check_number("OpenAIConfig.total_timeout_s", self.total_timeout_s)
        if isinstance(self.max_retries, bool) or not (
            isinstance(self.max_retries, int) and self.max_retries >= 0
        ):
            raise ValueError(f"OpenAIConfig.max_retries: an integer >= 0, got {self.max_retries!r}")
        for name in ("backoff_s", "backoff_factor"):
            check_number(f"OpenAIConfig.{name}", getattr(self, name), zero_ok=True)


def image_data_url(image: Any) -> str:
    """``data:image/png;base64,...`` URL of an RGB ``(H, W, 3) uint8`` image."""
    return "data:image/png;base64," + base64.b64encode(encode_png(image)).decode("ascii")


class OpenAIBackend:
    """Asks an OpenAI-compatible chat-completions server; returns the message content (text).

    Args:
        config: settings (default :class:`OpenAIConfig`); keyword ``options`` override fields.
    """

    name = "openai"

    def __init__(self, config: OpenAIConfig | None = None, **options: Any) -> None:
        base = config or OpenAIConfig()
        if options:
            known = {f.name for f in dataclasses.fields(OpenAIConfig)}
            unknown = sorted(set(options) - known)
            if unknown:
                raise TypeError(f"OpenAIBackend: unknown options {unknown}")
            base = dataclasses.replace(base, **options)
        if base.response_format not in ("json_schema", "json_object", "none"):
            raise ValueError(f"OpenAIBackend.response_format: bad value {base.response_format!r}")
        self.config = base
        self.url = base.base_url.rstrip("/") + "/chat/completions"

    def request_body(self, prompt: Prompt) -> dict[str, Any]:
        """The JSON body of the chat-completions request for ``prompt``."""
        cfg = self.config
        content: list[dict[str, Any]] = [{"type": "text", "text": prompt.text}]
        if cfg.send_bev_image:
            content.append(
                {"type": "image_url", "image_url": {"url": image_data_url(prompt.bev_image)}}
            )
        if cfg.send_front_image:
            content.append(
                {"type": "image_url", "image_url": {"url": image_data_url(prompt.front_image)}}
            )
        body: dict[str, Any] = {
            "model": cfg.model,
            "messages": [
                {"role": "system", "content": cfg.system_prompt},
                {"role": "user", "content": content},
            ],
            "temperature": cfg.temperature,
            "max_tokens": cfg.max_tokens,
        }
        if cfg.response_format == "json_schema":
            body["response_format"] = {
                "type": "json_schema",
                "json_schema": {
                    "name": "slow_answer",
                    "schema": ANSWER_JSON_SCHEMA,
                    "strict": True,
                },
            }
        elif cfg.response_format == "json_object":
            body["response_format"] = {"type": "json_object"}
        return body

    def _headers(self) -> dict[str, str]:
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        env = self.config.api_key_env
        key = os.environ.get(env) if env else None
        if key:
            headers["Authorization"] = f"Bearer {key}"
        return headers

    def _once(self, data: bytes, timeout_s: float) -> str:
        req = urllib.request.Request(self.url, data=data, headers=self._headers(), method="POST")
        try:
            with urllib.request.urlopen(req, timeout=timeout_s) as resp:
                payload = resp.read()
        except urllib.error.HTTPError as exc:
            code = "http_429" if exc.code == 429 else f"http_{exc.code // 100}xx"
            raise BackendError(code, f"{self.url}: HTTP {exc.code}") from None
        except TimeoutError:
            msg = f"{self.url}: no answer in {timeout_s:.3g} s"
            raise BackendError("timeout", msg) from None
        except urllib.error.URLError as exc:
            if isinstance(exc.reason, TimeoutError):
                raise BackendError("timeout", f"{self.url}: {exc.reason}") from None
            raise BackendError("connection_error", f"{self.url}: {exc.reason}") from None
        except (ConnectionError, OSError, http.client.HTTPException) as exc:
            # (HTTPException: e.g. IncompleteRead, a body cut off by the server)
            raise BackendError("connection_error", f"{self.url}: {exc!r}") from None
        try:
            obj = json.loads(payload)
            content = obj["choices"][0]["message"]["content"]
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, IndexError, TypeError):
            raise BackendError(
                "bad_response", f"{self.url}: not a chat-completions response"
            ) from None
        if not isinstance(content, str):
            raise BackendError("bad_response", f"{self.url}: message content is not text")
        return content

    def ask(self, prompt: Prompt, scene: Scene) -> str:
        """POST the prompt; retry retryable failures with exponential back-off, within
        ``total_timeout_s`` when set (no attempt or wait starts that would end after it).

        Returns:
            The assistant message's content (JSON text, to be parsed).

        Raises:
            BackendError: ``timeout``, ``connection_error``, ``http_4xx``, ``http_429``,
                ``http_5xx`` or ``bad_response`` after the last attempt.
        """
        cfg = self.config
        data = json.dumps(self.request_body(prompt)).encode("utf-8")
        deadline = None if cfg.total_timeout_s is None else time.monotonic() + cfg.total_timeout_s
        wait = cfg.backoff_s
        for attempt in range(cfg.max_retries + 1):
            limit = cfg.timeout_s
            if deadline is not None:
                limit = min(limit, deadline - time.monotonic())
            try:
                if limit <= 0.0:
                    raise BackendError("timeout", f"{self.url}: total_timeout_s used up")
                return self._once(data, limit)
            except BackendError as exc:
                retryable = exc.reason_code in (
                    "timeout",
                    "connection_error",
                    "http_429",
                    "http_5xx",
                )
                last = attempt == cfg.max_retries
                if deadline is not None and time.monotonic() + wait >= deadline:
                    last = True  # no time left for a wait and another attempt
                if not retryable or last:
                    raise
            time.sleep(wait)
            wait *= cfg.backoff_factor
        raise AssertionError("unreachable")  # pragma: no cover
