"""rsp_zoo.gym: the observation wrappers, on a tiny pixel environment and the tiny 32 px model."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch
from _tiny_model import tiny_vit32
from gymnasium import spaces

import rsp_zoo
from rsp_zoo.envs.gym import EmbedObservation, EmbedVectorObservation

FP32 = ("torch", "fp32")  # exact: the features can be compared with extract_features'


class PixelEnv(gymnasium.Env):
    """Random 40x48 RGB frames (and a 4-d state in the Dict form); episodes of ``length`` steps."""

    def __init__(self, as_dict: bool = False, length: int = 3) -> None:
        frames = spaces.Box(0, 255, (40, 48, 3), np.uint8)
        state = spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.observation_space = spaces.Dict({"state": state, "pixels": frames}) if as_dict else frames
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.as_dict, self.length = as_dict, length
        self.frames: list[np.ndarray] = []  # every frame observed, in order
        self.states: list[np.ndarray] = []

    def _observation(self):
        frame = self.np_random.integers(0, 256, (40, 48, 3), dtype=np.uint8)
        state = self.np_random.uniform(-1, 1, 4).astype(np.float32)
        self.frames.append(frame)
        self.states.append(state)
        return {"state": state, "pixels": frame} if self.as_dict else frame

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._observation(), {}

    def step(self, action):
        self.t += 1
        return self._observation(), 0.0, self.t >= self.length, False, {}


@pytest.fixture(scope="module")
def model():
    return tiny_vit32()


def reference_cls(model, frames: list[np.ndarray]) -> np.ndarray:
    """[CLS] of ``frames`` by extract_features on the preprocessed batch, independent of the wrapper."""
    with torch.inference_mode():
        batch = rsp_zoo.preprocess(model)(torch.from_numpy(np.stack(frames)))
        return rsp_zoo.extract_features(model, batch).cls.numpy()


class CountingEncoder:
    """Stands in for the wrapper's encoder: counts the calls and the batch sizes."""

    def __init__(self, encoder) -> None:
        self.encoder, self.batches = encoder, []

    def __call__(self, images):
        self.batches.append(len(images))
        return self.encoder(images)


@pytest.mark.parametrize("output,history", [("cls", 1), ("patch", 1), ("both", 1), ("cls", 3), ("both", 2)])
def test_observation_space_matches_what_reset_and_step_return(model, output, history):
    env = EmbedObservation(PixelEnv(), model, output=output, history=history, engine=FP32)
    tokens = {"cls": (), "patch": (4,), "both": (5,)}[output]  # a 2x2 patch grid, D = 192
    assert env.observation_space.shape == ((history,) if history > 1 else ()) + tokens + (192,)
    assert env.observation_space.dtype == np.float32
    observations = [env.reset(seed=0)[0]] + [env.step(env.action_space.sample())[0] for _ in range(3)]
    for observation in observations:
        assert observation.dtype == np.float32 and observation.shape == env.observation_space.shape
        assert env.observation_space.contains(observation)


def test_dict_keeps_its_other_keys_and_embeds_the_camera_key(model):
    inner = PixelEnv(as_dict=True)
    env = EmbedObservation(inner, model, key="pixels", engine=FP32)
    assert list(env.observation_space.spaces) == list(inner.observation_space.spaces)
    assert env.observation_space["state"] == inner.observation_space["state"]
    assert env.observation_space["pixels"].shape == (192,)
    observations = [env.reset(seed=1)[0], env.step(env.action_space.sample())[0]]
    for observation, state in zip(observations, inner.states, strict=True):
        assert sorted(observation) == ["pixels", "state"]
        np.testing.assert_array_equal(observation["state"], state)
        assert env.observation_space.contains(observation)
    embedded = np.stack([o["pixels"] for o in observations])
    np.testing.assert_allclose(embedded, reference_cls(model, inner.frames), rtol=1e-5, atol=1e-5)


def test_features_equal_extract_features_and_history_stacks_the_last_frames(model):
    inner = PixelEnv(length=10)
    env = EmbedObservation(inner, model, history=3, engine=FP32)
    observations = [env.reset(seed=2)[0]] + [env.step(env.action_space.sample())[0] for _ in range(3)]
    cls = reference_cls(model, inner.frames)  # frames 0..3
    # oldest first; before the episode's first frame, the first frame stands in (as the probe's window)
    expected = [cls[[0, 0, 0]], cls[[0, 0, 1]], cls[[0, 1, 2]], cls[[1, 2, 3]]]
    for observation, want in zip(observations, expected, strict=True):
        np.testing.assert_allclose(observation, want, rtol=1e-5, atol=1e-5)
    restarted = env.reset(seed=3)[0]
    np.testing.assert_allclose(restarted, reference_cls(model, inner.frames[-1:])[[0, 0, 0]], rtol=1e-5, atol=1e-5)


