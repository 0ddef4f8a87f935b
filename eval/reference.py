"""The reference row of each game in the results table: what the best team would score.

For a game whose reachable states are finite (CoopNav-3, DoorPassing) the reference is exact: the
optimal policy of value iteration on the game's pure model, slip included
(:class:`qcp_envs.optimal.OptimalPolicy`, under the planners' gamma). Where exact DP does not fit
(YoubotHandover: continuous joints) the experiment states a reference instead, a search with a
larger budget, labelled as such. Either is played over the same evaluation episodes as every
algorithm (the seeds of :func:`eval.runs.run_one`), and scored like them:

* ``final_reward``: what one planner iteration scores, the mean reward of ``policy_steps`` (T) team
  steps from a start drawn from Delta (after a success the env starts anew, as in an iteration),
  from the start of each evaluation episode: the table's main column;
* ``plan_success_rate`` / ``plan_reward`` (= ``episode_reward``): success and mean reward over
  the full episodes, the planners' ``plan_episodes`` of each seed, the same episodes the
  planners' searches are scored on.

Experiment keys (per game, or at top level for all games)::

    reference: optimal                     # default: exact value iteration
    reference: none                        # no reference row
    reference: {algo: vanilla-uct, seeds: 2, n_simulations: 1024}   # a stated reference: the
        # untrained agent's searches (hyperparameters over the game's planner layer), over the
        # evaluation episodes of the first `seeds` seeds of the set the experiment runs

The rows are cached in ``<out>/reference.csv`` under a hash of what defines them, so ``eval
report`` and a resumed sweep do not recompute them.
"""

from __future__ import annotations

import hashlib
import json
import pathlib
from typing import Any, Mapping, Sequence

from eval.configs import ConfigError, algorithm_settings, run_seeds

#: algorithm names of the reference rows (the table lists them after the algorithms)
OPTIMAL, STATED = "optimal", "reference"
REFERENCE_ALGOS = (OPTIMAL, STATED)


def reference_setting(config: Mapping[str, Any], game: str) -> dict[str, Any] | None:
    """The game's reference as a mapping (``{"algo": "optimal"}`` for the exact one), or None."""
    ref = config["games"][game].get("reference", config.get("reference", OPTIMAL))
    if ref in (None, "none", False):
        return None
    if ref == OPTIMAL:
        return {"algo": OPTIMAL}
    if isinstance(ref, Mapping) and isinstance(ref.get("algo"), str):
        return dict(ref)
    raise ConfigError(f"games.{game}.reference must be 'optimal', 'none' or a mapping with 'algo' (a search "
                      f"that states the reference, e.g. {{algo: vanilla-uct, n_simulations: 1024}}), got {ref!r}")


def check_reference(config: Mapping[str, Any], algorithms: Sequence[str]) -> None:
    """A ConfigError for a reference that could not be computed (before the sweep starts)."""
    for game in config["games"]:
        ref = reference_setting(config, game)
        if ref is None or ref["algo"] == OPTIMAL:
            continue
        if ref["algo"] not in algorithms:
            raise ConfigError(f"games.{game}.reference.algo {ref['algo']!r} is not a registered algorithm; "
                              f"registered: {sorted(algorithms)}")
        if "seeds" in ref and (not isinstance(ref["seeds"], int) or ref["seeds"] < 1):
            raise ConfigError(f"games.{game}.reference.seeds must be an integer >= 1, got {ref['seeds']!r}")


def _episodes(config: Mapping[str, Any], game: str) -> int:
    """The planners' evaluation episodes per seed (their ``plan_episodes``)."""
    g = config["games"][game]
    episodes = int(g.get("eval_episodes", config.get("eval_episodes", 0)))
    return int(g.get("plan_episodes", config.get("plan_episodes", episodes)))


def _planner_settings(config: Mapping[str, Any], game: str, algo: str) -> dict[str, Any]:
    """The hyperparameters the experiment gives ``algo`` on ``game`` (for the optimum: those of a
    planner without an algorithm layer of its own, for its ``policy_steps`` and ``gamma``)."""
    return algorithm_settings(config, game, "vanilla-uct" if algo == OPTIMAL else algo)["hyperparameters"]


def _definition(config: Mapping[str, Any], game: str) -> dict[str, Any] | None:
    ref = reference_setting(config, game)
    if ref is None:
        return None
    planner = _planner_settings(config, game, ref["algo"])
    seeds = run_seeds(config)
    return {"game": game, "env": config["games"][game]["env"], "reference": ref,
            "seeds": seeds[:int(ref.get("seeds", len(seeds)))], "episodes": _episodes(config, game),
            "window": int(planner.get("policy_steps", 5)), "gamma": float(planner.get("gamma", 0.8)),
            "planner": {k: v for k, v in planner.items() if k not in ("policy_kwargs",)}}


