"""k-nearest-neighbour label propagation over a video (the paper's Section 4.3 and Appendix A; DINO's protocol).

The first frame's labels (segmentation one-hot, part labels or keypoint heatmaps) are carried to
every later frame through feature affinities::

    A[c, i, j] = exp(cos(f_c[i], f_t[j]) / temperature) * [|row_i - row_j| <= r and |col_i - col_j| <= r]

for every context frame c (frame 0, then a queue of the m previous frames with their *soft*
labels), top-k over all context patches jointly for each target patch j (ties at the k-th value
kept), columns normalised to sum 1, labels ``y_t = A^T y_context``. The exponent is taken
relative to each target patch's best kept cosine (a factor the normalisation cancels), so that no
temperature overflows ``exp``: a very low one gives the top-1 labels, not NaN.

Everything is tensor code: the neighbourhood mask is built by broadcasting (no Python loop over
patches), the affinities of all context frames come from one matrix product, and only the k
kept neighbours are exponentiated and gathered; on CPU or CUDA.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class PropagationConfig:
    """Hyperparameters of the kNN propagation.

    Attributes:
        topk: neighbours kept per target patch, over all context frames jointly.
        radius: half-size, in patches, of the square window around each target patch
            (``|drow| <= radius and |dcol| <= radius``); a negative value disables the window.
        queue_size: number of previous frames kept as context besides frame 0.
        temperature: softmax-like temperature of ``exp(cos / temperature)``.
    """

    topk: int = 7
    radius: int = 30
    queue_size: int = 30
    temperature: float = 0.1

    def __post_init__(self) -> None:
        if self.topk < 1:
            raise ValueError(f"topk must be >= 1, got {self.topk}")
        if self.queue_size < 0:
            raise ValueError(f"queue_size must be >= 0, got {self.queue_size}")
        if not (self.temperature > 0 and math.isfinite(self.temperature)):
            raise ValueError(f"temperature must be a finite number > 0, got {self.temperature}")


# The paper's evaluation hyperparameters (Appendix A, table "Evaluation hyperparameters").
PRESETS: dict[str, PropagationConfig] = {
    "davis": PropagationConfig(topk=7, radius=30, queue_size=30, temperature=0.1),
    "vip": PropagationConfig(topk=7, radius=5, queue_size=3, temperature=0.1),
    "jhmdb": PropagationConfig(topk=10, radius=5, queue_size=30, temperature=0.1),
}


def get_preset(name: str, **overrides: int | float | None) -> PropagationConfig:
    """The paper's configuration for a benchmark, with some fields overridden.

    Args:
        name: ``"davis"``, ``"vip"`` or ``"jhmdb"``.
        **overrides: any :class:`PropagationConfig` field; ``None`` values keep the preset's.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown propagation preset {name!r}; choose one of {sorted(PRESETS)}")
    fields = {f.name for f in dataclasses.fields(PropagationConfig)}
    unknown = set(overrides) - fields
    if unknown:
        raise ValueError(f"unknown propagation option(s) {sorted(unknown)}; valid: {sorted(fields)}")
    return dataclasses.replace(PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})


