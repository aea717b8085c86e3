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
:mod:`rsp_zoo.video` (PyAV), so no episode is decoded into its neighbour. Parquet is read with
pyarrow (the ``lerobot`` extra).
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

VERSIONS = ("v3.0", "v2.1", "v2.0")
INFO = Path("meta") / "info.json"
INDEX_COLUMNS = ("index", "episode_index", "frame_index")
_READ_CHUNK = 64  # frames decoded per seek when an episode is read in order


def _pyarrow_parquet():  # pyarrow.parquet, an optional dependency
    try:
        import pyarrow.parquet as pq
    except ModuleNotFoundError:
        raise ModuleNotFoundError(
            "reading LeRobot datasets needs pyarrow: pip install 'rsp-zoo[lerobot]'", name="pyarrow"
        ) from None
    return pq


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

    root, name: the folder and its name; version: ``codebase_version``; fps: frames per second;
    cameras: the video features' keys; clips: ``{camera: [Clip per episode, in episode order]}``.
    """

    root: Path
    name: str
    version: str
    fps: float
    cameras: tuple[str, ...]
    clips: dict[str, list[Clip]]

    def check_cameras(self, cameras: Sequence[str] | None) -> list[str]:
        """The cameras asked for (all when None), each checked; an unknown one raises naming the cameras."""
        if not cameras:
            return list(self.cameras)
        bad = [c for c in cameras if c not in self.cameras]
        if bad:
            raise ValueError(f"camera {bad[0]!r} is not in the LeRobot dataset {self.name}: choose from {self.cameras}")
        return list(dict.fromkeys(cameras))

    def frame_table(self) -> dict[str, np.ndarray]:
        """``index``, ``episode_index`` and ``frame_index`` of every frame, in the dataset's order (by ``index``)."""
        pq = _pyarrow_parquet()
        files = sorted((self.root / "data").rglob("*.parquet"))
        if not files:
            raise ValueError(f"the LeRobot dataset {self.root} has no data/**.parquet files")
        columns: dict[str, list[np.ndarray]] = {c: [] for c in INDEX_COLUMNS}
        for path in files:
            table = pq.read_table(path, columns=list(INDEX_COLUMNS))
            for name in INDEX_COLUMNS:
                columns[name].append(table.column(name).to_numpy().astype(np.int64))
        table = {name: np.concatenate(parts) for name, parts in columns.items()}
        order = np.argsort(table["index"], kind="stable")
        return {name: values[order] for name, values in table.items()}

    def iter_frames(
        self, camera: str, table: dict[str, np.ndarray] | None = None
    ) -> Iterator[tuple[dict[str, int], np.ndarray]]:
        """Yield ``({"index", "episode_index", "frame_index"}, (H, W, 3) uint8 frame)`` for every frame, in order.

        ``table`` is :meth:`frame_table` when the caller has read it already.

        Raises:
            ValueError: a frame whose episode the metadata lacks, or a frame past its episode's length.
        """
        from rsp_zoo.data._video import read_frames

        clips = {clip.episode_index: clip for clip in self.clips[self.check_cameras([camera])[0]]}
        table = self.frame_table() if table is None else table
        rows = len(table["index"])
        start = 0
        while start < rows:  # runs of consecutive rows of one episode, read _READ_CHUNK frames a seek
            episode = int(table["episode_index"][start])
            end = start + 1
            while end < rows and end - start < _READ_CHUNK and table["episode_index"][end] == episode:
                end += 1
            clip = clips.get(episode)
            if clip is None:
                raise ValueError(
                    f"{self.name}: frame index {table['index'][start]} is of episode {episode}, "
                    "which meta/episodes does not list"
                )
            wanted = table["frame_index"][start:end]
            if wanted.min() < 0 or wanted.max() >= clip.length:
                raise ValueError(
                    f"{self.name}: episode {episode} has frame_index {wanted.max()}, past its "
                    f"length {clip.length} in meta/episodes"
                )
            frames = read_frames(self.root / clip.video, (clip.start_frame + wanted).tolist())
            for i, frame in enumerate(frames):
                yield {name: int(table[name][start + i]) for name in INDEX_COLUMNS}, frame
            start = end


