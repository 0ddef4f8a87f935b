"""What several test modules share: the Python blocks of the docs and game modules written from
them; the batched vector env of a game; the SB3 learners at a tiny size. (The step-for-step
comparison of a game's vector env with Gymnasium's SyncVectorEnv is the package's own,
:func:`qcp_envs.testing.vector_matches_sync`.)"""

from __future__ import annotations

import importlib
import pathlib
import re
import sys
import textwrap
from dataclasses import dataclass

import gymnasium as gym

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
_FENCE = re.compile(r"^(?P<indent>[ \t]*)```python[ \t]*\n(?P<body>.*?)^(?P=indent)```[ \t]*$", re.S | re.M)
_MODULE_HEADER = re.compile(r"#\s*(?P<name>[A-Za-z_]\w*)\.py\b")


@dataclass(frozen=True)
class Block:
    path: pathlib.Path
    line: int
    code: str

    @property
    def module_name(self) -> str | None:
        """``name`` when the block is a file (its first line is ``# name.py ...``), else None."""
        first = self.code.lstrip().splitlines()[0] if self.code.strip() else ""
        match = _MODULE_HEADER.match(first)
        return match.group("name") if match else None

    @property
    def id(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def python_blocks(path: pathlib.Path) -> list[Block]:
    """Every ```python block of a markdown file (indented ones, inside lists, dedented)."""
    text = path.read_text(encoding="utf-8")
    return [Block(path, text.count("\n", 0, m.start()) + 2, textwrap.dedent(m.group("body")))
            for m in _FENCE.finditer(text)]


def write_module_blocks(path: pathlib.Path, folder: pathlib.Path) -> list[str]:
    """Write the file blocks of a markdown file into ``folder``; return their module names."""
    names = []
    for block in python_blocks(path):
        if block.module_name:
            (folder / f"{block.module_name}.py").write_text(block.code, encoding="utf-8")
            names.append(block.module_name)
    return names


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
