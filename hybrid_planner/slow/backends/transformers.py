"""Back end for a local Hugging Face vision-language model (``transformers`` + ``torch``).

The model and its processor are loaded from a local directory (``local_files_only``: nothing is
downloaded) or passed in ready-made. The prompt's BEV raster and front view are given as images,
the prompt text as the user turn (through the processor's chat template where it has one), and
the answer is generated greedily. torch and transformers are imported only when this back end is
built, so the rest of the library runs without them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hybrid_planner.slow.prompts import Prompt
from hybrid_planner.types import Scene


class TransformersBackend:
    """A local Hugging Face VLM; returns the generated text (to be parsed).

    Args:
        model_path: directory with the model and processor (``save_pretrained`` layout), or None
            when ``model`` and ``processor`` are given.
        model: a ready ``transformers`` image-text-to-text model (overrides ``model_path``).
        processor: its processor (overrides ``model_path``).
        device: torch device string.
        max_new_tokens: answer length limit [tokens].
        send_bev_image: attach the BEV raster.
        send_front_image: attach the front view with waypoints.
    """

    name = "transformers"

    def __init__(
        self,
        model_path: str | Path | None = None,
        *,
        model: Any = None,
        processor: Any = None,
        device: str = "cpu",
        max_new_tokens: int = 512,
        send_bev_image: bool = True,
        send_front_image: bool = True,
    ) -> None:
        try:
            import torch
            import transformers
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ImportError(
                "the 'transformers' slow back end needs torch and transformers installed"
            ) from exc
        self._torch = torch
        if model is None or processor is None:
            if model_path is None:
                raise ValueError("TransformersBackend: give model_path or model and processor")
            path = str(model_path)
            if processor is None:
                processor = transformers.AutoProcessor.from_pretrained(path, local_files_only=True)
            if model is None:
                auto = getattr(transformers, "AutoModelForImageTextToText", None)
                if auto is None:  # transformers < 4.46
                    auto = getattr(transformers, "AutoModelForVision2Seq")  # noqa: B009
                model = auto.from_pretrained(path, local_files_only=True)
        self.model = model.to(device).eval()
        self.processor = processor
        self.device = device
        self.max_new_tokens = int(max_new_tokens)
        self.send_bev_image = send_bev_image
        self.send_front_image = send_front_image

    def _inputs(self, prompt: Prompt) -> Any:
        from PIL import Image

        images = []
        if self.send_bev_image:
            images.append(Image.fromarray(prompt.bev_image))
        if self.send_front_image:
            images.append(Image.fromarray(prompt.front_image))
        content: list[dict[str, Any]] = [{"type": "image"} for _ in images]
        content.append({"type": "text", "text": prompt.text})
        messages = [{"role": "user", "content": content}]
        if getattr(self.processor, "chat_template", None):
            text = self.processor.apply_chat_template(messages, add_generation_prompt=True)
        else:
            token = getattr(self.processor, "image_token", "<image>")
            text = token * len(images) + "\n" + prompt.text
        kwargs: dict[str, Any] = {"text": text, "return_tensors": "pt"}
        if images:
            kwargs["images"] = images
        return self.processor(**kwargs).to(self.device)

    def ask(self, prompt: Prompt, scene: Scene) -> str:
        """Generate the answer text for ``prompt`` (greedy decoding)."""
        inputs = self._inputs(prompt)
        with self._torch.no_grad():
            out = self.model.generate(**inputs, max_new_tokens=self.max_new_tokens, do_sample=False)
        new_tokens = out[:, inputs["input_ids"].shape[1] :]
        text = self.processor.batch_decode(new_tokens, skip_special_tokens=True)[0]
        return str(text)
