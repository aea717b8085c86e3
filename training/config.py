"""The trainer's configuration: one frozen :class:`TrainConfig` of four sections, every flag generated from it.

* :class:`ModelConfig`: everything that shapes the RSP model and its loss (the paper's defaults,
  the architectures, every ablation as a field); :meth:`ModelConfig.encoder_entry` is the zoo
  entry its encoder is built from (``rsp_zoo.hub.create_encoder``), at training time and at export.
* :class:`DataConfig`, :class:`OptimConfig`, :class:`RunConfig`: the frame pairs, the
  optimisation and its schedule, and how the run is carried out (devices, outputs, checkpoints).

Each field is declared with :func:`training.fields.option`: its default, its flag
(``training/pretrain.py`` generates the parser from it: spellings, the authors' included, help,
choices), its valid values, and what a resumed run may change (:func:`resume_differences`). The
dataclass defaults are the flags' defaults: ``TrainConfig()`` is ``pretrain.py`` with no flag. A
checkpoint stores ``asdict(cfg)``; ``--config FILE`` reads the same layout, so ``--print-config``
output is a valid config file.
"""

from __future__ import annotations

from dataclasses import Field, asdict, dataclass, field, fields, replace
from typing import Any

from .fields import FIXED, WARN, check_fields, flags_of, option
from .precision import TRAINING_PRECISIONS
from .zoo import DEFAULT_PREPROCESSING, VIT_SIZES

# Architecture name (the authors' --model) -> (timm architecture whose keys the encoder has, encoder
# kwargs), for the sizes the authors' code defines; the widths, heads and depths are the zoo's one table.
# The decoder defaults (512 wide, 8 blocks, 16 heads) are the paper's for all of them.
ARCHS: dict[str, tuple[str, dict[str, int]]] = {
    f"rsp_vit_{size}_patch16": (
        f"vit_{size}_patch16_224",
        {"embed_dim": VIT_SIZES[size][0], "depth": VIT_SIZES[size][2], "num_heads": VIT_SIZES[size][1]},
    )
    for size in ("tiny", "small", "base")
}
# Filled in by the architecture (``ARCHS``) unless given.
ARCH_FIELDS = frozenset(k for _, kwargs in ARCHS.values() for k in kwargs)

LATENTS = ("categorical", "gaussian", "none")
CONCATS = ("token", "channel")
MAE_DECODERS = ("shared", "separate")
MAE_PROJECTIONS = ("distinct", "same")


