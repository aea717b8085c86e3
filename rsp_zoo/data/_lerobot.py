"""Read a local LeRobot dataset (format v3.0, or v2.1): its episodes, cameras and frames, without torch.

The one reader of the format, shared by the trainer (``training/pretrain.py --data_path ROOT``)
and ``rsp-zoo embed --lerobot ROOT``. A dataset root holds ``meta/info.json`` (the version, fps,
features and path templates), the per-frame table in ``data/**.parquet`` (``index``,
``episode_index``, ``frame_index``, ...) and one mp4 stream per camera (the features of dtype
``video``):

- v3.0 concatenates many episodes into each ``videos/{camera}/chunk-XXX/file-XXX.mp4``;
  ``meta/episodes/**.parquet`` records, per episode and camera, the file (``chunk_index``,
  ``file_index``) and where the episode starts in it (``from_timestamp``, seconds);
- v2.1 has one mp4 per episode and camera; ``meta/episodes.jsonl`` lists the episodes.

An episode's frame ``f`` of a camera is frame ``start_frame + f`` of its file, where
``start_frame = round(from_timestamp * fps)``: frames are read by index through
:mod:`rsp_zoo.data._video` (PyAV), so no episode is decoded into its neighbour. Parquet is read with
pyarrow (the ``lerobot`` extra).

Only files inside the root are read, and the metadata is checked against itself, the data table
and the videos (:mod:`rsp_zoo.data._lerobot_meta`): a problem is a :class:`~rsp_zoo.errors.DatasetError`
naming the file, the field and the episode, never features of the wrong frames.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rsp_zoo.data._lerobot_meta import (
    INDEX_COLUMNS,
    INFO,
    Info,
    check_episodes,
    inside,
    integer,
    json_object,
    number,
    parquet_files,
    read_frame_table,
    read_info,
    read_parquet,
    video_file,
)
from rsp_zoo.errors import DatasetError

__all__ = ["INDEX_COLUMNS", "INFO", "Clip", "LeRobotRoot", "is_lerobot_root", "read_dataset"]
_READ_CHUNK = 64  # frames decoded per seek when an episode is read in order
FPS_TOLERANCE = 1e-3  # 29.97 passes for 30: under a frame of drift in 1000


def is_lerobot_root(path: str | Path) -> bool:
    """Whether ``path`` is a LeRobot dataset root (it holds ``meta/info.json``)."""
    return (Path(path) / INFO).is_file()


@dataclass(frozen=True)
class Clip:
    """One camera's view of one episode: frames ``[start_frame, start_frame + length)`` of ``video``."""

    episode_index: int
    camera: str
    video: str  # relative to the dataset root
    start_frame: int
    length: int
    from_index: int  # the dataset's global ``index`` of the episode's first frame


