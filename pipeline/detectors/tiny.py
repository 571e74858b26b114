"""Tiny randomly initialized Grounding DINO and OWLv2 checkpoints, built offline from small configs.

They are saved with save_pretrained (model, tokenizer from a generated vocabulary, image processor
settings) so tests and `partslip bench detect` load them through the real backend code.
"""

from __future__ import annotations

from pathlib import Path

WORDS = ("arm", "back", "seat", "leg", "wheel", "handle", "lid", "spout", "door", "drawer", "tabletop", "part")
CHARS = "abcdefghijklmnopqrstuvwxyz0123456789"


def bert_vocab() -> dict[str, int]:
    """A WordPiece vocabulary with Grounding DINO's delimiters where the model expects them."""
    tokens = ["[PAD]"] + [f"[unused{i}]" for i in range(1, 100)] + ["[UNK]", "[CLS]", "[SEP]", "[MASK]"]
    tokens += [f"[unused{i}]" for i in range(104, 1012)] + ["."]
    tokens += [f"[unused{i}]" for i in range(1013, 1029)] + ["?"]
    tokens += list(CHARS) + ["##" + c for c in CHARS] + list(WORDS)
    vocab = {token: i for i, token in enumerate(tokens)}
    assert (vocab["[CLS]"], vocab["[SEP]"], vocab["."], vocab["?"]) == (101, 102, 1012, 1029)
    return vocab


def clip_vocab_and_merges() -> tuple[dict[str, int], list[tuple[str, str]]]:
    """A byte-level BPE vocabulary (every byte, alone and word-final) plus merges for WORDS."""
    from tokenizers.pre_tokenizers import ByteLevel

    alphabet = sorted(ByteLevel.alphabet())
    tokens = alphabet + [c + "</w>" for c in alphabet]
    merges: list[tuple[str, str]] = []
    for word in WORDS:
        pieces = list(word[:-1]) + [word[-1] + "</w>"]
        while len(pieces) > 1:
            pair = (pieces[0], pieces[1])
            if pair not in merges:
                merges.append(pair)
                tokens.append(pair[0] + pair[1])
            pieces = [pair[0] + pair[1]] + pieces[2:]
    tokens += ["<|startoftext|>", "<|endoftext|>"]
    unique = list(dict.fromkeys(tokens))
    return {token: i for i, token in enumerate(unique)}, merges