def test_patch_and_both_outputs_are_the_token_grid(model):
    inner = PixelEnv()
    both = EmbedObservation(inner, model, output="both", engine=FP32).reset(seed=4)[0]
    with torch.inference_mode():
        batch = rsp_zoo.preprocess(model)(torch.from_numpy(inner.frames[-1][None]))
        feats = rsp_zoo.extract_features(model, batch)
    np.testing.assert_allclose(both[0], feats.cls[0].numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(both[1:], feats.patch_grid[0].flatten(0, 1).numpy(), rtol=1e-5, atol=1e-5)


def test_vector_form_embeds_the_whole_batch_in_one_encoder_call_per_step(model):
    venv = gymnasium.vector.SyncVectorEnv([lambda: PixelEnv(as_dict=True, length=2) for _ in range(3)])
    env = EmbedVectorObservation(venv, model, key="pixels", history=2, engine=FP32)
    counter = CountingEncoder(env.embedder.encoder)
    env.embedder.encoder = counter
    assert env.single_observation_space["pixels"].shape == (2, 192)
    observations = [env.reset(seed=5)[0]] + [env.step(env.action_space.sample())[0] for _ in range(4)]
    assert counter.batches == [3] * 5  # one call per reset/step, each with all three frames
    for observation in observations:
        assert env.observation_space.contains(observation)
    # Sub-env 0 saw: reset f0, step f1, f2 (its episode ends), then the autoreset's first frame f3, and f4.
    frames = venv.envs[0].frames
    cls = reference_cls(model, frames)
    np.testing.assert_array_equal(observations[3]["state"][0], venv.envs[0].states[3])
    want = [cls[[0, 0]], cls[[0, 1]], cls[[1, 2]], cls[[3, 3]], cls[[3, 4]]]
    for observation, expected in zip(observations, want, strict=True):
        np.testing.assert_allclose(observation["pixels"][0], expected, rtol=1e-5, atol=1e-5)


def test_the_default_engine_is_the_fastest_verified_path(model):
    from rsp_zoo.runtime._engine import fastest_engine

    env = EmbedObservation(PixelEnv(), model)
    assert (env.embedder.encoder.backend, env.embedder.encoder.precision) == fastest_engine(torch.device("cpu"))


@pytest.mark.parametrize(
    "space,key,message",
    [
        (spaces.Box(0.0, 1.0, (40, 48, 3), np.float32), None, "cast them to uint8"),
        (spaces.Box(0, 255, (3, 40, 48), np.uint8), None, "move the channels last"),
        (spaces.Box(0, 255, (40, 48), np.uint8), None, "(H, W, 3)"),
        (spaces.Box(-1.0, 1.0, (39,), np.float32), None, "(H, W, 3)"),
        (spaces.Discrete(4), None, "AddRenderObservation"),
        (spaces.Dict({"state": spaces.Box(-1, 1, (4,)), "rgb": spaces.Box(0, 255, (8, 8, 3), np.uint8)}), None, "key="),
        (spaces.Dict({"rgb": spaces.Box(0, 255, (8, 8, 3), np.uint8)}), "pixels", "not in the observation space"),
        (spaces.Dict({"rgb": spaces.Box(0, 1, (8, 8, 3), np.float32)}), "rgb", "key 'rgb'"),
        (spaces.Box(0, 255, (40, 48, 3), np.uint8), "pixels", "needs a Dict"),
    ],
)
def test_bad_observation_spaces_raise_an_error_naming_the_space(model, space, key, message):
    env = PixelEnv()
    env.observation_space = space
    with pytest.raises(ValueError, match="EmbedObservation") as err:
        EmbedObservation(env, model, key=key, engine=FP32)
    assert message in str(err.value)
    if isinstance(space, spaces.Dict):  # the Box at the key, or else the keys to choose from
        named = str(space[key]) if key in space.spaces else str(list(space.spaces))
    else:
        named = str(space)
    assert named in str(err.value)


@pytest.mark.parametrize(
    "kwargs,message",
    [({"output": "grid"}, "output must be"), ({"history": 0}, "history must be"), ({"engine": "fast"}, "engine")],
)
def test_bad_options_raise(model, kwargs, message):
    with pytest.raises(ValueError, match=message):
        EmbedObservation(PixelEnv(), model, **{"engine": FP32, **kwargs})


def test_vector_partial_reset_restarts_only_the_named_windows(model):
    from gymnasium.vector import AutoresetMode

    venv = gymnasium.vector.SyncVectorEnv(
        [lambda: PixelEnv(length=10) for _ in range(2)], autoreset_mode=AutoresetMode.DISABLED
    )
    env = EmbedVectorObservation(venv, model, history=3, engine=FP32)
    env.reset(seed=6)
    before = env.step(env.action_space.sample())[0]
    after = env.reset(options={"reset_mask": np.array([True, False])})[0]
    cls0 = reference_cls(model, venv.envs[0].frames[-1:])[0]
    np.testing.assert_allclose(after[0], np.stack([cls0] * 3), rtol=1e-5, atol=1e-5)  # a new episode: its first frame
    np.testing.assert_array_equal(after[1], before[1])  # no new frame for the other: its window stays
