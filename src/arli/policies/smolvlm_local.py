"""A SmolVLM backbone directory built offline: the `vlm_model_name` a SmolVLA is made from when no
model hub can be reached (docs/vla.md).

LeRobot's SmolVLA builds its backbone from `AutoConfig.from_pretrained(vlm_model_name)` and
`AutoProcessor.from_pretrained(vlm_model_name)` (with `load_vlm_weights=False` it never reads VLM
weights), and its preprocessor tokenises the task with `AutoTokenizer.from_pretrained` of the same
name. A local directory holding a `SmolVLMConfig`, a SmolVLM processor and a tokenizer serves all
three. `write(path, size)` makes one:

- the tokenizer is byte-level (every byte of any task string is a token; no merges to train, no
  vocabulary file to download), with the special tokens SmolVLA reads (`<fake_token_around_image>`,
  `<global-img>`, `<image>`, `<end_of_utterance>`) and a pad token;
- `SIZES` are the architectures: `tiny` (tests: a forward pass in milliseconds) and `cpu` (a small
  VLA trained and served on two CPU cores); both keep SmolVLM's structure (SigLIP-style vision
  tower, pixel-shuffle connector, Llama-style text model) at other widths, depths and image sizes.

Pass the directory as SmolVLA's `vlm_model_name`; arli's LeRobot backend resolves a relative
`vlm_model_name` against the checkpoint directory it loads, so a checkpoint can carry its backbone.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

SPECIAL_TOKENS = {"fake_image_token": "<fake_token_around_image>", "global_image_token": "<global-img>",
                  "image_token": "<image>", "end_of_utterance_token": "<end_of_utterance>"}
PAD, UNK, BOS, EOS = "<pad>", "<unk>", "<s>", "</s>"


@dataclasses.dataclass(frozen=True)
class VLMSize:
    """One SmolVLM architecture."""

    text_hidden: int
    """Hidden size of the text model (the action expert is a fraction of it)."""
    text_layers: int
    """Text-model layers (SmolVLA keeps its first `num_vlm_layers`)."""
    heads: int
    """Attention heads of the text model."""
    kv_heads: int
    """Key/value heads of the text model (grouped-query attention)."""
    vision_hidden: int
    """Hidden size of the vision tower."""
    vision_layers: int
    """Vision-tower layers."""
    image_size: int
    """Square image side the vision tower takes (SmolVLA resizes with padding to it)."""
    patch_size: int
    """Vision patch side: (image_size / patch_size)^2 patches, / scale_factor^2 image tokens."""
    scale_factor: int = 2
    """Pixel-shuffle factor of the connector."""


SIZES = {
    "tiny": VLMSize(text_hidden=64, text_layers=2, heads=4, kv_heads=2, vision_hidden=32, vision_layers=1,
                    image_size=32, patch_size=8),
    "cpu": VLMSize(text_hidden=256, text_layers=4, heads=4, kv_heads=2, vision_hidden=128, vision_layers=2,
                   image_size=64, patch_size=8),
}


def tokenizer():
    """The byte-level tokenizer (module docstring) as a transformers fast tokenizer."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    alphabet = pre_tokenizers.ByteLevel.alphabet()
    vocab = {t: i for i, t in enumerate([PAD, UNK, BOS, EOS, *SPECIAL_TOKENS.values(), *sorted(alphabet)])}
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token=UNK))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token=PAD, unk_token=UNK, bos_token=BOS, eos_token=EOS,
                                   extra_special_tokens=SPECIAL_TOKENS, model_max_length=512)