def build_grounding_dino(folder: str | Path, image_size: int = 128, seed: int = 0) -> Path:
    """A few-layer Grounding DINO (Swin backbone, BERT text) with 32-wide features, saved to `folder`."""
    import torch
    from transformers import (
        BertConfig,
        BertTokenizer,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessorPil,
        SwinConfig,
    )

    folder = Path(folder)
    vocab = bert_vocab()
    config = GroundingDinoConfig(
        backbone_config=SwinConfig(
            embed_dim=16, depths=[1, 1, 1, 1], num_heads=[1, 1, 2, 2], window_size=7, out_indices=[2, 3, 4]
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
        decoder_layers=2,
        encoder_ffn_dim=64,
        decoder_ffn_dim=64,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        encoder_n_points=2,
        decoder_n_points=2,
        num_queries=30,
        max_text_len=32,
    )
    torch.manual_seed(seed)
    GroundingDinoForObjectDetection(config).save_pretrained(folder)
    BertTokenizer(vocab=vocab).save_pretrained(folder)
    GroundingDinoImageProcessorPil(size={"shortest_edge": image_size, "longest_edge": image_size}).save_pretrained(folder)
    return folder


def build_owlv2(folder: str | Path, image_size: int = 96, seed: int = 0) -> Path:
    """A one-layer OWLv2 (ViT patch 16, CLIP text) with 32-wide features, saved to `folder`."""
    import torch
    from transformers import CLIPTokenizer, Owlv2Config, Owlv2ForObjectDetection, Owlv2ImageProcessorPil

    folder = Path(folder)
    vocab, merges = clip_vocab_and_merges()
    config = Owlv2Config(
        text_config=dict(
            vocab_size=len(vocab),
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=1,
            num_attention_heads=2,
            max_position_embeddings=16,
            bos_token_id=vocab["<|startoftext|>"],
            eos_token_id=vocab["<|endoftext|>"],
            pad_token_id=vocab["<|endoftext|>"],
        ),
        vision_config=dict(
            hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, image_size=image_size, patch_size=16
        ),
        projection_dim=32,
    )
    torch.manual_seed(seed)
    Owlv2ForObjectDetection(config).save_pretrained(folder)
    CLIPTokenizer(vocab=vocab, merges=merges).save_pretrained(folder)
    Owlv2ImageProcessorPil(size={"height": image_size, "width": image_size}).save_pretrained(folder)
    return folder


# The published architectures, written from the checkpoints' config.json / model cards (random
# weights: `partslip bench detect --size` measures speed and memory only, never quality).
PUBLISHED = {
    "tiny": {"grounding-dino": "IDEA-Research/grounding-dino-tiny", "owlv2": "google/owlv2-base-patch16-ensemble"},
    "base": {"grounding-dino": "IDEA-Research/grounding-dino-base", "owlv2": "google/owlv2-large-patch14-ensemble"},
}
# Swin-T (224, window 7) for grounding-dino-tiny, Swin-B (384, window 12) for grounding-dino-base;
# both: BERT-base text encoder, d_model 256, 6 + 6 layers, FFN 2048, 8 heads, 4 points, 900 queries,
# 256 text tokens, 4 feature levels; the image processor's shortest edge 800, longest 1333.
SWIN = {
    "tiny": dict(embed_dim=96, depths=[2, 2, 6, 2], num_heads=[3, 6, 12, 24], window_size=7, image_size=224),
    "base": dict(embed_dim=128, depths=[2, 2, 18, 2], num_heads=[4, 8, 16, 32], window_size=12, image_size=384),
}
# OWLv2 B/16 at 960 px (CLIP text 512 wide, 8 heads) and L/14 at 1008 px (text 768 wide, 12 heads).
OWL = {
    "tiny": dict(
        text=dict(hidden_size=512, intermediate_size=2048, num_hidden_layers=12, num_attention_heads=8),
        vision=dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12, image_size=960, patch_size=16),
        projection_dim=512,
    ),
    "base": dict(
        text=dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12),
        vision=dict(hidden_size=1024, intermediate_size=4096, num_hidden_layers=24, num_attention_heads=16, image_size=1008, patch_size=14),
        projection_dim=768,
    ),
}


def published_grounding_dino(size: str):
    """(config, tokenizer, image size) of the published Grounding DINO `size` ("tiny" or "base")."""
    from transformers import BertConfig, BertTokenizer, GroundingDinoConfig, SwinConfig

    config = GroundingDinoConfig(
        backbone_config=SwinConfig(**SWIN[size], mlp_ratio=4.0, patch_size=4, out_indices=[2, 3, 4]),
        text_config=BertConfig(
            vocab_size=30522, hidden_size=768, num_hidden_layers=12, num_attention_heads=12, intermediate_size=3072, max_position_embeddings=512
        ),
        d_model=256,
        encoder_layers=6,
        decoder_layers=6,
        encoder_ffn_dim=2048,
        decoder_ffn_dim=2048,
        encoder_attention_heads=8,
        decoder_attention_heads=8,
        encoder_n_points=4,
        decoder_n_points=4,
        num_queries=900,
        max_text_len=256,
        num_feature_levels=4,
    )
    return config, BertTokenizer(vocab=bert_vocab()), (800, 1333)


def published_owlv2(size: str):
    """(config, tokenizer, image size) of the published OWLv2 for `size` ("tiny": B/16, "base": L/14)."""
    from transformers import CLIPTokenizer, Owlv2Config

    vocab, merges = clip_vocab_and_merges()
    spec = OWL[size]
    ids = dict(bos_token_id=vocab["<|startoftext|>"], eos_token_id=vocab["<|endoftext|>"], pad_token_id=vocab["<|endoftext|>"])
    config = Owlv2Config(
        text_config=dict(vocab_size=49408, max_position_embeddings=16, **spec["text"], **ids),
        vision_config=dict(spec["vision"]),
        projection_dim=spec["projection_dim"],
    )
    side = spec["vision"]["image_size"]
    return config, CLIPTokenizer(vocab=vocab, merges=merges), (side, side)
