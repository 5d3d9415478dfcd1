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

SAM folder (`onnx:DIR` mask generator; format_version 2)
  encoder.onnx  pixel_values [1, 3, S, S] float32 (longest side resized to S, normalised, zero-padded bottom/right)
                -> image_embeddings [1, C, e, e]. Int8 weights with `--quantize` (config encoder_quantized).
  SAM's prompt encoder and mask decoder (single foreground points, multimask output) in three stages, which
  together compute what SamDecoder (transformers' one call, kept as the reference) does:
  decoder_context.onnx  image_embeddings -> image_context [N, W] (N = e*e): what no prompt changes, once per image.
  decoder_prompts.onnx  image_context, point_coords [B, 2] float32 (x, y in the S x S input frame, B dynamic)
                -> iou_predictions [B, 3], mask_weights [B, 3, C/8], image_states [B, N, C].
  decoder_masks.onnx    image_states [K, N, C], mask_weights [K, 3, C/8] -> masks [K, 3, m, m] (the three
                multimask logits at low resolution, m = 4 e); run only for prompts whose IoU can pass.
  config.json   kind "sam", image_size S, image_mean/std, encoder_quantized, source.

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
from langsurf.models.onnx_session import CONFIG_VERSIONS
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


def _global_attention(attn: nn.Module, x: torch.Tensor, rows: int) -> torch.Tensor:
    """transformers' SamVisionAttention (global, decomposed relative positions) of x [B, H, W, C], computed for
    `rows` rows of queries at a time: the same numbers, but the attention (heads x N x N floats, 0.8 GB per
    array for ViT-B at 1024 px) is never whole."""
    b, height, width, _ = x.shape
    heads = attn.num_attention_heads
    qkv = attn.qkv(x).reshape(b, height * width, 3, heads, -1).permute(2, 0, 3, 1, 4)
    q, k, v = qkv.reshape(3, b * heads, height * width, -1).unbind(0)  # [B*heads, N, d]
    if attn.use_rel_pos:
        rel_h = attn.get_rel_pos(height, height, attn.rel_pos_h)  # [H, H, d]
        rel_w = attn.get_rel_pos(width, width, attn.rel_pos_w)  # [W, W, d]
    out = []
    for r in range(0, height, rows):
        query = q[:, r * width : (r + rows) * width]  # [B*heads, rows*W, d]
        scores = (query * attn.scale) @ k.transpose(-2, -1)  # [B*heads, rows*W, N]
        if attn.use_rel_pos:
            grid = query.unflatten(1, (-1, width))  # [B*heads, rows, W, d]
            bias_h = torch.einsum("bhwc,hkc->bhwk", grid, rel_h[r : r + rows])
            bias_w = torch.einsum("bhwc,wkc->bhwk", grid, rel_w)
            scores = scores + (bias_h[..., :, None] + bias_w[..., None, :]).flatten(1, 2).flatten(2)
        out.append(torch.softmax(scores, dim=-1) @ v)
    out = torch.cat(out, dim=1).reshape(b, heads, height, width, -1).permute(0, 2, 3, 1, 4).reshape(b, height, width, -1)
    return attn.proj(out)


class SamEncoder(nn.Module):
    """SAM image encoder: pixel_values [1, 3, S, S] -> image_embeddings [1, C, e, e]. transformers' vision encoder,
    with its global-attention layers computed in blocks of `rows` query rows (ViT-B at 1024 px: peak RSS 4.0 GB
    whole, less in blocks)."""

    def __init__(self, sam: nn.Module, rows: int = 16) -> None:
        super().__init__()
        self.vision_encoder = sam.vision_encoder
        self.rows = rows

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        vision = self.vision_encoder
        x = vision.patch_embed(pixel_values)
        if vision.pos_embed is not None:
            x = x + vision.pos_embed
        for layer in vision.layers:
            if layer.window_size > 0:
                x = layer(x)
                continue
            x = x + _global_attention(layer.attn, layer.layer_norm1(x), self.rows)
            x = x + layer.mlp(layer.layer_norm2(x))
        return vision.neck(x)


class SamDecoder(nn.Module):
    """SAM prompt encoder + mask decoder for single foreground points, one prompt at a time as transformers runs
    it: image_embeddings [1, C, e, e], point_coords [B, 2] -> (mask logits [B, 3, m, m], iou_predictions [B, 3]).
    The reference that the staged decoder below is tested against (every prompt copies the image embedding)."""

    def __init__(self, sam: nn.Module) -> None:
        super().__init__()
        self.sam = sam

    def forward(self, image_embeddings: torch.Tensor, point_coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        points = point_coords[None, :, None, :]  # [1, B, 1, 2]: one prompt of one point per mask triple
        labels = torch.ones(points.shape[:3], dtype=torch.int64, device=point_coords.device)
        out = self.sam(image_embeddings=image_embeddings, input_points=points, input_labels=labels, multimask_output=True)
        return out.pred_masks[0], out.iou_scores[0]


def _heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    """[..., T, h*d] -> [..., h, T, d]"""
    return x.unflatten(-1, (heads, -1)).transpose(-2, -3)


def _merge(x: torch.Tensor) -> torch.Tensor:
    """[..., h, T, d] -> [..., T, h*d]"""
    return x.transpose(-2, -3).flatten(-2)


def _token_attention(attn: nn.Module, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    """A SamAttention over a few tokens, [B, T, C] each -> [B, T, C] (transformers' needs a point-batch axis)."""
    h = attn.num_attention_heads
    q, k, v = (_heads(proj(x), h) for proj, x in ((attn.q_proj, query), (attn.k_proj, key), (attn.v_proj, value)))
    weights = torch.softmax((q * attn.scaling) @ k.transpose(-1, -2), dim=-1)
    return attn.out_proj(_merge(weights @ v))


def _tokens_attend(attn: nn.Module, tokens: torch.Tensor, image: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
    """SAM's token -> image cross attention, folded so that no projection runs over the N image tokens:
    softmax(q_h . (W_k,h k + b_k,h)) = softmax((W_k,h^T q_h) . k) (the bias term is constant over the keys and
    cancels), and attn . (W_v,h x + b_v,h) = W_v,h (attn . x) + b_v,h (attention weights sum to 1).
    tokens [B, T, C] (positional embedding added), image [B, N, C] the values' input, keys [B, N, C] = image +
    positional embedding -> [B, T, C]."""
    h = attn.num_attention_heads
    q = _heads(attn.q_proj(tokens), h) * attn.scaling  # [B, h, T, d]
    wk = attn.k_proj.weight.unflatten(0, (h, -1))  # [h, d, C]
    folded = (q @ wk).flatten(1, 2)  # [B, h*T, C]
    weights = torch.softmax(folded @ keys.transpose(1, 2), dim=-1)  # [B, h*T, N]
    pooled = (weights @ image).unflatten(1, (h, -1))  # [B, h, T, C]
    wv = attn.v_proj.weight.unflatten(0, (h, -1))  # [h, d, C]
    values = pooled @ wv.transpose(1, 2) + attn.v_proj.bias.unflatten(0, (h, -1))[:, None]  # [B, h, T, d]
    return attn.out_proj(_merge(values))


def _image_attends(attn: nn.Module, queries: torch.Tensor, tokens: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """SAM's image -> token cross attention, folded so that the N image tokens meet only h*T columns: the keys
    go into the query projection (q_h . k_h = x . (W_q,h^T k_h) + b_q,h . k_h) and the output projection into
    the values (out_proj(sum_h attn_h v_h) = sum_h attn_h (W_o,h v_h + b_o / h), each head's weights summing to 1,
    so that no bias is added over the N image tokens).
    queries [B, N, C] = image + positional embedding (or [N, c'] already projected: the first layer's, shared),
    tokens [B, T, C] the keys' input, values [B, T, C] -> [B, N, C]."""
    h = attn.num_attention_heads
    k = _heads(attn.k_proj(tokens), h) * attn.scaling  # [B, h, T, d]
    if queries.shape[-1] == attn.q_proj.out_features:  # projected once per image
        # the heads' keys as one block-diagonal [B, h*d, h*T] matrix, so that the scores come out [B, N, h*T]
        eye = torch.eye(h, dtype=k.dtype, device=k.device)[:, None, :, None]  # [h, 1, h, 1]
        blocks = (k.transpose(-1, -2)[:, :, :, None, :] * eye).flatten(1, 2).flatten(2)
        scores = queries @ blocks
    else:
        wq = attn.q_proj.weight.unflatten(0, (h, -1))  # [h, d, C]
        folded = (wq.transpose(1, 2) @ k.transpose(-1, -2)).transpose(1, 2).flatten(2)  # [B, C, h*T]
        bias = (attn.q_proj.bias.unflatten(0, (h, -1))[:, None] @ k.transpose(-1, -2)).flatten(1)  # [B, h*T]
        scores = queries @ folded + bias[:, None]
    weights = torch.softmax(scores.unflatten(-1, (h, -1)), dim=-1).flatten(2)  # [B, N, h*T]
    v = _heads(attn.v_proj(values), h)  # [B, h, T, d]
    wo = attn.out_proj.weight.unflatten(1, (h, -1)).permute(1, 2, 0)  # [h, d, C]
    return weights @ ((v @ wo).flatten(1, 2) + attn.out_proj.bias / h)  # [B, N, C]


class SamContext(nn.Module):
    """The prompt-independent part of SAM's mask decoder, once per image: image_embeddings [1, C, e, e] ->
    image_context [N, 2C + 3c'] (N = e*e, c' = the cross attentions' width), the columns being the image tokens
    with the no-mask embedding added, the dense positional encoding, and the first layer's key and value
    projections (token -> image) and query projection (image -> token), which see only these."""

    def __init__(self, sam: nn.Module) -> None:
        super().__init__()
        self.layer = sam.mask_decoder.transformer.layers[0]
        self.register_buffer("no_mask", sam.prompt_encoder.no_mask_embed.weight.detach().clone(), persistent=False)
        pe = sam.get_image_wide_positional_embeddings().detach()[0]  # [C, e, e]
        self.register_buffer("pe", pe.flatten(1).T.contiguous(), persistent=False)  # [N, C]

    def forward(self, image_embeddings: torch.Tensor) -> torch.Tensor:
        x = image_embeddings[0].flatten(1).T + self.no_mask  # [N, C]
        keys = x + self.pe
        t2i, i2t = self.layer.cross_attn_token_to_image, self.layer.cross_attn_image_to_token
        return torch.cat([x, self.pe, t2i.k_proj(keys), t2i.v_proj(x), i2t.q_proj(keys)], dim=1)


class SamPrompts(nn.Module):
    """SAM's prompt encoder and two-way transformer for single foreground points, on SamContext's output:
    image_context [N, W], point_coords [B, 2] (x, y in the S x S input frame) -> iou_predictions [B, 3],
    mask_weights [B, 3, C/8] (the hypernetwork outputs of the three multimask tokens), image_states [B, N, C]
    (the image tokens after the transformer). The same arithmetic as SamDecoder up to float rounding, but the
    image side is never copied per prompt and its large projections are folded into the few tokens'."""

    def __init__(self, sam: nn.Module) -> None:
        super().__init__()
        decoder, prompt = sam.mask_decoder, sam.prompt_encoder
        self.transformer = decoder.transformer
        self.hypernetworks = decoder.output_hypernetworks_mlps
        self.iou_head = decoder.iou_prediction_head
        self.register_buffer("fourier", prompt.shared_embedding.positional_embedding.detach().clone(), persistent=False)
        fixed = torch.cat([decoder.iou_token.weight, decoder.mask_tokens.weight]).detach()  # [5, C]
        self.register_buffer("output_tokens", fixed, persistent=False)
        self.register_buffer("point_label", prompt.point_embed[1].weight.detach().clone(), persistent=False)
        self.register_buffer("padding", prompt.not_a_point_embed.weight.detach().clone(), persistent=False)
        self.input_size = prompt.input_image_size
        self.hidden = decoder.hidden_size
        self.width = self.transformer.layers[0].cross_attn_token_to_image.internal_dim

    def embed_points(self, point_coords: torch.Tensor) -> torch.Tensor:
        """[B, 2] -> the decoder's tokens [B, 7, C]: IoU token, 4 mask tokens, the point, the padding point."""
        coords = 2 * ((point_coords + 0.5) / self.input_size) - 1
        angles = 2 * torch.pi * (coords @ self.fourier)
        point = torch.cat([angles.sin(), angles.cos()], dim=1) + self.point_label  # [B, C]
        b = point_coords.shape[0]
        return torch.cat([self.output_tokens.expand(b, -1, -1), point[:, None], self.padding.expand(b, 1, -1)], dim=1)

    def forward(self, image_context: torch.Tensor, point_coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        c, w = self.hidden, self.width
        x0, pe, k0, v0, q0 = torch.split(image_context, [c, c, w, w, w], dim=1)
        prompt = self.embed_points(point_coords)  # [B, T, C], also the tokens' positional embedding
        first, second = self.transformer.layers
        # layer 0: self attention without positional embedding or residual (skip_first_layer_pe)
        tokens = first.layer_norm1(_token_attention(first.self_attn, prompt, prompt, prompt))
        attn = first.cross_attn_token_to_image
        h = attn.num_attention_heads
        q = _heads(attn.q_proj(tokens + prompt), h) * attn.scaling  # [B, h, T, d]
        weights = torch.softmax(q @ _heads(k0, h).transpose(-1, -2), dim=-1)  # [B, h, T, N]
        tokens = first.layer_norm2(tokens + attn.out_proj(_merge(weights @ _heads(v0, h))))
        tokens = first.layer_norm3(tokens + first.mlp(tokens))
        image = first.layer_norm4(x0 + _image_attends(first.cross_attn_image_to_token, q0, tokens + prompt, tokens))
        # layer 1
        query = tokens + prompt
        tokens = second.layer_norm1(tokens + _token_attention(second.self_attn, query, query, tokens))
        keys = image + pe
        tokens = second.layer_norm2(tokens + _tokens_attend(second.cross_attn_token_to_image, tokens + prompt, image, keys))
        tokens = second.layer_norm3(tokens + second.mlp(tokens))
        image = second.layer_norm4(image + _image_attends(second.cross_attn_image_to_token, keys, tokens + prompt, tokens))
        # the final token -> image attention, for the tokens read below: the IoU token and the multimask tokens
        used = [0, 2, 3, 4]
        query = (tokens + prompt)[:, used]
        final = _tokens_attend(self.transformer.final_attn_token_to_image, query, image, image + pe)
        tokens = self.transformer.layer_norm_final_attn(tokens[:, used] + final)
        iou = self.iou_head(tokens[:, 0])[:, 1:]
        mask_weights = torch.stack([mlp(tokens[:, i]) for i, mlp in enumerate(self.hypernetworks) if i], dim=1)
        return iou, mask_weights, image


class SamMasks(nn.Module):
    """SAM's mask upscaling, for the prompts worth it: image_states [K, N, C], mask_weights [K, 3, C/8] ->
    mask logits [K, 3, 4e, 4e]."""

    def __init__(self, sam: nn.Module) -> None:
        super().__init__()
        decoder = sam.mask_decoder
        self.conv1, self.norm, self.conv2 = decoder.upscale_conv1, decoder.upscale_layer_norm, decoder.upscale_conv2
        self.activation = decoder.activation
        self.size = sam.config.prompt_encoder_config.image_embedding_size

    def forward(self, image_states: torch.Tensor, mask_weights: torch.Tensor) -> torch.Tensor:
        k, n, c = image_states.shape
        x = image_states.transpose(1, 2).reshape(k, c, self.size, self.size)
        x = self.activation(self.conv2(self.activation(self.norm(self.conv1(x)))))  # [K, C/8, 4e, 4e]
        return (mask_weights @ x.flatten(2)).unflatten(2, x.shape[2:])


class StagedSamDecoder(nn.Module):
    """The three stages chained: image_embeddings [1, C, e, e], point_coords [B, 2] -> (mask logits
    [B, 3, m, m], iou_predictions [B, 3]), equal to SamDecoder's. Each stage is its own graph in a SAM folder."""

    def __init__(self, context: nn.Module, prompts: nn.Module, masks: nn.Module) -> None:
        super().__init__()
        self.context, self.prompts, self.masks = context, prompts, masks

    def forward(self, image_embeddings: torch.Tensor, point_coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        iou, mask_weights, states = self.prompts(self.context(image_embeddings), point_coords)
        return self.masks(states, mask_weights), iou


def staged_sam_decoder(sam: nn.Module) -> StagedSamDecoder:
    """The staged decoder of a transformers SamModel."""
    return StagedSamDecoder(SamContext(sam), SamPrompts(sam), SamMasks(sam))


# --- writing a folder ---


@dataclass(frozen=True)
class ExportResult:
    out: Path
    files: dict[str, int]  # file name -> bytes
    seconds: float
    check: dict[str, float]  # graph -> max |ONNX Runtime - torch| / max |torch| on the example input


def _check(path: Path, module: nn.Module, args: tuple[torch.Tensor, ...], inputs: list[str],
           tolerance: float = 1e-3) -> float:
    """Run the written graph in ONNX Runtime on the export's example input against the torch module: a wrong
    export is a bug, so it fails here, once, rather than as subtly wrong features later."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(None, {name: a.numpy() for name, a in zip(inputs, args)})
    with torch.no_grad():
        ref = module(*args)
    ref = [ref] if isinstance(ref, torch.Tensor) else list(ref)
    error = max(float(abs(g - r.numpy()).max() / max(float(r.abs().max()), 1e-12)) for g, r in zip(got, ref))
    if error > tolerance:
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
    config = {"format_version": CONFIG_VERSIONS[config["kind"]], **config, "langsurf_version": __version__}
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


def _quantize(path: Path) -> None:
    """Replace the float graph `path` (and its .data) by ONNX Runtime's dynamic int8 quantisation of its weights."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    staged = path.with_name(f"int8.{path.name}")
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        quantize_dynamic(path, staged, weight_type=QuantType.QInt8)
    path.with_name(path.name + ".data").unlink(missing_ok=True)
    staged.replace(path)


def write_sam_folder(
    encoder: nn.Module,  # SamEncoder or a module with the same inputs and outputs
    decoder: StagedSamDecoder,  # staged_sam_decoder(model), or stages with the same inputs and outputs
    image_size: int,  # S
    out: Path,
    mean: tuple[float, ...] = IMAGENET_MEAN,
    std: tuple[float, ...] = IMAGENET_STD,
    source: str = "",
    force: bool = False,
    quantize: bool = False,
    progress: Progress = no_progress,
) -> ExportResult:
    """Export a SAM model to `out` (encoder.onnx, decoder_context/prompts/masks.onnx, config.json); with
    `quantize`, the encoder's weights in int8 (the decoder stays float: quantised, it gets the masks wrong)."""
    start = time.perf_counter()
    with staged_folder(out, force) as folder:
        progress("export sam", 0, 4)
        pixels = torch.randn(1, 3, image_size, image_size)
        _to_onnx(encoder, (pixels,), folder / "encoder.onnx", ["pixel_values"], ["image_embeddings"])
        check = {"encoder.onnx": _check(folder / "encoder.onnx", encoder, (pixels,), ["pixel_values"])}
        if quantize:
            _quantize(folder / "encoder.onnx")
            check["encoder.onnx (int8)"] = _check(folder / "encoder.onnx", encoder, (pixels,), ["pixel_values"], 0.25)
        with torch.no_grad():
            embeddings = encoder.eval()(pixels)
            context = decoder.context.eval()(embeddings)
            _, weights, states = decoder.prompts.eval()(context, torch.rand(3, 2) * image_size)
        progress("export sam", 1, 4)
        _to_onnx(decoder.context, (embeddings,), folder / "decoder_context.onnx", ["image_embeddings"], ["image_context"])
        check["decoder_context.onnx"] = _check(folder / "decoder_context.onnx", decoder.context, (embeddings,), ["image_embeddings"])
        progress("export sam", 2, 4)
        prompts = torch.export.Dim("prompts", min=1, max=4096)
        names = ["image_context", "point_coords"]
        _to_onnx(decoder.prompts, (context, torch.rand(3, 2) * image_size), folder / "decoder_prompts.onnx", names,
                 ["iou_predictions", "mask_weights", "image_states"], dynamic_shapes=({}, {0: prompts}))
        check["decoder_prompts.onnx"] = _check(folder / "decoder_prompts.onnx", decoder.prompts,
                                               (context, torch.rand(5, 2) * image_size), names)
        progress("export sam", 3, 4)
        names = ["image_states", "mask_weights"]
        _to_onnx(decoder.masks, (states, weights), folder / "decoder_masks.onnx", names, ["masks"],
                 dynamic_shapes=({0: prompts}, {0: prompts}))
        check["decoder_masks.onnx"] = _check(folder / "decoder_masks.onnx", decoder.masks, (states[:2], weights[:2]), names)
        progress("export sam", 4, 4)
        _write_config(folder, {"kind": "sam", "image_size": image_size, "image_mean": list(mean),
                               "image_std": list(std), "encoder_quantized": quantize, "source": source})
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


def export_sam(source: str, out: Path, force: bool = False, quantize: bool = False,
               progress: Progress = no_progress) -> ExportResult:
    """A transformers SAM checkpoint (folder or hub id) -> a SAM folder for `--masks onnx:DIR` (`quantize`: the
    image encoder in int8)."""
    transformers = load_transformers()
    model = from_pretrained(transformers.SamModel, source, "SAM", "sam").eval()
    mean, std = processor_mean_std(transformers, source, (IMAGENET_MEAN, IMAGENET_STD))
    return write_sam_folder(SamEncoder(model), staged_sam_decoder(model), model.config.vision_config.image_size, out,
                            mean, std, source, force, quantize, progress)
