"""Gymnasium wrappers that replace camera frames with a zoo encoder's frozen features.

:class:`EmbedObservation` wraps one environment, :class:`EmbedVectorObservation` a
``gymnasium.vector`` environment (the whole batch of frames goes through the encoder in one call
per step). Both take the image from a ``Box`` of uint8 (H, W, 3) frames, or from one key of a
``Dict`` whose other keys (proprioception) pass through unchanged, and give float32 features:

- ``output="cls"``: the [CLS] embedding, shape (D,);
- ``output="patch"``: the patch tokens in raster order, (h*w, D);
- ``output="tokens"``: the final token sequence, [CLS] first, then the patch tokens: (1 + h*w, D).

With ``history=K > 1`` the features of the last K frames are stacked, oldest first: (K, ...). At
the start of an episode the first frame stands in for the frames before it, as in the MetaWorld
probe (``rsp_zoo.eval.robot.policy.fuse_window`` turns a K=3 window of [CLS] into its input).

Frames go through :func:`rsp_zoo.preprocess`'s tensor path and :class:`rsp_zoo.runtime.Engine`
without gradients. The engine is chosen as everywhere in the zoo (``backend=``, ``precision=``,
:func:`rsp_zoo.runtime.make_engine`): ``"auto"`` for both is the path measured fastest on this CPU
with the accuracy gate held (calibrated on the first batch of each size, cached per machine; an
environment runs for many steps, so the measurement is repaid), on a GPU the fastest verified one;
``precision="exact"`` holds the calibration to the eager-exact gate.
"""

from __future__ import annotations

from typing import Any

import numpy as np

try:
    import gymnasium
    from gymnasium import spaces
    from gymnasium.vector import AutoresetMode, VectorObservationWrapper
    from gymnasium.vector.utils import batch_space
except ModuleNotFoundError as err:  # a ModuleNotFoundError, so tools that skip optional extras still do
    raise ModuleNotFoundError(
        f"rsp_zoo.envs.gym needs gymnasium ({err}): pip install 'rsp-zoo[gym]'", name="gymnasium"
    ) from None
import torch
from timm.models.vision_transformer import VisionTransformer

from rsp_zoo import DEFAULT_MODEL  # ships inside the package: wrapping an environment works offline

WRAPPER_OUTPUTS = ("cls", "patch", "tokens")  # of data._features.OUTPUTS: one step's observation
_RENAMED_OUTPUTS = {"both": "tokens"}  # the earlier name, still accepted with a FutureWarning


def image_space(space: spaces.Space, key: str | None, who: str = "EmbedObservation") -> spaces.Box:
    """The uint8 (H, W, 3) ``Box`` of frames in ``space`` (at ``key`` of a ``Dict``); a clear error otherwise."""
    where = "the observation space"
    if isinstance(space, spaces.Dict):
        if key is None:
            raise ValueError(
                f"{who}: the observation space is a Dict with keys {list(space.spaces)}: pass key= naming the "
                f"camera's key (its other keys are kept)"
            )
        if key not in space.spaces:
            raise ValueError(f"{who}: key {key!r} is not in the observation space's keys {list(space.spaces)}")
        space, where = space.spaces[key], f"the observation space's key {key!r}"
    elif key is not None:
        raise ValueError(f"{who}: key={key!r} needs a Dict observation space, got {space}: drop key=")
    if not isinstance(space, spaces.Box):
        fix = "add camera frames with gymnasium.wrappers.AddRenderObservation(env, render_only=False), key='pixels'"
    elif space.shape[:1] == (3,) and len(space.shape) == 3:
        fix = "move the channels last: frames must be (H, W, 3)"
    elif len(space.shape) != 3 or space.shape[-1] != 3:
        fix = "give RGB camera frames of shape (H, W, 3)"
    elif space.dtype != np.uint8:
        fix = "scale the frames to 0-255 and cast them to uint8"
    else:
        return space
    raise ValueError(f"{who} needs RGB frames, a Box of uint8 with shape (H, W, 3); {where} is {space}: {fix}")


def _engine_options(output: str, backend: str, precision: str, engine: Any) -> tuple[str, str, str]:
    """(output, backend, precision) from the arguments, the earlier spellings mapped with a FutureWarning."""
    import warnings

    from rsp_zoo.runtime._engine import PRECISIONS

    if output in _RENAMED_OUTPUTS:
        warnings.warn(f'output="{output}" is now "{_RENAMED_OUTPUTS[output]}"', FutureWarning, stacklevel=4)
        output = _RENAMED_OUTPUTS[output]
    if output not in WRAPPER_OUTPUTS:
        raise ValueError(f"output must be one of {', '.join(WRAPPER_OUTPUTS)}, got {output!r}")
    if engine is None:
        return output, backend, precision
    warnings.warn("engine= is now backend= and precision=, as in rsp_zoo.embed", FutureWarning, stacklevel=4)
    if isinstance(engine, tuple) and len(engine) == 2:
        return output, *engine
    if engine in PRECISIONS:
        return output, "auto", str(engine)
    choices = f"'auto', a precision ({', '.join(PRECISIONS[1:])}) or a (backend, precision) pair"
    raise ValueError(f"engine must be {choices}, got {engine!r}")