def _hash(definition: Mapping[str, Any]) -> str:
    from eval.runs import game_fingerprint

    key = {**definition, "game_fingerprint": game_fingerprint(definition["env"])}
    return hashlib.sha1(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _agent(definition: Mapping[str, Any]):
    """What plays the reference's episodes: the optimal policy or the stated search."""
    import gymnasium as gym

    import qcp_envs  # noqa: F401
    from qcp_envs.optimal import OptimalPolicy

    ref = definition["reference"]
    env = gym.make(definition["env"])
    if ref["algo"] == OPTIMAL:
        return OptimalPolicy(env.unwrapped.model, gamma=definition["gamma"])
    import baselines
    from eval.runs import derive_seed

    kwargs = {**definition["planner"], **{k: v for k, v in ref.items() if k not in ("algo", "seeds")}}
    return baselines.make_agent(ref["algo"], env, seed=derive_seed("reference", definition["game"], 0), **kwargs)


def iteration_reward(agent: Any, env_id: str, steps: int, seeds: Sequence[int]) -> float:
    """Mean reward of ``steps`` team steps acted by ``agent.plan`` from each seed's start, a new
    start (seeded from the episode's seed) after a success: the reward of a planner iteration."""
    import gymnasium as gym
    import numpy as np

    env = gym.make(env_id)
    totals = []
    try:
        for seed in seeds:
            env.reset(seed=int(seed))
            rng = np.random.default_rng([int(seed), 1])
            total, restarts = 0.0, 0
            for _ in range(steps):
                _, reward, terminated, truncated, _ = env.step(agent.plan(env.unwrapped.state, rng=rng))
                total += float(reward)
                if terminated or truncated:
                    restarts += 1
                    env.reset(seed=int(seed) + 7919 * restarts)
            totals.append(total / steps)
    finally:
        env.close()
    return float(np.mean(totals))


def reference_runs(config: Mapping[str, Any], out: pathlib.Path, games: Sequence[str] | None = None,
                   log=print) -> "Any":
    """One row per (game, seed) of each game's reference (cached in ``out/reference.csv``)."""
    import pandas as pd

    from eval.files import atomic_write_text
    from eval.runs import derive_seed, evaluate_policy_episodes

    path = pathlib.Path(out) / "reference.csv"
    cached = pd.DataFrame()
    if path.is_file():
        try:
            cached = pd.read_csv(path)
        except (UnicodeDecodeError, ValueError, pd.errors.ParserError) as exc:
            log(f"reference.csv is damaged ({type(exc).__name__}); recomputing the reference rows")
    rows, keep = [], []
    for game in games or list(config["games"]):
        definition = _definition(config, game)
        if definition is None or definition["episodes"] == 0:
            continue
        key = _hash(definition)
        mine = cached[cached["reference_hash"] == key] if len(cached) and "reference_hash" in cached else pd.DataFrame()
        if not len(mine) and len(cached):
            log(f"reference rows of {game} are not in reference.csv; recomputing them")
        if len(mine):
            numbers = mine[["final_reward", "plan_success_rate", "plan_reward"]] if all(
                c in mine for c in ("final_reward", "plan_success_rate", "plan_reward")) else None
            if (numbers is not None and sorted(mine["seed"].tolist()) == sorted(definition["seeds"])
                    and numbers.notna().all().all()):
                keep.append(mine)
                continue
            log(f"reference rows of {game} in reference.csv are incomplete or damaged; recomputing them")
        algo = OPTIMAL if definition["reference"]["algo"] == OPTIMAL else STATED
        label = ("exact optimum (value iteration)" if algo == OPTIMAL else
                 "stated reference: " + ", ".join(f"{k}={v}" for k, v in definition["reference"].items()))
        log(f"reference of {game}: {label}")
        from threadpoolctl import threadpool_limits

        agent = _agent(definition)
        for seed in definition["seeds"]:
            seeds = [derive_seed("eval", game, seed, k) for k in range(definition["episodes"])]
            with threadpool_limits(limits=1):
                scores = evaluate_policy_episodes(agent, definition["env"], definition["episodes"], seeds, mode="plan")
                window = iteration_reward(agent, definition["env"], definition["window"], seeds)
            rows.append({"game": game, "env": definition["env"], "algo": algo, "seed": seed,
                         "final_reward": window, "plan_success_rate": scores["plan_success_rate"],
                         "plan_episodes": scores["plan_episodes"], "plan_reward": scores["plan_reward"],
                         "episode_reward": scores["plan_reward"],
                         "reference": label, "reference_hash": key})
    frame = pd.concat([*keep, pd.DataFrame(rows)], ignore_index=True) if keep or rows else pd.DataFrame()
    if len(frame):
        atomic_write_text(path, frame.to_csv(index=False))
    return frame


__all__ = ["reference_runs", "reference_setting", "check_reference", "OPTIMAL", "STATED", "REFERENCE_ALGOS"]
