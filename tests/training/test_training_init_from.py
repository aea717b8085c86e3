"""``--init_from``: a new run from a zoo model, an authors' release, a trainer checkpoint or a training-state asset."""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
from pathlib import Path

import pytest
import torch
from _training_helpers import REPO, TINY_FLAGS
from safetensors.torch import load_file

import training.loop
from training.checkpoint import checkpoint_path, load_checkpoint, save_checkpoint
from training.config import TrainConfig, model_config
from training.export import main as export_main
from training.init_from import init_model
from training.model import RSP, from_release_state_dict, release_state_dict
from training.pretrain import cli
from training.state_asset import FORMAT, record_path

# TINY_FLAGS's model as a config (the release test gives the decoder the authors' 16 heads).
TINY = {"img_size": 64, "depth": 2, "decoder_embed_dim": 64, "decoder_depth": 1, "decoder_num_heads": 2,
        "norm_pix_loss": True}  # fmt: skip
FIXED_TABLES = ("encoder.pos_embed", "decoder_pos_embed")


def _flags(clips: Path, out: Path, *extra: str) -> list[str]:
    return [*TINY_FLAGS, "--data_path", str(clips), "--output_dir", str(out), "--batch_size", "2", "--lr", "1e-3",
            "--warmup_steps", "1", "--log_every", "1", "--vis_every", "0", "--save_every", "1", "--keep_last", "0",
            *extra]  # fmt: skip


def _records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def source_run(small_clips, tmp_path_factory) -> Path:
    """A tiny model trained 3 steps: its last checkpoint."""
    out = tmp_path_factory.mktemp("source")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert cli(_flags(small_clips, out, "--max_steps", "3")) == 0
    finally:
        torch.set_num_threads(threads)
    return checkpoint_path(out, 3)


@pytest.fixture
def first_batch(monkeypatch) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """The first micro-batch a run trains on and the generator state its forward draws from."""
    seen: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    real = training.loop.Trainer.micro_step

    def spy(self, src: torch.Tensor, tgt: torch.Tensor, log_step: bool) -> None:
        if not seen:
            seen.append((src.clone(), tgt.clone(), torch.get_rng_state()))
        real(self, src, tgt, log_step)

    monkeypatch.setattr(training.loop.Trainer, "micro_step", spy)
    return seen


def _loss_on(weights: dict[str, torch.Tensor] | None, batch: tuple[torch.Tensor, ...]) -> float:
    """The tiny model's training loss on ``batch`` with its draws, from release-layout weights (None: a fresh init)."""
    model = RSP(model_config("rsp_vit_tiny_patch16", **TINY))
    if weights is not None:
        model.load_state_dict(from_release_state_dict(model, {k: v.float() for k, v in weights.items()}))
    src, tgt, rng = batch
    torch.set_rng_state(rng)
    with torch.no_grad():
        return float(model.train()(src.flatten(0, 1), tgt.flatten(0, 1)).loss)


def _continue(clips: Path, out: Path, spec: Path, caplog) -> dict:
    """One step from ``spec``; returns its first logged record after checking the report and the fresh start."""
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="rsp.train"):
        assert cli(_flags(clips, out, "--max_steps", "1", "--init_from", str(spec), "--seed", "1")) == 0
    reported = [r.getMessage() for r in caplog.records if r.getMessage().startswith("--init_from")]
    assert reported == [f"--init_from {spec}: {part} loaded" for part in ("encoder", "decoder", "posterior", "prior")]
    state = load_checkpoint(checkpoint_path(out, 1))  # a new step count, schedule and optimiser
    assert state["step"] == 1 and state["total_steps"] == 1 and state["init"]["spec"] == str(spec)
    assert {int(s["step"]) for s in state["optimizer"]["state"].values()} == {1}
    return next(r for r in _records(out) if r.get("step") == 1 and "loss" in r)