def neighbourhood_mask(
    height: int,
    width: int,
    radius: int,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """The (h*w, h*w) 0/1 window mask: entry [i, j] is 1 when patches i and j are within ``radius``.

    Patches are numbered row-major. Built from the (h, h) and (w, w) offset tests, O(1) Python work.
    A negative radius gives an all-ones mask (no restriction).
    """
    if radius < 0:
        return torch.ones(height * width, height * width, device=device, dtype=dtype)
    rows = torch.arange(height, device=device)
    cols = torch.arange(width, device=device)
    near_rows = ((rows[:, None] - rows[None, :]).abs() <= radius).to(dtype)  # (h, h)
    near_cols = ((cols[:, None] - cols[None, :]).abs() <= radius).to(dtype)  # (w, w)
    # Row-major numbering makes the 4-D mask [r1, c1, r2, c2] = rows[r1, r2] * cols[c1, c2] a Kronecker product.
    return torch.kron(near_rows, near_cols)


def _affinity(cos: torch.Tensor, best: torch.Tensor, temperature: float) -> torch.Tensor:
    """``exp((cos - best) / temperature)``: ``exp(cos / T)`` up to a per-target factor that normalising cancels.

    ``exp(1 / T)`` itself overflows float32 below T = 0.0113 (then inf / inf = NaN); shifted, every kept
    value is <= 1 and the best is exactly 1. ``best`` holds -inf for a target with no patch in its
    window (its row stays 0); a temperature under the dtype's smallest normal number would round
    to 0 there (0 / 0), and is raised to it, which ranks the same.
    """
    shift = best.nan_to_num(neginf=0.0)
    return torch.exp((cos - shift) / max(temperature, torch.finfo(cos.dtype).tiny))


def reference_neighbourhood_mask(height: int, width: int, radius: int) -> torch.Tensor:
    """The four-nested-loop construction of the authors' (DINO-derived) script, for tests and the benchmark.

    Deliberately slow (h * w * (2r + 1)^2 Python iterations); use :func:`neighbourhood_mask`.
    """
    mask = torch.zeros(height, width, height, width)
    for i in range(height):
        for j in range(width):
            for p in range(2 * radius + 1):
                for q in range(2 * radius + 1):
                    row, col = i - radius + p, j - radius + q
                    if 0 <= row < height and 0 <= col < width:
                        mask[i, j, row, col] = 1
    return mask.reshape(height * width, height * width)


def propagate_step(
    target: torch.Tensor,
    context_feats: torch.Tensor,
    context_labels: torch.Tensor,
    config: PropagationConfig,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Soft labels of one target frame from its context.

    Computes the same as the dense recipe (``exp(cos / T) * mask`` for all context patches, keep
    values >= each target's k-th largest, normalise, multiply the labels) but only exponentiates
    and gathers the k kept neighbours: ``exp`` is monotonic and the mask only zeroes entries, so
    masking the cosines with -inf and taking the top-k first gives the same neighbours and
    weights. One (N, C*N) product covers every context frame. Targets whose k-th value is tied
    with the next one take the dense path, so that ties at the k-th value are all kept.

    Args:
        target: (N, D) L2-normalised features of the target frame's N patches.
        context_feats: (C, N, D) L2-normalised features of the C context frames.
        context_labels: (C, N, K) soft labels of the context frames.
        config: propagation hyperparameters (``topk``, ``temperature``).
        mask: optional (N, N) neighbourhood mask, nonzero where (context patch, target patch) may match.

    Returns:
        (N, K) soft labels of the target patches.
    """
    num_ctx, num_patches, dim = context_feats.shape
    num_targets = target.shape[0]
    labels = context_labels.reshape(num_ctx * num_patches, -1)
    # (N_tgt, C * N_ctx): row j holds target patch j against every context patch, frame-major.
    cos = target @ context_feats.reshape(num_ctx * num_patches, dim).T
    if mask is not None:
        outside = ~mask.T.bool()  # (N_tgt, N_ctx), the same window for every context frame
        cos.view(num_targets, num_ctx, num_patches).masked_fill_(outside[:, None, :], float("-inf"))
    k = min(config.topk, cos.shape[1])
    # One extra value tells whether the k-th is tied with a neighbour outside the top k.
    vals, idx = torch.topk(cos, min(k + 1, cos.shape[1]), dim=1)
    weights = _affinity(vals[:, :k], vals[:, :1], config.temperature)  # masked (-inf) entries weigh 0
    weights = weights / weights.sum(dim=1, keepdim=True).clamp_min(torch.finfo(weights.dtype).tiny)
    out = torch.einsum("tk,tkc->tc", weights, labels[idx[:, :k]])
    if vals.shape[1] > k:
        tied = (vals[:, k] == vals[:, k - 1]) & torch.isfinite(vals[:, k])
        if bool(tied.any()):
            rows = tied.nonzero().squeeze(1)
            sub = cos[rows]
            dense = torch.where(sub >= vals[rows, k - 1 : k], _affinity(sub, vals[rows, :1], config.temperature), 0.0)
            out[rows] = (dense / dense.sum(dim=1, keepdim=True)) @ labels
    return out


def reference_propagate_step(
    target: torch.Tensor,
    context_feats: torch.Tensor,
    context_labels: torch.Tensor,
    config: PropagationConfig,
    mask: torch.Tensor,
) -> torch.Tensor:
    """The dense recipe of the authors' (DINO-derived) script, for tests and the benchmark.

    ``exp(cos / T)`` for every (context patch, target patch) pair (taken relative to each target's
    best cosine in its window, see :func:`_affinity`; the script overflowed there below T = 0.0113),
    times the mask (which that script always applies; all ones for no window), zero below each
    target's k-th largest value, columns normalised, labels multiplied. The result of
    :func:`propagate_step`, with several full passes over the (C*N, N) affinity more.
    """
    cos = torch.einsum("cnd,md->cnm", context_feats, target).masked_fill(mask == 0, float("-inf"))
    best = cos.flatten(0, 1).max(dim=0, keepdim=True).values  # each target's best cosine in its window
    aff = _affinity(cos, best, config.temperature) * mask
    aff = aff.reshape(-1, target.shape[0])
    kth = torch.topk(aff, min(config.topk, aff.shape[0]), dim=0).values.min(dim=0).values
    aff[aff < kth] = 0
    aff = aff / aff.sum(dim=0, keepdim=True)
    return aff.T @ context_labels.reshape(aff.shape[0], -1)


def iter_propagate(
    features: torch.Tensor,
    first_labels: torch.Tensor,
    config: PropagationConfig,
) -> Iterator[torch.Tensor]:
    """Propagate frame 0's labels through a video, yielding the soft labels of frames 1..T-1 in order.

    Args:
        features: (T, h, w, D) patch features of every frame (normalised here, any scale accepted).
        first_labels: (h, w, K) labels of frame 0 on the patch grid (one-hot or soft).
        config: propagation hyperparameters.

    Yields:
        (h, w, K) float soft labels of frame t, for t = 1 .. T-1.
    """
    if features.ndim != 4:
        raise ValueError(f"features must be (T, h, w, D), got shape {tuple(features.shape)}")
    num_frames, height, width, dim = features.shape
    if first_labels.shape[:2] != (height, width):
        raise ValueError(
            f"first-frame labels are on a {tuple(first_labels.shape[:2])} grid but the features on ({height}, {width})"
        )
    feats = F.normalize(features.reshape(num_frames, height * width, dim).float(), dim=-1)
    labels0 = first_labels.reshape(height * width, -1).to(feats)
    mask = neighbourhood_mask(height, width, config.radius, device=feats.device, dtype=feats.dtype)
    queue_feats: list[torch.Tensor] = []
    queue_labels: list[torch.Tensor] = []
    for t in range(1, num_frames):
        ctx_feats = torch.stack([feats[0], *queue_feats])
        ctx_labels = torch.stack([labels0, *queue_labels])
        soft = propagate_step(feats[t], ctx_feats, ctx_labels, config, mask)
        if config.queue_size > 0:
            if len(queue_feats) == config.queue_size:
                queue_feats.pop(0)
                queue_labels.pop(0)
            queue_feats.append(feats[t])
            queue_labels.append(soft)
        yield soft.reshape(height, width, -1)


def propagate(features: torch.Tensor, first_labels: torch.Tensor, config: PropagationConfig) -> torch.Tensor:
    """All frames' soft labels, (T, h, w, K); frame 0 is ``first_labels`` itself. See :func:`iter_propagate`."""
    rest = list(iter_propagate(features, first_labels, config))
    return torch.stack([first_labels.to(rest[0]) if rest else first_labels.float(), *rest])


def one_hot_labels(index_map: np.ndarray | torch.Tensor, num_classes: int | None = None) -> torch.Tensor:
    """(h, w) integer ids -> (h, w, K) float one-hot, K = ``num_classes`` or max id + 1."""
    ids = torch.as_tensor(np.array(index_map), dtype=torch.long)
    k = int(ids.max()) + 1 if num_classes is None else num_classes
    if int(ids.max()) >= k:
        raise ValueError(f"label id {int(ids.max())} does not fit {k} classes")
    return F.one_hot(ids, k).float()


def upsample_labels(soft: torch.Tensor, patch_size: int) -> torch.Tensor:
    """(h, w, K) soft labels -> (K, h*p, w*p): bilinear by the patch size, each channel min-max normalised.

    A channel whose maximum is 0 is left as is (no label to normalise), as the authors' script does.
    """
    up = F.interpolate(soft.permute(2, 0, 1)[None].float(), scale_factor=patch_size, mode="bilinear")[0]
    flat = up.flatten(1)
    lo, hi = flat.min(dim=1).values, flat.max(dim=1).values
    scale = torch.where(hi > 0, hi - lo, torch.ones_like(hi)).clamp_min(torch.finfo(up.dtype).tiny)
    shift = torch.where(hi > 0, lo, torch.zeros_like(lo))
    return (up - shift[:, None, None]) / scale[:, None, None]


def labels_to_mask(soft: torch.Tensor, patch_size: int, out_size: tuple[int, int]) -> np.ndarray:
    """Decode (h, w, K) soft labels into a (H, W) uint8 id map of the original frame size.

    Bilinear upsampling by the patch size, per-channel min-max normalisation, argmax, then nearest
    resize (Pillow, as the authors' script) to ``out_size = (H, W)``.
    """
    from PIL import Image

    ids = upsample_labels(soft, patch_size).argmax(dim=0).to(torch.uint8).cpu().numpy()
    height, width = out_size
    if ids.shape != (height, width):
        ids = np.asarray(Image.fromarray(ids).resize((width, height), Image.NEAREST))
    return ids


def gaussian_heatmaps(keypoints: np.ndarray | torch.Tensor, grid: tuple[int, int], sigma: float = 0.5) -> torch.Tensor:
    """Keypoints on the patch grid -> (h, w, J + 1) label maps: channel 0 background, then one Gaussian per joint.

    Args:
        keypoints: (J, 2) joint positions as (x, y) in patch units (patch centre of cell (r, c) is (c, r));
            a joint with a negative coordinate (invisible) gets an all-zero channel.
        grid: (h, w) patch grid.
        sigma: Gaussian standard deviation in patch units (0.5 in the CRW / UVC protocol).
    """
    pts = torch.as_tensor(np.asarray(keypoints), dtype=torch.float32)
    height, width = grid
    ys = torch.arange(height, dtype=torch.float32)[:, None, None]
    xs = torch.arange(width, dtype=torch.float32)[None, :, None]
    heat = torch.exp(-((xs - pts[:, 0]) ** 2 + (ys - pts[:, 1]) ** 2) / (2 * sigma**2))
    heat = heat * (pts >= 0).all(dim=1).float()
    background = (1 - heat.max(dim=-1, keepdim=True).values).clamp_min(0) if heat.shape[-1] else torch.ones(*grid, 1)
    return torch.cat([background, heat], dim=-1)


def decode_keypoints(heatmaps: torch.Tensor, topk: int = 3) -> torch.Tensor:
    """(J, H, W) joint heatmaps -> (J, 2) (x, y) positions: weighted mean of each joint's ``topk`` cells.

    A joint whose heatmap is all zero decodes to (-1, -1).
    """
    num_joints, _, width = heatmaps.shape
    flat = heatmaps.flatten(1)
    k = min(topk, flat.shape[1])
    vals, idx = torch.topk(flat, k, dim=1)
    total = vals.sum(dim=1, keepdim=True)
    weights = vals / total.clamp_min(torch.finfo(vals.dtype).tiny)
    xs = (weights * (idx % width).float()).sum(dim=1)
    ys = (weights * (idx // width).float()).sum(dim=1)
    coords = torch.stack([xs, ys], dim=1)
    coords[total[:, 0] <= 0] = -1
    return coords
