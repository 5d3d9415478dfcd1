"""CLIP and SAM through `transformers` (optional extra): a local checkpoint folder, or a hub id with internet.

The same computation as the ONNX backends, run in torch: the MaskCLIP dense features and EOS-pooled text
embedding of export.py's graphs (at the checkpoint's own input size, 224 x 224 for ViT-B/16), and onnx_sam.py's
automatic mask pipeline around SAM's encoder and decoder. A folder is read with local_files_only, so nothing is
downloaded unless a hub id is given.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from langsurf.models.export import (
    IMAGENET_MEAN, IMAGENET_STD, OPENAI_CLIP_MEAN, OPENAI_CLIP_STD, ClipText, MaskClipVision, SamEncoder,
    clip_special_ids, from_pretrained, load_transformers, processor_mean_std, staged_sam_decoder,
)
from langsurf.models.onnx_clip import clip_pixels
from langsurf.models.onnx_sam import AutoMaskOptions, automatic_masks, prompt_bytes
from langsurf.models.onnx_session import l2_normalize
from langsurf.models.tokenizer import ClipTokenizer


def _device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


class HFClipEncoder:
    """DenseEncoder over a transformers CLIPModel checkpoint."""

    def __init__(self, name_or_dir: str) -> None:
        transformers = load_transformers()
        model = from_pretrained(transformers.CLIPModel, str(name_or_dir), "CLIP", "clip").eval()
        tokenizer = from_pretrained(transformers.AutoTokenizer, str(name_or_dir), "CLIP tokenizer")
        vision = model.config.vision_config
        self.name = f"transformers:{name_or_dir}"
        self.dim = int(model.config.projection_dim)
        self.input_size = (vision.image_size, vision.image_size)
        self.grid = (vision.image_size // vision.patch_size,) * 2
        bos, eos, pad = clip_special_ids(tokenizer)
        self.tokenizer = ClipTokenizer(tokenizer.backend_tokenizer, bos, eos, pad,
                                       model.config.text_config.max_position_embeddings)
        self._mean, self._std = processor_mean_std(transformers, str(name_or_dir), (OPENAI_CLIP_MEAN, OPENAI_CLIP_STD))
        self._device = _device()
        self._vision = MaskClipVision(model, self.grid).to(self._device).eval()
        self._text = ClipText(model, eos).to(self._device).eval()

    def options(self) -> dict[str, object]:
        """What extract-hcam records about this backend."""
        return {"input_size": list(self.input_size), "grid": list(self.grid), "device": str(self._device)}

    @torch.no_grad()
    def encode_image(self, image: np.ndarray) -> np.ndarray:
        """image [H, W, 3] uint8 -> [D, h, w] float32, L2-normalised over D."""
        pixels = torch.from_numpy(clip_pixels(image, self.input_size, self._mean, self._std)).to(self._device)
        return l2_normalize(self._vision(pixels)[0].float().cpu().numpy(), axis=0)

    @torch.no_grad()
    def encode_text(self, text: str) -> np.ndarray:
        """text -> [D] float32, L2-normalised; LangsurfError for text without tokens."""
        ids = torch.from_numpy(self.tokenizer.encode(text)).to(self._device)
        return l2_normalize(self._text(ids)[0].float().cpu().numpy())


class HFSamMaskGenerator:
    """MaskGenerator over a transformers SamModel checkpoint (automatic masks as in onnx_sam.py, with the same
    staged decoder as the ONNX graphs); it is its own onnx_sam.Decoder."""

    def __init__(self, name_or_dir: str, options: AutoMaskOptions = AutoMaskOptions()) -> None:
        transformers = load_transformers()
        model = from_pretrained(transformers.SamModel, str(name_or_dir), "SAM", "sam").eval()
        self.name = f"transformers:{name_or_dir}"
        self.auto_options = options
        self.input_size = int(model.config.vision_config.image_size)
        self._mean, self._std = processor_mean_std(transformers, str(name_or_dir), (IMAGENET_MEAN, IMAGENET_STD))
        self._device = _device()
        self._encoder = SamEncoder(model).to(self._device).eval()
        self._decoder = staged_sam_decoder(model).to(self._device).eval()
        size = model.config.prompt_encoder_config.image_embedding_size
        self.bytes_per_prompt = prompt_bytes(size * size * model.config.mask_decoder_config.hidden_size)

    def options(self) -> dict[str, object]:
        """What extract-hcam records about this backend."""
        return {"input_size": self.input_size, "device": str(self._device), **dataclasses.asdict(self.auto_options)}

    @torch.no_grad()
    def _embed(self, pixels: np.ndarray) -> torch.Tensor:
        return self._encoder(torch.from_numpy(pixels).to(self._device))

    @torch.no_grad()
    def context(self, embeddings: torch.Tensor) -> torch.Tensor:
        return self._decoder.context(embeddings)

    @torch.no_grad()
    def prompts(self, context: torch.Tensor, points: np.ndarray) -> tuple[np.ndarray, tuple[torch.Tensor, torch.Tensor]]:
        iou, weights, states = self._decoder.prompts(context, torch.from_numpy(points).to(self._device))
        return iou.float().cpu().numpy(), (weights, states)

    @torch.no_grad()
    def masks(self, state: tuple[torch.Tensor, torch.Tensor], rows: np.ndarray) -> np.ndarray:
        weights, states = state
        index = torch.from_numpy(rows).to(self._device)
        return self._decoder.masks(states[index], weights[index]).float().cpu().numpy()

    def generate(self, image: np.ndarray) -> dict[str, list[np.ndarray]]:
        """image [H, W, 3] uint8 -> {"s", "m", "l": lists of bool [H, W] masks}."""
        return automatic_masks(image, self._embed, self, self.input_size, self._mean, self._std, self.auto_options)
