"""RSP pre-training: the model, the frame-pair data, the DDP trainer, checkpoints and export.

This package imports ``rsp_zoo``, only through ``training/zoo.py``; ``rsp_zoo`` never imports it. Entry points:
``python -m training.pretrain`` (train), ``python -m training.export`` (encoder into the zoo),
``python -m training.preresize`` (short side 256 copies of a video tree).
"""
