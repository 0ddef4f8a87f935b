"""One BLAS / OpenMP / torch thread in the test process, as in every worker of a sweep
(eval.experiment._limit_threads) and in the subprocesses the tests start (OMP_NUM_THREADS=1): a
number compared across processes is then computed the same way on both sides."""

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

try:
    import torch
except ImportError:  # pragma: no cover - torch is a dependency
    pass
else:
    torch.set_num_threads(1)
