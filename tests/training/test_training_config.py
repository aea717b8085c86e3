"""Command line and config files: the authors' flags verbatim, every flag from TrainConfig, precision 'auto'."""

from __future__ import annotations

import json

import pytest
import torch

import training.precision as precision
from training.config import DataConfig, ModelConfig, TrainConfig, config_fields, flags_of
from training.pretrain import get_args_parser, parse_config


def config_of(argv: list[str]) -> TrainConfig:
    return parse_config(argv)[0]


# The authors' README command (huiwon-jang/RSP, "Pre-training RSP on Kinetics-400"), placeholders filled in.
AUTHORS_README = (
    "--batch_size 48 --accum_iter 4 --model rsp_vit_small_patch16 --epochs 400 --warmup_epochs 40 "
    "--data_path /data/kinetics400 --log_dir out --output_dir out --norm_pix_loss --repeated_sampling 2"
).split()


def test_the_authors_readme_command_gives_the_paper_recipe():
    cfg = config_of(AUTHORS_README)
    optim, data = cfg.optim, cfg.data
    assert (optim.batch_size, optim.accum_iter, optim.epochs, optim.warmup_epochs) == (48, 4, 400, 40)
    assert data.repeated_sampling == 2 and optim.blr == 1.5e-4 and optim.weight_decay == 0.05
    assert data.data_path == "/data/kinetics400" and data.pin_mem and data.prefetch_factor == 2
    assert (cfg.run.output_dir, cfg.run.log_dir) == ("out", "out")
    assert cfg.model == ModelConfig(norm_pix_loss=True)  # the paper's recipe, every field


def test_the_authors_hyphenated_flags_and_defaults_are_accepted():
    argv = ["--data_path", "v", "--noise-scale", "0.1", "--kl-scale", "0.001", "--kl-balance", "0.3",
            "--kl-freebit", "0.2", "--no_pin_mem", "--prefetch_factor", "4", "--stoch", "16", "--discrete", "8",
            "--mask_ratio", "0.9", "--local_rank", "0", "--world_size", "8", "--dist_url", "env://"]  # fmt: skip
    cfg = config_of(argv)
    model = cfg.model
    assert (model.noise_scale, model.kl_scale, model.kl_balance, model.kl_freebit) == (0.1, 0.001, 0.3, 0.2)
    assert (model.stoch, model.discrete, model.mask_ratio) == (16, 8, 0.9)
    assert not cfg.data.pin_mem and cfg.data.prefetch_factor == 4
    # The authors' parser leaves --norm_pix_loss off unless it is given.
    assert config_of(["--data_path", "v"]).model.norm_pix_loss is False
    assert config_of(["--data_path", "v"]) == TrainConfig(data=DataConfig(data_path="v"))
    assert config_of(["--data_path", "v", "--noise_scale", "0.2"]).model.noise_scale == 0.2


def test_every_config_field_has_a_flag_and_the_architecture_fills_the_rest():
    help_text = get_args_parser().format_help()
    for section, f in config_fields():
        assert all(s in help_text for s in flags_of(f)), f"{section}.{f.name}"
        # Each flag sets its field: the parser's destinations are exactly the config's fields.
        action = next(a for a in get_args_parser()._actions if a.dest == f"{section}.{f.name}")
        assert action.option_strings[0] == flags_of(f)[0]
    assert len({f.name for _, f in config_fields()}) == len(config_fields())  # one field per flag name
    assert "--debug_step_delay" not in help_text
    cfg = config_of(["--data_path", "v", "--model", "rsp_vit_base_patch16", "--decoder_depth", "2"]).model
    assert (cfg.embed_dim, cfg.num_heads, cfg.decoder_depth, cfg.decoder_embed_dim) == (768, 12, 2, 512)
    with pytest.raises(SystemExit):
        get_args_parser().parse_args(["--data_path", "v", "--latent", "discrete"])


@pytest.mark.parametrize("native", [True, False], ids=["amx", "avx2-only"])
def test_auto_precision_on_cpu_follows_native_bf16(native, monkeypatch):
    monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda: native)
    cpu = torch.device("cpu")
    assert precision.training_precision("auto", cpu) == ("bf16" if native else "fp32")
    assert precision.training_precision("fp32", cpu) == "fp32"
    assert precision.training_precision("bf16", cpu) == "bf16"
    with pytest.raises(ValueError, match="fp16 needs a GPU"):
        precision.training_precision("fp16", cpu)


