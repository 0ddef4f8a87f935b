"""Fault injection for the tests of the sweep's retry path, kept out of the package: installed in
the worker processes of a Ray cluster that a test starts (``ray.init(runtime_env=ray_runtime_env(marker))``),
it makes the first run of the cluster lose its worker process, as a lost machine would, and lets
every later run (its retry included) go on."""

from __future__ import annotations

import os
import pathlib

#: names the marker file: the run that creates it dies, every run that finds it goes on
MARKER_ENV = "QCP_TEST_FAULT_MARKER"
HERE = pathlib.Path(__file__).resolve().parent


def ray_runtime_env(marker: pathlib.Path, **env_vars: str) -> dict:
    """A ``runtime_env`` whose workers find this module (on their PYTHONPATH) and run
    :func:`lose_the_first_run` when they start; ``env_vars`` are set in the workers too."""
    path = os.pathsep.join(p for p in (str(HERE), os.environ.get("PYTHONPATH")) if p)
    return {"env_vars": {"PYTHONPATH": path, MARKER_ENV: str(marker), **env_vars},
            "worker_process_setup_hook": "fault_injection.lose_the_first_run"}


def lose_the_first_run() -> None:
    """Ray's ``worker_process_setup_hook``: the first run of the cluster to make its game env (a
    run's first step, in ``eval.runs.run_one``) creates the marker and ends its own process at once
    (``os._exit``: no exception, no cleanup); every other run makes its env as usual.

    gymnasium is wrapped rather than eval: when the hook runs, the worker has not put the checkout
    on its ``sys.path`` yet, so importing eval here could import another copy of it."""
    import gymnasium

    make, marker = gymnasium.make, os.environ[MARKER_ENV]

    def make_unless_first(*args, **kwargs):
        gymnasium.make = make  # one look at the marker per worker process
        try:
            os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            return make(*args, **kwargs)
        os._exit(17)

    gymnasium.make = make_unless_first
