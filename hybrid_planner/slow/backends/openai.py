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
import json
import os
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from typing import Any, Literal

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
    max_retries: int = 2  # extra attempts after the first
    backoff_s: float = 0.5  # [s] wait before the first retry
    backoff_factor: float = 2.0  # [-] each further wait is this times longer
    response_format: Literal["json_schema", "json_object", "none"] = "json_schema"
    send_bev_image: bool = True  # attach the BEV raster
    send_front_image: bool = True  # attach the front view with waypoints
    temperature: float = 0.0  # [-] sampling temperature
    max_tokens: int = 768  # [-] answer length limit
    system_prompt: str = DEFAULT_SYSTEM_PROMPT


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

    def _once(self, data: bytes) -> str:
        req = urllib.request.Request(self.url, data=data, headers=self._headers(), method="POST")
        try:
            with urllib.request.urlopen(req, timeout=self.config.timeout_s) as resp:
                payload = resp.read()
        except urllib.error.HTTPError as exc:
            code = "http_429" if exc.code == 429 else f"http_{exc.code // 100}xx"
            raise BackendError(code, f"{self.url}: HTTP {exc.code}") from None
        except TimeoutError:
            msg = f"{self.url}: no answer in {self.config.timeout_s} s"
            raise BackendError("timeout", msg) from None
        except urllib.error.URLError as exc:
            if isinstance(exc.reason, TimeoutError):
                raise BackendError("timeout", f"{self.url}: {exc.reason}") from None
            raise BackendError("connection_error", f"{self.url}: {exc.reason}") from None
        except (ConnectionError, OSError) as exc:
            raise BackendError("connection_error", f"{self.url}: {exc}") from None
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
        """POST the prompt; retry retryable failures with exponential back-off.

        Returns:
            The assistant message's content (JSON text, to be parsed).

        Raises:
            BackendError: ``timeout``, ``connection_error``, ``http_4xx``, ``http_429``,
                ``http_5xx`` or ``bad_response`` after the last attempt.
        """
        data = json.dumps(self.request_body(prompt)).encode("utf-8")
        wait = self.config.backoff_s
        for attempt in range(self.config.max_retries + 1):
            try:
                return self._once(data)
            except BackendError as exc:
                retryable = exc.reason_code in (
                    "timeout",
                    "connection_error",
                    "http_429",
                    "http_5xx",
                )
                if not retryable or attempt == self.config.max_retries:
                    raise
            time.sleep(wait)
            wait *= self.config.backoff_factor
        raise AssertionError("unreachable")  # pragma: no cover