@dataclass(frozen=True)
class ModelConfig:
    """Everything that shapes the RSP model and its loss. Defaults are the paper's recipe (docs/method.md), but for
    ``norm_pix_loss``: off, as in the authors' parser, which their recipe switches on by its flag.

    Ablations (paper section 4.4, Table 4): ``latent="none"`` (deterministic) or ``"gaussian"``;
    ``mae=False``; ``mae_decoder="separate"``; ``mae_projection="same"``;
    ``latent_concat="channel"``; ``future_mask_ratio>0`` (mask the posterior's future frame
    instead of adding noise); ``noise_scale``; ``kl_scale``.

    ``flags`` lists each field's spellings, the authors' hyphenated ones included. A resumed run
    may change the loss weights (with a warning) and the speed switches, not the shapes.
    """

    arch: str = option("rsp_vit_small_patch16", "architecture", "--model", choices=tuple(ARCHS), resume=FIXED)
    img_size: int = option(224, "image size", "--input_size", resume=FIXED)
    patch_size: int = option(16, "patch size (architecture default)", resume=FIXED)
    in_chans: int = option(3, "image channels", resume=FIXED)
    embed_dim: int = option(384, "encoder width (architecture default)", resume=FIXED)
    depth: int = option(12, "encoder blocks (architecture default)", resume=FIXED)
    num_heads: int = option(6, "encoder heads (architecture default)", resume=FIXED)
    mlp_ratio: float = option(4.0, "MLP hidden width / width, encoder and decoder", above=0.0, resume=FIXED)
    decoder_embed_dim: int = option(512, "decoder width", resume=FIXED)
    decoder_depth: int = option(8, "decoder blocks", resume=FIXED)
    decoder_num_heads: int = option(16, "decoder heads", resume=FIXED)
    latent: str = option(
        "categorical", "stochastic latent; 'none' = deterministic prediction", choices=LATENTS, resume=FIXED
    )
    stoch: int = option(32, "latent variables (categoricals, or Gaussian dimensions)", resume=FIXED)
    discrete: int = option(32, "classes per categorical latent variable", resume=FIXED)
    kl_scale: float = option(0.01, "KL loss scale (the paper's beta)", "--kl_scale", "--kl-scale", low=0.0, resume=WARN)
    # The release's kl_balance weighs the term that trains the posterior, KL(q || sg(p)); the
    # paper's alpha = 1 - kl_balance = 0.8 weighs the one that trains the prior (DreamerV2).
    kl_balance: float = option(
        0.2,
        "weight of KL(q || sg(p)), the posterior's term; the paper's alpha = 1 - this",
        "--kl_balance",
        "--kl-balance",
        low=0.0,
        high=1.0,
        resume=WARN,
    )
    # Free bits are in the authors' code, not in the paper: kl_loss = max(KL, kl_freebit).
    kl_freebit: float = option(
        0.1, "free-bits floor of the balanced KL (authors' code)", "--kl_freebit", "--kl-freebit", low=0.0, resume=WARN
    )
    noise_scale: float = option(
        0.5,
        "std of the Gaussian noise on the posterior's future frame",
        "--noise_scale",
        "--noise-scale",
        low=0.0,
        resume=WARN,
    )
    future_mask_ratio: float = option(
        0.0, "mask the posterior's future frame by this share instead of adding noise", low=0.0, below=1.0, resume=WARN
    )
    mae: bool = option(True, "auxiliary MAE objective on the future frame", resume=FIXED)
    mask_ratio: float = option(0.75, "MAE masking ratio", low=0.0, below=1.0, resume=WARN)
    mae_decoder: str = option("shared", "decoder of the MAE branch", choices=MAE_DECODERS, resume=FIXED)
    mae_projection: str = option(
        "distinct", "input projection of the MAE branch", choices=MAE_PROJECTIONS, resume=FIXED
    )
    latent_concat: str = option("token", "how z joins the decoder context", choices=CONCATS, resume=FIXED)
    # The authors' parser default; their README command, and so the released checkpoints, pass --norm_pix_loss.
    norm_pix_loss: bool = option(False, "per-patch normalised pixel targets (the release's recipe)", resume=WARN)
    # Speed switches, no effect on the maths.
    fused_attn: bool = option(True, "PyTorch SDPA attention (off: the release's explicit softmax)")
    batched_encoder: bool = option(True, "encode x_t and the noisy x_t+k in one encoder call")

    def __post_init__(self) -> None:
        check_fields(self, "model")
        for f in fields(self):  # every count and size of the model is positive
            if f.metadata["kind"] is int and getattr(self, f.name) <= 0:
                raise ValueError(f"{flags_of(f)[0]} (model.{f.name}) must be > 0, got {getattr(self, f.name)}")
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


def model_config(arch: str, **overrides: Any) -> ModelConfig:
    """The config of a named architecture, with any field overridden (``None`` values are ignored).

    Example: ``model_config("rsp_vit_tiny_patch16", img_size=64, decoder_depth=2)``.
    """
    if arch not in ARCHS:
        raise ValueError(f"unknown architecture {arch!r}; choose one of {', '.join(ARCHS)}")
    base = ModelConfig(arch=arch, **ARCHS[arch][1])
    return replace(base, **{k: v for k, v in overrides.items() if v is not None})


# ----------------------------------------------------------------------------------------------
# The other sections, and the whole