def test_a_run_from_a_trainer_checkpoint_starts_at_the_loss_the_source_reached(
    small_clips, tmp_path, source_run, first_batch, caplog
):
    first = _continue(small_clips, tmp_path / "next", source_run, caplog)
    source = load_checkpoint(source_run)["model"]
    reached = _loss_on(source, first_batch[0])
    assert first["loss"] == pytest.approx(reached, rel=1e-5, abs=1e-6)
    fresh = _loss_on(None, first_batch[0])
    assert abs(fresh - reached) > 1e-3 * abs(reached), (fresh, reached)  # not the fresh model's
    # Resumed without --init_from, the run goes on and its checkpoints still say what it started from.
    assert cli(_flags(small_clips, tmp_path / "next", "--max_steps", "2", "--seed", "1", "--resume", "auto")) == 0
    later, earlier = (load_checkpoint(checkpoint_path(tmp_path / "next", n)) for n in (2, 1))
    assert later["step"] == 2 and later["init"] == earlier["init"]


def test_the_state_asset_keeps_every_part_in_float16_and_a_run_from_it_goes_on(
    small_clips, tmp_path, source_run, first_batch, caplog, capsys
):
    asset = tmp_path / "assets" / "tiny.rsp.safetensors"
    export_main([str(source_run), "--state", "--out", str(asset), "--note", "stage one"])
    tensors = load_file(str(asset))
    source = load_checkpoint(source_run)["model"]
    assert set(tensors) == set(source)  # the whole model, release layout: encoder, decoder, posterior, prior
    assert {t.dtype for t in tensors.values()} == {torch.float16}
    record = json.loads(record_path(asset).read_text())
    assert record["sha256"] == hashlib.sha256(asset.read_bytes()).hexdigest() and record["format"] == FORMAT
    assert [s["steps"] for s in record["stages"]] == [3] and record["stages"][0]["note"] == "stage one"
    with pytest.raises(FileExistsError):
        export_main([str(source_run), "--state", "--out", str(asset)])
    # A run from the asset starts at the loss the stored (float16) weights give, near the source's.
    first = _continue(small_clips, tmp_path / "next", asset, caplog)
    assert first["loss"] == pytest.approx(_loss_on(tensors, first_batch[0]), rel=1e-5, abs=1e-6)
    assert first["loss"] == pytest.approx(_loss_on(source, first_batch[0]), rel=2e-2)
    # Its export with --overwrite replaces the asset and appends its stage to the log it carried.
    export_main([str(checkpoint_path(tmp_path / "next", 1)), "--state", "--out", str(asset), "--overwrite"])
    record = json.loads(record_path(asset).read_text())
    assert [(s["steps"], s["init_from"]) for s in record["stages"]] == [(3, None), (1, str(asset))]
    assert record["stages"][1]["init_parts"]["prior"] == "loaded"
    # An asset that its record no longer describes is refused.
    record_path(asset).write_text(json.dumps({**record, "sha256": "0" * 64}))
    capsys.readouterr()
    assert cli(_flags(small_clips, tmp_path / "third", "--max_steps", "1", "--init_from", str(asset))) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "one was replaced without the other" in err[0], err


