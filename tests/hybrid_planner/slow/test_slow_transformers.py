"""The transformers back end with a tiny randomly initialised LLaVA built here (no downloads).

Skipped when torch or transformers is not installed. A random model writes random tokens, so the
runner must count a discard; the test checks the loading, prompting and generation plumbing.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from slow_scenes import make_scene, straight_candidates

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
tokenizers = pytest.importorskip("tokenizers")

from hybrid_planner.slow.backends import make_backend  # noqa: E402
from hybrid_planner.slow.prompts import build_prompt  # noqa: E402
from hybrid_planner.slow.runner import AsyncSlowRunner  # noqa: E402


def tiny_llava(path: Path) -> None:
    """Save a tiny random LLaVA model + processor to ``path``."""
    torch.manual_seed(0)
    words = ["<pad>", "<unk>", "<s>", "</s>", "<image>", "{", "}", '"plan"', ":", "STOP", "\n"]
    words += [f"w{i}" for i in range(53)]
    vocab = {w: i for i, w in enumerate(words)}
    tok = tokenizers.Tokenizer(tokenizers.models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = tokenizers.pre_tokenizers.WhitespaceSplit()
    fast = transformers.PreTrainedTokenizerFast(
        tokenizer_object=tok,
        unk_token="<unk>",
        pad_token="<pad>",
        bos_token="<s>",
        eos_token="</s>",
        extra_special_tokens={"image_token": "<image>"},
    )
    image_size, patch = 32, 8
    vision = transformers.CLIPVisionConfig(
        hidden_size=16,
        intermediate_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        image_size=image_size,
        patch_size=patch,
        projection_dim=16,
    )
    text = transformers.LlamaConfig(
        vocab_size=len(words),
        hidden_size=16,
        intermediate_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        num_key_value_heads=2,
        max_position_embeddings=4096,
        pad_token_id=0,
        bos_token_id=2,
        eos_token_id=3,
    )
    config = transformers.LlavaConfig(
        vision_config=vision, text_config=text, image_token_index=vocab["<image>"]
    )
    model = transformers.LlavaForConditionalGeneration(config).eval()
    image_processor = transformers.CLIPImageProcessor(
        size={"shortest_edge": image_size}, crop_size={"height": image_size, "width": image_size}
    )
    processor = transformers.LlavaProcessor(
        image_processor=image_processor,
        tokenizer=fast,
        patch_size=patch,
        vision_feature_select_strategy="default",
        num_additional_image_tokens=1,
    )
    model.save_pretrained(path)
    processor.save_pretrained(path)


def test_tiny_local_vlm_answers_and_random_text_is_discarded(tmp_path: Path) -> None:
    tiny_llava(tmp_path / "tiny")
    backend = make_backend("transformers", model_path=tmp_path / "tiny", max_new_tokens=8)
    scene = make_scene(ego_v=10.0)
    prompt = build_prompt(scene, straight_candidates(scene))
    raw = backend.ask(prompt, scene)
    assert isinstance(raw, str)
    assert raw == backend.ask(prompt, scene)  # greedy decoding is deterministic
    runner = AsyncSlowRunner(backend, synchronous=True, timeout_s=60.0)
    runner.submit(scene, None, 0.0)
    assert runner.poll(0.1, scene) is None
    assert runner.discards.total == 1 and runner.stats.get("accepted", 0) == 0
