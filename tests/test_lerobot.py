"""rsp_zoo.lerobot (the LeRobot format reader) and `rsp-zoo embed --lerobot`, on the fixture LeRobot's writer made.

tests/fixtures/lerobot_tiny (tests/fixtures/write_lerobot_fixture.py): three episodes of 20, 14
and 26 frames, coloured red, green and blue, a white square moving one pixel a frame; two
cameras, each one AV1 mp4 holding the three episodes back to back.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

import rsp_zoo
from rsp_zoo.cli._main import main
from rsp_zoo.data._lerobot import is_lerobot_root, read_dataset
from rsp_zoo.data._video import read_frames

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "lerobot_tiny"
TOP, WRIST = "observation.images.top", "observation.images.wrist"
LENGTHS = [20, 14, 26]


def episode_of(frame: np.ndarray) -> int:
    """The episode a fixture frame shows: its colour (0 red, 1 green, 2 blue), read below the square."""
    return int(np.argmax(frame[-4:, -4:].reshape(-1, 3).mean(0)))


def square_column(frame: np.ndarray) -> int:
    """The first column of the white square in row 16: 4 + the frame's index in its episode."""
    return int(np.argmax(frame[16].min(-1) > 180))


def test_reads_the_v3_fixture_metadata():
    dataset = read_dataset(FIXTURE)
    assert is_lerobot_root(FIXTURE) and not is_lerobot_root(FIXTURE / "meta")
    assert (dataset.version, dataset.fps, dataset.cameras) == ("v3.0", 10.0, (TOP, WRIST))
    for camera in (TOP, WRIST):
        clips = dataset.clips[camera]
        assert [c.length for c in clips] == LENGTHS
        assert [c.start_frame for c in clips] == [0, 20, 34]  # the episodes share one concatenated mp4
        assert [c.from_index for c in clips] == [0, 20, 34]
        assert {c.video for c in clips} == {f"videos/{camera}/chunk-000/file-000.mp4"}


@pytest.mark.parametrize("camera", [TOP, WRIST])
def test_each_clip_starts_and_ends_inside_its_episode(camera):
    for clip in read_dataset(FIXTURE).clips[camera]:
        last = clip.start_frame + clip.length - 1
        frames = read_frames(FIXTURE / clip.video, [clip.start_frame, last])
        assert [episode_of(f) for f in frames] == [clip.episode_index] * 2
        assert abs(square_column(frames[0]) - 4) <= 1 and abs(square_column(frames[1]) - (4 + clip.length - 1)) <= 1
        if clip.start_frame:  # the frame before is the previous episode's last
            assert episode_of(read_frames(FIXTURE / clip.video, [clip.start_frame - 1])[0]) == clip.episode_index - 1


