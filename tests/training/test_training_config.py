"""The command line: the authors' flags verbatim, flags generated from ModelConfig, and precision 'auto'."""

from __future__ import annotations

from dataclasses import fields

import pytest
import torch

import rsp_zoo.runtime as runtime
from training.config import ModelConfig
from training.loop import config_from_args
from training.pretrain import get_args_parser

# The authors' README command (huiwon-jang/RSP, "Pre-training RSP on Kinetics-400"), placeholders filled in.
AUTHORS_README = (
    "--batch_size 48 --accum_iter 4 --model rsp_vit_small_patch16 --epochs 400 --warmup_epochs 40 "
    "--data_path /data/kinetics400 --log_dir out --output_dir out --norm_pix_loss --repeated_sampling 2"
).split()


def test_the_authors_readme_command_gives_the_paper_recipe():
    args = get_args_parser().parse_args(AUTHORS_README)
    assert (args.batch_size, args.accum_iter, args.epochs, args.warmup_epochs) == (48, 4, 400, 40)
    assert args.repeated_sampling == 2 and args.blr == 1.5e-4 and args.weight_decay == 0.05
    assert args.data_path == "/data/kinetics400" and args.pin_mem and args.prefetch_factor == 2
    assert config_from_args(args) == ModelConfig()  # the paper's recipe, every field


def test_the_authors_hyphenated_flags_and_defaults_are_accepted():
    argv = ["--data_path", "v", "--noise-scale", "0.1", "--kl-scale", "0.001", "--kl-balance", "0.3",
            "--kl-freebit", "0.2", "--no_pin_mem", "--prefetch_factor", "4", "--stoch", "16", "--discrete", "8",
            "--mask_ratio", "0.9", "--local_rank", "0", "--world_size", "8", "--dist_url", "env://"]  # fmt: skip
    args = get_args_parser().parse_args(argv)
    cfg = config_from_args(args)
    assert (cfg.noise_scale, cfg.kl_scale, cfg.kl_balance, cfg.kl_freebit) == (0.1, 0.001, 0.3, 0.2)
    assert (cfg.stoch, cfg.discrete, cfg.mask_ratio) == (16, 8, 0.9)
    assert not args.pin_mem and args.prefetch_factor == 4
    # The authors' parser leaves --norm_pix_loss off unless it is given.
    bare = get_args_parser().parse_args(["--data_path", "v"])
    assert bare.norm_pix_loss is False and config_from_args(bare).norm_pix_loss is False
    assert get_args_parser().parse_args(["--data_path", "v", "--noise_scale", "0.2"]).noise_scale == 0.2


def test_every_model_field_has_a_flag_and_the_architecture_fills_the_rest():
    help_text = get_args_parser().format_help()
    for f in fields(ModelConfig):
        spellings = f.metadata["flags"] or (f"--{f.name}",)
        assert all(s in help_text for s in spellings), f.name
    assert "--debug_step_delay" not in help_text
    args = get_args_parser().parse_args(["--data_path", "v", "--model", "rsp_vit_base_patch16", "--decoder_depth", "2"])
    cfg = config_from_args(args)
    assert (cfg.embed_dim, cfg.num_heads, cfg.decoder_depth, cfg.decoder_embed_dim) == (768, 12, 2, 512)
    with pytest.raises(SystemExit):
        get_args_parser().parse_args(["--data_path", "v", "--latent", "discrete"])


@pytest.mark.parametrize("native", [True, False], ids=["amx", "avx2-only"])
def test_auto_precision_on_cpu_follows_native_bf16(native, monkeypatch):
    monkeypatch.setattr(runtime, "cpu_has_native_bf16", lambda: native)
    cpu = torch.device("cpu")
    assert runtime.training_precision("auto", cpu) == ("bf16" if native else "fp32")
    assert runtime.training_precision("fp32", cpu) == "fp32"
    assert runtime.training_precision("bf16", cpu) == "bf16"
    with pytest.raises(ValueError, match="fp16 needs a GPU"):
        runtime.training_precision("fp16", cpu)


def test_a_run_records_the_precision_auto_resolved_to(small_clips, tmp_path, monkeypatch):
    from _training_helpers import TINY_FLAGS

    from training.pretrain import main

    monkeypatch.setattr(runtime, "cpu_has_native_bf16", lambda: False)  # an AVX2 machine: never emulated bf16
    flags = [f for f in TINY_FLAGS if f not in ("--precision", "fp32")]
    out = tmp_path / "run"
    final = main([*flags, "--data_path", str(small_clips), "--output_dir", str(out), "--batch_size", "2",
                  "--max_steps", "1", "--vis_every", "0"])  # fmt: skip
    state = torch.load(final["checkpoint"], weights_only=True)
    assert state["args"]["precision"] == "auto" and state["precision"] == "fp32"
    assert state["args"]["data_path"] == str(small_clips.resolve())
