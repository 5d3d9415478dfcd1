"""Tiny randomly initialised CLIP and SAM models for the model-backend tests (no pretrained weights exist here).

With `transformers` installed they are the real architectures (CLIPModel, SamModel) at toy sizes, saved with
save_pretrained like a downloaded checkpoint. Without it, `TinyClip` and `TinySam` are plain torch modules:
TinyClip has CLIPModel's layout (same attribute names, pre-norm blocks, quick-GELU), so the exporter's graphs
run on it unchanged; TinySam only has SAM's inputs and outputs (an image encoder to a low-resolution embedding,
a point-prompted decoder in the three stages of a SAM folder, to three mask logits and their IoU predictions),
enough to test the ONNX pipeline.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import torch
from tokenizers import Regex, Tokenizer, decoders, normalizers, pre_tokenizers
from tokenizers.models import BPE
from torch import nn


def _has_transformers() -> bool:
    try:
        import transformers  # noqa: F401
    except ImportError:
        return False
    return True


HAS_TRANSFORMERS = _has_transformers()

BOS, EOS = "<|startoftext|>", "<|endoftext|>"
WORDS = ("a", "photo", "of", "the", "red", "green", "blue", "cat", "bowl", "ramen")
CLIP_SPLIT = r"""<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+"""
CONTEXT_LENGTH = 16
CLIP_IMAGE_SIZE, CLIP_PATCH = 32, 8
SAM_IMAGE_SIZE = 64


def tiny_vocab() -> tuple[dict[str, int], list[tuple[str, str]]]:
    """A CLIP-style byte-level BPE vocabulary: the 256 byte symbols with and without the end-of-word mark,
    plus merges that make each of WORDS one token."""
    vocab = {BOS: 0, EOS: 1}
    for c in pre_tokenizers.ByteLevel.alphabet():
        vocab.setdefault(c, len(vocab))
        vocab.setdefault(c + "</w>", len(vocab))
    merges: list[tuple[str, str]] = []
    for word in WORDS:
        symbols = list(word[:-1]) + [word[-1] + "</w>"]
        while len(symbols) > 1:
            pair = (symbols[0], symbols[1])
            if pair not in merges:
                merges.append(pair)
            symbols = [pair[0] + pair[1], *symbols[2:]]
            vocab.setdefault(symbols[0], len(vocab))
    return vocab, merges


def tiny_tokenizer() -> Tokenizer:
    """The tiny vocabulary in CLIP's tokenizer pipeline (what transformers' CLIPTokenizer builds)."""
    vocab, merges = tiny_vocab()
    tok = Tokenizer(BPE(vocab=vocab, merges=merges, continuing_subword_prefix="", end_of_word_suffix="</w>",
                        unk_token=EOS, fuse_unk=False))
    tok.normalizer = normalizers.Sequence([normalizers.NFC(), normalizers.Replace(Regex(r"\s+"), " "), normalizers.Lowercase()])
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(CLIP_SPLIT), behavior="removed", invert=True),
        pre_tokenizers.ByteLevel(add_prefix_space=False),
    ])
    tok.decoder = decoders.ByteLevel()
    tok.add_special_tokens([BOS, EOS])
    return tok


# --- with transformers: real architectures, saved like a checkpoint ---


def save_tiny_clip(folder: Path, seed: int = 0) -> Path:
    """A tiny random transformers CLIP checkpoint (model, tokenizer, image processor) in `folder`."""
    import transformers

    vocab, merges = tiny_vocab()
    torch.manual_seed(seed)
    config = transformers.CLIPConfig(
        text_config=dict(vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                         num_attention_heads=2, max_position_embeddings=CONTEXT_LENGTH, bos_token_id=0,
                         eos_token_id=1, pad_token_id=1),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                           image_size=CLIP_IMAGE_SIZE, patch_size=CLIP_PATCH),
        projection_dim=24,
    )
    model = transformers.CLIPModel(config).eval()
    model.save_pretrained(folder)
    transformers.CLIPTokenizer(vocab=vocab, merges=merges).save_pretrained(folder)
    transformers.CLIPImageProcessor(size={"shortest_edge": CLIP_IMAGE_SIZE},
                                    crop_size={"height": CLIP_IMAGE_SIZE, "width": CLIP_IMAGE_SIZE}).save_pretrained(folder)
    return folder


def save_tiny_sam(folder: Path, seed: int = 0, initializer_range: float = 0.02) -> Path:
    """A tiny random transformers SAM checkpoint (64 px input, 8 x 8 embeddings, 32 x 32 mask logits; windows of
    3 do not divide 8, so the export covers the padded windowed attention that ViT-B/H's 64 / 14 needs)."""
    import transformers

    torch.manual_seed(seed)
    config = transformers.SamConfig(
        vision_config=dict(hidden_size=32, output_channels=32, num_hidden_layers=2, num_attention_heads=2,
                           image_size=SAM_IMAGE_SIZE, patch_size=8, window_size=3, global_attn_indexes=[1],
                           num_pos_feats=16, mlp_dim=64),
        prompt_encoder_config=dict(hidden_size=32, image_size=SAM_IMAGE_SIZE, patch_size=8),
        mask_decoder_config=dict(hidden_size=32, mlp_dim=64, num_attention_heads=2, iou_head_hidden_dim=32),
        initializer_range=initializer_range,
    )
    model = transformers.SamModel(config).eval()
    model.save_pretrained(folder)
    return folder


# --- without transformers: plain torch modules ---


class _MLP(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(dim, hidden), nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.fc1(x)
        return self.fc2(x * torch.sigmoid(1.702 * x))  # CLIP's quick GELU


class _Attention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.num_heads = heads
        self.q_proj, self.k_proj, self.v_proj, self.out_proj = (nn.Linear(dim, dim) for _ in range(4))


class _Layer(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.self_attn = _Attention(dim, heads)
        self.layer_norm1, self.layer_norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.mlp = _MLP(dim, 2 * dim)


def _tower(dim: int, layers: int) -> nn.Module:
    tower = nn.Module()
    tower.embeddings = nn.Module()
    tower.encoder = nn.Module()
    tower.encoder.layers = nn.ModuleList(_Layer(dim, 2) for _ in range(layers))
    return tower


class TinyClip(nn.Module):
    """CLIPModel's layout at toy size, for the exporter without transformers."""

    def __init__(self, vocab_size: int, dim: int = 32, proj: int = 24, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        n = CLIP_IMAGE_SIZE // CLIP_PATCH
        self.vision_model = _tower(dim, 2)
        emb = self.vision_model.embeddings
        emb.patch_embedding = nn.Conv2d(3, dim, CLIP_PATCH, CLIP_PATCH, bias=False)
        emb.class_embedding = nn.Parameter(torch.randn(dim))
        emb.position_embedding = nn.Embedding(1 + n * n, dim)
        self.vision_model.pre_layrnorm, self.vision_model.post_layernorm = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.text_model = _tower(dim, 2)
        self.text_model.embeddings.token_embedding = nn.Embedding(vocab_size, dim)
        self.text_model.embeddings.position_embedding = nn.Embedding(CONTEXT_LENGTH, dim)
        self.text_model.final_layer_norm = nn.LayerNorm(dim)
        self.visual_projection = nn.Linear(dim, proj, bias=False)
        self.text_projection = nn.Linear(dim, proj, bias=False)
        self.config = SimpleNamespace(vision_config=SimpleNamespace(image_size=CLIP_IMAGE_SIZE, patch_size=CLIP_PATCH))


class TinySamEncoder(nn.Module):
    """pixel_values [1, 3, 64, 64] -> image_embeddings [1, 16, 8, 8]."""

    def __init__(self, channels: int = 16) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(3, channels, 8, 8), nn.GELU(), nn.Conv2d(channels, channels, 1))

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.net(pixel_values)


class TinySamContext(nn.Module):
    """image_embeddings [1, C, 8, 8] -> image_context [1024, C]: the embeddings upsampled 4x, one row per pixel."""

    def forward(self, image_embeddings: torch.Tensor) -> torch.Tensor:
        up = nn.functional.interpolate(image_embeddings, scale_factor=4, mode="bilinear", align_corners=False)
        return up[0].flatten(1).T


class TinySamPrompts(nn.Module):
    """image_context [N, C], point_coords [B, 2] -> iou_predictions [B, 3], mask_weights [B, 3, C], image_states
    [B, N, C]. A point's Fourier features pick three query vectors (the mask weights) and scale the image."""

    def __init__(self, channels: int = 16, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.register_buffer("freqs", torch.randn(2, channels // 2) * 3.0)
        self.queries = nn.Linear(channels, 3 * channels)
        self.iou = nn.Linear(channels, 3)
        self.gain = nn.Linear(channels, 1)

    def forward(self, image_context: torch.Tensor, point_coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        b, c = point_coords.shape[0], image_context.shape[1]
        angles = (point_coords / SAM_IMAGE_SIZE) @ self.freqs
        point = torch.cat([angles.sin(), angles.cos()], dim=1)  # [B, C]
        states = image_context[None] * (1 + self.gain(point))[:, None]  # [B, N, C]
        return torch.sigmoid(self.iou(point)), self.queries(point).view(b, 3, c), states


class TinySamMasks(nn.Module):
    """image_states [K, N, C], mask_weights [K, 3, C] -> masks [K, 3, 32, 32]: each mask is its query's
    similarity to the image, so masks differ per point and per level as SAM's do."""

    def forward(self, image_states: torch.Tensor, mask_weights: torch.Tensor) -> torch.Tensor:
        side = round(image_states.shape[1] ** 0.5)
        return (mask_weights @ image_states.transpose(1, 2)).unflatten(2, (side, side))


# --- exported folders, as the tests use them ---


def write_tiny_clip_folder(out: Path, image_size: tuple[int, int] = (CLIP_IMAGE_SIZE, CLIP_IMAGE_SIZE)) -> TinyClip:
    """Export a TinyClip (no transformers needed) to `out`; returns the torch model."""
    from langsurf.models.export import write_clip_folder

    vocab, _ = tiny_vocab()
    model = TinyClip(len(vocab)).eval()
    write_clip_folder(model, tiny_tokenizer(), (vocab[BOS], vocab[EOS], vocab[EOS]), out, image_size, CLIP_PATCH,
                      CONTEXT_LENGTH, source="TinyClip")
    return model


def write_tiny_sam_folder(out: Path, quantize: bool = False) -> tuple[TinySamEncoder, nn.Module]:
    """Export a TinySam (no transformers needed) to `out`; returns the encoder and the StagedSamDecoder."""
    from langsurf.models.export import StagedSamDecoder, write_sam_folder

    torch.manual_seed(0)
    encoder = TinySamEncoder().eval()
    decoder = StagedSamDecoder(TinySamContext(), TinySamPrompts(), TinySamMasks()).eval()
    write_sam_folder(encoder, decoder, SAM_IMAGE_SIZE, out, source="TinySam", quantize=quantize)
    return encoder, decoder


def tiny_clip_folder(root: Path) -> Path:
    """An exported tiny CLIP folder: from a transformers checkpoint when transformers is installed."""
    if not HAS_TRANSFORMERS:
        write_tiny_clip_folder(root / "clip_onnx")
        return root / "clip_onnx"
    from langsurf.models.export import export_clip

    export_clip(str(save_tiny_clip(root / "clip_checkpoint")), root / "clip_onnx")
    return root / "clip_onnx"


def tiny_sam_folder(root: Path) -> Path:
    """An exported tiny SAM folder: from a transformers checkpoint when transformers is installed."""
    if not HAS_TRANSFORMERS:
        write_tiny_sam_folder(root / "sam_onnx")
        return root / "sam_onnx"
    from langsurf.models.export import export_sam

    export_sam(str(save_tiny_sam(root / "sam_checkpoint")), root / "sam_onnx")
    return root / "sam_onnx"


_SHARED: dict[str, Path] = {}


def shared_folder(kind: str) -> Path:
    """tiny_clip_folder / tiny_sam_folder (kind "clip" / "sam"), exported once per test process and shared by
    the test modules (exporting is the slow part). Treat it as read-only: copy it before breaking files."""
    if kind not in _SHARED:
        root = Path(tempfile.mkdtemp(prefix=f"langsurf-tiny-{kind}-"))
        atexit.register(shutil.rmtree, root, True)
        _SHARED[kind] = tiny_clip_folder(root) if kind == "clip" else tiny_sam_folder(root)
    return _SHARED[kind]


def random_image(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A smooth random RGB image [H, W, 3] uint8 (blobs, so that masks and features vary over it)."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (4, 5, 3), dtype=np.uint8)
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