def _authors_release(path: Path, *, dim: int = 192, depth: int = 2, patch: int = 16, img: int = 64) -> dict:
    """A release file as the authors' ``models_rsp.RSP`` and ``main_pretrain_rsp.py`` save it: their key names and
    shapes (a 64-wide decoder of 1 block here), optimiser state, epoch, scaler and an ``argparse.Namespace``."""
    dec, z, tokens, hidden = 64, 32 * 32, (img // patch) ** 2 + 1, 4 * dim
    shapes = {"cls_token": (1, 1, dim), "pos_embed": (1, tokens, dim), "norm.weight": (dim,), "norm.bias": (dim,),
              "patch_embed.proj.weight": (dim, 3, patch, patch), "patch_embed.proj.bias": (dim,)}  # fmt: skip
    linears = {"to_posterior.0": (2 * dim, 2 * dim), "to_posterior.2": (z, 2 * dim), "to_prior.0": (2 * dim, dim),
               "to_prior.2": (z, 2 * dim), "decoder_embed_mae": (dec, dim), "decoder_embed_deter": (dec, dim),
               "decoder_embed_stoch": (dec, z), "decoder_pred": (patch * patch * 3, dec)}  # fmt: skip
    norms = ["decoder_norm"]
    for i in range(depth):
        b = f"blocks.{i}."
        linears |= {b + "attn.qkv": (3 * dim, dim), b + "attn.proj": (dim, dim), b + "mlp.fc1": (hidden, dim),
                    b + "mlp.fc2": (dim, hidden)}  # fmt: skip
        norms += [b + "norm1", b + "norm2"]
    b = "decoder_blocks.0."  # CSABlock: cross-attention, self-attention, MLP
    linears |= {b + "cattn.q": (dec, dec), b + "cattn.kv": (2 * dec, dec), b + "cattn.proj": (dec, dec),
                b + "attn.qkv": (3 * dec, dec), b + "attn.proj": (dec, dec), b + "mlp2.fc1": (4 * dec, dec),
                b + "mlp2.fc2": (dec, 4 * dec)}  # fmt: skip
    norms += [b + n for n in ("norm1", "norm_kv1", "norm3", "norm4")]
    for name, (out, *_) in linears.items():
        shapes |= {f"{name}.weight": linears[name], f"{name}.bias": (out,)}
    shapes |= {f"{n}.{p}": (dec if n.startswith("decoder") else dim,) for n in norms for p in ("weight", "bias")}
    shapes |= {"mask_token": (1, 1, dec), "decoder_pos_embed": (1, tokens, dec)}
    g = torch.Generator().manual_seed(0)
    model = {k: torch.randn(s, generator=g) for k, s in shapes.items()}
    args = argparse.Namespace(model="rsp_vit_tiny_patch16", stoch=32, discrete=32, input_size=img, batch_size=48)
    torch.save({"model": model, "optimizer": {"state": {}, "param_groups": []}, "epoch": 399,
                "scaler": {"scale": 65536.0}, "args": args}, path)  # fmt: skip
    return model


@pytest.mark.parametrize("img_size", [64, 32])
def test_an_authors_release_loads_every_part_at_any_image_size(tmp_path, caplog, img_size):
    path = tmp_path / "rsp_release.pth"
    release = _authors_release(path)
    model = RSP(model_config("rsp_vit_tiny_patch16", **{**TINY, "img_size": img_size, "decoder_num_heads": 16}))
    fresh = {k: v.clone() for k, v in model.state_dict().items()}
    with caplog.at_level(logging.INFO, logger="rsp.train"):
        init = init_model(model, str(path))
    assert init["parts"] == dict.fromkeys(("encoder", "decoder", "posterior", "prior"), "loaded")
    assert len([r for r in caplog.records if r.getMessage().startswith("--init_from")]) == 4
    ours = release_state_dict(model)
    assert set(ours) == set(release)  # the trainer's release layout is the authors'
    assert all(torch.equal(ours[k], v) for k, v in release.items() if k not in ("pos_embed", "decoder_pos_embed"))
    assert all(torch.equal(model.state_dict()[k], fresh[k]) for k in FIXED_TABLES)  # recomputed for this size


SHIPPED = REPO / "rsp_zoo" / "weights" / "vit_t16_metaworld.safetensors"


@pytest.mark.parametrize("spec", ["vit_t16_metaworld", str(SHIPPED)])
def test_a_zoo_name_or_an_encoder_file_loads_the_encoder_and_leaves_the_rest_fresh(caplog, spec):
    from rsp_zoo import load

    model = RSP(model_config("rsp_vit_tiny_patch16", **{**TINY, "depth": 6}))  # the shipped model's shapes
    fresh = {k: v.clone() for k, v in model.state_dict().items()}
    with caplog.at_level(logging.INFO, logger="rsp.train"):
        init = init_model(model, spec)
    expected = {"encoder": "loaded", **dict.fromkeys(("decoder", "posterior", "prior"), "freshly initialised")}
    assert init["parts"] == expected and init["sha256"]
    messages = [r.getMessage() for r in caplog.records]
    assert messages == [f"--init_from {spec}: {part} {state}" for part, state in expected.items()]
    shipped = load("vit_t16_metaworld").state_dict()  # at 112 px; this model is 64 px
    encoder = {k.removeprefix("encoder."): v for k, v in model.state_dict().items() if k.startswith("encoder.")}
    assert all(torch.equal(encoder[k], v) for k, v in shipped.items() if k != "pos_embed")
    assert all(torch.equal(v, fresh[k]) for k, v in model.state_dict().items() if not k.startswith("encoder."))


def _source(kind: str, folder: Path) -> str:
    """A source of other shapes than the tiny model's, by kind; other kinds are zoo names."""
    if kind.startswith("release"):
        path = folder / f"{kind}.pth"
        _authors_release(path, patch=8 if kind == "release-patch8" else 16)
        return str(path)
    changes = {"latent": {"stoch": 16}, "wider-decoder": {"decoder_embed_dim": 128}}.get(kind)
    if changes is None:
        return kind
    cfg = model_config("rsp_vit_tiny_patch16", **{**TINY, **changes})
    state = {"model": release_state_dict(RSP(cfg)), "config": TrainConfig(model=cfg).to_dict()}
    return str(save_checkpoint(folder / f"{kind}.pth", state))


@pytest.mark.parametrize(
    "kind, flags, said",
    [
        ("vit_t16_metaworld", [], ["--depth 6 there, 2 here"]),
        ("release", ["--model", "rsp_vit_small_patch16"], ["--embed_dim 192 there, 384 here", "--num_heads 3 there"]),
        ("release-patch8", [], ["--patch_size 8 there, 16 here"]),
        ("latent", [], ["--stoch 16 there, 32 here", "--stoch x --discrete 512 there, 1024 here"]),
        ("wider-decoder", [], ["--decoder_embed_dim 128 there, 64 here"]),
    ],
)
def test_a_source_of_other_shapes_is_one_line_naming_each_field(small_clips, tmp_path, capsys, kind, flags, said):
    spec = _source(kind, tmp_path)
    assert cli(_flags(small_clips, tmp_path / "run", "--max_steps", "1", "--init_from", str(spec), *flags)) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and all(s in err[0] for s in said), err
    assert err[0].startswith(f"pretrain.py: error: --init_from {spec} does not fit this model")


def test_init_from_and_resume_file_together_is_one_line(small_clips, tmp_path, capsys):
    flags = _flags(small_clips, tmp_path / "run", "--init_from", "vit_t16_metaworld", "--resume", str(tmp_path / "c"))
    assert cli(flags) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--init_from and --resume FILE cannot be given together" in err[0], err


def test_init_from_with_resume_auto_starts_once_then_continues(small_clips, source_run, tmp_path, caplog):
    """One command for the start and every restart: the source's weights only while the folder has no checkpoint."""
    run = tmp_path / "run"
    flags = _flags(small_clips, run, "--init_from", str(source_run), "--resume", "auto", "--max_steps", "2")
    with caplog.at_level("INFO"):
        assert cli(flags) == 0
    assert "encoder loaded" in caplog.text and "resumed from" not in caplog.text
    caplog.clear()
    with caplog.at_level("INFO"):
        assert cli([*flags[:-1], "3"]) == 0  # --max_steps 3: one more step from the checkpoint at 2
    assert "resumed from" in caplog.text and "at step 2" in caplog.text and "encoder loaded" not in caplog.text
    assert "applies to a run's start only" in caplog.text


def test_the_state_asset_stays_out_of_the_wheel():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    setuptools = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert setuptools["packages"]["find"]["include"] == ["rsp_zoo*"]  # training/ is no package of the wheel
    assert set(setuptools["package-data"]) == {"rsp_zoo"}


def test_the_committed_training_state_is_whole_and_continues_the_shipped_architecture():
    """The default model's asset (training/assets/) matches its record, loads strictly and logs its stages."""
    from training.state_asset import read_state_asset

    asset = REPO / "training" / "assets" / "vit_t16_metaworld.rsp.safetensors"
    if not asset.exists():
        pytest.skip("no stage has been kept yet")
    state, cfg, stages = read_state_asset(asset)  # refuses an asset its record contradicts
    shipped = load_file(str(REPO / "rsp_zoo" / "weights" / "vit_t16_metaworld.safetensors"))
    assert {k: v.shape for k, v in shipped.items() if k != "pos_embed"} == {
        k: v.shape for k, v in state.items() if k in shipped and k != "pos_embed"
    }, "the asset's encoder is the shipped encoder's architecture (the image size may differ)"
    model = RSP(cfg)
    model.load_state_dict(from_release_state_dict(model, state))  # every part, strictly
    assert all(v.dtype == torch.float16 for v in state.values())
    assert stages and all(s["steps"] > 0 and s["note"] for s in stages), "each stage is logged with its note"
    assert json.loads(record_path(asset).read_text())["stages"] == stages