@dataclass(frozen=True)
class DataConfig:
    """The frame pairs (paper section 4.1): where the videos are, the gaps, the crops, the loader."""

    data_path: str = option(
        "", "folder tree of videos (mp4, webm, avi, mkv, mov), or a LeRobot dataset root; required", resume=WARN
    )
    camera: str | None = option(
        None,
        "a LeRobot dataset's cameras to train on, comma-separated, e.g. observation.images.top (default: all)",
        kind=str,
        resume=WARN,
    )
    index_file: str | None = option(None, "JSON video index (default: OUTPUT_DIR/video_index.json)", kind=str)
    repeated_sampling: int = option(2, "pairs drawn per video read", low=1, resume=FIXED)
    min_distance: int = option(4, "smallest frame gap k", low=1, resume=FIXED)
    max_distance: int = option(48, "largest frame gap k", low=1, resume=FIXED)
    min_crop_scale: float = option(0.5, "random-resized-crop smallest area share", above=0.0, high=1.0, resume=FIXED)
    independent_aug: bool = option(False, "ablation: a different crop and flip per frame", resume=FIXED)
    num_workers: int | None = option(
        None, "loader processes per training process (default: cores - 1, at most 6)", kind=int, low=0
    )
    prefetch_factor: int = option(2, "batches each loader process reads ahead", low=1)
    pin_mem: bool = option(True, "pin CPU memory for GPU copies", negative=("--no_pin_mem",))

    @property
    def cameras(self) -> list[str] | None:
        """``camera`` as a list of keys; None for all of a LeRobot dataset's cameras."""
        return None if self.camera is None else [key.strip() for key in self.camera.split(",")]

    def __post_init__(self) -> None:
        check_fields(self, "data")
        if self.camera is not None and not all(self.cameras or ()):
            raise ValueError(f"--camera (data.camera) names an empty camera: {self.camera!r}; give KEY[,KEY...]")
        if self.min_distance > self.max_distance:
            raise ValueError(f"--min_distance {self.min_distance} is larger than --max_distance {self.max_distance}")


@dataclass(frozen=True)
class OptimConfig:
    """Batch, steps and AdamW (the authors' defaults); the schedule is ``training/schedule.py``'s."""

    batch_size: int = option(64, "videos per process per iteration", low=1, resume=WARN)
    accum_iter: int = option(1, "gradient accumulation (total batch = batch x accum x GPUs)", low=1, resume=WARN)
    epochs: int = option(400, "effective epochs (a pass counts repeated_sampling)", low=1, resume=WARN)
    warmup_epochs: int = option(40, "effective epochs of linear warmup", low=0, resume=WARN)
    max_steps: int | None = option(
        None, "stop after this many optimizer steps; warmup and cosine schedule are fit to this length", kind=int, low=1
    )
    warmup_steps: int | None = option(
        None, "warmup in optimizer steps (overrides epochs)", kind=int, low=0, resume=WARN
    )
    start_pass: int = option(0, "first pass over the videos when not resuming", "--start_pass", "--start_epoch", low=0)
    weight_decay: float = option(0.05, "AdamW weight decay (not on biases/norms)", low=0.0, resume=WARN)
    lr: float | None = option(
        None, "absolute learning rate (default: blr x total batch / 256)", kind=float, above=0.0, resume=WARN
    )
    blr: float = option(1.5e-4, "base learning rate", above=0.0, resume=WARN)
    min_lr: float = option(0.0, "lower bound of the cosine schedule", low=0.0, resume=WARN)
    clip_grad: float | None = option(None, "clip the gradient norm to this value", kind=float, above=0.0, resume=WARN)

    def __post_init__(self) -> None:
        check_fields(self, "optim")


@dataclass(frozen=True)
class RunConfig:
    """How the run is carried out: device, precision, seed, outputs, checkpoints, logging."""

    device: str = option("cuda", "cuda, cuda:N, cpu or auto")
    precision: str = option(
        "auto",
        "auto: bf16 (or fp16 + grad scaler) on GPU; on CPU bf16 with AMX / AVX512-BF16, else fp32",
        choices=TRAINING_PRECISIONS,
        resume=WARN,
    )
    # The data order and every draw follow the seed: another seed is another run.
    seed: int = option(0, "random seed", low=0, resume=FIXED)
    output_dir: str = option("./output_dir", "checkpoints, log.jsonl, vis/ (rank 0 writes)")
    log_dir: str | None = option(None, "TensorBoard folder (when tensorboard is installed)", kind=str)
    resume: str = option("", "checkpoint to resume from, or 'auto' for OUTPUT_DIR's newest loadable one")
    init_from: str = option(
        "",
        "start a new run from these weights: a zoo model name, an authors' .pth, a checkpoint of this trainer or a "
        "training-state asset (new optimiser, schedule and step count; see --resume to continue a run)",
    )
    save_every: int = option(1000, "checkpoint every N steps (and at the end and on Ctrl-C); 0: only then", low=0)
    keep_last: int = option(3, "loadable checkpoints to keep (0 = all)", low=0)
    log_every: int = option(20, "decode a prior sample and print every N steps", low=1)
    vis_every: int = option(1000, "PNG prediction grid every N steps and at the end (0: never)", low=0)
    no_progress: bool = option(False, "no progress bar (lines at log steps instead)")
    dist_timeout: float = option(600.0, "seconds a process waits for its peers before it fails", above=0.0)

    def __post_init__(self) -> None:
        check_fields(self, "run")
        if not self.output_dir:
            raise ValueError("--output_dir must name a folder")
        if self.init_from and self.resume not in ("", "auto"):
            raise ValueError(
                "--init_from and --resume FILE cannot be given together: --resume FILE continues that run (its "
                "optimiser, schedule and step), --init_from starts a new one from weights; give one of them "
                "(--resume auto with --init_from continues this run's own checkpoints once it has some)"
            )