def test_iter_frames_follows_the_data_table():
    dataset = read_dataset(FIXTURE)
    data = pq.read_table(FIXTURE / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    rows = list(dataset.iter_frames(TOP))
    assert [r for r, _ in rows] == [
        {"index": i, "episode_index": e, "frame_index": f}
        for i, e, f in zip(data["index"], data["episode_index"], data["frame_index"], strict=True)
    ]
    assert [episode_of(frame) for _, frame in rows] == [r["episode_index"] for r, _ in rows]
    assert all(abs(square_column(frame) - 4 - r["frame_index"]) <= 1 for r, frame in rows)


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


def test_reads_a_v21_dataset(tmp_path):
    write_v21(tmp_path, [5, 7])
    dataset = read_dataset(tmp_path)
    clips = dataset.clips["observation.images.cam"]
    assert [(c.start_frame, c.length, c.from_index) for c in clips] == [(0, 5, 0), (0, 7, 5)]
    rows = list(dataset.iter_frames("observation.images.cam"))
    assert [r["index"] for r, _ in rows] == list(range(12))
    assert [int(np.argmax(f[-2:, -2:].reshape(-1, 3).mean(0))) for _, f in rows] == [0] * 5 + [1] * 7


def copy_fixture(tmp_path: Path) -> Path:
    return Path(shutil.copytree(FIXTURE, tmp_path / "copy"))


@pytest.mark.parametrize(
    "damage,message",
    [
        (lambda root: (root / "meta" / "info.json").unlink(), "has no meta/info.json"),
        (lambda root: _edit_info(root, codebase_version="v1.6"), "v1.6 is not supported"),
        (lambda root: _edit_info(root, features={"x": {"dtype": "image"}}), "stored as images"),
        (lambda root: shutil.rmtree(root / "videos" / WRIST), f"lacks the video file videos/{WRIST}"),
        (lambda root: shutil.rmtree(root / "meta" / "episodes"), "no meta/episodes"),
    ],
)
def test_bad_datasets_raise_naming_the_problem(tmp_path, damage, message):
    root = copy_fixture(tmp_path)
    damage(root)
    with pytest.raises(ValueError, match=message):
        read_dataset(root)


def _edit_info(root: Path, **changes: object) -> None:
    path = root / "meta" / "info.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))


def test_unknown_camera_names_the_cameras():
    with pytest.raises(ValueError, match=r"'observation.images.side' is not in .* choose from \('observation"):
        read_dataset(FIXTURE).check_cameras(["observation.images.side"])


# ---------------------------------------------------------------------------------------- rsp-zoo embed --lerobot


def test_embed_lerobot_writes_one_row_per_frame_in_dataset_order(tmp_path, capsys):
    out = tmp_path / "top.safetensors"
    argv = ["embed", "--lerobot", str(FIXTURE), "--camera", TOP, "--out", str(out), "--fp32", "--no-progress"]
    assert main(argv) == 0
    assert "60x192 cls embeddings" in capsys.readouterr().out
    from safetensors import safe_open

    with safe_open(str(out), framework="np") as handle:
        header = json.loads(handle.metadata()["rsp_zoo"])
        columns = {name: handle.get_tensor(name) for name in ("embeddings", "index", "episode_index", "frame_index")}
    data = pq.read_table(FIXTURE / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    for name in ("index", "episode_index", "frame_index"):
        assert columns[name].tolist() == data[name]
    assert columns["embeddings"].shape == (60, 192) and columns["embeddings"].dtype == np.float32
    entry = rsp_zoo.model_info(rsp_zoo.DEFAULT_MODEL)
    assert header["model"] == rsp_zoo.DEFAULT_MODEL and header["weights_sha256"] == entry["sha256"]
    assert (header["camera"], header["dataset"], header["lerobot_version"]) == (TOP, "lerobot_tiny", "v3.0")
    # Rows either side of each episode boundary are the frames decoded independently, there.
    model = rsp_zoo.load(rsp_zoo.DEFAULT_MODEL)
    rows = [19, 20, 33, 34]
    frames = read_frames(FIXTURE / f"videos/{TOP}/chunk-000/file-000.mp4", rows)
    with torch.inference_mode():
        expected = rsp_zoo.extract_features(model, rsp_zoo.preprocess(model)(list(frames))).cls.numpy()
    np.testing.assert_allclose(columns["embeddings"][rows], expected, rtol=1e-4, atol=1e-4)


def test_embed_lerobot_parquet_output(tmp_path, capsys):
    out = tmp_path / "wrist.parquet"
    argv = ["embed", rsp_zoo.DEFAULT_MODEL, "--lerobot", str(FIXTURE), "--camera", WRIST, "--out", str(out)]
    assert main([*argv, "--output", "patch", "--fp32", "--no-progress", "--random-init"]) == 0
    table = pq.read_table(out)
    header = json.loads(table.schema.metadata[b"rsp_zoo"])
    assert table.column_names == ["index", "episode_index", "frame_index", "embedding"]
    assert table.column("index").to_pylist() == list(range(60))
    assert table.column("episode_index").to_pylist() == [0] * 20 + [1] * 14 + [2] * 26
    assert header["shape"] == [60, 49, 192] and header["weights_sha256"] is None  # random init: no weights file
    assert len(table.column("embedding")[0]) == 49 * 192


@pytest.mark.parametrize(
    "argv,needles",
    [
        (["--lerobot", str(FIXTURE), "--out", "x.safetensors"], ["has cameras", TOP, "--camera"]),
        (["--lerobot", str(FIXTURE), "--camera", "side", "--out", "x.safetensors"], ["'side' is not in"]),
        (["--lerobot", str(FIXTURE), "--camera", TOP, "--out", "x.npy"], [".safetensors or .parquet"]),
        (["--lerobot", "/nonexistent", "--out", "x.parquet"], ["not a LeRobot dataset root"]),
        (["--camera", TOP, "vit_t16_metaworld", "a.png", "--out", "x.npy"], ["--lerobot ROOT"]),
        (["vit_t16_metaworld", "--out", "x.npy"], ["NAME INPUT"]),
    ],
)
def test_embed_lerobot_bad_usage_is_one_error_line(argv, needles, capsys):
    assert main(["embed", *argv]) == 1
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("rsp-zoo: error: ")
    assert all(needle in lines[0] for needle in needles), lines[0]
