"""What several test modules share: the Python blocks of the docs and game modules written from
them; the batched vector env of a game; the SB3 learners at a tiny size; the subprocesses, tables
and damaged files of the sweep's tests. (The step-for-step
comparison of a game's vector env with Gymnasium's SyncVectorEnv is the package's own,
:func:`qcp_envs.testing.vector_matches_sync`.)"""

from __future__ import annotations

import importlib
import os
import pathlib
import re
import subprocess
import sys

import gymnasium as gym
import pandas as pd

import qcp_envs

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
sys.path.insert(0, str(ROOT / "docs" / "_ext"))  # the docs' one block extractor, which the docs build uses too
from doc_blocks import MARKER, RUN, RUN_SLOW, SHELL_LANGUAGES, Block, python_blocks, shell_blocks, write_module_blocks  # noqa: E402,F401


def outside(site, *extra) -> dict[str, str]:
    """An environment whose imports come from the installed wheel in ``site`` (and ``extra``
    folders), never the checkout."""
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), *map(str, extra)]), PYTHONSAFEPATH="1")


#: the built-in ids the per-game suites run on: the paper's three games and the largest team size,
#: CoopNav-8 (the other CoopNav-N share its module and rules: tests/test_coop_nav_sizes.py checks
#: every size, and the slow tier runs check_game on each)
SUITE_GAME_IDS = [g for g in qcp_envs.GAMES
                  if not re.fullmatch(r"qcp/CoopNav-\d+-v0", g) or g in ("qcp/CoopNav-3-v0", "qcp/CoopNav-8-v0")]


def game_module(env_id):
    """The module of a built-in game, with its functions taking the id's registered keywords
    (``qcp/CoopNav-8-v0`` -> ``coop_nav_v0`` with ``n_agents=8, grid_size=7``), so that
    ``game_module(id).parallel_env()`` is the id's game; the module itself for the other ids."""
    import functools
    import types

    import qcp_envs
    from qcp_envs.registration import BUILTIN_GAME_KWARGS

    module = importlib.import_module(qcp_envs.GAMES[env_id])
    kwargs = BUILTIN_GAME_KWARGS.get(env_id)
    if not kwargs:
        return module
    shim = types.SimpleNamespace(__name__=module.__name__, module=module)
    for name in ("env", "raw_env", "parallel_env", "team_env", "vector_env"):
        fn = functools.partial(getattr(module, name), **kwargs)
        setattr(shim, name, functools.wraps(getattr(module, name))(lambda *a, _fn=fn, **kw: _fn(*a, **kw)))
    return shim


def forget(module_names=(), env_ids=()) -> None:
    """Undo what importing a game module did: its registrations and its ``sys.modules`` entry."""
    import pettingzoo

    for env_id in env_ids:
        for registry in (gym.registry, pettingzoo.parallel_registry, pettingzoo.aec_registry):
            registry.pop(env_id, None)
    for name in module_names:
        sys.modules.pop(name, None)
    importlib.invalidate_caches()


#: a CoopNav with one robot on a 2x2 grid ends often (success or the 6-step limit): every branch runs
SHORT_COOPNAV = dict(n_agents=1, grid_size=2, max_cycles=6)


def make_vec(env_id, mode, num_envs=4, **kwargs):
    """A game's batched vector env (its vector entry point) in autoreset ``mode``."""
    return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", autoreset_mode=mode,
                        **kwargs)


#: the SB3 learners with few steps and small batches: a few hundred team steps with real updates
TINY_LEARNERS = {
    "dqn": dict(learning_starts=50, buffer_size=1_000, batch_size=32, target_update_interval=50, log_every=100),
    "ppo": dict(n_envs=2, n_steps=64, batch_size=64, n_epochs=2, log_every=100),
    "ppo-shared": dict(n_envs=2, n_steps=32, batch_size=64, n_epochs=2, log_every=100),
}


def tiny_learner(name, env, seed=0, **kwargs):
    """Learner ``name`` of the factory at the size of :data:`TINY_LEARNERS` (``kwargs`` on top)."""
    from baselines import make_agent

    return make_agent(name, env, seed=seed, **{**TINY_LEARNERS[name], **kwargs})


def policy_params(agent):
    """A copy of an SB3 agent's policy parameters (to see whether a gradient step was taken)."""
    return [p.detach().clone() for p in agent.policy.parameters()]


# ---------------------------------------------------------------- the sweep's tests
#: the environment of the ``python -m eval`` / ``python -m train`` subprocesses the tests start
SUBPROCESS_ENV = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
#: a small slice of the quick experiment (4 runs), for the interruption and Ray tests
QUICK_SLICE = ["--games", "handover", "--algos", "random-uct", "td-search", "--seeds", "2"]


def run_python(args, timeout=240, **kw) -> subprocess.CompletedProcess:
    """``python ARGS`` from the checkout; asserts it exits 0 (its output tails in the message)."""
    proc = subprocess.run([sys.executable, *args], cwd=ROOT, env=SUBPROCESS_ENV, capture_output=True, text=True,
                          timeout=timeout, **kw)
    assert proc.returncode == 0, f"{args} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


def metrics_table(out: pathlib.Path, keep=None) -> pd.DataFrame:
    """metrics.csv without its timing columns, in a fixed row and column order (``keep``: a row
    filter); the columns are those some kept row has (metrics.csv holds the union of all runs')."""
    from eval.files import is_timing_column

    frame = pd.read_csv(out / "metrics.csv")
    frame = frame[keep(frame)] if keep is not None else frame
    frame = frame.drop(columns=[c for c in frame if is_timing_column(c)]).dropna(axis=1, how="all")
    numbers = frame.select_dtypes("number").columns  # a column NaN for the runs left out was read as float
    frame = frame.astype({c: float for c in numbers})
    return frame[sorted(frame.columns)].sort_values(["game", "algo", "seed", "iteration"]).reset_index(drop=True)


#: the ways a crash, a disk or a hand edit damages a run CSV (:func:`damage_run_csv`)
RUN_CSV_DAMAGE = ["last row cut after spec_hash", "renamed column", "cut inside the first row", "garbled bytes",
                  "one digit changed"]


def damage_run_csv(path: pathlib.Path, how: str) -> None:
    """Damage a run CSV in one of the :data:`RUN_CSV_DAMAGE` ways."""
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    if how == "last row cut after spec_hash":
        cells = lines[-1].split(",")
        lines[-1] = ",".join(cells[:6]) + "\n"
        path.write_text("".join(lines))
    elif how == "renamed column":
        path.write_text(text.replace("normalized_reward", "normalised_reward", 1))
    elif how == "cut inside the first row":
        path.write_text(lines[0] + lines[1][: len(lines[1]) // 2])
    elif how == "garbled bytes":
        path.write_bytes(path.read_bytes()[:200] + b"\xff\xfe\x00garbage" + path.read_bytes()[220:])
    elif how == "one digit changed":
        row = lines[-1]
        i = row.rindex(",", 0, len(row) - 2) - 1  # a digit of the second-to-last cell
        while not row[i].isdigit():
            i -= 1
        lines[-1] = row[:i] + str((int(row[i]) + 1) % 10) + row[i + 1:]
        path.write_text("".join(lines))
