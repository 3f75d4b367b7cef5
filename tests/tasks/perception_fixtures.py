"""Tiny randomly initialised perception models built from configs and saved as local folders (no download).

    save_tiny_grounding_dino(tmp / "gdino", words)   # GroundingDinoForObjectDetection + processor
    save_tiny_sam2(tmp / "sam2")                      # Sam2VideoModel + Sam2VideoProcessor (128 px input)
    save_tiny_depth(tmp / "depth", kind="relative")   # DepthAnythingForDepthEstimation + DPT processor
    save_tiny_internvl(tmp / "internvl")              # InternVLForConditionalGeneration + processor

The folders load through the same ``from_pretrained(..., local_files_only=True)`` calls as real weights.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

SAM2_SIZE = 128


def save_tiny_grounding_dino(path: Path, words: list[str], seed: int = 0) -> Path:
    from transformers import (
        BertConfig,
        BertTokenizerFast,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessor,
        GroundingDinoProcessor,
        SwinConfig,
    )

    path.mkdir(parents=True, exist_ok=True)
    vocab = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", *sorted({w.lower() for w in words})]
    (path / "vocab.txt").write_text("\n".join(vocab) + "\n")
    tok = BertTokenizerFast(vocab_file=str(path / "vocab.txt"))
    cfg = GroundingDinoConfig(
        backbone_config=SwinConfig(
            embed_dim=16,
            depths=[1, 1, 1, 1],
            num_heads=[1, 1, 1, 1],
            window_size=4,
            out_features=["stage2", "stage3", "stage4"],
            image_size=224,
        ),
        text_config=BertConfig(
            vocab_size=len(vocab),
            hidden_size=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            intermediate_size=64,
            max_position_embeddings=64,
        ),
        d_model=32,
        encoder_layers=1,
        decoder_layers=1,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        encoder_ffn_dim=64,
        decoder_ffn_dim=64,
        num_queries=20,
        max_text_len=32,
        encoder_n_points=2,
        decoder_n_points=2,
        num_feature_levels=4,
    )
    torch.manual_seed(seed)
    GroundingDinoForObjectDetection(cfg).save_pretrained(path)
    proc = GroundingDinoProcessor(
        image_processor=GroundingDinoImageProcessor(size={"shortest_edge": 120, "longest_edge": 160}),
        tokenizer=tok,
    )
    proc.save_pretrained(path)
    return path


def tiny_sam2_config() -> Any:
    from transformers import Sam2VideoConfig

    s = SAM2_SIZE
    return Sam2VideoConfig(
        vision_config=dict(
            backbone_config=dict(
                model_type="sam2_hiera_det_model",
                image_size=[s, s],
                hidden_size=16,
                blocks_per_stage=[1, 1, 2, 1],
                embed_dim_per_stage=[16, 32, 64, 128],
                num_attention_heads_per_stage=[1, 1, 1, 1],
                window_size_per_stage=[4, 4, 4, 4],
                global_attention_blocks=[3],
            ),
            backbone_channel_list=[128, 64, 32, 16],
            backbone_feature_sizes=[[s // 4, s // 4], [s // 8, s // 8], [s // 16, s // 16]],
        ),
        prompt_encoder_config=dict(image_size=s),
        mask_decoder_config=dict(mlp_dim=64, num_attention_heads=2, iou_head_hidden_dim=32),
        image_size=s,
        memory_attention_num_layers=1,
        memory_attention_feed_forward_hidden_size=64,
        memory_attention_rope_feat_sizes=[s // 16, s // 16],
        memory_fuser_intermediate_dim=64,
        memory_fuser_num_layers=1,
    )


def save_tiny_sam2(path: Path, seed: int = 0, present_bias: float | None = 10.0) -> Path:
    """A tiny SAM2; ``present_bias`` forces the object-presence head positive (random weights otherwise
    declare every object absent, which would leave every mask empty)."""
    from transformers import (
        Sam2ImageProcessorFast,
        Sam2VideoModel,
        Sam2VideoProcessor,
        Sam2VideoVideoProcessor,
    )

    s = SAM2_SIZE
    torch.manual_seed(seed)
    model = Sam2VideoModel(tiny_sam2_config())
    if present_bias is not None:
        last = model.mask_decoder.pred_obj_score_head.proj_out
        with torch.no_grad():
            last.weight.zero_()
            last.bias.fill_(present_bias)
    model.save_pretrained(path)
    Sam2VideoProcessor(
        image_processor=Sam2ImageProcessorFast(
            size={"height": s, "width": s}, mask_size={"height": s // 4, "width": s // 4}
        ),
        video_processor=Sam2VideoVideoProcessor(size={"height": s, "width": s}),
    ).save_pretrained(path)
    return path


def save_tiny_depth(path: Path, kind: str = "relative", seed: int = 0) -> Path:
    from transformers import (
        DepthAnythingConfig,
        DepthAnythingForDepthEstimation,
        Dinov2Config,
        DPTImageProcessor,
    )

    bb = Dinov2Config(
        hidden_size=32,
        num_hidden_layers=4,
        num_attention_heads=2,
        intermediate_size=64,
        image_size=56,
        patch_size=14,
        out_features=["stage1", "stage2", "stage3", "stage4"],
        reshape_hidden_states=False,
    )
    cfg = DepthAnythingConfig(
        backbone_config=bb,
        reassemble_hidden_size=32,
        neck_hidden_sizes=[16, 16, 32, 32],
        fusion_hidden_size=16,
        head_hidden_size=8,
        depth_estimation_type=kind,
        max_depth=5.0,
    )
    torch.manual_seed(seed)
    DepthAnythingForDepthEstimation(cfg).save_pretrained(path)
    DPTImageProcessor(
        size={"height": 56, "width": 56},
        keep_aspect_ratio=True,
        ensure_multiple_of=14,
        do_pad=False,
        image_mean=[0.485, 0.456, 0.406],
        image_std=[0.229, 0.224, 0.225],
    ).save_pretrained(path)
    return path


INTERNVL_TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for item in message['content'] %}{% if item['type'] == 'image' %}<IMG_CONTEXT>\n"
    "{% elif item['type'] == 'text' %}{{ item['text'] }}{% endif %}{% endfor %}{% endif %}<|im_end|>\n"
    "{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


def save_tiny_internvl(path: Path, seed: int = 0) -> Path:
    """A tiny InternVL with a byte-level tokenizer (every text round-trips; no vocabulary download)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import (
        GotOcr2ImageProcessorFast,
        InternVLConfig,
        InternVLForConditionalGeneration,
        InternVLProcessor,
        InternVLVideoProcessor,
        PreTrainedTokenizerFast,
    )

    path.mkdir(parents=True, exist_ok=True)
    alphabet = pre_tokenizers.ByteLevel.alphabet()
    specials = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<img>", "</img>", "<IMG_CONTEXT>", "<video>"]
    vocab = {tok: i for i, tok in enumerate(sorted(alphabet))}
    for sp in specials:
        vocab[sp] = len(vocab)
    tk = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    tk.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tk.decoder = decoders.ByteLevel()
    tok = PreTrainedTokenizerFast(
        tokenizer_object=tk,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        model_input_names=["input_ids", "attention_mask"],
        additional_special_tokens=specials,
        extra_special_tokens={
            "start_image_token": "<img>",
            "end_image_token": "</img>",
            "context_image_token": "<IMG_CONTEXT>",
            "video_token": "<video>",
        },
    )
    image_size, patch = 28, 14
    seq = int((image_size // patch) ** 2 * 0.25)
    cfg = InternVLConfig(
        vision_config=dict(
            hidden_size=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            intermediate_size=64,
            image_size=[image_size, image_size],
            patch_size=[patch, patch],
        ),
        text_config=dict(
            model_type="qwen2",
            vocab_size=len(vocab),
            hidden_size=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            num_key_value_heads=1,
            intermediate_size=64,
            max_position_embeddings=8192,
            eos_token_id=vocab["<|im_end|>"],
            pad_token_id=vocab["<|endoftext|>"],
        ),
        image_token_id=vocab["<IMG_CONTEXT>"],
        image_seq_length=seq,
    )
    torch.manual_seed(seed)
    model = InternVLForConditionalGeneration(cfg)
    assert model.generation_config is not None
    model.generation_config.eos_token_id = vocab["<|im_end|>"]
    model.generation_config.pad_token_id = vocab["<|endoftext|>"]
    model.save_pretrained(path)
    proc = InternVLProcessor(
        image_processor=GotOcr2ImageProcessorFast(
            size={"height": image_size, "width": image_size}, crop_to_patches=False
        ),
        tokenizer=tok,
        video_processor=InternVLVideoProcessor(size={"height": image_size, "width": image_size}),
        image_seq_length=seq,
        chat_template=INTERNVL_TEMPLATE,
    )
    proc.save_pretrained(path)
    (path / "espada_fixture.json").write_text(json.dumps({"tiny": True}))
    return path
