"""Helpers for the LeRobot tests: the v3.0 fixture, copies of it with one thing broken, a v2.1 writer."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

# Three episodes of 20, 14 and 26 frames at 10 fps, two cameras (tests/fixtures/write_lerobot_fixture.py).
FIXTURE = Path(__file__).resolve().parent / "fixtures" / "lerobot_tiny"
TOP, WRIST = "observation.images.top", "observation.images.wrist"
EPISODES_FILE = Path("meta") / "episodes" / "chunk-000" / "file-000.parquet"
DATA_FILE = Path("data") / "chunk-000" / "file-000.parquet"
V3_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


def copy_fixture(tmp_path: Path, name: str = "copy") -> Path:
    return Path(shutil.copytree(FIXTURE, tmp_path / name))


def copy_outside(root: Path) -> Path:
    """A copy of the fixture's videos beside ``root`` (``root.parent / "outside"``), where no read may go."""
    return Path(shutil.copytree(FIXTURE / "videos", root.parent / "outside", dirs_exist_ok=True))


def replace_with_link(link: Path, target: Path) -> None:
    """Replace the file or folder ``link`` with a symlink to ``target``."""
    if link.is_dir():
        shutil.rmtree(link)
    else:
        link.unlink()
    link.symlink_to(target, target_is_directory=target.is_dir())


def edit_info(root: Path, **changes: Any) -> None:
    """Set (or, for a value of ``...``, remove) fields of ``meta/info.json``."""
    path = root / "meta" / "info.json"
    info = {**json.loads(path.read_text()), **changes}
    path.write_text(json.dumps({key: value for key, value in info.items() if value is not ...}))


def edit_table(path: Path, change: Callable[[pa.Table], pa.Table]) -> None:
    pq.write_table(change(pq.read_table(path)), path)


def set_values(path: Path, name: str, row: int, value: Any) -> None:
    """Set one cell of a parquet file (None: a null), keeping the column's type."""

    def change(table: pa.Table) -> pa.Table:
        values = table.column(name).to_pylist()
        values[row] = value
        field = table.schema.field(name)
        return table.set_column(table.schema.get_field_index(name), field, pa.array(values, field.type))

    edit_table(path, change)


def rename_camera(root: Path, old: str, new: str) -> None:
    """Rename a video feature in meta/info.json and the episodes' columns (its mp4 stays where it was)."""
    info = json.loads((root / "meta" / "info.json").read_text())
    features = {new if key == old else key: value for key, value in info["features"].items()}
    edit_info(root, features=features)
    prefix = f"videos/{old}/"
    edit_table(
        root / EPISODES_FILE,
        lambda table: table.rename_columns(
            [f"videos/{new}/{c[len(prefix) :]}" if c.startswith(prefix) else c for c in table.column_names]
        ),
    )


def write_v21(root: Path, lengths: list[int]) -> None:
    """A LeRobot v2.1 dataset after its spec: one mp4 per episode, meta/episodes.jsonl, one parquet per episode."""
    import av

    info = {
        "codebase_version": "v2.1",
        "fps": 10,
        "chunks_size": 1000,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": {"observation.images.cam": {"dtype": "video", "shape": [32, 32, 3]}},
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    episodes = [{"episode_index": e, "tasks": ["t"], "length": n} for e, n in enumerate(lengths)]
    (root / "meta" / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
    index = 0
    for e, n in enumerate(lengths):
        video = root / info["video_path"].format(episode_chunk=0, video_key="observation.images.cam", episode_index=e)
        video.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(video), "w") as container:
            stream = container.add_stream("libx264", rate=10)
            stream.width = stream.height = 32
            stream.pix_fmt = "yuv420p"
            for t in range(n):
                image = np.zeros((32, 32, 3), np.uint8)
                image[..., e] = 200
                image[12:20, 2 + t : 8 + t] = 255
                container.mux(stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")))
            container.mux(stream.encode())
        data = root / info["data_path"].format(episode_chunk=0, episode_index=e)
        data.parent.mkdir(parents=True, exist_ok=True)
        table = {"index": range(index, index + n), "episode_index": [e] * n, "frame_index": range(n)}
        pq.write_table(pa.table({k: pa.array(list(v), pa.int64()) for k, v in table.items()}), data)
        index += n
