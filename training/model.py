"""RSP: stochastic frame prediction with an auxiliary MAE objective (paper section 3, Algorithm 1).

Read top to bottom: the decoder's blocks, then :class:`RSP`, whose ``forward(x_t, x_tk)`` is
Algorithm 1; the loss terms are the functions of ``objectives.py``. Shapes: B batch, C channels,
N patches, D encoder width, E decoder width, S latent variables of K classes,
P = patch_size**2 * C pixels per patch.

The encoder is the zoo's own timm ``VisionTransformer`` (``rsp_zoo.hub.create_encoder``), so
its state dict has the keys ``rsp_zoo.load`` serves. :func:`release_state_dict` renames the whole
model to the layout of the authors' checkpoints (encoder keys at the top level, ``decoder_*``,
``to_posterior.*`` ...).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
from timm.layers import Mlp
from timm.models.vision_transformer import VisionTransformer

from .config import ModelConfig
from .objectives import (
    categorical_kl,
    gaussian_kl,
    gaussian_params,
    kl_balanced,
    norm_pix_target,
    patch_mse,
    perturb,
    random_masking,
    restore_order,
    straight_through_onehot,
)
from .zoo import create_encoder as create_zoo_encoder
from .zoo import sincos_2d

# ----------------------------------------------------------------------------------------------
# Decoder blocks: cross-attention -> self-attention -> MLP, each pre-norm and residual


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, fused: bool) -> torch.Tensor:
    """Scaled dot-product attention over (B, heads, T, d); ``fused`` picks PyTorch's SDPA kernel."""
    if fused:
        return F.scaled_dot_product_attention(q, k, v)
    weights = (q * q.shape[-1] ** -0.5) @ k.transpose(-2, -1)  # (B, h, Tq, Tk), the release's way
    return weights.softmax(dim=-1) @ v


def fused_attention_pays(device: torch.device, precision: str) -> bool:
    """Whether PyTorch's SDPA kernel is the faster attention for training on ``device`` at ``precision``.

    Not on a CPU in bf16: there its flash-attention backward took 38% of a ViT-S/16 step (1.28 of
    3.35 s, batch 8, 224 px, 2-core Xeon with AMX), while the explicit softmax's batched matmuls run
    on AMX: 3.38 -> 2.54 s a step (``benchmarks/train_step.py``).
    """
    return not (device.type == "cpu" and precision == "bf16")


