"""What several test modules share: the Python blocks of the docs, game modules written from them,
and the step-for-step comparison of a game's vector env with Gymnasium's SyncVectorEnv."""

from __future__ import annotations

import importlib
import pathlib
import re
import sys
import textwrap
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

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


def assert_same_info(a: dict, b: dict, where) -> None:
    assert a.keys() == b.keys(), (where, a.keys(), b.keys())
    for key in a:
        if key == "final_obs":
            assert all((x is None and y is None) or np.array_equal(x, y) for x, y in zip(a[key], b[key])), where
        elif isinstance(a[key], dict):
            assert_same_info(a[key], b[key], (where, key))
        else:
            assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key]), (where, key)


def vector_and_sync_agree(env_id: str, mode: AutoresetMode, steps: int, seed: int, num_envs: int = 4,
                          **kwargs) -> int:
    """Step ``gym.make_vec(env_id)``'s vector entry point and Gymnasium's SyncVectorEnv with the
    same seeds and actions, asserting identical results; return the episode ends seen."""
    from qcp_envs.vector_env import TeamVectorEnv

    vec = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", autoreset_mode=mode,
                       **kwargs)
    sync = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": mode}, **kwargs)
    assert isinstance(vec.unwrapped, TeamVectorEnv) and vec.metadata["autoreset_mode"] is mode
    assert vec.single_observation_space == sync.single_observation_space
    assert vec.single_action_space == sync.single_action_space
    obs_v, info_v = vec.reset(seed=seed)
    obs_s, info_s = sync.reset(seed=seed)
    assert np.array_equal(obs_v, obs_s) and info_v == info_s == {}
    vec.action_space.seed(seed)
    ends = 0
    for t in range(steps):
        actions = vec.action_space.sample()
        out_v, out_s = vec.step(actions), sync.step(actions)
        for name, x, y in zip(("obs", "rewards", "terminations", "truncations"), out_v[:4], out_s[:4]):
            assert x.dtype == y.dtype and np.array_equal(x, y), (t, name, x, y)
        assert_same_info(out_v[4], out_s[4], t)
        ended = out_v[2] | out_v[3]
        ends += int(ended.sum())
        if mode is AutoresetMode.DISABLED and ended.any():
            obs_v, _ = vec.reset(options={"reset_mask": ended.copy()})
            obs_s, _ = sync.reset(options={"reset_mask": ended.copy()})
            assert np.array_equal(obs_v, obs_s)
    vec.close()
    sync.close()
    return ends