def config(size: VLMSize, vocab_size: int, image_token_id: int, pad_token_id: int):
    """A `SmolVLMConfig` of the given architecture."""
    from transformers import SmolVLMConfig

    head_dim = size.text_hidden // size.heads
    text = {"model_type": "llama", "hidden_size": size.text_hidden, "intermediate_size": 4 * size.text_hidden,
            "num_hidden_layers": size.text_layers, "num_attention_heads": size.heads,
            "num_key_value_heads": size.kv_heads, "head_dim": head_dim, "vocab_size": vocab_size,
            "max_position_embeddings": 1024, "rms_norm_eps": 1e-5, "pad_token_id": pad_token_id, "tie_word_embeddings": False}
    vision = {"hidden_size": size.vision_hidden, "intermediate_size": 4 * size.vision_hidden,
              "num_hidden_layers": size.vision_layers, "num_attention_heads": max(1, size.vision_hidden // 32),
              "image_size": size.image_size, "patch_size": size.patch_size}
    return SmolVLMConfig(text_config=text, vision_config=vision, scale_factor=size.scale_factor,
                         image_token_id=image_token_id, vocab_size=vocab_size, pad_token_id=pad_token_id)


def write(path: str | Path, size: str = "tiny") -> Path:
    """Write a SmolVLM backbone directory (config, processor, tokenizer) of `SIZES[size]` to `path`."""
    from transformers import SmolVLMImageProcessor, SmolVLMProcessor, SmolVLMVideoProcessor

    if size not in SIZES:
        raise ValueError(f"unknown SmolVLM size {size!r}; choose one of {sorted(SIZES)}")
    s, path = SIZES[size], Path(path)
    tok = tokenizer()
    path.mkdir(parents=True, exist_ok=True)
    cfg = config(s, len(tok), tok.convert_tokens_to_ids(SPECIAL_TOKENS["image_token"]), tok.pad_token_id)
    cfg.save_pretrained(path)
    images = SmolVLMImageProcessor(do_resize=False, do_image_splitting=False, size={"longest_edge": s.image_size},
                                   max_image_size={"longest_edge": s.image_size})
    tokens_per_image = (s.image_size // s.patch_size) ** 2 // s.scale_factor**2
    SmolVLMProcessor(image_processor=images, tokenizer=tok, video_processor=SmolVLMVideoProcessor(),
                     image_seq_len=tokens_per_image).save_pretrained(path)
    return path


def new_smolvla(path: str | Path, state_dim: int, action_dim: int, cameras: tuple[str, ...] = ("top",),
                size: str = "tiny", stats: dict | None = None, chunk_size: int = 50, seed: int = 0,
                camera_side: int | None = None, **overrides) -> Path:
    """A randomly initialised SmolVLA checkpoint directory (LeRobot's layout: `config.json`,
    `model.safetensors`, the pre/post-processor pipelines) with its backbone in `path/vlm` and
    `vlm_model_name: vlm`; `stats` (`{feature: {"mean", "std"}}` arrays) set its normalisation.
    `camera_side` is the side of the camera frames it takes (default: the backbone's image size; the
    policy resizes with padding to that). `overrides` are SmolVLAConfig fields (e.g. `num_steps`)."""
    import json

    import numpy as np
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    path = Path(path)
    vlm = write(path / "vlm", size)
    side = SIZES[size].image_size
    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (state_dim,))}
    cam = camera_side or side
    inputs |= {f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, cam, cam)) for c in cameras}
    cfg = SmolVLAConfig(vlm_model_name=str(vlm.resolve()), load_vlm_weights=False, input_features=inputs,
                        output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
                        resize_imgs_with_padding=(side, side), num_vlm_layers=SIZES[size].text_layers,
                        chunk_size=chunk_size, n_action_steps=chunk_size, device="cpu", push_to_hub=False, **overrides)
    torch.manual_seed(seed)
    policy = SmolVLAPolicy(cfg)
    stats = {k: {s: torch.as_tensor(np.asarray(v, np.float32)) for s, v in d.items()} for k, d in (stats or {}).items()}
    pre, post = make_smolvla_pre_post_processors(cfg, dataset_stats=stats or None)
    policy.save_pretrained(path)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    card = json.loads((path / "config.json").read_text())
    card["vlm_model_name"] = "vlm"  # the checkpoint carries its backbone (resolved by arli's LeRobot backend)
    (path / "config.json").write_text(json.dumps(card, indent=2) + "\n")
    return path
