"""Stage 4, the tolerance study engine: the paper's simulation and the Monte Carlo over perturbed K.

:mod:`carmcheck.study.simulation` (the synthetic scene), :mod:`carmcheck.study.montecarlo` (one
trial, the per-trial engine, the result models), :mod:`carmcheck.study.batched` (the batched engine).
"""
