"""The ``transformers``-level parts of the tiny bases (:mod:`lerobot_rl2.bases.tiny`), built offline: the byte-level
BPE tokenizer trained in code on robot-instruction text (:func:`build_tokenizer`; every string tokenizes, ids stay
below the tiny vocabulary), the local SmolVLM-style directory that SmolVLA's ``vlm_model_name`` points at
(:func:`write_smolvlm_dir`), and the tiny random Llava that stands in for OpenVLA (:func:`build_tiny_llava`). No
LeRobot policy is built here; :mod:`lerobot_rl2.bases.tiny` does that and re-exports these names.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from lerobot_rl2.bases.tiny import TinyVLASpec

# Words used to train the tiny BPE tokenizer: the vocabulary of tabletop manipulation instructions.
_CORPUS = """
pick up the red cube and put it in the toolbox. place the carrot on the plate. put the tape in the toolbox.
put the screwdriver into the toolbox. move the towel to the basket. grasp the green block and drop it in
the basket. lift the object, move it over the container and release it. open the gripper, close the
gripper, rotate the wrist, go left, go right, move up, move down, forward, backward. the yellow, blue,
orange, purple, white, black, small, large, round, square object. task: state: action: robot arm.
Place it carefully next to the bowl, on top of the box, inside the bin, near the edge of the table.
"""


# ---------------------------------------------------------------------------------------- tokenizer
def build_tokenizer(save_dir: str | Path, vocab_size: int = 1024, extra_special_tokens: dict[str, str] | None = None):
    """Train a byte-level BPE tokenizer in code and save it (``tokenizer.json`` + config) to ``save_dir``.

    Byte-level means any instruction, including unseen rephrases, tokenizes without unknown tokens.
    Returns the ``PreTrainedTokenizerFast``; ``AutoTokenizer.from_pretrained(save_dir)`` reloads it.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast

    specials = ["<pad>", "<eos>", "<bos>", "<unk>"]
    extra = dict(extra_special_tokens or {})
    all_specials = specials + [t for t in extra.values() if t not in specials]
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=all_specials,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator([line for line in _CORPUS.splitlines() if line.strip()] * 4, trainer=trainer)
    bos_id = tok.token_to_id("<bos>")
    tok.post_processor = processors.TemplateProcessing(
        single="<bos> $A", pair="<bos> $A $B", special_tokens=[("<bos>", bos_id)]
    )
    if tok.get_vocab_size() > vocab_size:
        raise RuntimeError(f"tokenizer has {tok.get_vocab_size()} tokens, more than vocab_size={vocab_size}")
    hf_tok = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token="<bos>",
        eos_token="<eos>",
        pad_token="<pad>",
        unk_token="<unk>",
        model_max_length=512,
        extra_special_tokens=extra or None,
    )
    save_dir = Path(save_dir)
    save_dir.mkdir(parents=True, exist_ok=True)
    hf_tok.save_pretrained(save_dir)
    return hf_tok


# ------------------------------------------------------------------------------------ SmolVLM dir
_SMOLVLM_SPECIALS = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}


def write_smolvlm_dir(save_dir: str | Path, spec: TinyVLASpec, image_size: int) -> Path:
    """Write a local SmolVLM-style model directory (config + processor + tokenizer), as SmolVLA's
    ``vlm_model_name`` expects, with no weights (SmolVLA builds the VLM from its config)."""
    from transformers import SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor, SmolVLMVideoProcessor

    save_dir = Path(save_dir)
    tokenizer = build_tokenizer(save_dir, spec.vocab_size, extra_special_tokens=_SMOLVLM_SPECIALS)
    v = spec.vision
    t = spec.vlm
    config = SmolVLMConfig(
        text_config={
            "model_type": "llama",
            "hidden_size": t.width,
            "intermediate_size": t.mlp_dim,
            "num_hidden_layers": t.depth,
            "num_attention_heads": t.num_heads,
            "num_key_value_heads": t.num_kv_heads,
            "head_dim": t.head_dim,
            "vocab_size": spec.vocab_size,
            "pad_token_id": tokenizer.pad_token_id,
        },
        vision_config={
            "hidden_size": v.hidden_size,
            "intermediate_size": v.intermediate_size,
            "num_hidden_layers": v.num_hidden_layers,
            "num_attention_heads": v.num_attention_heads,
            "image_size": image_size,
            "patch_size": v.patch_size,
        },
        scale_factor=2,
        image_token_id=tokenizer.convert_tokens_to_ids("<image>"),
        vocab_size=spec.vocab_size,
    )
    config.save_pretrained(save_dir)
    seq_len = int(((image_size // v.patch_size) ** 2) / 4)
    image_processor = SmolVLMImageProcessor(
        do_resize=False, do_image_splitting=False, max_image_size={"longest_edge": image_size}
    )
    processor = SmolVLMProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=seq_len,
    )
    processor.save_pretrained(save_dir)
    return save_dir


# ------------------------------------------------------------------------- tiny OpenVLA-style VLM
def build_tiny_llava(save_dir: str | Path | None = None, vocab_size: int = 1024, image_size: int = 32, seed: int = 0):
    """A tiny, random ``transformers``-native Llava (tiny CLIP vision tower + tiny Llama) with our BPE
    tokenizer — the offline stand-in for OpenVLA's autoregressive action-token interface (the last 256
    vocabulary ids are action bins, as in OpenVLA). Returns ``(model, processor)``; saved if ``save_dir``."""
    import tempfile

    from transformers import CLIPImageProcessor, LlavaConfig, LlavaForConditionalGeneration, LlavaProcessor

    tok_dir = Path(save_dir) if save_dir is not None else Path(tempfile.mkdtemp())
    tokenizer = build_tokenizer(tok_dir, vocab_size, extra_special_tokens={"image_token": "<image>"})
    image_token_id = tokenizer.convert_tokens_to_ids("<image>")
    config = LlavaConfig(
        vision_config={
            "model_type": "clip_vision_model", "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1,
            "num_attention_heads": 2, "image_size": image_size, "patch_size": 8, "projection_dim": 32,
        },
        text_config={
            "model_type": "llama", "hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
            "num_attention_heads": 4, "num_key_value_heads": 2, "vocab_size": vocab_size,
            "max_position_embeddings": 256, "pad_token_id": tokenizer.pad_token_id,
        },
        image_token_index=image_token_id,
        vision_feature_select_strategy="default",
        vision_feature_layer=-1,
    )  # fmt: skip
    torch.manual_seed(seed)
    model = LlavaForConditionalGeneration(config).eval()
    image_processor = CLIPImageProcessor(
        size={"shortest_edge": image_size}, crop_size={"height": image_size, "width": image_size}
    )
    processor = LlavaProcessor(
        image_processor=image_processor, tokenizer=tokenizer, patch_size=8, vision_feature_select_strategy="default",
        num_additional_image_tokens=1,
    )  # fmt: skip
    if save_dir is not None:
        model.save_pretrained(save_dir)
        processor.save_pretrained(save_dir)
    return model, processor
