"""torch.hub entry points: ``torch.hub.load(REPO_DIR, "vit_s16_k400", source="local")``.

One entry point per registry model, each a thin wrapper over :func:`rsp_zoo.load` (as dinov2's
hubconf only re-exports its builders); everything else here is private, so the public callables
are exactly the models. As with ``rsp_zoo.load``, the first call of a release model (``vit_s16_k400``,
``vit_b16_k400``) downloads the authors' file from its link, imports it and caches the encoder.
"""

import rsp_zoo as _rsp_zoo

dependencies = ["torch", "timm", "safetensors", "huggingface_hub"]


def _entry_point(name):
    def build(pretrained=True, **kwargs):
        return _rsp_zoo.load(name, pretrained=pretrained, **kwargs)

    build.__name__ = build.__qualname__ = name
    build.__doc__ = f"{_rsp_zoo.model_info(name)['description']}\n\nArguments are those of rsp_zoo.load()."
    return build


for _name in _rsp_zoo.list_models():
    globals()[_name] = _entry_point(_name)
