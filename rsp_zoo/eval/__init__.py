"""Evaluation as the paper measures it: video label propagation (DAVIS 2017, VIP, JHMDB).

``labelprop`` propagates first-frame labels by k-nearest neighbours over patch features,
``metrics`` scores the result (J&F, mIoU, PCK), ``datasets`` reads the benchmarks' layouts,
``run`` drives a whole benchmark, ``synthetic`` writes small benchmark-layout sequences for tests,
and ``cli`` is ``rsp-zoo eval``.
"""
