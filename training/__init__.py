"""RSP pre-training: the model, the frame-pair data, the DDP trainer, checkpoints and export.

This package imports ``rsp_zoo``; ``rsp_zoo`` never imports it. Entry points:
``python training/pretrain.py`` (train), ``python training/export.py`` (encoder into the zoo),
``python training/preresize.py`` (short side 256 copies of a video tree).
"""