class FrameEmbedder:
    """uint8 (B, H, W, 3) frames -> float32 features of a frozen encoder, one encoder call per batch.

    The piece both wrappers share, usable without gymnasium's classes: :meth:`embed` for frames
    alone, :meth:`step` for B parallel episodes with a ``history`` window each.

    Args:
        model: a zoo name or path (loaded with :func:`rsp_zoo.load` on ``device``) or a loaded encoder.
        output: ``"cls"``, ``"patch"`` or ``"tokens"`` (see the module docstring).
        history: how many frames' features to stack (1: the current frame's alone, no extra axis).
        backend, precision: the engine, as :func:`rsp_zoo.embed.embed` takes it: ``"auto"``, ``"torch"``,
            ``"onnxruntime"`` or ``"openvino"``; ``"auto"``, ``"exact"``, ``"fp32"``, ``"bf16"`` or
            ``"int8"`` (:func:`rsp_zoo.runtime.check_engine`). Backend ``"auto"`` with ``"auto"`` or
            ``"exact"``: calibrated (module docstring; ``"exact"`` holds the eager-exact gate).
        engine: the earlier spelling (a precision or a (backend, precision) pair); FutureWarning.
        device: where a named model is loaded (default: the CPU).
    """

    def __init__(
        self,
        model: str | VisionTransformer = DEFAULT_MODEL,
        *,
        output: str = "cls",
        history: int = 1,
        backend: str = "auto",
        precision: str = "auto",
        engine: Any = None,
        device: str | torch.device | None = None,
    ) -> None:
        import rsp_zoo
        from rsp_zoo.runtime._calibrate import make_engine
        from rsp_zoo.runtime._engine import check_engine, is_calibrated

        output, backend, precision = _engine_options(output, backend, precision, engine)
        if not isinstance(history, int) or history < 1:
            raise ValueError(f"history must be an int >= 1 (frames stacked), got {history!r}")
        if isinstance(model, str):
            model = rsp_zoo.load(model, device=device)
        elif device is not None:
            raise ValueError("device= applies to a model name; move a loaded model with model.to(device) first")
        self.model = model
        self.output, self.history = output, history
        self.transform = rsp_zoo.preprocess(model)
        if not is_calibrated(backend, precision):
            backend, precision = check_engine(backend, precision, next(model.parameters()).device)
        self.engine = make_engine(model, backend, precision)
        _, height, width = self.transform.data_config["input_size"]
        tokens = (height // self.transform.patch_size) * (width // self.transform.patch_size)
        dim = int(model.embed_dim)
        shapes = {"cls": (dim,), "patch": (tokens, dim), "tokens": (1 + tokens, dim)}
        self.feature_shape: tuple[int, ...] = shapes[output]
        self.shape = self.feature_shape if history == 1 else (history, *self.feature_shape)
        self._window: np.ndarray | None = None  # (B, history, *feature_shape)

    def space(self) -> spaces.Box:
        """The ``Box`` one observation's features live in: unbounded float32 of :attr:`shape`."""
        return spaces.Box(-np.inf, np.inf, self.shape, np.float32)

    def embed(self, frames: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) uint8 frames -> (B, *feature_shape) float32 features, in one encoder call."""
        with torch.inference_mode():
            cls, grid = self.engine(self.transform(torch.from_numpy(np.ascontiguousarray(frames))))
            tokens = grid.flatten(1, 2)
            if self.output == "tokens":
                tokens = torch.cat([cls[:, None], tokens], 1)
            out = cls if self.output == "cls" else tokens
        return out.cpu().numpy()  # the encoder's device may be a GPU

    def step(self, frames: np.ndarray, restart: np.ndarray, hold: np.ndarray | None = None) -> np.ndarray:
        """Features of B parallel episodes' current frames, with their history windows: (B, *shape).

        Args:
            frames: (B, H, W, 3) uint8, one frame per episode.
            restart: (B,) bool, episodes whose frame is their first (their window fills with it).
            hold: (B,) bool, episodes whose frame is not new (a partial reset of the others): their
                window stays as it is.
        """
        feats = self.embed(frames)
        if self.history == 1:
            return feats
        restart = np.asarray(restart, dtype=bool)
        if self._window is None or len(self._window) != len(feats):
            self._window, restart = np.repeat(feats[:, None], self.history, axis=1), np.ones(len(feats), bool)
        advance = ~restart if hold is None else ~restart & ~np.asarray(hold, dtype=bool)
        self._window[advance] = np.concatenate([self._window[advance, 1:], feats[advance, None]], axis=1)
        self._window[restart] = feats[restart, None]
        return self._window.copy()


def _with_features(observation: Any, key: str | None, features: np.ndarray) -> Any:
    """The observation with its frames replaced by ``features`` (the other keys of a dict kept, in order)."""
    if key is None:
        return features
    return {name: features if name == key else value for name, value in observation.items()}


def _feature_space(space: spaces.Space, key: str | None, features: spaces.Box) -> spaces.Space:
    if key is None:
        return features
    return spaces.Dict({name: features if name == key else value for name, value in space.spaces.items()})


class _FrameFeatures:
    """What both wrappers share: the frames' space checked, the embedder, the features' space, the conversion."""

    def __init__(
        self,
        env: Any,
        model: str | VisionTransformer = DEFAULT_MODEL,
        *,
        key: str | None = None,
        output: str = "cls",
        history: int = 1,
        backend: str = "auto",
        precision: str = "auto",
        engine: Any = None,
        device: str | torch.device | None = None,
    ) -> None:
        super().__init__(env)  # the gymnasium wrapper's
        source = self._source_space(env)
        image_space(source, key, type(self).__name__)
        self.key = key
        self.embedder = FrameEmbedder(
            model, output=output, history=history, backend=backend, precision=precision, engine=engine, device=device
        )
        self._set_space(_feature_space(source, key, self.embedder.space()))

    def _source_space(self, env: Any) -> spaces.Space:
        raise NotImplementedError

    def _set_space(self, space: spaces.Space) -> None:
        raise NotImplementedError

    def _embed(self, observation: Any, restart: np.ndarray, hold: np.ndarray | None = None) -> Any:
        """The observation (frames, or a dict with them at ``key``) with its frames embedded."""
        frames = np.asarray(observation[self.key] if self.key is not None else observation)
        batched = isinstance(self, VectorObservationWrapper)  # a single env's frame is a batch of one
        features = self.embedder.step(frames if batched else frames[None], restart, hold)
        return _with_features(observation, self.key, features if batched else features[0])


class EmbedObservation(_FrameFeatures, gymnasium.ObservationWrapper):
    """An environment whose camera frames are replaced by frozen features (see the module docstring).

    Args:
        env: an environment observing a uint8 (H, W, 3) ``Box``, or a ``Dict`` with one.
        model: a zoo name or path, or a loaded encoder (default: the shipped default model).
        key: the ``Dict`` key of the frames (None for a ``Box``).
        output, history, backend, precision, engine, device: as :class:`FrameEmbedder`.

    Raises:
        ValueError: an observation space without uint8 (H, W, 3) frames (naming it), a bad option.
    """

    def _source_space(self, env: gymnasium.Env) -> spaces.Space:
        return env.observation_space

    def _set_space(self, space: spaces.Space) -> None:
        self.observation_space = space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        observation, info = self.env.reset(seed=seed, options=options)
        return self._embed(observation, np.array([True])), info

    def observation(self, observation: Any) -> Any:
        return self._embed(observation, np.array([False]))


class EmbedVectorObservation(_FrameFeatures, VectorObservationWrapper):
    """A vector environment whose frames are embedded, all sub-environments in one encoder call per step.

    Takes the arguments of :class:`EmbedObservation`. A sub-environment's history window restarts
    with the first frame of each of its episodes: the step after it ended (gymnasium's default
    ``NEXT_STEP`` autoreset), or a ``reset`` that names it in ``options["reset_mask"]``.
    """

    def _source_space(self, env: gymnasium.vector.VectorEnv) -> spaces.Space:
        return env.single_observation_space

    def _set_space(self, space: spaces.Space) -> None:
        self.single_observation_space = space
        self.observation_space = batch_space(space, self.num_envs)
        self._next_restart = np.zeros(self.num_envs, dtype=bool)

    def reset(self, *, seed: Any = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        mask = (options or {}).get("reset_mask")  # read first: SyncVectorEnv pops it from the options
        observations, infos = self.env.reset(seed=seed, options=options)
        restart = np.ones(self.num_envs, bool) if mask is None else np.asarray(mask, dtype=bool)
        self._next_restart = np.zeros(self.num_envs, dtype=bool)
        return self._embed(observations, restart, hold=~restart), infos

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        observations, rewards, terminations, truncations, infos = self.env.step(actions)
        restart = self._next_restart
        ended = np.asarray(terminations, dtype=bool) | np.asarray(truncations, dtype=bool)
        next_step = self.env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP) == AutoresetMode.NEXT_STEP
        self._next_restart = ended if next_step else np.zeros(self.num_envs, dtype=bool)
        return self._embed(observations, restart), rewards, terminations, truncations, infos

    def observations(self, observations: Any) -> Any:
        return self._embed(observations, np.zeros(self.num_envs, dtype=bool))
