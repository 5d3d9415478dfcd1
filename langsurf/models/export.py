"""`langsurf models export clip|sam`: a `transformers` CLIP or SAM checkpoint -> the folder the onnx: backends read.

The graphs (their input/output names and ranks are the contract with onnx_clip.py and onnx_sam.py):

CLIP folder (`onnx:DIR` encoder)
  vision.onnx   pixel_values [1, 3, H, W] float32, (rgb/255 - mean) / std, H x W = config image_size
                -> dense_features [1, D, h, w], h = H / patch, w = W / patch, not normalised.
                MaskCLIP (Zhou et al. 2022) dense tokens: the ViT runs as trained up to its last block; the last
                block replaces its query-key attention by the identity, so each patch token keeps its own value
                embedding (x + out_proj(v_proj(ln_1(x))), then the block's MLP with its residual); the patch tokens
                (class token dropped) then go through post_layernorm and the visual projection into the joint
                space, as CLIP's class token does. The patch position embeddings are resampled (bicubic, as
                transformers does) to the h x w grid at export time, so the grid is fixed per folder.
  text.onnx     input_ids [1, L] int64 (BOS, tokens, EOS, padding; L = the context length, 77 for OpenAI CLIP)
                -> text_embeds [1, D]: the text tower (causal), final layer norm, the hidden state at the first
                EOS token, the text projection. Not normalised.
  tokenizer.json  the checkpoint's CLIP byte-level BPE (HF tokenizers format).
  config.json   kind "clip", image_size [H, W], patch_size, grid [h, w], image_mean/std, embed_dim,
                context_length, bos/eos/pad token ids, source.

SAM folder (`onnx:DIR` mask generator)
  encoder.onnx  pixel_values [1, 3, S, S] float32 (longest side resized to S, normalised, zero-padded bottom/right)
                -> image_embeddings [1, C, e, e].
  decoder.onnx  image_embeddings [1, C, e, e], point_coords [B, 2] float32 (x, y in the S x S input frame; one
                foreground point per prompt, B dynamic) -> masks [B, 3, m, m] (the three multimask logits at low
                resolution, m = 4 e), iou_predictions [B, 3].
  config.json   kind "sam", image_size S, image_mean/std, source.

Weights larger than the exporter's inline limit go to `<name>.onnx.data` beside each graph; keep them together.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from langsurf import __version__
from langsurf.errors import LangsurfError
from langsurf.formats.common import staged_folder
from langsurf.models.onnx_session import CONFIG_VERSION
from langsurf.progress import Progress, no_progress

OPENAI_CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# --- the graphs, as torch modules over a transformers CLIPModel / SamModel (also run directly by hf.py) ---


def _attention(attn: nn.Module, x: torch.Tensor, causal: bool) -> torch.Tensor:
    """CLIP multi-head self-attention of x [B, N, C] (q/k/v/out_proj Linear layers, attn.num_heads heads)."""
    b, n, c = x.shape

    def heads(t: torch.Tensor) -> torch.Tensor:
        return t.view(b, n, attn.num_heads, c // attn.num_heads).transpose(1, 2)

    out = F.scaled_dot_product_attention(heads(attn.q_proj(x)), heads(attn.k_proj(x)), heads(attn.v_proj(x)), is_causal=causal)
    return attn.out_proj(out.transpose(1, 2).reshape(b, n, c))


def _block(layer: nn.Module, x: torch.Tensor, causal: bool) -> torch.Tensor:
    """One pre-norm CLIP transformer block."""
    x = x + _attention(layer.self_attn, layer.layer_norm1(x), causal)
    return x + layer.mlp(layer.layer_norm2(x))


def resample_position_embedding(pos: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """CLIP position embeddings [1 + n*n, C] (class token first) -> [1 + h*w, C] for an h x w patch grid."""
    n = round((pos.shape[0] - 1) ** 0.5)
    if (n, n) == grid:
        return pos
    patches = pos[1:].reshape(1, n, n, -1).permute(0, 3, 1, 2)
    patches = F.interpolate(patches, size=grid, mode="bicubic", align_corners=False)
    return torch.cat([pos[:1], patches.permute(0, 2, 3, 1).reshape(grid[0] * grid[1], -1)])


class MaskClipVision(nn.Module):
    """CLIP vision tower -> MaskCLIP dense patch features in the joint space (see the module docstring)."""

    def __init__(self, clip: nn.Module, grid: tuple[int, int]) -> None:
        super().__init__()
        vision = clip.vision_model
        self.patch_embedding = vision.embeddings.patch_embedding
        self.class_embedding = vision.embeddings.class_embedding
        pos = vision.embeddings.position_embedding.weight.detach()
        self.register_buffer("position_embedding", resample_position_embedding(pos, grid), persistent=False)
        self.pre_layernorm = vision.pre_layrnorm
        self.layers = vision.encoder.layers
        self.post_layernorm = vision.post_layernorm
        self.projection = clip.visual_projection

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:  # [1, 3, H, W] -> [1, D, h, w]
        x = self.patch_embedding(pixel_values)  # [1, C, h, w]
        b, c, h, w = x.shape
        x = torch.cat([self.class_embedding.expand(b, 1, c), x.flatten(2).transpose(1, 2)], dim=1)
        x = self.pre_layernorm(x + self.position_embedding)
        for layer in self.layers[:-1]:
            x = _block(layer, x, causal=False)
        last = self.layers[-1]
        x = x + last.self_attn.out_proj(last.self_attn.v_proj(last.layer_norm1(x)))  # attention := identity
        x = x + last.mlp(last.layer_norm2(x))
        tokens = self.projection(self.post_layernorm(x[:, 1:]))  # [1, h*w, D]
        return tokens.transpose(1, 2).reshape(b, -1, h, w)


class ClipText(nn.Module):
    """CLIP text tower: input_ids [1, L] -> projected embedding [1, D] at the first EOS token."""

    def __init__(self, clip: nn.Module, eos_token_id: int) -> None:
        super().__init__()
        text = clip.text_model
        self.token_embedding = text.embeddings.token_embedding
        self.position_embedding = text.embeddings.position_embedding
        self.layers = text.encoder.layers
        self.final_layer_norm = text.final_layer_norm
        self.projection = clip.text_projection
        self.eos_token_id = eos_token_id

    def forward(self, input_ids: torch.Tensor) -> torch.Tensor:
        x = self.token_embedding(input_ids) + self.position_embedding.weight[: input_ids.shape[1]]
        for layer in self.layers:
            x = _block(layer, x, causal=True)  # causal: the padding after EOS cannot change the EOS state
        x = self.final_layer_norm(x)
        eos = (input_ids == self.eos_token_id).to(torch.float32).argmax(dim=1)  # the first EOS
        return self.projection(x[torch.arange(x.shape[0]), eos])


class SamEncoder(nn.Module):
    """SAM image encoder: pixel_values [1, 3, S, S] -> image_embeddings [1, C, e, e]."""

    def __init__(self, sam: nn.Module) -> None:
        super().__init__()
        self.vision_encoder = sam.vision_encoder

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.vision_encoder(pixel_values)[0]


class SamDecoder(nn.Module):
    """SAM prompt encoder + mask decoder for single foreground points: image_embeddings [1, C, e, e],
    point_coords [B, 2] -> (mask logits [B, 3, m, m], iou_predictions [B, 3])."""

    def __init__(self, sam: nn.Module) -> None:
        super().__init__()
        self.sam = sam

    def forward(self, image_embeddings: torch.Tensor, point_coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        points = point_coords[None, :, None, :]  # [1, B, 1, 2]: one prompt of one point per mask triple
        labels = torch.ones(points.shape[:3], dtype=torch.int64, device=point_coords.device)
        out = self.sam(image_embeddings=image_embeddings, input_points=points, input_labels=labels, multimask_output=True)
        return out.pred_masks[0], out.iou_scores[0]


# --- writing a folder ---


@dataclass(frozen=True)
class ExportResult:
    out: Path
    files: dict[str, int]  # file name -> bytes
    seconds: float
    check: dict[str, float]  # graph -> max |ONNX Runtime - torch| / max |torch| on the example input


def _check(path: Path, module: nn.Module, args: tuple[torch.Tensor, ...], inputs: list[str]) -> float:
    """Run the written graph in ONNX Runtime on the export's example input against the torch module: a wrong
    export is a bug, so it fails here, once, rather than as subtly wrong features later."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(None, {name: a.numpy() for name, a in zip(inputs, args)})
    with torch.no_grad():
        ref = module(*args)
    ref = [ref] if isinstance(ref, torch.Tensor) else list(ref)
    error = max(float(abs(g - r.numpy()).max() / max(float(r.abs().max()), 1e-12)) for g, r in zip(got, ref))
    if error > 1e-3:
        raise LangsurfError(
            f"{path.name}: ONNX Runtime differs from torch by {error:.2e} (relative) on the example input, so the "
            "export is wrong: try another torch or onnxruntime version, or report it"
        )
    return error


