"""RSP's terms, each against an independent computation on tiny shapes (paper section 3, docs/method.md)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rsp_zoo.hub._convert import encoder_state_dict
from rsp_zoo.hub._pos_embed import sincos_2d
from training.config import ModelConfig, model_config
from training.model import (
    RSP,
    Draws,
    adamw,
    from_release_state_dict,
    fused_attention_pays,
    param_groups,
    release_state_dict,
)
from training.objectives import (
    kl_balanced,
    norm_pix_target,
    patchify,
    random_masking,
    restore_order,
    straight_through_onehot,
    unpatchify,
)
from training.schedule import lr_at


def tiny(**overrides) -> ModelConfig:
    # The paper's recipe (per-patch normalised targets, which the authors' command turns on) at a tiny size.
    base = dict(img_size=32, patch_size=8, embed_dim=16, depth=1, num_heads=2, decoder_embed_dim=16,
                decoder_depth=1, decoder_num_heads=2, stoch=3, discrete=4, norm_pix_loss=True)  # fmt: skip
    return model_config("rsp_vit_tiny_patch16", **{**base, **overrides})


def _softmax(a: np.ndarray) -> np.ndarray:
    e = np.exp(a - a.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def _kl_np(q_logits: np.ndarray, p_logits: np.ndarray) -> float:
    q, p = _softmax(q_logits), _softmax(p_logits)
    return float((q * (np.log(q) - np.log(p))).sum(axis=(-1, -2)).mean())


def _norm_pix_np(img: np.ndarray, p: int) -> np.ndarray:
    """Loops over patches: pixels in (row, col, channel) order, minus mean over sqrt(unbiased var + 1e-6)."""
    b, c, h, w = img.shape
    out = []
    for n in range(b):
        patches = []
        for i in range(h // p):
            for j in range(w // p):
                block = img[n, :, i * p : (i + 1) * p, j * p : (j + 1) * p].transpose(1, 2, 0).reshape(-1)
                patches.append((block - block.mean()) / np.sqrt(block.var(ddof=1) + 1e-6))
        out.append(patches)
    return np.asarray(out)


def test_norm_pix_target_matches_loops_and_patchify_inverts():
    img = torch.randn(2, 3, 8, 12, dtype=torch.float64)
    got = norm_pix_target(img, 4).numpy()
    np.testing.assert_allclose(got, _norm_pix_np(img.numpy(), 4), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(unpatchify(patchify(img, 4), 4, 2, 3), img)
    assert torch.equal(norm_pix_target(img, 4, normalize=False), patchify(img.float(), 4))


def test_kl_balanced_with_free_bits_on_known_logits():
    post = torch.tensor([[[2.0, 0.0, -1.0], [0.5, 0.5, 0.0]], [[0.0, 1.0, 0.0], [-2.0, 1.0, 3.0]]], requires_grad=True)
    prior = torch.tensor([[[0.0, 0.0, 0.0], [1.0, -1.0, 0.0]], [[1.0, 0.0, 2.0], [0.0, 0.0, 1.0]]], requires_grad=True)
    kl_loss, kl_value = kl_balanced(post, prior, balance=0.2, free_bits=0.1)
    expected = _kl_np(post.detach().numpy(), prior.detach().numpy())
    assert kl_value.item() == pytest.approx(expected, rel=1e-5)
    assert kl_loss.item() == pytest.approx(max(expected, 0.1), rel=1e-5)
    kl_loss.backward()
    # Balancing: the prior gets 0.8 of the plain KL's gradient, the posterior 0.2.
    p2, q2 = prior.detach().clone().requires_grad_(), post.detach().clone().requires_grad_()
    plain = (F.softmax(q2, -1) * (F.log_softmax(q2, -1) - F.log_softmax(p2, -1))).sum((-1, -2)).mean()
    plain.backward()
    torch.testing.assert_close(prior.grad, 0.8 * p2.grad)
    torch.testing.assert_close(post.grad, 0.2 * q2.grad)


def test_free_bits_floor_stops_the_gradient():
    post = torch.zeros(2, 3, 4, requires_grad=True)
    prior = (0.01 * torch.randn(2, 3, 4)).requires_grad_()
    kl_loss, kl_value = kl_balanced(post, prior, free_bits=0.1)
    assert kl_value.item() < 0.1 and kl_loss.item() == pytest.approx(0.1)
    kl_loss.backward()
    assert post.grad.abs().max() == 0 and prior.grad.abs().max() == 0


def test_straight_through_value_is_one_hot_and_gradient_is_softmax():
    logits = torch.randn(2, 3, 5, requires_grad=True)
    index = torch.tensor([[0, 4, 2], [1, 1, 3]])
    weights = torch.randn(2, 3, 5)
    z = straight_through_onehot(logits, index)
    torch.testing.assert_close(z.detach(), F.one_hot(index, 5).float())
    (z * weights).sum().backward()
    ref = logits.detach().clone().requires_grad_()
    (ref.softmax(-1) * weights).sum().backward()
    torch.testing.assert_close(logits.grad, ref.grad)
    drawn = straight_through_onehot(torch.randn(4, 3, 5))
    torch.testing.assert_close(drawn.detach().sum(-1), torch.ones(4, 3))
    assert set(drawn.detach().round().unique().tolist()) == {0.0, 1.0}


def test_masking_keeps_the_smallest_noise_and_restore_puts_tokens_back_in_order():
    b, n, d = 2, 8, 3
    tokens = torch.arange(b * n * d, dtype=torch.float32).reshape(b, n, d)
    noise = torch.rand(b, n)
    kept, mask, ids_restore = random_masking(tokens, 0.75, noise)
    n_keep = int(n * 0.25)
    for i in range(b):
        keep = set(np.argsort(noise[i].numpy())[:n_keep].tolist())
        assert set(kept[i, :, 0].div(d).long().remainder(n).tolist()) == keep
        assert mask[i].tolist() == [0.0 if j in keep else 1.0 for j in range(n)]
    cls = torch.full((b, 1, d), -1.0)
    mask_token = torch.full((1, 1, d), -7.0)
    restored = restore_order(torch.cat([cls, kept], 1), mask_token, ids_restore)
    assert restored.shape == (b, 1 + n, d)
    assert torch.equal(restored[:, 0], cls[:, 0])
    for i in range(b):
        for j in range(n):
            expected = mask_token[0, 0] if mask[i, j] else tokens[i, j]
            assert torch.equal(restored[i, 1 + j], expected)


def test_decoder_context_layout():
    torch.manual_seed(0)
    model = RSP(tiny()).eval()
    h_t, z = torch.randn(2, 17, 16), torch.randn(2, 12)
    ctx = model.future_context(h_t, z)
    assert ctx.shape == (2, 2 + 16, 16)  # [z token; h_t's 1 + N tokens]
    torch.testing.assert_close(ctx[:, 0], model.decoder_embed_stoch(z))
    torch.testing.assert_close(ctx[:, 1:], model.decoder_embed_deter(h_t) + model.decoder_pos_embed)
    channel = RSP(tiny(latent_concat="channel")).eval()
    ctx = channel.future_context(h_t, z)
    assert ctx.shape == (2, 17, 16)
    expected = channel.decoder_embed_deter(torch.cat([h_t, z[:, None].expand(-1, 17, -1)], -1))
    torch.testing.assert_close(ctx, expected + channel.decoder_pos_embed)
    assert RSP(tiny(latent="none")).future_context(h_t, None).shape == (2, 17, 16)
    q = model.queries(2)
    torch.testing.assert_close(q, model.mask_token.expand(2, 17, 16) + model.decoder_pos_embed)


def test_encoder_is_timm_vit_with_frozen_mae_layout_positions():
    torch.manual_seed(0)
    model = RSP(tiny())
    x = torch.randn(2, 3, 32, 32)
    torch.testing.assert_close(model.encode(x)[0], model.encoder.forward_features(x))
    assert not model.encoder.pos_embed.requires_grad
    torch.testing.assert_close(model.encoder.pos_embed.detach(), sincos_2d(16, 4, 4))
    torch.testing.assert_close(model.decoder_pos_embed, sincos_2d(16, 4, 4))
    groups = param_groups(model, 0.05)
    no_decay = {id(p) for p in groups[0]["params"]}
    named = dict(model.named_parameters())
    assert id(named["encoder.blocks.0.norm1.weight"]) in no_decay
    assert id(named["encoder.blocks.0.attn.qkv.bias"]) in no_decay
    assert id(named["encoder.blocks.0.attn.qkv.weight"]) not in no_decay
    assert all(p is not model.encoder.pos_embed for g in groups for p in g["params"])


def test_the_fused_adamw_makes_the_release_optimizers_update():
    # The trainer's fused kernel is a speed choice: three steps agree with torch's default AdamW.
    torch.manual_seed(0)
    models = [RSP(tiny()) for _ in range(2)]
    models[1].load_state_dict(models[0].state_dict())
    start = models[0].mask_token.detach().clone()
    optimizers = [adamw(models[0], 1e-3, 0.05), adamw(models[1], 1e-3, 0.05, fused=False)]
    assert optimizers[0].defaults["fused"] and optimizers[0].defaults["betas"] == (0.9, 0.95)
    for _ in range(3):
        grads = {name: torch.randn_like(p) for name, p in models[0].named_parameters()}
        for model, opt in zip(models, optimizers, strict=True):
            for name, p in model.named_parameters():
                p.grad = grads[name].clone()
            opt.step()
    for (name, fused), default in zip(models[0].state_dict().items(), models[1].state_dict().values(), strict=True):
        torch.testing.assert_close(fused, default, rtol=1e-5, atol=1e-6, msg=name)
    assert (models[0].mask_token - start).abs().mean() > 1e-4  # the steps moved the weights (100x the tolerance)


def test_losses_match_a_hand_computation():
    torch.manual_seed(0)
    cfg = tiny()
    model = RSP(cfg).eval()
    b, n = 2, cfg.num_patches
    x_t, x_tk = torch.randn(b, 3, 32, 32), torch.randn(b, 3, 32, 32)
    draws = Draws(
        perturb_eps=torch.randn(b, 3, 32, 32),
        post_index=torch.tensor([[0, 1, 2], [3, 3, 0]]),
        prior_index=torch.tensor([[1, 1, 1], [2, 0, 3]]),
        mask_noise=torch.rand(b, n),
    )
    out = model(x_t, x_tk, draws)
    pred_prior, loss_prior = model.decode_prior(out, draws.prior_index)

    target = _norm_pix_np(x_tk.numpy(), 8)
    pred_post, pred_mae = out.pred_post.detach().numpy(), out.pred_mae.detach().numpy()
    loss_post = ((pred_post - target) ** 2).mean()
    keep = np.argsort(draws.mask_noise.numpy(), axis=1)[:, : int(n * 0.25)]
    masked = np.ones((b, n))
    np.put_along_axis(masked, keep, 0.0, axis=1)
    mae = (((pred_mae - target) ** 2).mean(-1) * masked).sum() / masked.sum()
    kl = _kl_np(out.post_logits.detach().reshape(b, 3, 4).numpy(), out.prior_logits.detach().reshape(b, 3, 4).numpy())
    assert out.loss_post.item() == pytest.approx(loss_post, rel=1e-5)
    assert out.mae_loss.item() == pytest.approx(mae, rel=1e-5)
    assert out.kl_value.item() == pytest.approx(kl, rel=1e-5)
    assert out.kl_loss.item() == pytest.approx(max(kl, 0.1), rel=1e-5)
    assert out.loss.item() == pytest.approx(loss_post + 0.01 * max(kl, 0.1) + mae, rel=1e-5)
    assert loss_prior.item() == pytest.approx(((pred_prior.numpy() - target) ** 2).mean(), rel=1e-5)

    # What the parts were computed from: the noisy future for the posterior, the given one-hots.
    with torch.no_grad():
        h_t = model.encoder.forward_features(x_t)
        h_noisy = model.encoder.forward_features(x_tk + 0.5 * draws.perturb_eps)
        torch.testing.assert_close(out.post_logits, model.to_posterior(torch.cat([h_t[:, 0], h_noisy[:, 0]], -1)))
        torch.testing.assert_close(out.prior_logits, model.to_prior(h_t[:, 0]))
        z_post = F.one_hot(draws.post_index, 4).float().flatten(1)
        torch.testing.assert_close(out.pred_post, model.decode_future(h_t, z_post))
        z_prior = F.one_hot(draws.prior_index, 4).float().flatten(1)
        torch.testing.assert_close(pred_prior, model.decode_future(h_t, z_prior))
    # The same draws replay exactly.
    again = model(x_t, x_tk, draws)
    assert again.parts() == out.parts()
    assert model.decode_prior(again, draws.prior_index)[1] == loss_prior


def test_speed_switches_do_not_change_the_maths():
    torch.manual_seed(0)
    fast = RSP(tiny())
    slow = RSP(tiny(fused_attn=False, batched_encoder=False))
    slow.load_state_dict(fast.state_dict())
    x_t, x_tk = torch.randn(2, 3, 32, 32), torch.randn(2, 3, 32, 32)
    index = torch.randint(0, 4, (2, 3))
    draws = Draws(torch.randn(2, 3, 32, 32), index, index.flip(0), torch.rand(2, 16))
    out_fast, out_slow = fast(x_t, x_tk, draws), slow(x_t, x_tk, draws)
    assert out_fast.parts() == pytest.approx(out_slow.parts(), rel=1e-5)
    prior_fast, prior_slow = fast.decode_prior(out_fast, index), slow.decode_prior(out_slow, index)
    assert prior_fast[1].item() == pytest.approx(prior_slow[1].item(), rel=1e-5)


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"latent": "none"},
        {"latent": "gaussian"},
        {"mae": False},
        {"mae_decoder": "separate"},
        {"mae_projection": "same"},
        {"latent_concat": "channel"},
        {"future_mask_ratio": 0.75},
        {"noise_scale": 0.0, "kl_scale": 0.1},
        {"norm_pix_loss": False},
    ],
    ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "paper",
)
def test_every_ablation_trains_all_its_parameters(overrides):
    torch.manual_seed(0)
    model = RSP(tiny(**overrides))
    out = model(torch.randn(2, 3, 32, 32), torch.randn(2, 3, 32, 32))
    assert torch.isfinite(out.loss)
    prior = model.decode_prior(out)
    assert (prior is None) == (overrides.get("latent") == "none")
    assert prior is None or torch.isfinite(prior[1])
    out.loss.backward()
    # Every trainable parameter gets a gradient: DDP (without find_unused_parameters) needs it.
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing


def test_config_rejects_bad_values_with_the_fix():
    with pytest.raises(ValueError, match=r"--latent \(model\.latent\) must be one of"):
        tiny(latent="discrete")
    with pytest.raises(ValueError, match="multiple of patch_size"):
        tiny(img_size=30)
    with pytest.raises(ValueError, match="unknown architecture"):
        model_config("rsp_vit_huge")
    with pytest.raises(ValueError, match="mae_projection='same'"):
        tiny(latent_concat="channel", mae_projection="same")


def test_release_layout_and_the_encoder_keys_load_into_the_zoo_architecture():
    from rsp_zoo.hub._factory import create_encoder

    torch.manual_seed(0)
    model = RSP(tiny(mae_decoder="separate"))
    state = release_state_dict(model)
    assert {"cls_token", "pos_embed", "patch_embed.proj.weight", "norm.weight", "mask_token"} <= set(state)
    assert "decoder_blocks.0.cattn.q.weight" in state and "decoder_pred.weight" in state
    assert "mae_decoder_blocks.0.attn.qkv.weight" in state and "to_posterior.0.weight" in state
    twin = RSP(tiny(mae_decoder="separate"))
    twin.load_state_dict(from_release_state_dict(twin, state))
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), twin.state_dict().values(), strict=True))
    kwargs = {"img_size": 32, "patch_size": 8, "embed_dim": 16, "depth": 1, "num_heads": 2}
    entry = {"architecture": "vit_tiny_patch16_224", "name": "t", "input_size": [3, 32, 32], "mean": [0.5] * 3,
             "std": [0.5] * 3, "interpolation": "bicubic", "crop_pct": 0.875, "crop_mode": "center",
             "license": "MIT", "model_kwargs": kwargs}  # fmt: skip
    vit = create_encoder(entry)
    vit.load_state_dict(encoder_state_dict(state), strict=True)
    with pytest.raises(ValueError, match="does not fit this model"):
        RSP(tiny()).load_state_dict(from_release_state_dict(RSP(tiny()), state))


def test_lr_schedule_warms_up_linearly_then_follows_a_half_cosine():
    assert lr_at(0, 100, 10, 1.0) == 0.0
    assert lr_at(5, 100, 10, 1.0) == pytest.approx(0.5)
    assert lr_at(10, 100, 10, 1.0) == pytest.approx(1.0)
    assert lr_at(55, 100, 10, 1.0) == pytest.approx(0.5)
    assert lr_at(100, 100, 10, 1.0, min_lr=0.1) == pytest.approx(0.1)


def test_attention_is_explicit_only_for_cpu_bf16_training():
    assert not fused_attention_pays(torch.device("cpu"), "bf16")  # CPU flash-attention backward is slow in bf16
    assert fused_attention_pays(torch.device("cpu"), "fp32")
    assert fused_attention_pays(torch.device("cuda"), "bf16")


def test_switching_attention_keeps_the_loss_and_the_gradients():
    torch.manual_seed(0)
    model = RSP(tiny())
    x_t, x_tk = torch.randn(2, 3, 32, 32), torch.randn(2, 3, 32, 32)
    draws = Draws(torch.randn(2, 3, 32, 32), torch.randint(0, 4, (2, 3)), None, torch.rand(2, 16))

    def loss_and_grad():
        model.zero_grad()
        loss = model(x_t, x_tk, draws).loss
        loss.backward()
        return loss.detach(), model.encoder.blocks[0].attn.qkv.weight.grad.clone()

    fused = loss_and_grad()
    model.set_fused_attention(False)
    assert not model.encoder.blocks[0].attn.fused_attn and not model.decoder.blocks[0].cattn.fused
    explicit = loss_and_grad()
    torch.testing.assert_close(explicit[0], fused[0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(explicit[1], fused[1], rtol=1e-4, atol=1e-6)
