"""The equations of RSP's objective as small functions (paper section 3, Eq. 4 and Algorithm 1; docs/method.md).

Shapes: B batch, C channels, N patches, D width, S latent variables of K classes,
P = patch_size**2 * C pixels per patch.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F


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
    """Reconstruction target (paper section 3.2; docs/method.md): each patch minus its mean, over sqrt(var + 1e-6).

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


def copy_frame_mse(x_t: torch.Tensor, target: torch.Tensor, patch_size: int, norm_pix: bool) -> torch.Tensor:
    """The error of predicting the future as the current frame ``x_t``: the bar a useful prediction clears."""
    return patch_mse(norm_pix_target(x_t, patch_size, norm_pix), target)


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
    """Put [MASK] tokens at the removed places and undo the shuffle (docs/method.md, MAE context).

    visible: (B, 1 + N_keep, E) with the [CLS] token first; returns (B, 1 + N, E).
    """
    b, _, e = visible.shape
    n = ids_restore.shape[1]
    masks = mask_token.to(visible.dtype).expand(b, n + 1 - visible.shape[1], e)
    patches = torch.cat([visible[:, 1:], masks], dim=1)  # (B, N, E), shuffled order
    patches = torch.gather(patches, 1, ids_restore.unsqueeze(-1).expand(-1, -1, e))
    return torch.cat([visible[:, :1], patches], dim=1)


def straight_through_onehot(logits: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
    """One-hot samples of categoricals with the straight-through gradient (paper section 3.1).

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
    kl_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] = categorical_kl,
) -> tuple[torch.Tensor, torch.Tensor]:
    """KL balancing (DreamerV2) with a free-bits floor: the KL term of the paper's Eq. 4.

    kl_value = mean_B[ balance * KL(q || sg(p)) + (1 - balance) * KL(sg(q) || p) ]. The paper
    writes the balance as alpha on the prior's side: alpha = 1 - balance = 0.8 trains the prior,
    0.2 the posterior. Both terms have the same value, so kl_value is the plain KL; only the
    gradients differ. kl_loss = max(kl_value, free_bits): free bits come from the authors' code,
    the paper does not mention them.

    Returns:
        (kl_loss, kl_value), scalars.
    """
    trains_post = kl_fn(post_logits, prior_logits.detach())
    trains_prior = kl_fn(post_logits.detach(), prior_logits)
    kl_value = (balance * trains_post + (1.0 - balance) * trains_prior).mean()
    return torch.clamp(kl_value, min=free_bits), kl_value


def perturb(x: torch.Tensor, scale: float, eps: torch.Tensor | None = None) -> torch.Tensor:
    """The posterior's future frame x + scale * eps, eps standard normal (drawn when None)."""
    if scale == 0:
        return x
    eps = torch.randn_like(x) if eps is None else eps.to(x.dtype)
    return x + scale * eps
