"""``rsp-zoo embed --lerobot ROOT``: per-frame features of one LeRobot camera, aligned to the dataset's frames.

Row i of the result is the frame whose global ``index`` is the i-th in the dataset's order; the
``index``, ``episode_index`` and ``frame_index`` columns travel with the features, so a policy
can join them to the dataset's parquet rows and train on frozen features without decoding video.
The file also records the model, the sha256 of its weights file, the dataset and the camera:

- ``.safetensors``: tensors ``embeddings`` (N, ...) and ``index`` / ``episode_index`` /
  ``frame_index`` (N,) int64; the header JSON in the metadata key ``rsp_zoo``;
- ``.parquet``: columns ``index``, ``episode_index``, ``frame_index`` and ``embedding`` (each
  row's features flattened; ``shape`` in the header gives the array's shape); the header JSON in
  the schema metadata key ``rsp_zoo``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from timm.models.vision_transformer import VisionTransformer

from rsp_zoo.data._fileio import atomic_write, sha256_file
from rsp_zoo.data._lerobot import INDEX_COLUMNS, read_dataset
from rsp_zoo.embed._files import Embeddings, _header, embed_frames

SUFFIXES = (".safetensors", ".parquet")


def weights_sha256(model: VisionTransformer) -> str | None:
    """sha256 of the weights file ``model`` was loaded from (None for random weights)."""
    file = model.pretrained_cfg.get("file")
    return sha256_file(file) if file else None


def embed_lerobot(model: VisionTransformer, root: str | Path, camera: str | None = None, **options: Any) -> Embeddings:
    """Embed every frame of ``camera`` (the only camera when None) of the LeRobot dataset at ``root``, in order.

    The records are ``{"index", "episode_index", "frame_index"}`` per row; the metadata adds the
    dataset, its format version, the camera, fps and :func:`weights_sha256`. ``options``: ``output``,
    ``batch_size``, ``precision``, ``backend``, ``progress``, as :func:`rsp_zoo.embed.embed` takes them.

    Raises:
        ValueError: no camera named while the dataset has several, an unknown camera, bad metadata.
    """
    dataset = read_dataset(root)
    if camera is None:
        if len(dataset.cameras) > 1:
            raise ValueError(
                f"the LeRobot dataset {dataset.name} has cameras {dataset.cameras}: pick one with --camera"
            )
        camera = dataset.cameras[0]
    dataset.check_cameras([camera])
    table = dataset.frame_table()
    result = embed_frames(model, dataset.iter_frames(camera, table), total=len(table["index"]), **options)
    result.metadata.update(
        weights_sha256=weights_sha256(model),
        dataset=dataset.name,
        lerobot_version=dataset.version,
        camera=camera,
        fps=dataset.fps,
    )
    return result


def lerobot_header(result: Embeddings) -> dict[str, Any]:
    """What a file of :func:`save_lerobot_embeddings` records beside the arrays (the rows' records are columns)."""
    header = {key: value for key, value in _header(result).items() if key != "inputs"}
    return {**header, "columns": list(INDEX_COLUMNS)}


def save_lerobot_embeddings(result: Embeddings, path: str | Path) -> Path:
    """Write :func:`embed_lerobot`'s result as ``.safetensors`` or ``.parquet`` (see the module docstring)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(f"output file {str(path)!r} must end in {' or '.join(SUFFIXES)} for --lerobot")
    columns = {name: np.array([r[name] for r in result.records], dtype=np.int64) for name in INDEX_COLUMNS}
    header = json.dumps(lerobot_header(result))
    if suffix == ".safetensors":
        from safetensors.numpy import save

        tensors = {"embeddings": np.ascontiguousarray(result.array), **columns}
        return atomic_write(path, save(tensors, metadata={"rsp_zoo": header}))
    import pyarrow as pa
    import pyarrow.parquet as pq

    flat = np.ascontiguousarray(result.array.reshape(len(result.array), -1))
    embedding = pa.FixedSizeListArray.from_arrays(pa.array(flat.ravel()), flat.shape[1])
    table = pa.table({**columns, "embedding": embedding}).replace_schema_metadata({"rsp_zoo": header})
    return atomic_write(path, lambda handle: pq.write_table(table, handle))