def _to_onnx(module: nn.Module, args: tuple[torch.Tensor, ...], path: Path, inputs: list[str], outputs: list[str],
             dynamic_shapes: Any = None) -> None:
    log = io.StringIO()  # the dynamo exporter prints its steps on stdout; keep them for a failure
    onnx_logger = logging.getLogger("torch.onnx")
    level = onnx_logger.level
    onnx_logger.setLevel(logging.ERROR)  # e.g. "torchvision is not installed. Skipping torchvision::nms"
    try:
        with torch.no_grad(), contextlib.redirect_stdout(log), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                module.eval(), args, str(path), input_names=inputs, output_names=outputs,
                dynamo=True, external_data=True, dynamic_shapes=dynamic_shapes,
            )
    except Exception as e:
        raise RuntimeError(f"ONNX export of {path.name} failed:\n{log.getvalue()}") from e
    finally:
        onnx_logger.setLevel(level)


def _write_config(folder: Path, config: dict[str, Any]) -> None:
    config = {"format_version": CONFIG_VERSION, **config, "langsurf_version": __version__}
    (folder / "config.json").write_text(json.dumps(config, indent=2) + "\n")


def _result(out: Path, start: float, check: dict[str, float]) -> ExportResult:
    files = {p.name: p.stat().st_size for p in sorted(out.iterdir())}
    return ExportResult(out=out, files=files, seconds=time.perf_counter() - start, check=check)


