"""RSP: stochastic frame prediction with an auxiliary MAE objective (SPEC.md, paper Algorithm 1).

Read top to bottom: the equations as small functions (patch targets, masking, straight-through
sampling, balanced KL), the decoder's blocks, then :class:`RSP` whose ``forward(x_t, x_tk)`` is
Algorithm 1. Shapes: B batch, C channels, N patches, D encoder width, E decoder width,
S latent variables of K classes, P = patch_size**2 * C pixels per patch.

The encoder is a timm ``VisionTransformer`` (``self.encoder``), so its state dict has the keys
``rsp_zoo.load`` serves. :func:`release_state_dict` renames the whole model to the layout of
the authors' checkpoints (encoder keys at the top level, ``decoder_*``, ``to_posterior.*`` ...).
"""

from __future__ import annotations

from dataclasses import dataclass

import timm
import torch
import torch.nn as nn
import torch.nn.functional as F
from timm.models.vision_transformer import VisionTransformer

from rsp_zoo.convert import encoder_state_dict as release_encoder_state_dict
from rsp_zoo.pos_embed import sincos_2d

from .config import ModelConfig

# ----------------------------------------------------------------------------------------------
# The equations


def patchify(imgs: torch.Tensor, patch_size: int) -> torch.Tensor:
    """(B, C, H, W) -> (B, N, P), patches row-major, pixels ordered (row, col, channel) as in MAE."""
    b, c, h, w = imgs.shape
    p = patch_size
    x = imgs.reshape(b, c, h // p, p, w // p, p)
    x = torch.einsum("bchpwq->bhwpqc", x)
    return x.reshape(b, (h // p) * (w // p), p * p * c)


def unpatchify(patches: torch.Tensor, patch_size: int, grid_h: int, grid_w: int) -> torch.Tensor:
    """Inverse of :func:`patchify`: (B, N, P) -> (B, C, H, W)."""
    b, n, pp = patches.shape
    p = patch_size
    c = pp // (p * p)
    x = patches.reshape(b, grid_h, grid_w, p, p, c)
    x = torch.einsum("bhwpqc->bchpwq", x)
    return x.reshape(b, c, grid_h * p, grid_w * p)


def norm_pix_target(imgs: torch.Tensor, patch_size: int, normalize: bool = True) -> torch.Tensor:
    """Reconstruction target (SPEC: Objective): each patch minus its mean, over sqrt(var + 1e-6).

    ``var`` is the unbiased variance over the patch's P pixels, as in MAE's ``forward_loss``.
    """
    target = patchify(imgs.float(), patch_size)  # (B, N, P)
    if not normalize:
        return target
    mean = target.mean(dim=-1, keepdim=True)
    var = target.var(dim=-1, keepdim=True)
    return (target - mean) / (var + 1.0e-6) ** 0.5


def patch_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared error over all patches, or over the masked ones only (mask: (B, N), 1 = masked)."""
    err = (pred.float() - target) ** 2  # (B, N, P)
    if mask is None:
        return err.mean()
    per_patch = err.mean(dim=-1)  # (B, N)
    return (per_patch * mask).sum() / mask.sum()


def random_masking(
    tokens: torch.Tensor, mask_ratio: float, noise: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """MAE's per-sample random masking by argsort of uniform noise: the smallest values are kept.

    Args:
        tokens: (B, N, D) patch tokens (position embedding already added).
        mask_ratio: share of patches removed; ``int(N * (1 - mask_ratio))`` are kept.
        noise: (B, N) in [0, 1), or None to draw it.

    Returns:
        kept (B, N_keep, D) in shuffled order, mask (B, N) with 1 on removed patches, and
        ids_restore (B, N): the permutation that puts [kept, removed] back in patch order.
    """
    b, n, d = tokens.shape
    n_keep = int(n * (1 - mask_ratio))
    if noise is None:
        noise = torch.rand(b, n, device=tokens.device)
    if noise.shape != (b, n):
        raise ValueError(f"mask_noise must have shape {(b, n)}, got {tuple(noise.shape)}")
    ids_shuffle = torch.argsort(noise, dim=1)  # ascending: the first n_keep are kept
    ids_restore = torch.argsort(ids_shuffle, dim=1)
    ids_keep = ids_shuffle[:, :n_keep]
    kept = torch.gather(tokens, 1, ids_keep.unsqueeze(-1).expand(-1, -1, d))
    mask = torch.ones(b, n, device=tokens.device)
    mask[:, :n_keep] = 0
    mask = torch.gather(mask, 1, ids_restore)  # back to patch order
    return kept, mask, ids_restore


def restore_order(visible: torch.Tensor, mask_token: torch.Tensor, ids_restore: torch.Tensor) -> torch.Tensor:
    """Put [MASK] tokens at the removed places and undo the shuffle (SPEC: MAE context).

    visible: (B, 1 + N_keep, E) with the [CLS] token first; returns (B, 1 + N, E).
    """
    b, _, e = visible.shape
    n = ids_restore.shape[1]
    masks = mask_token.to(visible.dtype).expand(b, n + 1 - visible.shape[1], e)
    patches = torch.cat([visible[:, 1:], masks], dim=1)  # (B, N, E), shuffled order
    patches = torch.gather(patches, 1, ids_restore.unsqueeze(-1).expand(-1, -1, e))
    return torch.cat([visible[:, :1], patches], dim=1)


def straight_through_onehot(logits: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
    """One-hot samples of categoricals with the straight-through gradient (SPEC: Stochastic latent).

    The value is the one-hot of ``index`` (drawn from ``softmax(logits)`` when None); the gradient
    is that of ``softmax(logits)``, as ``td.OneHotCategoricalStraightThrough.rsample``.

    Args:
        logits: (B, S, K).
        index: (B, S) integer classes, or None.
    """
    probs = logits.float().softmax(dim=-1)
    if index is None:
        index = torch.multinomial(probs.detach().reshape(-1, probs.shape[-1]), 1).reshape(probs.shape[:-1])
    if index.shape != probs.shape[:-1]:
        raise ValueError(f"latent index must have shape {tuple(probs.shape[:-1])}, got {tuple(index.shape)}")
    onehot = F.one_hot(index.long(), probs.shape[-1]).to(probs.dtype)
    return onehot + probs - probs.detach()


def categorical_kl(q_logits: torch.Tensor, p_logits: torch.Tensor) -> torch.Tensor:
    """KL(q || p) of S independent categoricals, summed over S: (B, S, K) x 2 -> (B,)."""
    log_q = q_logits.float().log_softmax(dim=-1)
    log_p = p_logits.float().log_softmax(dim=-1)
    return (log_q.exp() * (log_q - log_p)).sum(dim=(-1, -2))


def gaussian_params(logits: torch.Tensor, min_std: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 2S) -> mean, std of a diagonal Gaussian latent (the paper's Gaussian ablation)."""
    mean, raw_std = logits.float().chunk(2, dim=-1)
    return mean, F.softplus(raw_std) + min_std


def gaussian_kl(q_logits: torch.Tensor, p_logits: torch.Tensor) -> torch.Tensor:
    """KL(q || p) of diagonal Gaussians, summed over dimensions: (B, 2S) x 2 -> (B,)."""
    mq, sq = gaussian_params(q_logits)
    mp, sp = gaussian_params(p_logits)
    kl = torch.log(sp / sq) + (sq**2 + (mq - mp) ** 2) / (2 * sp**2) - 0.5
    return kl.sum(dim=-1)


def kl_balanced(
    post_logits: torch.Tensor,
    prior_logits: torch.Tensor,
    balance: float = 0.2,
    free_bits: float = 0.1,
    kl_fn=categorical_kl,  # noqa: ANN001 - categorical_kl or gaussian_kl
) -> tuple[torch.Tensor, torch.Tensor]:
    """KL balancing (DreamerV2) with a free-bits floor (SPEC: Stochastic latent).

    kl_value = mean_B[ balance * KL(q || sg(p)) + (1 - balance) * KL(sg(q) || p) ]: with the
    default 0.2 the prior is trained with weight 0.8, the posterior with 0.2. Both terms have the
    same value, so kl_value is the plain KL; only the gradients differ.
    kl_loss = max(kl_value, free_bits).

    Returns:
        (kl_loss, kl_value), scalars.
    """
    trains_post = kl_fn(post_logits, prior_logits.detach())
    trains_prior = kl_fn(post_logits.detach(), prior_logits)
    kl_value = (balance * trains_post + (1.0 - balance) * trains_prior).mean()
    return torch.clamp(kl_value, min=free_bits), kl_value


# ----------------------------------------------------------------------------------------------
# Decoder blocks: cross-attention -> self-attention -> MLP, each pre-norm and residual


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, fused: bool) -> torch.Tensor:
    """Scaled dot-product attention over (B, heads, T, d); ``fused`` picks PyTorch's SDPA kernel."""
    if fused:
        return F.scaled_dot_product_attention(q, k, v)
    weights = (q * q.shape[-1] ** -0.5) @ k.transpose(-2, -1)  # (B, h, Tq, Tk), the release's way
    return weights.softmax(dim=-1) @ v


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


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class CrossSelfBlock(nn.Module):
    """One decoder block (SPEC: Shared decoder); module names follow the release's ``CSABlock``."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, fused: bool = True) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.norm_kv1 = nn.LayerNorm(dim, eps=1e-6)  # the context is normalised separately
        self.cattn = Attention(dim, num_heads, cross=True, fused=fused)
        self.norm3 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads, fused=fused)
        self.norm4 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp2 = Mlp(dim, int(dim * mlp_ratio))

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
    prior_index: torch.Tensor | None = None  # (B, S) prior classes (used when the prior is decoded)
    mask_noise: torch.Tensor | None = None  # (B, N) uniform [0, 1): the MAE branch keeps the smallest


@dataclass
class RSPOutput:
    """The total loss, its parts, and what the parts were computed from (for tests and images)."""

    loss: torch.Tensor
    loss_post: torch.Tensor
    kl_loss: torch.Tensor
    kl_value: torch.Tensor
    mae_loss: torch.Tensor
    loss_prior: torch.Tensor | None  # only when the prior sample was decoded (monitoring)
    pred_post: torch.Tensor  # (B, N, P) prediction of the future frame from the posterior sample
    pred_prior: torch.Tensor | None
    pred_mae: torch.Tensor | None
    target: torch.Tensor  # (B, N, P)
    post_logits: torch.Tensor | None
    prior_logits: torch.Tensor | None
    mae_mask: torch.Tensor | None  # (B, N), 1 = masked

    def parts(self) -> dict[str, float]:
        """The scalar losses as floats (``loss_prior`` only when it was computed)."""
        names = ("loss", "loss_post", "kl_loss", "kl_value", "mae_loss", "loss_prior")
        return {n: float(getattr(self, n).detach()) for n in names if getattr(self, n) is not None}


def _mlp(dim_in: int, hidden: int, dim_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim_in, hidden), nn.ReLU(), nn.Linear(hidden, dim_out))


def create_encoder(cfg: ModelConfig) -> VisionTransformer:
    """The shared encoder: timm's ViT of ``cfg.timm_arch`` at ``cfg``'s sizes, fixed sin-cos positions."""
    vit = timm.create_model(
        cfg.timm_arch,
        pretrained=False,
        num_classes=0,
        img_size=cfg.img_size,
        patch_size=cfg.patch_size,
        in_chans=cfg.in_chans,
        embed_dim=cfg.embed_dim,
        depth=cfg.depth,
        num_heads=cfg.num_heads,
        mlp_ratio=cfg.mlp_ratio,
    )
    for block in vit.blocks:
        block.attn.fused_attn = cfg.fused_attn
    return vit


class RSP(nn.Module):
    """Representation learning with stochastic frame prediction (Jang et al., ICML 2024)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d, e = cfg.embed_dim, cfg.decoder_embed_dim
        self.encoder = create_encoder(cfg)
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

    def _init_weights(self) -> None:
        """SPEC: xavier-uniform linears (patch embedding as a linear), zero biases, tokens N(0, 0.02)."""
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
        # The fixed MAE-layout table (not timm's layout), frozen: SPEC: Encoder.
        table = sincos_2d(self.cfg.embed_dim, self.cfg.grid_size, self.cfg.grid_size, cls_token=True)
        with torch.no_grad():
            self.encoder.pos_embed.copy_(table)
        self.encoder.pos_embed.requires_grad_(False)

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

    # -- latent ----------------------------------------------------------------------------------

    def sample_latent(self, logits: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
        """A latent sample z, (B, latent_dim): flattened straight-through one-hots, or a Gaussian rsample."""
        cfg = self.cfg
        if cfg.latent == "categorical":
            return straight_through_onehot(logits.reshape(-1, cfg.stoch, cfg.discrete), index).flatten(1)
        mean, std = gaussian_params(logits)
        return mean + std * torch.randn_like(std)

    def kl(self, post_logits: torch.Tensor, prior_logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.cfg
        if cfg.latent == "categorical":
            shape = (-1, cfg.stoch, cfg.discrete)
            post_logits, prior_logits = post_logits.reshape(shape), prior_logits.reshape(shape)
            kl_fn = categorical_kl
        else:
            kl_fn = gaussian_kl
        return kl_balanced(post_logits, prior_logits, cfg.kl_balance, cfg.kl_freebit, kl_fn)

    # -- decoder ---------------------------------------------------------------------------------

    def queries(self, batch: int) -> torch.Tensor:
        """The learned [MASK] token at every position ([CLS] + patches) plus the position table."""
        return self.mask_token.expand(batch, self.decoder_pos_embed.shape[1], -1) + self.decoder_pos_embed

    def future_context(self, h_t: torch.Tensor, z: torch.Tensor | None) -> torch.Tensor:
        """Frame-prediction context (SPEC: Shared decoder): [proj(z); proj(h_t) + pos], (B, 2 + N, E).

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

    def forward(
        self, x_t: torch.Tensor, x_tk: torch.Tensor, draws: Draws | None = None, decode_prior: bool = False
    ) -> RSPOutput:
        """One training forward on a batch of frame pairs (B, C, H, W) x 2 (normalised pixels).

        Args:
            x_t: the current frames.
            x_tk: the future frames (k frames later); the clean frame is the target.
            draws: optional random draws to replay (see :class:`Draws`).
            decode_prior: also decode a prior sample (no gradient) and report ``loss_prior``.
        """
        cfg = self.cfg
        draws = draws or Draws()
        target = norm_pix_target(x_tk, cfg.patch_size, cfg.norm_pix_loss)  # (B, N, P), clean future

        # Encode x_t and the perturbed future x_tk + sigma * eps with the shared encoder.
        h_tk = post_logits = prior_logits = z_post = None
        if cfg.latent == "none":
            h_t = self.encode(x_t)[0]  # deterministic: the future is only the target
        elif cfg.future_mask_ratio > 0:
            # Ablation: mask the posterior's future frame instead of adding noise (other length: 2 calls).
            h_t = self.encode(x_t)[0]
            h_tk = self.encode(x_tk, cfg.future_mask_ratio)[0]
        else:
            x_noisy = x_tk
            if cfg.noise_scale > 0:
                eps = draws.perturb_eps if draws.perturb_eps is not None else torch.randn_like(x_tk)
                x_noisy = x_tk + cfg.noise_scale * eps.to(x_tk.dtype)
            if cfg.batched_encoder:
                h_t, h_tk = self.encode(torch.cat([x_t, x_noisy]))[0].chunk(2)  # one call, (B, 1+N, D) x 2
            else:
                h_t, h_tk = self.encode(x_t)[0], self.encode(x_noisy)[0]

        # Posterior q(z | h_t, h_tk), prior p(z | h_t), balanced KL with free bits.
        zero = target.new_zeros(())
        kl_loss = kl_value = zero
        if cfg.latent != "none":
            post_logits = self.to_posterior(torch.cat([h_t[:, 0], h_tk[:, 0]], dim=-1))  # (B, S*K)
            prior_logits = self.to_prior(h_t[:, 0])
            z_post = self.sample_latent(post_logits, draws.post_index)  # (B, S*K)
            kl_loss, kl_value = self.kl(post_logits, prior_logits)

        # Predict the future frame from h_t and the posterior sample.
        pred_post = self.decode_future(h_t, z_post)
        loss_post = patch_mse(pred_post, target)

        # Auxiliary MAE on the clean future frame, loss on the masked patches only.
        mae_loss, pred_mae, mae_mask = zero, None, None
        if cfg.mae:
            h_vis, mae_mask, ids_restore = self.encode(x_tk, cfg.mask_ratio, draws.mask_noise)
            pred_mae = self.decode_mae(h_vis, ids_restore)
            mae_loss = patch_mse(pred_mae, target, mae_mask)

        loss = loss_post + cfg.kl_scale * kl_loss + mae_loss

        # Monitoring only: the prediction from a prior sample, without gradient.
        loss_prior = pred_prior = None
        if decode_prior and cfg.latent != "none":
            with torch.no_grad():
                pred_prior = self.decode_future(h_t, self.sample_latent(prior_logits, draws.prior_index))
                loss_prior = patch_mse(pred_prior, target)
        return RSPOutput(
            loss=loss,
            loss_post=loss_post,
            kl_loss=kl_loss,
            kl_value=kl_value,
            mae_loss=mae_loss,
            loss_prior=loss_prior,
            pred_post=pred_post,
            pred_prior=pred_prior,
            pred_mae=pred_mae,
            target=target,
            post_logits=post_logits,
            prior_logits=prior_logits,
            mae_mask=mae_mask,
        )

    @torch.no_grad()
    def predict(
        self, x_t: torch.Tensor, x_tk: torch.Tensor, num_prior_samples: int = 3
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Predictions (B, N, P) from the posterior sample (noise-free future) and from prior samples."""
        h = self.encode(torch.cat([x_t, x_tk]))[0]
        h_t, h_tk = h.chunk(2)
        if self.cfg.latent == "none":
            pred = self.decode_future(h_t, None)
            return pred, [pred] * num_prior_samples
        z_post = self.sample_latent(self.to_posterior(torch.cat([h_t[:, 0], h_tk[:, 0]], dim=-1)))
        prior_logits = self.to_prior(h_t[:, 0])
        priors = [self.decode_future(h_t, self.sample_latent(prior_logits)) for _ in range(num_prior_samples)]
        return self.decode_future(h_t, z_post), priors


# ----------------------------------------------------------------------------------------------
# State-dict layouts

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


def encoder_state_dict(release_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The timm-ViT keys of a release-layout state dict (ours or the authors'): the encoder alone.

    The zoo's release importer does the filtering, so a checkpoint of this trainer and the
    authors' release lose exactly the same pre-training-only keys.
    """
    return release_encoder_state_dict(release_state)


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: decay on weight matrices; none on biases, norms and other 1-D parameters."""
    decay, no_decay = [], []
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue  # the fixed position table
        (no_decay if param.ndim <= 1 or name.endswith(".bias") else decay).append(param)
    return [{"params": no_decay, "weight_decay": 0.0}, {"params": decay, "weight_decay": weight_decay}]
