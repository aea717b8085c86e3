"""Model configuration: the paper's defaults, the architectures, and every ablation as a field.

A :class:`ModelConfig` is plain data: it is stored in each checkpoint (``asdict``) so the
model can be rebuilt exactly; :meth:`ModelConfig.encoder_entry` is the zoo entry its encoder
is built from (``rsp_zoo.factory.create_encoder``), at training time and at export.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from rsp_zoo.registry import DEFAULT_PREPROCESSING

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
# Fields a resumed run may change: they weigh or perturb the loss, or pick a kernel, and leave the weights' shapes.
LOSS_FIELDS = (
    "kl_scale",
    "kl_balance",
    "kl_freebit",
    "noise_scale",
    "future_mask_ratio",
    "mask_ratio",
    "norm_pix_loss",
)
SPEED_FIELDS = ("fused_attn", "batched_encoder")


def _opt(default: Any, help: str, *flags: str, choices: tuple[str, ...] | None = None) -> Any:
    """A field whose metadata generates its ``pretrain.py`` flag: help text, spellings, choices."""
    return field(default=default, metadata={"help": help, "flags": flags, "choices": choices})


@dataclass(frozen=True)
class ModelConfig:
    """Everything that shapes the RSP model and its loss. Defaults are the paper's recipe (docs/method.md).

    Ablations (paper section 4.4, Table 4): ``latent="none"`` (deterministic) or ``"gaussian"``;
    ``mae=False``; ``mae_decoder="separate"``; ``mae_projection="same"``;
    ``latent_concat="channel"``; ``future_mask_ratio>0`` (mask the posterior's future frame
    instead of adding noise); ``noise_scale``; ``kl_scale``.

    Each field's metadata is its command-line flag (``training/pretrain.py`` generates the
    model flags from it); ``flags`` lists the spellings, the authors' hyphenated ones included.
    """

    arch: str = _opt("rsp_vit_small_patch16", "architecture", "--model", choices=tuple(ARCHS))
    img_size: int = _opt(224, "image size", "--input_size")
    patch_size: int = _opt(16, "patch size (architecture default)")
    in_chans: int = _opt(3, "image channels")
    embed_dim: int = _opt(384, "encoder width (architecture default)")
    depth: int = _opt(12, "encoder blocks (architecture default)")
    num_heads: int = _opt(6, "encoder heads (architecture default)")
    mlp_ratio: float = _opt(4.0, "MLP hidden width / width, encoder and decoder")
    decoder_embed_dim: int = _opt(512, "decoder width")
    decoder_depth: int = _opt(8, "decoder blocks")
    decoder_num_heads: int = _opt(16, "decoder heads")
    latent: str = _opt("categorical", "stochastic latent; 'none' = deterministic prediction", choices=LATENTS)
    stoch: int = _opt(32, "latent variables (categoricals, or Gaussian dimensions)")
    discrete: int = _opt(32, "classes per categorical latent variable")
    kl_scale: float = _opt(0.01, "KL loss scale (the paper's beta)", "--kl_scale", "--kl-scale")
    # The release's kl_balance weighs the term that trains the posterior, KL(q || sg(p)); the
    # paper's alpha = 1 - kl_balance = 0.8 weighs the one that trains the prior (DreamerV2).
    kl_balance: float = _opt(
        0.2,
        "weight of KL(q || sg(p)), the posterior's term; the paper's alpha = 1 - this",
        "--kl_balance",
        "--kl-balance",
    )
    # Free bits are in the authors' code, not in the paper: kl_loss = max(KL, kl_freebit).
    kl_freebit: float = _opt(0.1, "free-bits floor of the balanced KL (authors' code)", "--kl_freebit", "--kl-freebit")
    noise_scale: float = _opt(
        0.5, "std of the Gaussian noise on the posterior's future frame", "--noise_scale", "--noise-scale"
    )
    future_mask_ratio: float = _opt(0.0, "mask the posterior's future frame by this share instead of adding noise")
    mae: bool = _opt(True, "auxiliary MAE objective on the future frame")
    mask_ratio: float = _opt(0.75, "MAE masking ratio")
    mae_decoder: str = _opt("shared", "decoder of the MAE branch", choices=MAE_DECODERS)
    mae_projection: str = _opt("distinct", "input projection of the MAE branch", choices=MAE_PROJECTIONS)
    latent_concat: str = _opt("token", "how z joins the decoder context", choices=CONCATS)
    norm_pix_loss: bool = _opt(True, "per-patch normalised pixel targets")
    # Speed switches, no effect on the maths.
    fused_attn: bool = _opt(True, "PyTorch SDPA attention (off: the release's explicit softmax)")
    batched_encoder: bool = _opt(True, "encode x_t and the noisy x_t+k in one encoder call")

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

    def encoder_kwargs(self) -> dict[str, Any]:
        """timm kwargs that differ from ``timm_arch``'s defaults (a zoo entry's ``model_kwargs``)."""
        defaults = {"img_size": 224, "patch_size": 16, "in_chans": 3, "mlp_ratio": 4.0, **ARCHS[self.arch][1]}
        kwargs = {k: getattr(self, k) for k in defaults if getattr(self, k) != defaults[k]}
        if "mlp_ratio" in kwargs:
            kwargs["mlp_ratio"] = float(kwargs["mlp_ratio"])
        return kwargs

    def encoder_entry(self) -> dict[str, Any]:
        """The zoo entry fields of the encoder: architecture and input (ImageNet statistics, as the trainer)."""
        return {
            "architecture": self.timm_arch,
            "model_kwargs": self.encoder_kwargs(),
            "input_size": [self.in_chans, self.img_size, self.img_size],
            "patch_size": self.patch_size,
            **DEFAULT_PREPROCESSING,
        }

    def shape_differences(self, other: ModelConfig) -> dict[str, tuple[Any, Any]]:
        """Fields that change the weights' shapes or names, ``{name: (self's, other's)}`` where they differ."""
        return {
            f.name: (getattr(self, f.name), getattr(other, f.name))
            for f in fields(self)
            if f.name not in LOSS_FIELDS + SPEED_FIELDS and getattr(self, f.name) != getattr(other, f.name)
        }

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


def flag_of(name: str) -> str:
    """The command-line flag of a :class:`ModelConfig` field (``arch`` -> ``--model``)."""
    spelled = next(f.metadata["flags"] for f in fields(ModelConfig) if f.name == name)
    return spelled[0] if spelled else f"--{name}"