def read_dataset(root: str | Path) -> LeRobotRoot:
    """Read a LeRobot dataset's metadata (v3.0 or v2.1): its cameras and where each episode's frames are.

    Raises:
        ValueError: naming the problem and the file: no ``meta/info.json``, an unsupported version,
            no video camera, episodes metadata that is missing or lacks a camera's columns, a
            video file that does not exist.
    """
    root = Path(root)
    if not is_lerobot_root(root):
        raise ValueError(f"{str(root)!r} is not a LeRobot dataset root: it has no {INFO.as_posix()}")
    info = json.loads((root / INFO).read_text())
    version = str(info.get("codebase_version"))
    if version not in VERSIONS:
        raise ValueError(
            f"{root / INFO}: LeRobot format {version} is not supported (only {', '.join(VERSIONS)}): convert it "
            "with LeRobot's own converter (python -m lerobot.scripts.convert_dataset_v21_to_v30)"
        )
    features: dict[str, Any] = info.get("features", {})
    cameras = tuple(key for key, feature in features.items() if feature.get("dtype") == "video")
    if not cameras:
        images = [key for key, feature in features.items() if feature.get("dtype") == "image"]
        stored = f": its cameras {images} are stored as images in parquet, which is not read" if images else ""
        raise ValueError(f"the LeRobot dataset {root} has no video camera{stored}")
    fps = float(info["fps"])
    read = _v3_clips if version == "v3.0" else _v2_clips
    clips = {camera: read(root, info, camera, fps) for camera in cameras}
    for camera_clips in clips.values():
        for video in sorted({clip.video for clip in camera_clips}):
            if not (root / video).is_file():
                raise ValueError(f"the LeRobot dataset {root} lacks the video file {video} its metadata names")
    return LeRobotRoot(root, root.resolve().name, version, fps, cameras, clips)


def _v3_clips(root: Path, info: dict[str, Any], camera: str, fps: float) -> list[Clip]:
    pq = _pyarrow_parquet()
    files = sorted((root / "meta" / "episodes").rglob("*.parquet"))
    if not files:
        raise ValueError(f"the LeRobot v3.0 dataset {root} has no meta/episodes/**.parquet files")
    prefix = f"videos/{camera}/"
    wanted = ["episode_index", "length", "dataset_from_index"] + [
        prefix + c for c in ("chunk_index", "file_index", "from_timestamp")
    ]
    clips = []
    for path in files:
        names = pq.read_schema(path).names
        missing = [c for c in wanted if c not in names]
        if missing:
            raise ValueError(f"{path}: the episodes metadata lacks the columns {missing}")
        for row in pq.read_table(path, columns=wanted).to_pylist():
            video = info["video_path"].format(
                video_key=camera, chunk_index=row[prefix + "chunk_index"], file_index=row[prefix + "file_index"]
            )
            start = int(round(row[prefix + "from_timestamp"] * fps))
            clips.append(Clip(row["episode_index"], camera, video, start, row["length"], row["dataset_from_index"]))
    return sorted(clips, key=lambda clip: clip.episode_index)


def _v2_clips(root: Path, info: dict[str, Any], camera: str, fps: float) -> list[Clip]:
    path = root / "meta" / "episodes.jsonl"
    if not path.is_file():
        raise ValueError(f"the LeRobot {info['codebase_version']} dataset {root} has no meta/episodes.jsonl")
    episodes = sorted(
        (json.loads(line) for line in path.read_text().splitlines() if line.strip()), key=lambda e: e["episode_index"]
    )
    clips, from_index = [], 0
    for episode in episodes:
        index = int(episode["episode_index"])
        chunk = index // int(info.get("chunks_size", 1000))
        video = info["video_path"].format(episode_chunk=chunk, video_key=camera, episode_index=index)
        clips.append(Clip(index, camera, video, 0, int(episode["length"]), from_index))
        from_index += int(episode["length"])
    return clips