def write_clip_folder(
    clip: nn.Module,  # a transformers CLIPModel, or a module with its attribute layout
    tokenizer: Any,  # tokenizers.Tokenizer
    special_ids: tuple[int, int, int],  # bos, eos, pad
    out: Path,
    image_size: tuple[int, int],  # H, W of the vision input; multiples of the patch size
    patch_size: int,
    context_length: int,
    mean: tuple[float, ...] = OPENAI_CLIP_MEAN,
    std: tuple[float, ...] = OPENAI_CLIP_STD,
    source: str = "",
    force: bool = False,
    progress: Progress = no_progress,
) -> ExportResult:
    """Export a CLIP model to `out` (vision.onnx, text.onnx, tokenizer.json, config.json)."""
    start = time.perf_counter()
    if image_size[0] % patch_size or image_size[1] % patch_size or min(image_size) < patch_size:
        raise LangsurfError(f"--input-size {image_size[0]}x{image_size[1]}: both sides must be multiples of the patch size {patch_size}")
    grid = (image_size[0] // patch_size, image_size[1] // patch_size)
    bos, eos, pad = special_ids
    vision, text = MaskClipVision(clip, grid), ClipText(clip, eos)
    with staged_folder(out, force) as folder:
        progress("export clip", 0, 2)
        pixels = torch.randn(1, 3, *image_size)
        _to_onnx(vision, (pixels,), folder / "vision.onnx", ["pixel_values"], ["dense_features"])
        check = {"vision.onnx": _check(folder / "vision.onnx", vision, (pixels,), ["pixel_values"])}
        ids = torch.full((1, context_length), pad, dtype=torch.int64)
        ids[0, :2] = torch.tensor([bos, eos])
        progress("export clip", 1, 2)
        _to_onnx(text, (ids,), folder / "text.onnx", ["input_ids"], ["text_embeds"])
        check["text.onnx"] = _check(folder / "text.onnx", text, (ids,), ["input_ids"])
        progress("export clip", 2, 2)
        tokenizer.save(str(folder / "tokenizer.json"))
        with torch.no_grad():
            dim = int(text(ids).shape[-1])
        _write_config(folder, {
            "kind": "clip", "image_size": list(image_size), "patch_size": patch_size, "grid": list(grid),
            "image_mean": list(mean), "image_std": list(std), "embed_dim": dim, "context_length": context_length,
            "bos_token_id": bos, "eos_token_id": eos, "pad_token_id": pad, "source": source,
        })
    return _result(out, start, check)


def write_sam_folder(
    encoder: nn.Module,  # SamEncoder or a module with the same inputs and outputs
    decoder: nn.Module,  # SamDecoder or the same
    image_size: int,  # S
    out: Path,
    mean: tuple[float, ...] = IMAGENET_MEAN,
    std: tuple[float, ...] = IMAGENET_STD,
    source: str = "",
    force: bool = False,
    progress: Progress = no_progress,
) -> ExportResult:
    """Export a SAM model to `out` (encoder.onnx, decoder.onnx, config.json)."""
    start = time.perf_counter()
    with staged_folder(out, force) as folder:
        progress("export sam", 0, 2)
        pixels = torch.randn(1, 3, image_size, image_size)
        _to_onnx(encoder, (pixels,), folder / "encoder.onnx", ["pixel_values"], ["image_embeddings"])
        check = {"encoder.onnx": _check(folder / "encoder.onnx", encoder, (pixels,), ["pixel_values"])}
        with torch.no_grad():
            embeddings = encoder.eval()(pixels)
        progress("export sam", 1, 2)
        points = torch.rand(3, 2) * image_size
        batch = torch.export.Dim("points", min=1, max=4096)
        names = ["image_embeddings", "point_coords"]
        _to_onnx(decoder, (embeddings, points), folder / "decoder.onnx", names, ["masks", "iou_predictions"],
                 dynamic_shapes=({}, {0: batch}))
        check["decoder.onnx"] = _check(folder / "decoder.onnx", decoder, (embeddings, torch.rand(5, 2) * image_size), names)
        progress("export sam", 2, 2)
        _write_config(folder, {"kind": "sam", "image_size": image_size, "image_mean": list(mean),
                               "image_std": list(std), "source": source})
    return _result(out, start, check)


# --- from a transformers checkpoint ---


def load_transformers() -> Any:
    try:
        import transformers
    except ImportError as e:
        raise LangsurfError("the transformers package is not installed; run `pip install 'langsurf[transformers]'`") from e
    transformers.logging.set_verbosity_error()
    transformers.logging.disable_progress_bar()
    return transformers


def resolve_source(source: str) -> tuple[str, bool]:
    """(what to pass to from_pretrained, whether it is a local folder). A source that exists or is written
    like a path (/x, ./x, ../x, ~/x) is a folder and never goes to the network; anything else is a hub id."""
    path = Path(source).expanduser()
    if not (path.exists() or source.startswith(("/", ".", "~"))):
        return source, False
    if not path.is_dir():
        raise LangsurfError(f"{source}: checkpoint folder not found; give a folder written by save_pretrained or a hub id")
    return str(path), True


def from_pretrained(cls: Any, source: str, what: str, model_type: str | None = None) -> Any:
    """cls.from_pretrained(source) for a local folder (never the network) or a hub id; with model_type, the
    checkpoint's config must be of that type (a SAM folder given as CLIP is refused, not half-loaded)."""
    from transformers import AutoConfig

    path, local = resolve_source(source)
    try:
        if model_type is not None:
            found = AutoConfig.from_pretrained(path, local_files_only=local).model_type
            if found != model_type:
                raise LangsurfError(f"{source}: a {found!r} checkpoint, not {what}; give a {what} checkpoint")
        return cls.from_pretrained(path, local_files_only=local)
    except (OSError, ValueError, KeyError) as e:
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise LangsurfError(
            f"{source}: cannot load a {what} checkpoint ({reason}); give a folder written by save_pretrained "
            "or a hub id such as openai/clip-vit-base-patch16 (needs internet)"
        ) from e


def processor_mean_std(transformers: Any, source: str, default: tuple[tuple[float, ...], tuple[float, ...]]):
    """The checkpoint's image normalisation (preprocessor_config.json), else `default`."""
    path, local = resolve_source(source)
    try:
        processor = transformers.AutoImageProcessor.from_pretrained(path, local_files_only=local)
        return tuple(processor.image_mean), tuple(processor.image_std)
    except (OSError, ValueError, KeyError, AttributeError, TypeError):
        return default


def clip_special_ids(tokenizer: Any) -> tuple[int, int, int]:
    """(bos, eos, pad) ids of a transformers CLIP tokenizer; pad defaults to EOS as in OpenAI's CLIP."""
    eos = tokenizer.eos_token_id
    pad = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else eos
    return int(tokenizer.bos_token_id), int(eos), int(pad)


def export_clip(source: str, out: Path, input_size: tuple[int, int] | None = None, force: bool = False,
                progress: Progress = no_progress) -> ExportResult:
    """A transformers CLIP checkpoint (folder or hub id) -> a CLIP folder for `--encoder onnx:DIR`.

    input_size (H, W) sets the vision input and so the dense grid (default: the model's own square size,
    224 x 224 -> 14 x 14 for ViT-B/16)."""
    transformers = load_transformers()
    model = from_pretrained(transformers.CLIPModel, source, "CLIP", "clip").eval()
    tokenizer = from_pretrained(transformers.AutoTokenizer, source, "CLIP tokenizer")
    if getattr(tokenizer, "backend_tokenizer", None) is None:
        raise LangsurfError(f"{source}: the tokenizer has no tokenizer.json (fast) form to export")
    vision = model.config.vision_config
    size = input_size or (vision.image_size, vision.image_size)
    mean, std = processor_mean_std(transformers, source, (OPENAI_CLIP_MEAN, OPENAI_CLIP_STD))
    return write_clip_folder(
        model, tokenizer.backend_tokenizer, clip_special_ids(tokenizer), out, size, vision.patch_size,
        model.config.text_config.max_position_embeddings, mean, std, source, force, progress,
    )


def export_sam(source: str, out: Path, force: bool = False, progress: Progress = no_progress) -> ExportResult:
    """A transformers SAM checkpoint (folder or hub id) -> a SAM folder for `--masks onnx:DIR`."""
    transformers = load_transformers()
    model = from_pretrained(transformers.SamModel, source, "SAM", "sam").eval()
    mean, std = processor_mean_std(transformers, source, (IMAGENET_MEAN, IMAGENET_STD))
    return write_sam_folder(SamEncoder(model), SamDecoder(model), model.config.vision_config.image_size, out,
                            mean, std, source, force, progress)