@dataclass(frozen=True)
class TrainConfig:
    """The whole run: ``TrainConfig()`` is what ``pretrain.py`` gives with no flag (the authors' defaults)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """A config from :meth:`to_dict`'s layout, any field left out taking its default.

        A model section's left-out sizes are its architecture's (``model_config``). Unknown
        sections or fields are an error naming them (a typo, or a newer version's file).
        """
        if not isinstance(data, dict):
            raise ValueError(f"a config must be a mapping of the sections {', '.join(SECTIONS)}; got {data!r}")
        unknown = sorted(set(data) - set(SECTIONS))
        if unknown:
            raise ValueError(f"unknown config sections {unknown}; the sections are {', '.join(SECTIONS)}")
        given: dict[str, dict[str, Any]] = {}
        for name, section in SECTIONS.items():
            values = data.get(name) or {}
            if not isinstance(values, dict):
                raise ValueError(f"config section {name!r} must be a mapping of fields, got {values!r}")
            values = {RENAMED.get(k, k): v for k, v in values.items()}
            known = {f.name for f in fields(section)}
            extra = sorted(set(values) - known)
            if extra:
                raise ValueError(f"unknown {name} config fields {extra}; is the file from a newer version?")
            given[name] = values
        model = dict(given["model"])
        arch = model.pop("arch", ModelConfig.arch)
        if arch not in ARCHS:
            raise ValueError(f"--model (model.arch) must be one of {', '.join(ARCHS)}; got {arch!r}")
        return cls(
            model=model_config(arch, **model),
            data=DataConfig(**given["data"]),
            optim=OptimConfig(**given["optim"]),
            run=RunConfig(**given["run"]),
        )

    @classmethod
    def from_flat(cls, args: dict[str, Any], model: dict[str, Any] | None = None) -> TrainConfig:
        """A config from a flat ``{field: value}`` dict: what older checkpoints stored (``vars(args)``).

        Keys that are no field (the authors' launcher flags) are left out; ``model`` is the
        checkpoint's ``model_config`` when it has one.
        """
        args = {RENAMED.get(k, k): v for k, v in args.items()}
        data = {
            name: {f.name: args[f.name] for f in fields(section) if f.name in args}
            for name, section in SECTIONS.items()
        }
        if model is not None:
            data["model"] = model
        return cls.from_dict(data)

    def replace(self, section: str, **changes: Any) -> TrainConfig:
        """A copy with fields of one section changed (``cfg.replace("data", data_path=...)``)."""
        return replace(self, **{section: replace(getattr(self, section), **changes)})


# Fields by the names older checkpoints and config files gave them.
RENAMED = {"start_epoch": "start_pass"}
SECTIONS: dict[str, type] = {"model": ModelConfig, "data": DataConfig, "optim": OptimConfig, "run": RunConfig}


def config_fields() -> list[tuple[str, Field]]:
    """(section, field) of every field of :class:`TrainConfig`, in flag order."""
    return [(name, f) for name, section in SECTIONS.items() for f in fields(section)]


def resume_differences(saved: TrainConfig, cfg: TrainConfig) -> dict[str, list[str]]:
    """The fields that differ between a checkpoint's config and this run's, by what a resume does with them.

    Returns ``{FIXED: [...], WARN: [...]}``, each item ``"--flag THEIRS (flags: OURS)"``.
    """
    found: dict[str, list[str]] = {FIXED: [], WARN: []}
    for section, f in config_fields():
        theirs, ours = getattr(getattr(saved, section), f.name), getattr(getattr(cfg, section), f.name)
        if theirs != ours and f.metadata["resume"] in found:
            found[f.metadata["resume"]].append(f"{flags_of(f)[0]} {theirs} (flags: {ours})")
    return found
