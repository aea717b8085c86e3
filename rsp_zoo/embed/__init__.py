"""The embedding job: images, folders, videos and LeRobot datasets to [CLS] or patch features, in order.

Internals: ``_files`` (image and video inputs, batching, saving to ``.safetensors`` / ``.npy``)
and ``_lerobot`` (a LeRobot dataset's camera, written back as its own columns).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from rsp_zoo import lazy_exports

if TYPE_CHECKING:
    from rsp_zoo.embed._files import Embeddings, collect_inputs, embed, load_embeddings, save_embeddings
    from rsp_zoo.embed._lerobot import embed_lerobot, save_lerobot_embeddings

_EXPORTS = {
    "Embeddings": "_files",
    "collect_inputs": "_files",
    "embed": "_files",
    "load_embeddings": "_files",
    "save_embeddings": "_files",
    "embed_lerobot": "_lerobot",
    "save_lerobot_embeddings": "_lerobot",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = [
    "Embeddings",
    "collect_inputs",
    "embed",
    "embed_lerobot",
    "load_embeddings",
    "save_embeddings",
    "save_lerobot_embeddings",
]
