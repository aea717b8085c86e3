"""Pre-train RSP on a folder tree of videos: ``python training/pretrain.py --data_path DIR ...``.

The authors' command line works unchanged, under torchrun too::

    torchrun --nproc_per_node 8 training/pretrain.py --batch_size 48 --accum_iter 4 \\
        --model rsp_vit_small_patch16 --epochs 400 --warmup_epochs 40 --data_path K400/train \\
        --log_dir out --output_dir out --norm_pix_loss --repeated_sampling 2

and a short CPU run::

    python training/pretrain.py --model rsp_vit_tiny_patch16 --data_path clips --input_size 64 \\
        --batch_size 4 --max_steps 200 --decoder_embed_dim 128 --decoder_depth 2 --decoder_num_heads 4 \\
        --output_dir out/tiny --device cpu --num_workers 1
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `training` and `rsp_zoo` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from training.config import ARCHS, CONCATS, LATENTS, MAE_DECODERS, MAE_PROJECTIONS  # noqa: E402


def get_args_parser() -> argparse.ArgumentParser:
    """The authors' flags (same names and meanings) plus ours; ``--help`` explains each."""
    p = argparse.ArgumentParser(
        "RSP pre-training",
        description="Pre-train RSP (stochastic frame prediction + MAE) on videos. Defaults are the paper's.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    g = p.add_argument_group("batch and schedule")
    g.add_argument("--batch_size", type=int, default=64, help="videos per process per iteration")
    g.add_argument(
        "--accum_iter", type=int, default=1, help="gradient accumulation steps (total batch = batch x accum x GPUs)"
    )
    g.add_argument("--epochs", type=int, default=400, help="effective epochs (a pass counts repeated_sampling)")
    g.add_argument("--warmup_epochs", type=int, default=40, help="effective epochs of linear warmup")
    g.add_argument(
        "--max_steps",
        type=int,
        default=None,
        help="stop after this many optimizer steps; the warmup "
        "and cosine schedule are fit to this length (for short runs)",
    )
    g.add_argument("--warmup_steps", type=int, default=None, help="warmup in optimizer steps (overrides epochs)")
    g.add_argument("--start_epoch", type=int, default=0, help="first pass when not resuming")

    g = p.add_argument_group("model")
    g.add_argument("--model", default="rsp_vit_small_patch16", choices=list(ARCHS), help="architecture")
    g.add_argument("--input_size", type=int, default=224, help="image size")
    g.add_argument("--patch_size", type=int, default=None, help="patch size (architecture default 16)")
    g.add_argument("--embed_dim", type=int, default=None, help="encoder width (architecture default)")
    g.add_argument("--depth", type=int, default=None, help="encoder blocks (architecture default)")
    g.add_argument("--num_heads", type=int, default=None, help="encoder heads (architecture default)")
    g.add_argument("--decoder_embed_dim", type=int, default=None, help="decoder width (paper: 512)")
    g.add_argument("--decoder_depth", type=int, default=None, help="decoder blocks (paper: 8)")
    g.add_argument("--decoder_num_heads", type=int, default=None, help="decoder heads (paper: 16)")
    g.add_argument("--stoch", type=int, default=32, help="number of categorical latent variables")
    g.add_argument("--discrete", type=int, default=32, help="classes per latent variable")
    g.add_argument("--mask_ratio", type=float, default=0.75, help="MAE masking ratio")
    g.add_argument(
        "--norm_pix_loss", action=argparse.BooleanOptionalAction, default=True, help="per-patch normalised targets"
    )

    g = p.add_argument_group("objective and ablations (paper section 4.4)")
    g.add_argument("--kl_scale", type=float, default=0.01, help="KL loss scale beta")
    g.add_argument("--kl_balance", type=float, default=0.2, help="weight of KL(q || sg(p)), training the posterior")
    g.add_argument("--kl_freebit", type=float, default=0.1, help="free-bits floor of the balanced KL")
    g.add_argument("--noise_scale", type=float, default=0.5, help="std of the Gaussian noise on the future frame")
    g.add_argument("--latent", default="categorical", choices=LATENTS, help="'none' = deterministic prediction")
    g.add_argument("--mae", action=argparse.BooleanOptionalAction, default=True, help="auxiliary MAE objective")
    g.add_argument("--mae_decoder", default="shared", choices=MAE_DECODERS, help="decoder of the MAE branch")
    g.add_argument("--mae_projection", default="distinct", choices=MAE_PROJECTIONS, help="MAE input projection")
    g.add_argument("--latent_concat", default="token", choices=CONCATS, help="how z joins the decoder context")
    g.add_argument(
        "--future_mask_ratio", type=float, default=0.0, help="mask the posterior's future frame instead of noise"
    )
    g.add_argument("--independent_aug", action="store_true", help="a different crop and flip per frame")

    g = p.add_argument_group("data")
    g.add_argument("--data_path", required=True, help="folder tree of videos (mp4, webm, avi, mkv, mov)")
    g.add_argument("--index_file", default=None, help="JSON video index (default: OUTPUT_DIR/video_index.json)")
    g.add_argument("--repeated_sampling", type=int, default=2, help="pairs drawn per video read")
    g.add_argument("--min_distance", type=int, default=4, help="smallest frame gap k")
    g.add_argument("--max_distance", type=int, default=48, help="largest frame gap k")
    g.add_argument("--min_crop_scale", type=float, default=0.5, help="random-resized-crop smallest area share")
    g.add_argument("--num_workers", type=int, default=10, help="data loading processes per training process")
    g.add_argument("--pin_mem", action=argparse.BooleanOptionalAction, default=True, help="pin CPU memory (GPU)")

    g = p.add_argument_group("optimizer")
    g.add_argument("--weight_decay", type=float, default=0.05, help="AdamW weight decay (not on biases/norms)")
    g.add_argument("--lr", type=float, default=None, help="absolute learning rate (default: blr x total batch / 256)")
    g.add_argument("--blr", type=float, default=1.5e-4, help="base learning rate")
    g.add_argument("--min_lr", type=float, default=0.0, help="lower bound of the cosine schedule")
    g.add_argument("--clip_grad", type=float, default=None, help="clip the gradient norm to this value")

    g = p.add_argument_group("run, speed and outputs")
    g.add_argument("--device", default="cuda", help="cuda, cuda:N, cpu or auto")
    g.add_argument(
        "--precision",
        default="auto",
        choices=("auto", "fp32", "bf16", "fp16"),
        help="auto: bf16 (or fp16 + grad scaler) on GPU, fp32 on CPU",
    )
    g.add_argument("--fused_attn", action=argparse.BooleanOptionalAction, default=True, help="SDPA attention")
    g.add_argument(
        "--batched_encoder",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="encode x_t and the noisy x_t+k in one encoder call",
    )
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--output_dir", default="./output_dir", help="checkpoints, log.jsonl, vis/ (rank 0 writes)")
    g.add_argument("--log_dir", default=None, help="TensorBoard folder (when tensorboard is installed)")
    g.add_argument("--resume", default="", help="checkpoint to resume from, or 'auto' for OUTPUT_DIR's newest")
    g.add_argument("--save_every", type=int, default=1000, help="checkpoint every N steps (and at the end)")
    g.add_argument("--keep_last", type=int, default=3, help="checkpoints to keep (0 = all)")
    g.add_argument("--log_every", type=int, default=20, help="decode a prior sample and print every N steps")
    g.add_argument("--vis_every", type=int, default=1000, help="PNG prediction grid every N steps and at the end")
    g.add_argument("--no_progress", action="store_true", help="no progress bar (lines at log steps instead)")
    # Accepted for the authors' launch scripts; torchrun's environment is what is used.
    g.add_argument("--world_size", type=int, default=1, help=argparse.SUPPRESS)
    g.add_argument("--local_rank", "--local-rank", type=int, default=-1, help=argparse.SUPPRESS)
    g.add_argument("--dist_on_itp", action="store_true", help=argparse.SUPPRESS)
    g.add_argument("--dist_url", default="env://", help=argparse.SUPPRESS)
    g.add_argument("--debug_step_delay", type=float, default=0.0, help=argparse.SUPPRESS)  # tests: slow steps
    return p


def main(argv: list[str] | None = None) -> dict:
    """Parse ``argv`` and train; returns the final log record."""
    args = get_args_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from training.engine import train

    return train(args)


if __name__ == "__main__":
    from rsp_zoo.errors import RspZooError
    from training.engine import NonFiniteLossError

    try:
        main()
    except (ValueError, RspZooError, NonFiniteLossError) as err:  # a bad flag, bad data or a diverged run
        sys.exit(f"pretrain.py: error: {err}")
