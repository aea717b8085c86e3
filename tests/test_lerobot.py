"""rsp_zoo.data._lerobot (the LeRobot reader) and `rsp-zoo embed --lerobot`, on the fixture LeRobot's writer made.

tests/fixtures/lerobot_tiny (tests/fixtures/write_lerobot_fixture.py): three episodes of 20, 14
and 26 frames, coloured red, green and blue, a white square moving one pixel a frame; two
cameras, each one AV1 mp4 holding the three episodes back to back.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute
import pyarrow.parquet as pq
import pytest
import torch
from _lerobot_helpers import (
    DATA_FILE,
    EPISODES_FILE,
    FIXTURE,
    TOP,
    V3_VIDEO_PATH,
    WRIST,
    copy_fixture,
    copy_outside,
    edit_info,
    edit_table,
    rename_camera,
    replace_with_link,
    set_values,
    write_v21,
)

import rsp_zoo
from rsp_zoo.cli._main import main
from rsp_zoo.data._lerobot import INFO, is_lerobot_root, read_dataset
from rsp_zoo.data._video import read_frames
from rsp_zoo.errors import DatasetError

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


def test_reads_a_v21_dataset(tmp_path):
    write_v21(tmp_path, [5, 7])
    dataset = read_dataset(tmp_path)
    clips = dataset.clips["observation.images.cam"]
    assert [(c.start_frame, c.length, c.from_index) for c in clips] == [(0, 5, 0), (0, 7, 5)]
    rows = list(dataset.iter_frames("observation.images.cam"))
    assert [r["index"] for r, _ in rows] == list(range(12))
    assert [int(np.argmax(f[-2:, -2:].reshape(-1, 3).mean(0))) for _, f in rows] == [0] * 5 + [1] * 7


@pytest.mark.parametrize(
    "damage,message",
    [
        (lambda root: (root / "meta" / "info.json").unlink(), "has no meta/info.json"),
        (lambda root: edit_info(root, codebase_version="v1.6"), "v1.6 is not supported"),
        (lambda root: edit_info(root, features={"x": {"dtype": "image"}}), "stored as images"),
        (lambda root: shutil.rmtree(root / "videos" / WRIST), f"lacks the video file videos/{WRIST}/.* episode 0 of"),
        (lambda root: shutil.rmtree(root / "meta" / "episodes"), "no meta/episodes"),
    ],
)
def test_bad_datasets_raise_naming_the_problem(tmp_path, damage, message):
    root = copy_fixture(tmp_path)
    damage(root)
    with pytest.raises(ValueError, match=message):
        read_dataset(root)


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


# ---------------------------------------------------------------------------------------- only inside the root


@pytest.mark.parametrize(
    "damage",
    [
        pytest.param(lambda root, out: edit_info(root, video_path=f"{out}/{V3_VIDEO_PATH[7:]}"), id="absolute"),
        pytest.param(lambda root, out: edit_info(root, video_path=f"../outside/{V3_VIDEO_PATH[7:]}"), id="dotdot"),
        pytest.param(lambda root, out: rename_camera(root, TOP, f"../../outside/{TOP}"), id="camera-dotdot"),
        pytest.param(lambda root, out: rename_camera(root, TOP, ".."), id="camera-is-dotdot"),
        pytest.param(lambda root, out: replace_with_link(root / "videos" / TOP, out / TOP), id="video-folder-link"),
        pytest.param(lambda root, out: _link_out(root, out, DATA_FILE), id="data-file-link"),
        pytest.param(lambda root, out: _link_out(root, out, DATA_FILE, Path("data")), id="data-folder-link"),
        pytest.param(lambda root, out: _link_out(root, out, EPISODES_FILE), id="episodes-link"),
        pytest.param(lambda root, out: _link_out(root, out, EPISODES_FILE, Path("meta/episodes")), id="episodes-dir"),
        pytest.param(lambda root, out: _link_out(root, out, INFO), id="info-link"),
        pytest.param(lambda root, out: _link_out(root, out, INFO, Path("meta")), id="meta-folder-link"),
    ],
)
def test_nothing_outside_the_root_is_read(tmp_path, damage):
    root = copy_fixture(tmp_path)
    outside = copy_outside(root)
    damage(root, outside)
    with pytest.raises(DatasetError, match=r"leads out of the dataset root|must be one plain name"):
        read_dataset(root)


def _link_out(root: Path, out: Path, relative: Path, link: Path | None = None) -> None:
    """Copy ``root / relative`` into ``out`` and make ``link`` (default: the file itself) a link to the copy."""
    (out / "copied" / relative).parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(root / relative, out / "copied" / relative)
    replace_with_link(root / (link or relative), out / "copied" / (link or relative))


def test_links_inside_the_root_are_followed(tmp_path):
    root = copy_fixture(tmp_path)
    (root / "store").mkdir()
    shutil.move(root / "videos" / TOP, root / "store" / "top")
    (root / "videos" / TOP).symlink_to("../store/top", target_is_directory=True)
    edit_info(root, video_path="videos/../videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
    clips = read_dataset(root).clips[TOP]
    assert [c.length for c in clips] == LENGTHS and read_dataset(tmp_path / "copy" / ".." / "copy").name == "copy"


@pytest.mark.parametrize(
    "template,message",
    [
        ("videos/{video_key.__class__.__mro__}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
         "uses the field {video_key.__class__.__mro__}"),
        ("videos/{video_key[0]}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", r"uses the field {video_key\[0\]}"),
        ("videos/{0}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", "uses the field {0}"),
        ("videos/{}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", "uses the field {}"),
        ("videos/{video_key}/{episode_index:06d}/file-{file_index:03d}.mp4", "uses the field {episode_index}"),
        ("videos/{video_key!r}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", "formats {video_key!r}"),
        ("videos/{video_key:>40}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", "formats {video_key:>40}"),
        ("videos/{video_key}/chunk-{chunk_index:{file_index}}/file-{file_index:03d}.mp4",
         "formats {chunk_index:{file_index}}"),
        ("videos/{video_key}/chunk-{chunk_index:x}/file-{file_index:03d}.mp4", "formats {chunk_index:x}"),
        ("videos/{video_key}/chunk-{chunk_index:03d}.mp4", r"lacks \['file_index'\]"),
        ("videos/observation.images.top/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", r"lacks \['video_key'\]"),
        ("videos/{video_key/chunk.mp4", "is not a template"),
        (42, "video_path must be a string, not 42"),
    ],
)  # fmt: skip
def test_video_path_takes_only_lerobots_fields(tmp_path, template, message):
    root = copy_fixture(tmp_path)
    edit_info(root, video_path=template)
    with pytest.raises(DatasetError, match=rf"info.json: video_path .*{message}|{message}"):
        read_dataset(root)


# ---------------------------------------------------------------------------------------- metadata checked


def _write_info(root: Path, text: str) -> None:
    (root / INFO).write_text(text)


@pytest.mark.parametrize(
    "damage,message",
    [
        (lambda root: edit_info(root, fps=0), "info.json: fps must be a number > 0, not 0"),
        (lambda root: edit_info(root, fps=-10), "fps must be a number > 0, not -10"),
        (lambda root: edit_info(root, fps=float("nan")), "fps must be a number > 0, not nan"),
        (lambda root: edit_info(root, fps="10"), "fps must be a number > 0, not '10'"),
        (lambda root: edit_info(root, fps=None), "fps must be a number > 0, not null"),
        (lambda root: edit_info(root, fps=True), "fps must be a number > 0, not True"),
        (lambda root: edit_info(root, fps=...), "info.json: has no fps"),
        (lambda root: edit_info(root, fps=1e308), r"from_timestamp 2.0 times fps 1e\+308 is no frame"),
        (lambda root: edit_info(root, codebase_version=...), "info.json: has no codebase_version"),
        (lambda root: edit_info(root, video_path=...), "info.json: has no video_path"),
        (lambda root: edit_info(root, features=...), "info.json: has no features"),
        (lambda root: edit_info(root, features=[TOP]), "features must be an object .* not a list"),
        (lambda root: edit_info(root, features={TOP: "video"}), f"feature '{TOP}' must be an object .* not a string"),
        (lambda root: edit_info(root, features={"a/b": {"dtype": "video"}}), "'a/b' must be one plain name"),
        (lambda root: _write_info(root, "[1, 2]"), "info.json: must hold a JSON object, not a list"),
        (lambda root: _write_info(root, "{not json"), "info.json: cannot read it as JSON"),
        (lambda root: _write_info(root, "null"), "must hold a JSON object, not a null"),
    ],
)
def test_bad_info_json_is_one_dataset_error(tmp_path, damage, message):
    root = copy_fixture(tmp_path)
    damage(root)
    with pytest.raises(DatasetError, match=message):
        read_dataset(root)


def _from_timestamp(camera: str = TOP) -> str:
    return f"videos/{camera}/from_timestamp"


EPISODE_DAMAGE = [
    ((_from_timestamp(), 1, 1.5), rf"episode 1 of {TOP} in videos/{TOP}/chunk-000/file-000.mp4 starts at frame 15, "
                                  r"before the end of episode 0 \(frame 0 .. 19\)"),
    ([(_from_timestamp(WRIST), 0, 4.0), (f"videos/{WRIST}/to_timestamp", 0, 6.0)],
     f"episode 1 of {WRIST} .* starts at frame 20, before the end of episode 0 \\(frame 40 .. 59\\)"),
    ([("dataset_from_index", 1, 10), ("dataset_to_index", 1, 24)],
     "episode 1 starts at dataset_from_index 10, before the end of episode 0"),
    ((_from_timestamp(), 1, None), f"episode 1: {_from_timestamp()} must be a number >= 0, not null"),
    ((_from_timestamp(), 1, -0.5), f"episode 1: {_from_timestamp()} must be a number >= 0, not -0.5"),
    ((_from_timestamp(), 1, float("nan")), f"episode 1: {_from_timestamp()} must be a number >= 0, not nan"),
    ((f"videos/{TOP}/to_timestamp", 1, 1.0), f"episode 1: videos/{TOP}/to_timestamp 1.0 is not after .* 2.0"),
    (("length", 1, 0), "episode 1: length must be an integer >= 1, not 0"),
    (("length", 1, -3), "episode 1: length must be an integer >= 1, not -3"),
    (("length", 1, None), "episode 1: length must be an integer >= 1, not null"),
    (("episode_index", 1, 0), "episode 0 is listed twice"),
    (("episode_index", 1, None), "file-000.parquet: episode_index must be an integer >= 0, not null"),
    (("episode_index", 1, -1), "file-000.parquet: episode_index must be an integer >= 0, not -1"),
    (("dataset_from_index", 1, None), "episode 1: dataset_from_index must be an integer >= 0, not null"),
    (("dataset_to_index", 1, 40), r"episode 1: dataset_to_index 40 is not dataset_from_index \+ length \(20 \+ 14\)"),
    ((f"videos/{TOP}/chunk_index", 2, None), f"episode 2: videos/{TOP}/chunk_index must be an integer >= 0, not null"),
    ((f"videos/{TOP}/file_index", 2, -1), f"episode 2: videos/{TOP}/file_index must be an integer >= 0, not -1"),
    ([("dataset_from_index", 2, 40), ("dataset_to_index", 2, 66)],
     r"row 34 \(index 34, episode 2\): index 34 is not dataset_from_index \+ frame_index \(40 \+ 0"),
]  # fmt: skip


@pytest.mark.parametrize("cell,message", EPISODE_DAMAGE)
def test_inconsistent_episodes_metadata_is_an_error(tmp_path, cell, message):
    root = copy_fixture(tmp_path)
    for one in cell if isinstance(cell, list) else [cell]:
        set_values(root / EPISODES_FILE, *one)
    with pytest.raises(DatasetError, match=rf"meta/episodes/chunk-000/file-000.parquet: .*{message}|{message}"):
        read_dataset(root)


def _drop_episode(table: pa.Table, episode: int) -> pa.Table:
    return table.filter(pa.compute.not_equal(table.column("episode_index"), episode))


DATA_DAMAGE = [
    (lambda path: edit_table(path, lambda t: pa.concat_tables([t, t.slice(5, 1)])),
     r"row 60 \(index 5, episode 0\): has the index of .* row 5 \(index 5, episode 0\)"),
    (lambda path: set_values(path, "index", 3, None), r"file-000.parquet: row 3: index is null"),
    (lambda path: set_values(path, "episode_index", 3, None), r"file-000.parquet: row 3: episode_index is null"),
    (lambda path: set_values(path, "frame_index", 3, -1),
     r"row 3 \(index 3, episode 0\): frame_index -1 is outside the episode's frames 0 .. 19"),
    (lambda path: set_values(path, "frame_index", 21, 14),
     r"row 21 \(index 21, episode 1\): frame_index 14 is outside the episode's frames 0 .. 13 \(length 14"),
    (lambda path: set_values(path, "frame_index", 4, 3), r"row 4 .* has the episode_index and frame_index of .* row 3"),
    (lambda path: set_values(path, "index", 0, -1), r"row 0 \(index -1, episode 0\): index must be >= 0, not -1"),
    (lambda path: set_values(path, "index", 59, 100),
     r"row 59 \(index 100, episode 2\): index 100 is not dataset_from_index \+ frame_index \(34 \+ 25"),
    (lambda path: edit_table(path, lambda t: t.slice(0, 0)), "episode 0 has length 20, but the data table has 0 rows"),
    (lambda path: set_values(path, "episode_index", 59, 7), r"row 59 .*: meta/episodes does not list episode 7"),
    (lambda path: edit_table(path, lambda t: _drop_episode(t, 2)),
     "meta/episodes: episode 2 has length 26, but the data table has 0 rows of it"),
    (lambda path: edit_table(path, lambda t: t.slice(0, 59)), "episode 2 has length 26, but .* 25 rows"),
    (lambda path: edit_table(path, lambda t: t.set_column(t.schema.get_field_index("index"), "index",
                                                          pa.array(np.arange(60.0)))),
     "file-000.parquet: the column index must hold integers, not double"),
    (lambda path: edit_table(path, lambda t: t.drop_columns(["frame_index"])), r"lacks the columns \['frame_index'\]"),
    (lambda path: path.write_bytes(b"not parquet"), "file-000.parquet: cannot read it as parquet"),
    (lambda path: path.unlink(), "has no data/\\*\\*.parquet files"),
]  # fmt: skip


@pytest.mark.parametrize("damage,message", DATA_DAMAGE)
def test_a_data_table_that_disagrees_with_the_episodes_is_an_error(tmp_path, damage, message):
    root = copy_fixture(tmp_path)
    damage(root / DATA_FILE)
    with pytest.raises(DatasetError, match=message):
        read_dataset(root)


def test_an_episode_past_the_end_of_its_video_is_an_error(tmp_path):
    root = copy_fixture(tmp_path)
    set_values(root / EPISODES_FILE, _from_timestamp(), 2, 3.5)  # frames 35 .. 60 of a 60-frame video
    dataset = read_dataset(root)
    message = rf"episode 2 of {TOP} ends at frame 60 of videos/{TOP}/chunk-000/file-000.mp4, which has 60 frames"
    with pytest.raises(DatasetError, match=message):
        dataset.video_frames(TOP)
    with pytest.raises(DatasetError, match=message):
        next(dataset.iter_frames(TOP))
    assert set(dataset.video_frames(WRIST).values()) == {60}


def test_an_episodes_table_without_rows_is_an_error(tmp_path):
    root = copy_fixture(tmp_path)
    edit_table(root / EPISODES_FILE, lambda table: table.slice(0, 0))
    with pytest.raises(DatasetError, match=r"meta/episodes: its parquet files list no episode"):
        read_dataset(root)


def test_fps_that_is_not_the_videos_rate_is_an_error(tmp_path):
    root = copy_fixture(tmp_path)
    edit_info(root, fps=20)  # the starts 0, 40, 68 still follow each other: only the video tells
    with pytest.raises(DatasetError, match=rf"info.json: fps 20, but videos/{TOP}/.* plays at 10 frames a second"):
        read_dataset(root).video_frames(TOP)


@pytest.fixture(scope="module")
def v21_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("v21") / "dataset"
    write_v21(root, [5, 7])
    return root


def _jsonl(root: Path, *lines: str) -> None:
    (root / "meta" / "episodes.jsonl").write_text("".join(line + "\n" for line in lines))


V21_DAMAGE = [
    (lambda root: edit_info(root, chunks_size=0), "info.json: chunks_size must be an integer >= 1, not 0"),
    (lambda root: edit_info(root, chunks_size="1000"), "chunks_size must be an integer >= 1, not '1000'"),
    (lambda root: edit_info(root, fps=0), "info.json: fps must be a number > 0, not 0"),
    (lambda root: _jsonl(root, '{"episode_index": 0, "length": 5}', '{"episode_index": 1, "tasks": []}'),
     r"episodes.jsonl line 2 \(episode 1\): has no length"),
    (lambda root: _jsonl(root, '{"episode_index": 0, "length": 0}', '{"episode_index": 1, "length": 7}'),
     r"episodes.jsonl line 1 \(episode 0\): length must be an integer >= 1, not 0"),
    (lambda root: _jsonl(root, '{"length": 5}'), "episodes.jsonl line 1: has no episode_index"),
    (lambda root: _jsonl(root, '{"episode_index": "0", "length": 5}'), "episode_index must be .* not '0'"),
    (lambda root: _jsonl(root, "[0, 5]"), "episodes.jsonl line 1: must hold a JSON object, not a list"),
    (lambda root: _jsonl(root, "", "  "), "episodes.jsonl: lists no episode"),
    (lambda root: edit_info(root, chunks_size=None), "info.json: chunks_size must be an integer >= 1, not null"),
    (lambda root: edit_info(root, fps=20), "info.json: fps 20, but .*episode_000000.mp4 plays at 10 frames a second"),
    (lambda root: (root / "meta" / "episodes.jsonl").unlink(), "has no meta/episodes.jsonl"),
    (lambda root: _jsonl(root, "{0: 5}"), "episodes.jsonl line 1: not JSON"),
    (lambda root: _jsonl(root, '{"episode_index": 0, "length": 5}', '{"episode_index": 0, "length": 7}'),
     "episodes.jsonl: episode 0 is listed twice"),
    (lambda root: _jsonl(root, '{"episode_index": 0, "length": 5}'),
     r"row 0 \(index 5, episode 1\): meta/episodes.jsonl does not list episode 1"),
    (lambda root: edit_info(root, video_path="../../{video_key}/episode_{episode_index:06d}.mp4"),
     "leads out of the dataset root"),
    (lambda root: edit_info(root, video_path="videos/{video_key}/{chunk_index:03d}/{episode_index:06d}.mp4"),
     "uses the field {chunk_index}: a LeRobot v2 video_path has only the fields video_key, episode_chunk"),
    (lambda root: edit_info(root, video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode.mp4"),
     r"lacks \['episode_index'\]"),
]  # fmt: skip


@pytest.mark.parametrize("damage,message", V21_DAMAGE)
def test_bad_v21_metadata_is_an_error(tmp_path, v21_root, damage, message):
    root = Path(shutil.copytree(v21_root, tmp_path / "copy"))
    damage(root)
    with pytest.raises(DatasetError, match=message):
        read_dataset(root).video_frames("observation.images.cam")


def test_without_pyarrow_the_error_names_the_extra(v21_root, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow then fails
    with pytest.raises(ModuleNotFoundError, match=r"pip install 'rsp-zoo\[lerobot\]'"):
        read_dataset(v21_root)


def test_a_v21_episode_longer_than_its_video_is_an_error(tmp_path, v21_root):
    root = Path(shutil.copytree(v21_root, tmp_path / "copy"))
    _jsonl(root, '{"episode_index": 0, "length": 5}', '{"episode_index": 1, "length": 8}')
    row = pa.table({name: pa.array([value], pa.int64()) for name, value in (("index", 12), ("episode_index", 1),
                                                                              ("frame_index", 7))})  # fmt: skip
    edit_table(next((root / "data").rglob("episode_000001.parquet")), lambda table: pa.concat_tables([table, row]))
    with pytest.raises(DatasetError, match=r"episode 1 of observation.images.cam ends at frame 7 of .*, which has 7"):
        read_dataset(root).video_frames("observation.images.cam")


# ---------------------------------------------------------------------------------------- one line on the CLI


def _embed(root: Path, tmp_path: Path, *flags: str) -> list[str]:
    out = tmp_path / "out.safetensors"
    argv = ["embed", "--lerobot", str(root), "--out", str(out), "--random-init", "--fp32", "--no-progress", *flags]
    assert main(argv) == 1 and not out.exists()
    return argv


@pytest.mark.parametrize(
    "damage,message",
    [
        (lambda root: edit_info(root, fps=0), "fps must be a number > 0, not 0"),
        (lambda root: edit_info(root, video_path="{video_key.__class__.__mro__}"), "uses the field"),
        (lambda root: edit_info(root, video_path=f"../outside/{V3_VIDEO_PATH[7:]}"), "leads out of the dataset root"),
        (lambda root: _write_info(root, "[]"), "must hold a JSON object, not a list"),
        (lambda root: edit_info(root, features=[]), "features must be an object"),
        (lambda root: set_values(root / EPISODES_FILE, _from_timestamp(), 1, None), "from_timestamp must be a number"),
        (lambda root: set_values(root / EPISODES_FILE, _from_timestamp(), 2, 3.5), "ends at frame 60"),
        (lambda root: set_values(root / DATA_FILE, "index", 3, None), "index is null"),
        (lambda root: edit_table(root / DATA_FILE, lambda t: pa.concat_tables([t, t.slice(5, 1)])), "has the index of"),
        (lambda root: set_values(root / DATA_FILE, "frame_index", 3, -1), "frame_index -1 is outside"),
        (lambda root: edit_info(root, fps=20), "plays at 10 frames a second"),
        (lambda root: rename_camera(root, TOP, ".."), "must be one plain name"),
        (lambda root: replace_with_link(root / "videos" / TOP, root.parent / "outside" / TOP), "leads out of"),
        (lambda root: edit_info(root, video_path="{video_key}/{episode_chunk}/{file_index}"), "uses the field"),
    ],
)
def test_embed_lerobot_bad_dataset_is_one_error_line(tmp_path, capsys, damage, message):
    root = copy_fixture(tmp_path)
    copy_outside(root)
    damage(root)
    _embed(root, tmp_path, "--camera", TOP)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err and len(lines) == 1 and lines[0].startswith("rsp-zoo: error: "), err
    assert message in lines[0], lines[0]


def test_embed_lerobot_camera_that_is_not_a_video_is_one_error_line(tmp_path, capsys):
    _embed(FIXTURE, tmp_path, "--camera", "observation.state")
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "camera 'observation.state' is not in the LeRobot dataset" in lines[0], lines
