"""Tiny randomly initialised base models, written to a local folder, for tests and CPU benchmarks.

``build_tiny_llava``: a real ``LlavaForConditionalGeneration`` (CLIP vision tower + Llama) with a
word-level tokenizer of ``vocab_size`` ids and a ``LlavaProcessor``. ``build_tiny_openvla``: the
same network behind OpenVLA's interface: modeling code shipped in the folder (``auto_map``, so it
loads only with ``trust_remote_code``) and ``norm_stats`` in its config.json. Nothing is downloaded.
"""

from __future__ import annotations

import json
from pathlib import Path

WORDS = ["<pad>", "<unk>", "<s>", "</s>", "<image>", "in", "what", "action", "should", "the", "robot", "take",
         "to", "out", "pick", "up", "place", "it", "on", "lift", "cube", "stack", "red", "green", "move",
         "gripper", "left", "right", "forward", "back", "down", "close", "open", "toward", "a", "and", "block"]

_REMOTE_CONFIG = '''from transformers import LlavaConfig


class TinyOpenVLAConfig(LlavaConfig):
    model_type = "tiny_openvla"

    def __init__(self, norm_stats=None, n_action_bins=256, **kwargs):
        super().__init__(**kwargs)
        self.norm_stats = norm_stats
        self.n_action_bins = n_action_bins
'''
_REMOTE_MODEL = '''from transformers import LlavaForConditionalGeneration

from .configuration_tiny_openvla import TinyOpenVLAConfig


class TinyOpenVLAForActionPrediction(LlavaForConditionalGeneration):
    config_class = TinyOpenVLAConfig
'''


def _parts(vocab_size: int, hidden: int, layers: int, image_size: int, patch: int, seed: int):
    import torch
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import (CLIPImageProcessorPil, CLIPVisionConfig, LlamaConfig, LlavaConfig, LlavaProcessor,
                              PreTrainedTokenizerFast)

    vocab = {w: i for i, w in enumerate(WORDS)}
    vocab.update({f"w{i}": i for i in range(len(vocab), vocab_size)})
    core = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    core.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=core, unk_token="<unk>", pad_token="<pad>",
                                        bos_token="<s>", eos_token="</s>")
    tokenizer.add_tokens(["<image>"], special_tokens=True)
    images = CLIPImageProcessorPil(size={"shortest_edge": image_size}, crop_size={"height": image_size, "width": image_size})
    processor = LlavaProcessor(image_processor=images, tokenizer=tokenizer, patch_size=patch,
                               vision_feature_select_strategy="default", image_token="<image>",
                               num_additional_image_tokens=1)
    config = dict(
        vision_config=CLIPVisionConfig(hidden_size=hidden // 2, intermediate_size=hidden, num_hidden_layers=1,
                                       num_attention_heads=2, image_size=image_size, patch_size=patch),
        text_config=LlamaConfig(vocab_size=vocab_size, hidden_size=hidden, intermediate_size=2 * hidden,
                                num_hidden_layers=layers, num_attention_heads=2, num_key_value_heads=2,
                                max_position_embeddings=512),
        image_token_id=vocab["<image>"], vision_feature_layer=-1)
    torch.manual_seed(seed)
    return LlavaConfig, config, processor


def build_tiny_llava(directory: str | Path, vocab_size: int = 320, hidden: int = 32, layers: int = 2,
                     image_size: int = 16, patch: int = 8, seed: int = 0) -> Path:
    """A tiny native Llava in ``directory`` (model, tokenizer, processor); returns the folder."""
    from transformers import LlavaForConditionalGeneration

    config_cls, config, processor = _parts(vocab_size, hidden, layers, image_size, patch, seed)
    directory = Path(directory)
    LlavaForConditionalGeneration(config_cls(**config)).save_pretrained(directory)
    processor.save_pretrained(directory)
    return directory


def build_tiny_openvla(directory: str | Path, norm_stats: dict, vocab_size: int = 320, hidden: int = 32,
                       layers: int = 2, image_size: int = 16, patch: int = 8, seed: int = 0) -> Path:
    """A tiny OpenVLA-interface model: remote code in the folder and ``norm_stats`` in config.json."""
    from transformers.dynamic_module_utils import get_class_from_dynamic_module

    _, config, processor = _parts(vocab_size, hidden, layers, image_size, patch, seed)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "configuration_tiny_openvla.py").write_text(_REMOTE_CONFIG)
    (directory / "modeling_tiny_openvla.py").write_text(_REMOTE_MODEL)
    # Built from the folder's own classes, as a loader sees them, so the saved weights load back exactly.
    config_cls = get_class_from_dynamic_module("configuration_tiny_openvla.TinyOpenVLAConfig", str(directory),
                                               local_files_only=True)
    model_cls = get_class_from_dynamic_module("modeling_tiny_openvla.TinyOpenVLAForActionPrediction", str(directory),
                                              local_files_only=True)
    model_cls(config_cls(norm_stats=norm_stats, **config)).save_pretrained(directory)
    processor.save_pretrained(directory)
    data = json.loads((directory / "config.json").read_text())
    data.update(auto_map={"AutoConfig": "configuration_tiny_openvla.TinyOpenVLAConfig",
                          "AutoModelForVision2Seq": "modeling_tiny_openvla.TinyOpenVLAForActionPrediction"})
    (directory / "config.json").write_text(json.dumps(data, indent=2))
    return directory
