"""kNN label propagation: the vectorised mask, top-k with ties, the queue, decoding."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rsp_zoo.eval import labelprop
from rsp_zoo.eval.labelprop import PropagationConfig

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA"))]


@pytest.mark.parametrize("height,width,radius", [(3, 4, 1), (5, 3, 2), (4, 4, 0), (2, 3, 10), (6, 7, 3)])
def test_vectorised_mask_equals_the_four_loop_construction(height, width, radius):
    fast = labelprop.neighbourhood_mask(height, width, radius)
    slow = labelprop.reference_neighbourhood_mask(height, width, radius)
    torch.testing.assert_close(fast, slow, rtol=0, atol=0)


def test_negative_radius_means_no_window():
    assert labelprop.neighbourhood_mask(3, 4, -1).eq(1).all()


def test_presets_are_the_papers_and_overridable():
    assert labelprop.PRESETS["davis"] == PropagationConfig(topk=7, radius=30, queue_size=30, temperature=0.1)
    assert labelprop.PRESETS["vip"] == PropagationConfig(topk=7, radius=5, queue_size=3, temperature=0.1)
    assert labelprop.PRESETS["jhmdb"] == PropagationConfig(topk=10, radius=5, queue_size=30, temperature=0.1)
    cfg = labelprop.get_preset("davis", topk=5, radius=None)
    assert cfg.topk == 5 and cfg.radius == 30
    with pytest.raises(ValueError, match="unknown propagation preset 'kitti'"):
        labelprop.get_preset("kitti")
    with pytest.raises(ValueError, match="unknown propagation option"):
        labelprop.get_preset("vip", k=3)
    with pytest.raises(ValueError, match="topk must be >= 1"):
        PropagationConfig(topk=0)
    with pytest.raises(ValueError, match="temperature"):
        PropagationConfig(temperature=0)


def test_topk_keeps_ties_and_columns_sum_to_one():
    # Three context patches share the target's feature exactly; top-1 keeps all three (a tie).
    feats = torch.eye(4)
    ctx = torch.stack([feats[0], feats[0], feats[0], feats[1]])[None]  # (C=1, N=4, D=4)
    labels = F.one_hot(torch.tensor([0, 1, 2, 3]), 4).float()[None]
    target = torch.stack([feats[0], feats[1], feats[2], feats[3]])
    out = labelprop.propagate_step(target, ctx, labels, PropagationConfig(topk=1))
    torch.testing.assert_close(out[0], torch.tensor([1 / 3, 1 / 3, 1 / 3, 0.0]))
    torch.testing.assert_close(out[1], torch.tensor([0.0, 0.0, 0.0, 1.0]))
    torch.testing.assert_close(out.sum(dim=1), torch.ones(4))  # a convex combination of one-hot labels


def test_topk_weights_follow_exp_cos_over_temperature():
    target = torch.tensor([[1.0, 0.0]])
    ctx = F.normalize(torch.tensor([[[1.0, 0.0], [0.6, 0.8]]]), dim=-1)  # cos 1 and 0.6
    labels = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])
    out = labelprop.propagate_step(target, ctx, labels, PropagationConfig(topk=2, temperature=0.5))
    w1, w2 = np.exp(1 / 0.5), np.exp(0.6 / 0.5)
    torch.testing.assert_close(out[0], torch.tensor([w1 / (w1 + w2), w2 / (w1 + w2)], dtype=torch.float32))


@pytest.mark.parametrize("device", DEVICES)
def test_identity_features_carry_the_labels_exactly(device):
    # Every patch has a unique feature that stays put: each frame must copy frame 0's labels.
    h, w, frames = 4, 5, 6
    feats = torch.eye(h * w, device=device).reshape(1, h, w, h * w).repeat(frames, 1, 1, 1)
    ids = torch.randint(0, 3, (h, w), generator=torch.Generator().manual_seed(0))
    labels0 = labelprop.one_hot_labels(ids.numpy(), 3).to(device)
    soft = labelprop.propagate(feats, labels0, PropagationConfig(topk=1, radius=1, queue_size=2))
    assert soft.shape == (frames, h, w, 3) and soft.device.type == device
    for t in range(frames):
        torch.testing.assert_close(soft[t], labels0)


def test_window_restricts_the_neighbours():
    # A 1x6 strip. Target patch 3 looks exactly like frame-0 patch 0 (3 cells away, label 1); every
    # other frame-0 patch is orthogonal to it (label 0). Radius 2 cannot reach the match, radius 3 can.
    frame0 = torch.eye(6)
    frame1 = torch.ones(6, 6)
    frame1[3] = frame0[0]
    feats = torch.stack([frame0, frame1]).reshape(2, 1, 6, 6)
    labels0 = labelprop.one_hot_labels(np.array([[1, 0, 0, 0, 0, 0]]), 2)
    near = labelprop.propagate(feats, labels0, PropagationConfig(topk=1, radius=2, queue_size=0))
    far = labelprop.propagate(feats, labels0, PropagationConfig(topk=1, radius=3, queue_size=0))
    assert near[1, 0, 3, 1] == 0.0 and far[1, 0, 3, 1] == 1.0


def test_queue_provides_context_beyond_frame_zero():
    # Frame 1 half-resembles frame 0; frame 2 resembles only frame 1: only the queue can label it.
    e = torch.eye(4)
    frame0 = torch.stack([e[0], e[1]])
    frame1 = F.normalize(torch.stack([e[0] + e[2], e[1] + e[3]]), dim=-1)
    frame2 = torch.stack([e[2], e[3]])
    feats = torch.stack([frame0, frame1, frame2]).reshape(3, 1, 2, 4)
    labels0 = labelprop.one_hot_labels(np.array([[0, 1]]), 2)
    with_queue = labelprop.propagate(feats, labels0, PropagationConfig(topk=1, radius=-1, queue_size=1))
    no_queue = labelprop.propagate(feats, labels0, PropagationConfig(topk=1, radius=-1, queue_size=0))
    torch.testing.assert_close(with_queue[2, 0], labels0[0])
    torch.testing.assert_close(no_queue[2, 0], torch.full((2, 2), 0.5))  # all ties with frame 0: a blur


def test_min_max_normalisation_before_argmax():
    # Raw argmax says class 0 everywhere; after per-channel min-max, the second cell is class 1.
    soft = torch.tensor([[[0.6, 0.0], [0.5, 0.4]]])  # (h=1, w=2, K=2)
    np.testing.assert_array_equal(labelprop.labels_to_mask(soft, 1, (1, 2)), [[0, 1]])
    zero_channel = torch.tensor([[[0.2, 0.0], [0.1, 0.0]]])  # max 0: left untouched, never wins
    np.testing.assert_array_equal(labelprop.labels_to_mask(zero_channel, 1, (1, 2)), [[0, 0]])


def test_labels_to_mask_upsamples_and_resizes():
    ids = np.array([[0, 1], [2, 0]])
    soft = labelprop.one_hot_labels(ids, 3)
    up = labelprop.labels_to_mask(soft, 4, (8, 8))
    assert up.dtype == np.uint8 and up.shape == (8, 8)
    np.testing.assert_array_equal(up[::4, ::4], ids)
    resized = labelprop.labels_to_mask(soft, 4, (6, 10))
    assert resized.shape == (6, 10) and set(np.unique(resized)) == {0, 1, 2}


def test_gaussian_heatmaps_and_decoding_round_trip():
    joints = np.array([[2.0, 3.0], [4.0, 1.0], [-1.0, -1.0]])
    heat = labelprop.gaussian_heatmaps(joints, (5, 6), sigma=0.5)
    assert heat.shape == (5, 6, 4)
    assert heat[3, 2, 1] == 1.0 and heat[1, 4, 2] == 1.0 and heat[..., 3].eq(0).all()
    torch.testing.assert_close(heat[..., 0], (1 - heat[..., 1:].max(dim=-1).values).clamp_min(0))
    decoded = labelprop.decode_keypoints(heat.permute(2, 0, 1)[1:], topk=1)
    torch.testing.assert_close(decoded, torch.tensor(joints, dtype=torch.float32))
    # Two equal peaks average to their midpoint.
    two = torch.zeros(1, 4, 4)
    two[0, 1, 0] = two[0, 1, 2] = 1.0
    torch.testing.assert_close(labelprop.decode_keypoints(two, topk=2), torch.tensor([[1.0, 1.0]]))


def test_iter_propagate_validates_shapes():
    with pytest.raises(ValueError, match=r"\(T, h, w, D\)"):
        next(labelprop.iter_propagate(torch.zeros(3, 4, 5), torch.zeros(4, 5, 2), PropagationConfig()))
    with pytest.raises(ValueError, match="grid"):
        next(labelprop.iter_propagate(torch.zeros(2, 4, 5, 3), torch.zeros(4, 6, 2), PropagationConfig()))


@pytest.mark.parametrize("topk,radius,quantise", [(7, 2, False), (3, 1, True), (10, -1, False), (7, 0, True)])
def test_fast_step_equals_the_dense_recipe(topk, radius, quantise):
    gen = torch.Generator().manual_seed(topk + radius)
    # Quantised: entries +-0.5 in 4-D are unit vectors with exactly representable cosines (multiples
    # of 0.25), so there are many exact ties at the k-th value whatever the summation order.
    h, w, ctx, dim = 5, 6, 4, 4 if quantise else 8
    target = torch.randn(h * w, dim, generator=gen)
    context = torch.randn(ctx, h * w, dim, generator=gen)
    if quantise:
        target, context = target.sign(), context.sign()
    target, context = F.normalize(target, dim=-1), F.normalize(context, dim=-1)
    labels = torch.softmax(torch.randn(ctx, h * w, 3, generator=gen), dim=-1)
    cfg = PropagationConfig(topk=topk, radius=radius)
    mask = labelprop.neighbourhood_mask(h, w, radius)
    fast = labelprop.propagate_step(target, context, labels, cfg, mask)
    torch.testing.assert_close(
        fast, labelprop.reference_propagate_step(target, context, labels, cfg, mask), rtol=1e-5, atol=1e-6
    )


@pytest.mark.parametrize("temperature", [0.011, 0.01, 1e-3, 1e-6, 1e-300])
def test_low_temperatures_weigh_the_neighbours_without_overflow(temperature):
    # exp(cos / T) overflows float32 below T = 0.0113 (inf / inf = NaN, J&F 0.000 on DAVIS); both
    # paths must give the float64 softmax of cos / T over each target's top k, and at a very low
    # temperature the labels of its best neighbour alone.
    gen = torch.Generator().manual_seed(25)
    h, w, ctx, dim, topk, radius = 5, 6, 3, 8, 7, 2
    context = F.normalize(torch.randn(ctx, h * w, dim, generator=gen), dim=-1)
    # A target frame close to frame 0, as in a video: best cosines near 1, where exp(1 / 0.011) is inf.
    target = F.normalize(context[0] + 0.1 * torch.randn(h * w, dim, generator=gen), dim=-1)
    labels = torch.softmax(torch.randn(ctx, h * w, 3, generator=gen), dim=-1)
    mask = labelprop.neighbourhood_mask(h, w, radius)
    cfg = PropagationConfig(topk=topk, radius=radius, temperature=temperature)

    cos = (target @ context.reshape(-1, dim).T).double()
    cos.view(h * w, ctx, h * w).masked_fill_(~mask.T.bool()[:, None, :], float("-inf"))
    vals, idx = torch.topk(cos, topk, dim=1)
    expected = torch.einsum("tk,tkc->tc", torch.softmax(vals / temperature, dim=1), labels.reshape(-1, 3).double()[idx])

    fast = labelprop.propagate_step(target, context, labels, cfg, mask)
    dense = labelprop.reference_propagate_step(target, context, labels, cfg, mask)
    for out in (fast, dense):
        torch.testing.assert_close(out.double(), expected, rtol=1e-5, atol=1e-5)
    if temperature <= 1e-6:
        top1 = labelprop.propagate_step(target, context, labels, PropagationConfig(topk=1, radius=radius), mask)
        torch.testing.assert_close(fast, top1, rtol=0, atol=0)
        torch.testing.assert_close(dense, top1, rtol=0, atol=1e-7)


@pytest.mark.parametrize("device", DEVICES)
def test_a_very_low_temperature_propagates_the_top1_labels_through_a_video(device):
    gen = torch.Generator().manual_seed(7)
    feats = torch.randn(6, 4, 5, 8, generator=gen).to(device)
    labels0 = labelprop.one_hot_labels(torch.randint(0, 3, (4, 5), generator=gen).numpy(), 3).to(device)
    top1 = labelprop.propagate(feats, labels0, PropagationConfig(topk=1, radius=1, queue_size=2))
    cold = labelprop.propagate(feats, labels0, PropagationConfig(topk=7, radius=1, queue_size=2, temperature=1e-4))
    assert torch.isfinite(cold).all()
    torch.testing.assert_close(cold, top1, rtol=0, atol=1e-6)


@pytest.mark.parametrize("temperature", [0.0, float("inf"), float("nan")])
def test_temperature_must_be_finite_and_positive(temperature):
    with pytest.raises(ValueError, match="temperature must be a finite number > 0"):
        PropagationConfig(temperature=temperature)