@dataclass(frozen=True)
class LeRobotRoot:
    """A local LeRobot dataset's metadata, from :func:`read_dataset`.

    root, name: the folder (resolved) and its name; version: ``codebase_version``; fps: frames per
    second; cameras: the video features' keys; clips: ``{camera: [Clip per episode, in episode
    order]}``; table: :meth:`frame_table`.
    """

    root: Path
    name: str
    version: str
    fps: float
    cameras: tuple[str, ...]
    clips: dict[str, list[Clip]]
    table: dict[str, np.ndarray] = field(repr=False, compare=False)

    def check_cameras(self, cameras: Sequence[str] | None) -> list[str]:
        """The cameras asked for (all when None), each checked; an unknown one raises naming the cameras."""
        if not cameras:
            return list(self.cameras)
        bad = [c for c in cameras if c not in self.cameras]
        if bad:
            raise ValueError(f"camera {bad[0]!r} is not in the LeRobot dataset {self.name}: choose from {self.cameras}")
        return list(dict.fromkeys(cameras))

    def frame_table(self) -> dict[str, np.ndarray]:
        """``index``, ``episode_index`` and ``frame_index`` of every frame, in the dataset's order (by ``index``).

        :func:`read_dataset` checked it: every row of a listed episode, inside it, once.
        """
        return self.table

    def video_frames(self, camera: str) -> dict[str, int | str]:
        """The frames each of ``camera``'s video files holds (probed once), or why it cannot be read.

        Raises:
            DatasetError: a file whose frame rate is not ``fps`` (the episodes' starts, in seconds,
                would fall on other frames), an episode that ends past the last frame of its file.
        """
        from rsp_zoo.data._video import probe

        frames: dict[str, int | str] = {}
        for clip in self.clips[self.check_cameras([camera])[0]]:
            if clip.video not in frames:
                try:
                    video = probe(self.root / clip.video)
                except ValueError as err:
                    frames[clip.video] = str(err)
                else:
                    if abs(video.fps - self.fps) > FPS_TOLERANCE * self.fps:
                        raise DatasetError(
                            f"{self.root / INFO}: fps {self.fps:g}, but {clip.video} plays at {video.fps:g} "
                            "frames a second: set fps to the videos' rate"
                        )
                    frames[clip.video] = video.num_frames
            held = frames[clip.video]
            if isinstance(held, int) and clip.start_frame + clip.length > held:
                raise DatasetError(
                    f"{self.name}: episode {clip.episode_index} of {camera} ends at frame "
                    f"{clip.start_frame + clip.length - 1} of {clip.video}, which has {held} frames: "
                    "the episodes metadata and the video disagree"
                )
        return frames

    def iter_frames(
        self, camera: str, table: dict[str, np.ndarray] | None = None
    ) -> Iterator[tuple[dict[str, int], np.ndarray]]:
        """Yield ``({"index", "episode_index", "frame_index"}, (H, W, 3) uint8 frame)`` for every frame, in order.

        ``table`` is :meth:`frame_table` when the caller has read it already.

        Raises:
            DatasetError: an episode that ends past the last frame of its video (:meth:`video_frames`).
        """
        from rsp_zoo.data._video import read_frames

        self.video_frames(camera)
        clips = {clip.episode_index: clip for clip in self.clips[camera]}
        table = self.table if table is None else table
        rows = len(table["index"])
        start = 0
        while start < rows:  # runs of consecutive rows of one episode, read _READ_CHUNK frames a seek
            episode = int(table["episode_index"][start])
            end = start + 1
            while end < rows and end - start < _READ_CHUNK and table["episode_index"][end] == episode:
                end += 1
            clip = clips[episode]
            frames = read_frames(self.root / clip.video, (clip.start_frame + table["frame_index"][start:end]).tolist())
            for i, frame in enumerate(frames):
                yield {name: int(table[name][start + i]) for name in INDEX_COLUMNS}, frame
            start = end


def read_dataset(root: str | Path) -> LeRobotRoot:
    """Read a LeRobot dataset's metadata (v3.0 or v2.1) and data table, checked (:mod:`rsp_zoo.data._lerobot_meta`).

    Raises:
        DatasetError: naming the problem and the file: no ``meta/info.json``, an unsupported
            version, no video camera, a file outside the root, metadata that is missing, of the
            wrong type or inconsistent, a video file that does not exist.
    """
    if not is_lerobot_root(root):
        raise DatasetError(f"{str(root)!r} is not a LeRobot dataset root: it has no {INFO.as_posix()}")
    root = Path(root).resolve()
    info = read_info(root)
    clips, where = (_v3_clips if info.family == "v3.0" else _v2_clips)(root, info)
    check_episodes(clips, where)
    for camera, camera_clips in clips.items():
        for video, clip in {clip.video: clip for clip in reversed(camera_clips)}.items():  # each file's first
            if not inside(root, video, "the video file").is_file():
                raise DatasetError(
                    f"the LeRobot dataset {root} lacks the video file {video} that its metadata names for "
                    f"episode {clip.episode_index} of {camera}"
                )
    # v2 derives each episode's first index from the lengths; v3 records it, and the table must agree
    starts = {clip.episode_index: clip.from_index for clip in clips[info.cameras[0]]} if info.family == "v3.0" else None
    lengths = {clip.episode_index: clip.length for clip in clips[info.cameras[0]]}
    table = read_frame_table(root, lengths, "meta/episodes" if info.family == "v3.0" else "meta/episodes.jsonl", starts)
    return LeRobotRoot(root, root.name, info.version, info.fps, info.cameras, clips, table)


