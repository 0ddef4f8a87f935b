"""One BLAS / OpenMP / torch thread in the test process, as in every worker of a sweep
(eval.runs.limit_threads) and in the subprocesses the tests start (OMP_NUM_THREADS=1): a
number compared across processes is then computed the same way on both sides. And the quick sweep
that the slow tests of several modules (resume, damaged files, the Ray backend) compare against."""

import os
import subprocess
import sys

import pytest

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

try:
    import torch
except ImportError:  # pragma: no cover - torch is a dependency
    pass
else:
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def quick(tmp_path_factory):
    """``python -m eval paper --quick`` on 2 workers, once per session (its stdout in _stdout.txt)."""
    from helpers import run_python

    out = tmp_path_factory.mktemp("quick") / "results"
    proc = run_python(["-m", "eval", "paper", "--quick", "--out", str(out), "--workers", "2", "--no-progress"],
                      timeout=900)
    (out / "_stdout.txt").write_text(proc.stdout)
    return out


@pytest.fixture(scope="session")
def dists(tmp_path_factory):
    """The wheel and the sdist of the checkout, built with ``python -m build`` once a session."""
    from helpers import ROOT

    out = tmp_path_factory.mktemp("dist")
    subprocess.run([sys.executable, "-m", "build", "--no-isolation", "--outdir", str(out), str(ROOT)],
                   check=True, capture_output=True, text=True, timeout=600)
    (wheel,) = out.glob("*.whl")
    (sdist,) = out.glob("*.tar.gz")
    return wheel, sdist


@pytest.fixture(scope="session")
def installed(dists, tmp_path_factory):
    """The wheel installed with pip into a folder of its own (its console scripts in ``bin/``);
    :func:`helpers.outside` is an environment that imports from it and never from the checkout."""
    wheel, _ = dists
    site = tmp_path_factory.mktemp("site")
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--target", str(site),
                    str(wheel)], check=True, capture_output=True, timeout=300)
    return site


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (``-n``, ``--dist loadgroup``), the tests of the quick sweep run on one
    worker: it computes the sweep once, and the Ray tests, which share the machine's one local Ray
    cluster, run one at a time; the tests of the installed wheel run on one worker too, so that they
    share one install (a session fixture is a worker's) and the numba cache compiled into it."""
    for item in items:
        names = getattr(item, "fixturenames", ())
        if "quick" in names or "ray" in item.nodeid.lower().replace("array", ""):
            item.add_marker(pytest.mark.xdist_group("quick"))
        elif "installed" in names or "dists" in names or "from_the_wheel" in item.nodeid:
            item.add_marker(pytest.mark.xdist_group("wheel"))