class Attention(nn.Module):
    """Multi-head attention; self-attention when ``context`` is None, cross-attention otherwise."""

    def __init__(self, dim: int, num_heads: int, cross: bool = False, fused: bool = True) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.cross = cross
        self.fused = fused
        if cross:
            self.q = nn.Linear(dim, dim)
            self.kv = nn.Linear(dim, 2 * dim)
        else:
            self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape  # -> (B, heads, T, d / heads)
        return x.reshape(b, t, self.num_heads, d // self.num_heads).transpose(1, 2)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        if self.cross:
            q = self.q(x)
            k, v = self.kv(context).chunk(2, dim=-1)
        else:
            q, k, v = self.qkv(x).chunk(3, dim=-1)
        out = attention(self._heads(q), self._heads(k), self._heads(v), self.fused)
        return self.proj(out.transpose(1, 2).flatten(2))


class CrossSelfBlock(nn.Module):
    """One decoder block (paper section 3.2); module names follow the release's ``CSABlock``."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, fused: bool = True) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.norm_kv1 = nn.LayerNorm(dim, eps=1e-6)  # the context is normalised separately
        self.cattn = Attention(dim, num_heads, cross=True, fused=fused)
        self.norm3 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads, fused=fused)
        self.norm4 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp2 = Mlp(dim, int(dim * mlp_ratio))  # timm's: fc1, GELU, fc2

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        x = x + self.cattn(self.norm1(x), self.norm_kv1(context))
        x = x + self.attn(self.norm3(x))
        return x + self.mlp2(self.norm4(x))


class Decoder(nn.Module):
    """Blocks, final norm and the per-token pixel head: (queries, context) -> (B, N, P), [CLS] dropped."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        e = cfg.decoder_embed_dim
        self.blocks = nn.ModuleList(
            CrossSelfBlock(e, cfg.decoder_num_heads, cfg.mlp_ratio, cfg.fused_attn) for _ in range(cfg.decoder_depth)
        )
        self.norm = nn.LayerNorm(e, eps=1e-6)
        self.pred = nn.Linear(e, cfg.patch_size**2 * cfg.in_chans)

    def forward(self, queries: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        x = queries
        for block in self.blocks:
            x = block(x, context)
        return self.pred(self.norm(x))[:, 1:]


# ----------------------------------------------------------------------------------------------
# The model


@dataclass
class Draws:
    """Random draws of one training forward, handed in to replay a known case exactly.

    Any field left None is drawn by the model from torch's global generator.
    """

    perturb_eps: torch.Tensor | None = None  # (B, C, H, W) standard normal: x_tk + noise_scale * eps
    post_index: torch.Tensor | None = None  # (B, S) posterior classes
    prior_index: torch.Tensor | None = None  # (B, S) prior classes (for decode_prior)
    mask_noise: torch.Tensor | None = None  # (B, N) uniform [0, 1): the MAE branch keeps the smallest


@dataclass
class RSPOutput:
    """The total loss, its parts, and what the parts were computed from (for tests, monitoring, images)."""

    loss: torch.Tensor
    loss_post: torch.Tensor
    kl_loss: torch.Tensor
    kl_value: torch.Tensor
    mae_loss: torch.Tensor
    pred_post: torch.Tensor  # (B, N, P) prediction of the future frame from the posterior sample
    pred_mae: torch.Tensor | None
    target: torch.Tensor  # (B, N, P)
    h_t: torch.Tensor  # (B, 1 + N, D) the current frame's tokens
    post_logits: torch.Tensor | None
    prior_logits: torch.Tensor | None
    mae_mask: torch.Tensor | None  # (B, N), 1 = masked

    def parts(self) -> dict[str, float]:
        """The scalar losses as floats."""
        names = ("loss", "loss_post", "kl_loss", "kl_value", "mae_loss")
        return {n: float(getattr(self, n).detach()) for n in names}


def _mlp(dim_in: int, hidden: int, dim_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim_in, hidden), nn.ReLU(), nn.Linear(hidden, dim_out))


class RSP(nn.Module):
    """Representation learning with stochastic frame prediction (Jang et al., ICML 2024)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d, e = cfg.embed_dim, cfg.decoder_embed_dim
        # The shared encoder, from the zoo's builder (fixed, frozen MAE-layout sin-cos positions);
        # dynamic_img_size off: encode() masks the (B, N, D) patch tokens between embedding and blocks.
        self.encoder: VisionTransformer = create_zoo_encoder(
            {"name": cfg.arch, **cfg.encoder_entry()}, dynamic_img_size=False
        )
        if cfg.latent != "none":
            logits = cfg.latent_dim if cfg.latent == "categorical" else 2 * cfg.stoch
            self.to_posterior = _mlp(2 * d, 2 * d, logits)  # q(z | h_t, h_tk) from both [CLS]
            self.to_prior = _mlp(d, 2 * d, logits)  # p(z | h_t) from [CLS]_t
        channel = cfg.latent_concat == "channel"
        self.decoder_embed_deter = nn.Linear(d + (cfg.latent_dim if channel else 0), e)
        if cfg.latent != "none" and not channel:
            self.decoder_embed_stoch = nn.Linear(cfg.latent_dim, e)  # z becomes one extra context token
        if cfg.mae and cfg.mae_projection == "distinct":
            self.decoder_embed_mae = nn.Linear(d, e)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, e))
        self.register_buffer("decoder_pos_embed", sincos_2d(e, cfg.grid_size, cfg.grid_size, cls_token=True))
        self.decoder = Decoder(cfg)
        if cfg.mae and cfg.mae_decoder == "separate":
            self.mae_decoder = Decoder(cfg)
        self._init_weights()
        self.set_fused_attention(cfg.fused_attn)

    def _init_weights(self) -> None:
        """MAE's init: xavier-uniform linears (patch embedding as a linear), zero biases, tokens N(0, 0.02)."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        w = self.encoder.patch_embed.proj.weight
        nn.init.xavier_uniform_(w.data.view(w.shape[0], -1))
        nn.init.zeros_(self.encoder.patch_embed.proj.bias)
        nn.init.normal_(self.encoder.cls_token, std=0.02)
        nn.init.normal_(self.mask_token, std=0.02)

    def set_fused_attention(self, fused: bool) -> None:
        """Switch every attention, encoder and decoder, between SDPA and the explicit softmax (same maths)."""
        for block in self.encoder.blocks:
            block.attn.fused_attn = fused
        for module in self.modules():
            if isinstance(module, Attention):
                module.fused = fused

    # -- encoder ---------------------------------------------------------------------------------

    def encode(
        self, imgs: torch.Tensor, mask_ratio: float = 0.0, noise: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """The shared ViT on (B, C, H, W); with ``mask_ratio`` > 0 only the kept patches are encoded.

        Returns:
            h (B, 1 + N_keep, D) after the final norm ([CLS] first), mask (B, N) and ids_restore
            (B, N) when masking (else None). Unmasked, h equals ``encoder.forward_features``.
        """
        vit = self.encoder
        x = vit.patch_embed(imgs) + vit.pos_embed[:, 1:]  # (B, N, D)
        mask = ids_restore = None
        if mask_ratio > 0:
            x, mask, ids_restore = random_masking(x, mask_ratio, noise)
        cls = (vit.cls_token + vit.pos_embed[:, :1]).expand(x.shape[0], -1, -1)
        x = vit.norm_pre(torch.cat([cls, x], dim=1))
        return vit.norm(vit.blocks(x)), mask, ids_restore

    def encode_pair(
        self, x_t: torch.Tensor, x_tk: torch.Tensor, eps: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """h_t and the posterior's view of the future, h_tk (None without a latent): (B, 1 + N, D) each.

        The future frame is perturbed, x_tk + noise_scale * eps; the masking ablation encodes a
        masked future instead (another token count, so a second encoder call).
        """
        cfg = self.cfg
        if cfg.latent == "none":
            return self.encode(x_t)[0], None
        if cfg.future_mask_ratio > 0:
            return self.encode(x_t)[0], self.encode(x_tk, cfg.future_mask_ratio)[0]
        x_noisy = perturb(x_tk, cfg.noise_scale, eps)
        if cfg.batched_encoder:
            h_t, h_tk = self.encode(torch.cat([x_t, x_noisy]))[0].chunk(2)
            return h_t, h_tk
        return self.encode(x_t)[0], self.encode(x_noisy)[0]

    # -- latent ----------------------------------------------------------------------------------

    def sample_latent(self, logits: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
        """A latent sample z, (B, latent_dim): flattened straight-through one-hots, or a Gaussian rsample."""
        cfg = self.cfg
        if cfg.latent == "categorical":
            return straight_through_onehot(logits.reshape(-1, cfg.stoch, cfg.discrete), index).flatten(1)
        mean, std = gaussian_params(logits)
        return mean + std * torch.randn_like(std)

    def kl(self, post_logits: torch.Tensor, prior_logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(kl_loss, kl_value) of :func:`kl_balanced` for this model's latent."""
        cfg = self.cfg
        if cfg.latent == "categorical":
            shape = (-1, cfg.stoch, cfg.discrete)
            return kl_balanced(
                post_logits.reshape(shape), prior_logits.reshape(shape), cfg.kl_balance, cfg.kl_freebit, categorical_kl
            )
        return kl_balanced(post_logits, prior_logits, cfg.kl_balance, cfg.kl_freebit, gaussian_kl)

    # -- decoder ---------------------------------------------------------------------------------

    def queries(self, batch: int) -> torch.Tensor:
        """The learned [MASK] token at every position ([CLS] + patches) plus the position table."""
        return self.mask_token.expand(batch, self.decoder_pos_embed.shape[1], -1) + self.decoder_pos_embed

    def future_context(self, h_t: torch.Tensor, z: torch.Tensor | None) -> torch.Tensor:
        """Frame-prediction context: [proj(z); proj(h_t) + pos], (B, 2 + N, E).

        The latent token comes first, as in the release. Ablations: no token (deterministic), or
        z concatenated to every token's channels before the projection (1 + N tokens).
        """
        if z is None:
            return self.decoder_embed_deter(h_t) + self.decoder_pos_embed
        if self.cfg.latent_concat == "channel":
            z_tokens = z.to(h_t.dtype)[:, None].expand(-1, h_t.shape[1], -1)
            return self.decoder_embed_deter(torch.cat([h_t, z_tokens], dim=-1)) + self.decoder_pos_embed
        z_token = self.decoder_embed_stoch(z.to(h_t.dtype))[:, None]  # (B, 1, E)
        return torch.cat([z_token, self.decoder_embed_deter(h_t) + self.decoder_pos_embed], dim=1)

    def decode_future(self, h_t: torch.Tensor, z: torch.Tensor | None) -> torch.Tensor:
        """Predict the future frame's patches from h_t and a latent sample: (B, N, P)."""
        return self.decoder(self.queries(h_t.shape[0]), self.future_context(h_t, z))

    def decode_mae(self, h_visible: torch.Tensor, ids_restore: torch.Tensor) -> torch.Tensor:
        """MAE branch: project the visible tokens, restore [MASK]s and order, add positions, decode."""
        proj = self.decoder_embed_deter if self.cfg.mae_projection == "same" else self.decoder_embed_mae
        context = restore_order(proj(h_visible), self.mask_token, ids_restore) + self.decoder_pos_embed
        decoder = self.mae_decoder if self.cfg.mae_decoder == "separate" else self.decoder
        return decoder(self.queries(h_visible.shape[0]), context)

    # -- Algorithm 1 -----------------------------------------------------------------------------

    def forward(self, x_t: torch.Tensor, x_tk: torch.Tensor, draws: Draws | None = None) -> RSPOutput:
        """One training forward on a batch of frame pairs (B, C, H, W) x 2 (normalised pixels).

        Args:
            x_t: the current frames.
            x_tk: the future frames (k frames later); the clean frame is the target.
            draws: optional random draws to replay (see :class:`Draws`).
        """
        cfg, draws = self.cfg, draws or Draws()
        target = norm_pix_target(x_tk, cfg.patch_size, cfg.norm_pix_loss)  # (B, N, P), the clean future
        h_t, h_tk = self.encode_pair(x_t, x_tk, draws.perturb_eps)

        # Posterior q(z | h_t, h_tk), prior p(z | h_t), balanced KL; z from the posterior.
        z = post_logits = prior_logits = None
        kl_loss = kl_value = target.new_zeros(())
        if cfg.latent != "none":
            post_logits = self.to_posterior(torch.cat([h_t[:, 0], h_tk[:, 0]], dim=-1))  # (B, S*K)
            prior_logits = self.to_prior(h_t[:, 0])
            z = self.sample_latent(post_logits, draws.post_index)
            kl_loss, kl_value = self.kl(post_logits, prior_logits)
        pred_post = self.decode_future(h_t, z)
        loss_post = patch_mse(pred_post, target)

        # Auxiliary MAE on the clean future frame, loss on the masked patches only.
        mae_loss, pred_mae, mae_mask = target.new_zeros(()), None, None
        if cfg.mae:
            h_visible, mae_mask, ids_restore = self.encode(x_tk, cfg.mask_ratio, draws.mask_noise)
            pred_mae = self.decode_mae(h_visible, ids_restore)
            mae_loss = patch_mse(pred_mae, target, mae_mask)

        loss = loss_post + cfg.kl_scale * kl_loss + mae_loss
        return RSPOutput(loss, loss_post, kl_loss, kl_value, mae_loss, pred_post, pred_mae, target, h_t,
                         post_logits, prior_logits, mae_mask)  # fmt: skip

    @torch.no_grad()
    def decode_prior(
        self, out: RSPOutput, index: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Monitoring: the future predicted from a prior sample and its error, (B, N, P) and a scalar.

        None for the deterministic ablation. The release decodes this every step; the trainer only
        on logging steps, as it trains nothing.
        """
        if out.prior_logits is None:
            return None
        pred = self.decode_future(out.h_t.detach(), self.sample_latent(out.prior_logits.detach(), index))
        return pred, patch_mse(pred, out.target)

    @torch.no_grad()
    def predict(
        self, x_t: torch.Tensor, x_tk: torch.Tensor, num_prior_samples: int = 3
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Predictions (B, N, P) from the posterior sample (noise-free future) and from prior samples."""
        h_t, h_tk = self.encode(torch.cat([x_t, x_tk]))[0].chunk(2)
        if self.cfg.latent == "none":
            pred = self.decode_future(h_t, None)
            return pred, [pred] * num_prior_samples
        z_post = self.sample_latent(self.to_posterior(torch.cat([h_t[:, 0], h_tk[:, 0]], dim=-1)))
        prior_logits = self.to_prior(h_t[:, 0])
        priors = [self.decode_future(h_t, self.sample_latent(prior_logits)) for _ in range(num_prior_samples)]
        return self.decode_future(h_t, z_post), priors


# ----------------------------------------------------------------------------------------------
# State-dict layouts and optimizer groups

# Our module path -> the release's key prefix, first match wins.
_RELEASE_RENAMES = (
    ("encoder.", ""),
    ("mae_decoder.blocks.", "mae_decoder_blocks."),
    ("mae_decoder.", "mae_decoder_"),
    ("decoder.blocks.", "decoder_blocks."),
    ("decoder.", "decoder_"),
)


def _release_key(key: str) -> str:
    for ours, theirs in _RELEASE_RENAMES:
        if key.startswith(ours):
            return theirs + key[len(ours) :]
    return key


def release_state_dict(model: RSP) -> dict[str, torch.Tensor]:
    """The model's weights in the release's layout: encoder keys (timm ViT names) at the top level.

    Decoder keys become ``decoder_blocks.N.*``, ``decoder_norm.*``, ``decoder_pred.*`` (and
    ``mae_decoder_*`` for the separate-decoder ablation), as in the authors' checkpoints.
    """
    return {_release_key(k): v for k, v in model.state_dict().items()}


def from_release_state_dict(model: RSP, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Inverse of :func:`release_state_dict` for this model's keys (for ``load_state_dict``)."""
    mapping = dict(zip(release_state_dict(model).keys(), model.state_dict().keys(), strict=True))
    unknown = sorted(set(state) - set(mapping))
    missing = sorted(set(mapping) - set(state))
    if unknown or missing:
        raise ValueError(
            f"checkpoint does not fit this model: missing {missing[:5]}, unexpected {unknown[:5]} "
            "(was it trained with other --model / ablation flags?)"
        )
    return {mapping[k]: v for k, v in state.items()}


def adamw(model: nn.Module, lr: float, weight_decay: float, fused: bool = True) -> torch.optim.AdamW:
    """The trainer's AdamW: the release's betas (0.9, 0.95) over :func:`param_groups`.

    ``fused`` updates every parameter in one kernel instead of a chain of per-tensor ops, with the
    same arithmetic: 0.08 instead of 0.30 s a step for ViT-S/16 and its decoder on one CPU thread.
    """
    return torch.optim.AdamW(param_groups(model, weight_decay), lr=lr, betas=(0.9, 0.95), fused=fused)


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: decay on weight matrices; none on biases, norms and other 1-D parameters."""
    decay, no_decay = [], []
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue  # the fixed position table
        (no_decay if param.ndim <= 1 or name.endswith(".bias") else decay).append(param)
    return [{"params": no_decay, "weight_decay": 0.0}, {"params": decay, "weight_decay": weight_decay}]
