"""train: ``python -m train --algo ALGO --env ENV ...`` trains one agent of the benchmark through
the ``baselines`` factory, with config files, ``--set`` overrides, TensorBoard logs, periodic
checkpoints, ``--resume`` and the saved model. See :mod:`train.__main__` and docs/benchmark.md."""