def test_a_run_records_the_precision_auto_resolved_to(small_clips, tmp_path, monkeypatch):
    from _training_helpers import TINY_FLAGS

    from training.pretrain import main

    monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda: False)  # an AVX2 machine: never emulated bf16
    flags = [f for f in TINY_FLAGS if f not in ("--precision", "fp32")]
    out = tmp_path / "run"
    final = main([*flags, "--data_path", str(small_clips), "--output_dir", str(out), "--batch_size", "2",
                  "--max_steps", "1", "--vis_every", "0"])  # fmt: skip
    state = torch.load(final["checkpoint"], weights_only=True)
    assert state["config"]["run"]["precision"] == "auto" and state["precision"] == "fp32"
    assert state["config"]["data"]["data_path"] == str(small_clips.resolve())
    # The checkpoint's config is the run's: resolved, and read back whole.
    argv = [*flags, "--data_path", str(small_clips), "--output_dir", str(out), "--batch_size", "2",
            "--max_steps", "1", "--vis_every", "0"]  # fmt: skip
    saved = TrainConfig.from_dict(state["config"])
    assert saved == config_of(argv).replace("data", data_path=str(small_clips.resolve()))
    # ... and a --config file of it gives it back.
    (tmp_path / "saved.json").write_text(json.dumps(state["config"]))
    assert config_of(["--config", str(tmp_path / "saved.json")]) == saved


ARGV = ["--data_path", "clips", "--model", "rsp_vit_tiny_patch16", "--depth", "2", "--batch_size", "8",
        "--lr", "1e-3", "--no_pin_mem", "--latent", "gaussian", "--max_steps", "100"]  # fmt: skip


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_a_config_file_round_trips_and_the_flags_given_override_it(suffix, tmp_path, capsys):
    cfg = config_of(ARGV)
    assert (cfg.model.depth, cfg.model.embed_dim, cfg.optim.lr, cfg.data.pin_mem) == (2, 192, 1e-3, False)
    # --print-config prints what --config reads (JSON is YAML too).
    assert parse_config([*ARGV, "--print-config"])[1]
    from training.pretrain import main

    main([*ARGV, "--print-config"])
    path = tmp_path / f"run{suffix}"
    path.write_text(capsys.readouterr().out)
    assert config_of(["--config", str(path)]) == cfg
    overridden = config_of(["--config", str(path), "--batch_size", "3", "--pin_mem", "--depth", "4"])
    assert overridden == cfg.replace("optim", batch_size=3).replace("data", pin_mem=True).replace("model", depth=4)
    # A partial file: the rest are the defaults, the model's sizes its architecture's.
    path.write_text('{"model": {"arch": "rsp_vit_base_patch16"}, "optim": {"blr": 1}}')
    partial = config_of(["--config", str(path)])
    assert (partial.model.embed_dim, partial.model.num_heads, partial.optim.blr) == (768, 12, 1.0)
    assert partial.run == TrainConfig().run


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"optim": {"batch_sise": 8}}', "unknown optim config fields ['batch_sise']"),
        ('{"optimizer": {}}', "unknown config sections ['optimizer']"),
        ('{"optim": {"batch_size": "8"}}', "--batch_size (optim.batch_size) must be of type int, got '8'"),
        ('{"optim": {"accum_iter": 0}}', "--accum_iter (optim.accum_iter) must be >= 1, got 0"),
        ("[1, 2]", "must map the sections model, data, optim, run to their fields"),
        ('{"optim": 3}', "must map the sections"),
        ("{not json", "is not valid JSON"),
    ],
)
def test_a_bad_config_file_is_one_line_naming_the_field(text, message, tmp_path, capsys):
    from training.pretrain import cli

    path = tmp_path / "bad.json"
    path.write_text(text)
    assert cli(["--config", str(path), "--data_path", "v", "--device", "cpu"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pretrain.py: error: ") and message in err[0], err