_Clips = tuple[dict[str, list[Clip]], dict[int, str]]  # each camera's clips, each episode's metadata file


def _v3_clips(root: Path, info: Info) -> _Clips:
    files = parquet_files(root, "meta/episodes")
    if not files:
        raise DatasetError(f"the LeRobot v3.0 dataset {root} has no meta/episodes/**.parquet files")
    prefixes = {camera: f"videos/{camera}/" for camera in info.cameras}
    per_camera = [p + c for p in prefixes.values() for c in ("chunk_index", "file_index", "from_timestamp")]
    required = ["episode_index", "length", "dataset_from_index", *per_camera]
    optional = ["dataset_to_index", *(p + "to_timestamp" for p in prefixes.values())]
    clips: dict[str, list[Clip]] = {camera: [] for camera in info.cameras}
    where: dict[int, str] = {}
    for path in files:
        for row in read_parquet(path, required, optional).to_pylist():
            episode = integer(row, "episode_index", str(path))
            at = f"{path}, episode {episode}"
            where.setdefault(episode, str(path))
            length = integer(row, "length", at, minimum=1)
            from_index = integer(row, "dataset_from_index", at)
            if "dataset_to_index" in row and integer(row, "dataset_to_index", at) != from_index + length:
                raise DatasetError(f"{at}: dataset_to_index {row['dataset_to_index']} is not dataset_from_index + "
                                   f"length ({from_index} + {length})")  # fmt: skip
            for camera, prefix in prefixes.items():
                start = number(row, prefix + "from_timestamp", at)
                if prefix + "to_timestamp" in row and number(row, prefix + "to_timestamp", at) <= start:
                    raise DatasetError(f"{at}: {prefix}to_timestamp {row[prefix + 'to_timestamp']} is not after "
                                       f"{prefix}from_timestamp {start}")  # fmt: skip
                chunk, file = integer(row, prefix + "chunk_index", at), integer(row, prefix + "file_index", at)
                video = video_file(info, video_key=camera, chunk_index=chunk, file_index=file)
                frame = start * info.fps
                if not math.isfinite(frame):  # round() would raise OverflowError
                    raise DatasetError(f"{at}: {prefix}from_timestamp {start} times fps {info.fps} is no frame")
                clips[camera].append(Clip(episode, camera, video, round(frame), length, from_index))
    if not where:
        raise DatasetError(f"{root / 'meta' / 'episodes'}: its parquet files list no episode")
    return {camera: sorted(c, key=lambda clip: clip.episode_index) for camera, c in clips.items()}, where


def _v2_clips(root: Path, info: Info) -> _Clips:
    relative = Path("meta") / "episodes.jsonl"
    path, where = inside(root, relative, "the file"), str(root / relative)
    if not path.is_file():
        raise DatasetError(f"the LeRobot {info.version} dataset {root} has no meta/episodes.jsonl")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise DatasetError(f"{where}: cannot read it: {err}") from None
    episodes = []
    for line_number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        at = f"{where} line {line_number}"
        try:
            record = json_object(json.loads(line), at)
        except json.JSONDecodeError as err:
            raise DatasetError(f"{at}: not JSON: {err}") from None
        episode = integer(record, "episode_index", at)
        episodes.append((episode, integer(record, "length", f"{at} (episode {episode})", minimum=1)))
    if not episodes:
        raise DatasetError(f"{where}: lists no episode")
    clips: dict[str, list[Clip]] = {camera: [] for camera in info.cameras}
    from_index = 0
    for episode, length in sorted(episodes):
        for camera in info.cameras:
            video = video_file(info, episode_chunk=episode // info.chunks_size, video_key=camera, episode_index=episode)
            clips[camera].append(Clip(episode, camera, video, 0, length, from_index))
        from_index += length
    return clips, {episode: where for episode, _ in episodes}
