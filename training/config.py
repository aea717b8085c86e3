"""Model configuration: the paper's defaults, the architectures, and every ablation as a field.

A :class:`ModelConfig` is plain data: it is stored in each checkpoint (``asdict``) so the
model can be rebuilt exactly, and ``export.py`` reads the encoder's shape from it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

# Architecture name -> (timm architecture whose keys the encoder has, encoder kwargs).
# The decoder defaults (512 wide, 8 blocks, 16 heads) are the paper's for all of them.
ARCHS: dict[str, tuple[str, dict[str, int]]] = {
    "rsp_vit_tiny_patch16": ("vit_tiny_patch16_224", {"embed_dim": 192, "depth": 12, "num_heads": 3}),
    "rsp_vit_small_patch16": ("vit_small_patch16_224", {"embed_dim": 384, "depth": 12, "num_heads": 6}),
    "rsp_vit_base_patch16": ("vit_base_patch16_224", {"embed_dim": 768, "depth": 12, "num_heads": 12}),
}

LATENTS = ("categorical", "gaussian", "none")
CONCATS = ("token", "channel")
MAE_DECODERS = ("shared", "separate")
MAE_PROJECTIONS = ("distinct", "same")


@dataclass(frozen=True)
class ModelConfig:
    """Everything that shapes the RSP model and its loss. Defaults are the paper's (SPEC.md).

    Ablations (paper section 4.4): ``latent="none"`` (deterministic) or ``"gaussian"``;
    ``mae=False``; ``mae_decoder="separate"``; ``mae_projection="same"``;
    ``latent_concat="channel"``; ``future_mask_ratio>0`` (mask the posterior's future frame
    instead of adding noise); ``noise_scale``; ``kl_scale``.
    """

    arch: str = "rsp_vit_small_patch16"
    img_size: int = 224
    patch_size: int = 16
    in_chans: int = 3
    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: float = 4.0
    decoder_embed_dim: int = 512
    decoder_depth: int = 8
    decoder_num_heads: int = 16
    # Stochastic latent: `stoch` categorical variables of `discrete` classes (or `stoch` Gaussians).
    latent: str = "categorical"
    stoch: int = 32
    discrete: int = 32
    kl_scale: float = 0.01
    kl_balance: float = 0.2  # weight of KL(q || sg(p)), the term that trains the posterior
    kl_freebit: float = 0.1
    noise_scale: float = 0.5
    future_mask_ratio: float = 0.0
    # Auxiliary MAE objective on the future frame.
    mae: bool = True
    mask_ratio: float = 0.75
    mae_decoder: str = "shared"
    mae_projection: str = "distinct"
    latent_concat: str = "token"
    norm_pix_loss: bool = True
    # Speed switches (no effect on the maths): SDPA attention, one encoder call for both frames.
    fused_attn: bool = True
    batched_encoder: bool = True

    def __post_init__(self) -> None:
        _check_choice("latent", self.latent, LATENTS)
        _check_choice("latent_concat", self.latent_concat, CONCATS)
        _check_choice("mae_decoder", self.mae_decoder, MAE_DECODERS)
        _check_choice("mae_projection", self.mae_projection, MAE_PROJECTIONS)
        if self.img_size % self.patch_size:
            raise ValueError(f"img_size {self.img_size} must be a multiple of patch_size {self.patch_size}")
        for name, dim, heads in (
            ("", self.embed_dim, self.num_heads),
            ("decoder_", self.decoder_embed_dim, self.decoder_num_heads),
        ):
            if dim % heads:
                raise ValueError(f"{name}embed_dim {dim} must be divisible by {name}num_heads {heads}")
            if dim % 4:
                raise ValueError(f"{name}embed_dim {dim} must be divisible by 4 (2-D sin-cos position table)")
        for name in ("mask_ratio", "future_mask_ratio"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")
        if self.noise_scale < 0 or self.kl_scale < 0 or self.kl_freebit < 0:
            raise ValueError("noise_scale, kl_scale and kl_freebit must be >= 0")
        if not 0.0 <= self.kl_balance <= 1.0:
            raise ValueError(f"kl_balance must be in [0, 1], got {self.kl_balance}")
        if self.latent == "none" and self.latent_concat == "channel":
            raise ValueError("latent_concat='channel' needs a latent (latent='categorical' or 'gaussian')")
        if self.latent_concat == "channel" and self.mae and self.mae_projection == "same":
            # The channel-concatenated projection takes D + latent_dim inputs, the MAE tokens only D.
            raise ValueError("mae_projection='same' cannot be combined with latent_concat='channel'")

    @property
    def timm_arch(self) -> str:
        """The timm architecture the encoder's keys follow (``vit_small_patch16_224``, ...)."""
        return ARCHS[self.arch][0]

    @property
    def grid_size(self) -> int:
        return self.img_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid_size**2

    @property
    def latent_dim(self) -> int:
        """Width of a latent sample z (flattened one-hots, or the Gaussian's dimensions)."""
        if self.latent == "categorical":
            return self.stoch * self.discrete
        return self.stoch if self.latent == "gaussian" else 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Rebuild from :meth:`to_dict` output; unknown keys are an error (a newer checkpoint)."""
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown model config fields {sorted(unknown)}; is the checkpoint from a newer version?")
        return cls(**data)


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(choices)}; got {value!r}")


def model_config(arch: str, **overrides: Any) -> ModelConfig:
    """The config of a named architecture, with any field overridden (``None`` values are ignored).

    Example: ``model_config("rsp_vit_tiny_patch16", img_size=64, decoder_depth=2)``.
    """
    if arch not in ARCHS:
        raise ValueError(f"unknown architecture {arch!r}; choose one of {', '.join(ARCHS)}")
    base = ModelConfig(arch=arch, **ARCHS[arch][1])
    return replace(base, **{k: v for k, v in overrides.items() if v is not None})
