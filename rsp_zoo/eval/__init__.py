"""Evaluation as the paper measures it (Section 4): video label propagation, and the robot-learning probe.

Label propagation (DAVIS 2017, VIP, JHMDB; the paper's Section 4.3, hyperparameters in Appendix A):

- ``suites``: each benchmark as data (:class:`~rsp_zoo.eval.suites.Benchmark` in ``BENCHMARKS``):
  its reader, frame size, propagation preset, what it predicts, how it is scored, its options;
- ``run``: :func:`~rsp_zoo.eval.run.evaluate` runs any of them (resumable, ``summary.json``, CSV tables),
  :func:`~rsp_zoo.eval.run.score_results` scores a results folder from any method;
- ``pipeline``: frame resizing and normalisation, the encoder's patch features, the propagation loop;
- ``labelprop``: k-nearest-neighbour propagation itself; ``metrics``: J&F, mIoU, PCK;
- ``segmentation`` (DAVIS, VIP) and ``pose`` (JHMDB): per-video prediction and scoring;
- ``datasets``: the benchmarks' folder layouts; ``results``: scores and their CSV tables;
- ``synthetic``: small benchmark-layout videos with exact labels, for tests and examples.

The command line (``rsp-zoo eval``, one subcommand per benchmark) is ``rsp_zoo.cli._eval``.

``robot``: behaviour cloning on frozen features in MetaWorld (``rsp-zoo eval metaworld``) and a ridge
read-out of positions from them (``rsp-zoo eval metaworld-state``).
"""
