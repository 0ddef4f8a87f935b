"""One run of the experiment: a (game, algorithm, seed) planned from the experiment config,
trained and scored in a worker.

:func:`plan_runs` turns an experiment config into :class:`RunSpec` s; :func:`run_one` (a
module-level function, so spawn- and Ray-safe) builds the agent through ``baselines.make_agent``,
trains it for its budget, evaluates the final policy for a few episodes and returns its
per-iteration history as records (it writes no file: :mod:`eval.sweep` does). A run's records carry
a hash of its spec and of the game itself (:func:`game_fingerprint`), so a CSV from another
configuration, or from an earlier version of the game under the same id, is not taken as done.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import shutil
import time
from typing import Any, Iterable, Mapping, Sequence

from eval.configs import ConfigError, algorithm_settings, check_file_name, run_seeds
from qcp_envs.metrics import SHARED_KEYS
from qcp_envs.versions import game_fingerprint  # (here since the runs' hashes first used it)


def derive_seed(*parts: Any) -> int:
    """A stable 31-bit seed from the parts (same on every machine and Python)."""
    digest = hashlib.sha256("|".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """Everything one run needs; picklable and hashable into ``spec_hash``."""

    game: str  # key in the config ("coopnav")
    env: str  # gymnasium id
    algo: str
    seed: int  # the seed index 0..n-1
    iterations: int | None
    timesteps_per_iteration: int | None
    timesteps: int | None
    hyperparameters: Mapping[str, Any]
    eval_episodes: int = 0
    tensorboard_dir: str | None = None
    plan_episodes: int = 0  # episodes acted by the searches (planners only; each step runs every agent's search)

    #: how ``run_seed`` is derived; part of ``spec_hash`` so that runs seeded another way are redone
    SEEDING = "paired"

    @property
    def run_seed(self) -> int:
        """Paired across algorithms: every algorithm's seed ``k`` of a game gets the same seed, so its
        iterations start from the same states (common random numbers: the per-iteration comparisons
        of the claims see the algorithms' differences, not different draws of start states)."""
        return derive_seed(self.game, self.seed)

    @property
    def name(self) -> str:
        return f"{self.game}/{self.algo}/seed{self.seed}"

    def spec_hash(self) -> str:
        payload = {k: v for k, v in dataclasses.asdict(self).items() if k != "tensorboard_dir"}
        payload["seeding"] = self.SEEDING
        payload["game_fingerprint"] = game_fingerprint(self.env)  # a changed game under the same id
        return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]

    def csv_path(self, out: pathlib.Path) -> pathlib.Path:
        return out / "runs" / self.game / self.algo / f"seed{self.seed}.csv"


def plan_runs(config: Mapping[str, Any], *, algorithms: Sequence[str], games: Sequence[str] | None = None,
              seeds: Sequence[int] | None = None, tensorboard_root: pathlib.Path | None = None) -> list[RunSpec]:
    """The runs of an experiment: every game x algorithm x seed (default: the seeds of the set the
    experiment runs, :func:`eval.configs.run_seeds`), seed by seed and the longest runs of a seed
    first: a sweep stopped early holds whole seeds (every game and algorithm paired) plus part of one."""
    game_keys = list(games) if games else list(config["games"])
    for g in game_keys:
        if g not in config["games"]:
            raise ConfigError(f"unknown game {g!r}; the config has {list(config['games'])}")
    seeds = list(seeds) if seeds is not None else run_seeds(config)
    specs = []
    for g in game_keys:
        env_id = config["games"][g].get("env", g)
        # episodes of the final agent: the game's counts, else the experiment's (plan: else eval's)
        episodes = int(config["games"][g].get("eval_episodes", config.get("eval_episodes", 0)))
        plan_episodes = int(config["games"][g].get("plan_episodes", config.get("plan_episodes", episodes)))
        for algo in algorithms:
            s = algorithm_settings(config, g, algo)
            for seed in seeds:
                tb = None
                if tensorboard_root is not None:
                    tb = str(tensorboard_root / g / f"{algo}_seed{seed}")
                specs.append(RunSpec(g, env_id, algo, int(seed), s["iterations"], s["timesteps_per_iteration"],
                                     s["timesteps"], s["hyperparameters"], episodes, tb, plan_episodes))

    order = {seed: i for i, seed in enumerate(seeds)}
    return sorted(specs, key=lambda spec: (order[spec.seed], -run_cost(spec)))


def run_cost(spec: RunSpec) -> float:
    """A run's planned cost in its own unit: timesteps x simulations per search (1 for a learner).
    Runs of one algorithm on one game cost about the same seconds per unit; across algorithms and
    games the rate differs (see :class:`eval.sweep.SweepProgress`). The longest runs of a seed are started first."""
    h = spec.hyperparameters
    per_iteration = spec.timesteps_per_iteration or h.get("policy_steps", 1)
    timesteps = spec.timesteps or (spec.iterations or 1) * float(per_iteration)
    return float(timesteps) * float(h.get("n_simulations", 1))


# ---------------------------------------------------------------------- one run (in a worker)
#: threads a run may use (BLAS, OpenMP, torch, numba); runs are the unit of parallelism
THREADS_VARIABLE = "QCP_THREADS"


def limit_threads(n: int | None = None) -> int:
    """Hold this process to ``n`` threads in every pool that could spin (BLAS and OpenMP through
    threadpoolctl, torch, numba), set once when a run starts: with one run per core, a run's CPU
    time stays its wall time on a busy machine. ``n`` defaults to ``$QCP_THREADS``, else 1
    (``QCP_THREADS=2 qcp-train ...`` gives a single run two). Returns ``n``."""
    if n is None:
        raw = os.environ.get(THREADS_VARIABLE, "1")
        try:
            n = int(raw)
        except ValueError:
            raise ConfigError(f"{THREADS_VARIABLE}={raw!r} is not a number of threads: set a whole number >= 1") from None
    if n < 1:
        raise ConfigError(f"{THREADS_VARIABLE} must be a whole number >= 1, got {n}")
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(n)  # for the processes this one starts
    try:
        import torch

        torch.set_num_threads(n)
    except Exception:  # pragma: no cover - torch is a dependency
        pass
    try:
        import numba

        numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    except Exception:  # pragma: no cover - numba is a dependency; its threads serve parallel kernels only
        pass
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=n)  # every pool loaded by now (BLAS, each OpenMP): until the process ends
    return n


def budget_of(spec: RunSpec, agent: Any) -> int:
    """Total timesteps of a run: explicit ``timesteps``, else iterations x (``timesteps_per_iteration``
    or the planner's ``policy_steps``, its executed steps per iteration)."""
    if spec.timesteps is not None:
        return int(spec.timesteps)
    per = spec.timesteps_per_iteration or getattr(agent, "policy_steps", None)
    if not per:
        raise ConfigError(f"{spec.name}: set timesteps_per_iteration (or timesteps) in the config: the agent has "
                          "no policy_steps to size an iteration")
    return int(spec.iterations) * int(per)


def evaluate_policy_episodes(agent: Any, env_id: str, episodes: int, seeds: Iterable[int],
                             mode: str = "predict") -> dict[str, float]:
    """Full episodes of the final agent on a fresh team env, seeded by ``seeds``: success rate
    (``info["is_success"]``), mean per-step reward and mean length, under ``eval_`` keys.

    ``mode="predict"`` acts with the greedy policy (``agent.predict_joint(obs)`` when the agent has
    it, as the SB3 learners of baselines.sb3 do, else ``agent.predict(obs, deterministic=True)``);
    ``mode="plan"`` acts with the planner's searches (``agent.plan(state)``), under ``plan_`` keys:
    how a planner's team acts, and what it executes while learning."""
    import gymnasium as gym
    import numpy as np

    if mode not in ("predict", "plan"):
        raise ValueError(f"mode must be 'predict' or 'plan', got {mode!r}")
    env = gym.make(env_id)
    if mode == "plan":
        def act(obs, episode_rng):
            return agent.plan(env.unwrapped.state, rng=episode_rng)
    else:
        joint = getattr(agent, "predict_joint", None)  # an agent acting in its own (wrapped) env maps
        if joint is None:                                # team observations to team actions with it

            def joint(obs, deterministic=True):
                return agent.predict(obs, deterministic=deterministic)[0]

        def act(obs, episode_rng):
            return joint(obs, deterministic=True)

    successes, rewards, lengths = [], [], []
    try:
        for _, seed in zip(range(episodes), seeds):
            obs, _ = env.reset(seed=int(seed))
            episode_rng = np.random.default_rng([int(seed), 1])  # the searches' own draws
            done, success, total, n = False, False, 0.0, 0
            while not done:
                obs, reward, terminated, truncated, info = env.step(act(obs, episode_rng))
                total += float(reward)
                n += 1
                success = success or bool(info.get("is_success", terminated))
                done = terminated or truncated
            successes.append(success)
            rewards.append(total / max(n, 1))
            lengths.append(n)
    finally:
        env.close()
    prefix = "eval" if mode == "predict" else "plan"
    return {f"{prefix}_success_rate": float(np.mean(successes)), f"{prefix}_episodes": len(successes),
            f"{prefix}_reward": float(np.mean(rewards)), f"{prefix}_length": float(np.mean(lengths))}


def train_agent(spec: RunSpec, env: Any) -> tuple[Any, int]:
    """The run's agent, made by the factory on ``env`` and trained for the run's budget (seeded by
    ``spec.run_seed``, as :func:`run_one` trains it); returns ``(agent, total timesteps)``."""
    import baselines
    from stable_baselines3.common.utils import set_random_seed

    set_random_seed(spec.run_seed)
    agent = baselines.make_agent(spec.algo, env, seed=spec.run_seed, tensorboard_log=spec.tensorboard_dir,
                                 **dict(spec.hyperparameters))
    total = budget_of(spec, agent)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(limits=1):
            agent.learn(total_timesteps=total, tb_log_name=spec.algo)
    else:  # pragma: no cover
        agent.learn(total_timesteps=total, tb_log_name=spec.algo)
    return agent, total


def plan_episode_seeds(spec: RunSpec) -> list[int]:
    """The seeds of a run's evaluation episodes (greedy and searched alike): the same for every algorithm."""
    return [derive_seed("eval", spec.game, spec.seed, k) for k in range(max(spec.eval_episodes, spec.plan_episodes))]


def run_one(spec: RunSpec) -> dict[str, Any]:
    """Train one agent for its budget; return ``{"name", "records", "run_time"}`` (no files written
    except TensorBoard logs when ``spec.tensorboard_dir`` is set)."""
    limit_threads()
    import gymnasium as gym
    import numpy as np

    import qcp_envs  # noqa: F401  (registers the games)

    try:  # imported by the first mixture fit: a one-off cost of the worker (1.3 s), not of its first run
        import sklearn.mixture  # noqa: F401
    except ImportError:  # pragma: no cover
        pass
    start = time.perf_counter()  # the run's time, without the worker's one-off imports
    cpu_start = time.process_time()

    run_seed = spec.run_seed  # train_agent seeds everything with it
    if spec.tensorboard_dir:  # an interrupted attempt's partial logs; only ever a run's own folder
        tb = pathlib.Path(spec.tensorboard_dir)
        check_file_name("a game name", spec.game)
        check_file_name("an algorithm name", spec.algo)
        if tb.name != f"{spec.algo}_seed{spec.seed}" or tb.parent.name != spec.game:
            raise ConfigError(f"{spec.name}: refusing to clear {tb}: not the run's own TensorBoard folder")
        shutil.rmtree(tb, ignore_errors=True)
    env = gym.make(spec.env)
    agent, total = train_agent(spec, env)
    history = list(getattr(agent, "history", []))
    if not history:
        raise RuntimeError(f"{spec.name}: the agent logged no history (agent.history is empty)")
    extra: dict[str, float] = {}
    eval_seeds = plan_episode_seeds(spec)
    if spec.eval_episodes > 0:
        extra = evaluate_policy_episodes(agent, spec.env, spec.eval_episodes, eval_seeds)
    if spec.plan_episodes > 0 and callable(getattr(agent, "plan", None)):  # a planner is also scored by its searches
        extra.update(evaluate_policy_episodes(agent, spec.env, spec.plan_episodes, eval_seeds, mode="plan"))
    run_time = time.perf_counter() - start
    cpu_time = time.process_time() - cpu_start
    base = {"game": spec.game, "env": spec.env, "algo": spec.algo, "seed": spec.seed, "run_seed": run_seed,
            "spec_hash": spec.spec_hash()}
    records = []
    wall = 0.0
    for row in history:
        wall += float(row.get("iteration_time", 0.0))
        rec = {**base, **{k: row.get(k, np.nan) for k in SHARED_KEYS},
               **{k: v for k, v in row.items() if k not in SHARED_KEYS}, "wall_time": wall}
        records.append(rec)
    for rec in records:
        rec.update(extra)
        rec["run_time"] = run_time
        rec["cpu_time"] = cpu_time
        rec["timesteps_budget"] = total
        rec["n_iterations"] = len(records)
    env.close()
    return {"name": spec.name, "records": records, "run_time": run_time, "pid": os.getpid()}


def check_runs(specs: Sequence[RunSpec]) -> None:
    """Build the agent of every (game, algorithm) of the sweep once, with its hyperparameters, and
    size its budget: an unknown or misspelt hyperparameter, a value out of range or a missing extra
    (the agents check their arguments when built) stops the sweep before its first run, with a
    ConfigError naming the game, the algorithm and the agent's message. Costs milliseconds a pair."""
    import gymnasium as gym

    import baselines
    import qcp_envs

    checked = set()
    for spec in specs:
        if (spec.game, spec.algo) in checked:  # the seeds of a (game, algorithm) share its settings
            continue
        checked.add((spec.game, spec.algo))
        if spec.env not in gym.registry:
            raise ConfigError(f"games.{spec.game}.env: unknown gymnasium id {spec.env!r}; the qcp games are "
                              f"{list(qcp_envs.GAMES)}")
        env = gym.make(spec.env)
        try:
            agent = baselines.make_agent(spec.algo, env, seed=spec.run_seed, **dict(spec.hyperparameters))
            budget_of(spec, agent)
            agent.env.close()
        except (ValueError, TypeError, ImportError) as exc:
            raise ConfigError(f"{spec.game} / {spec.algo}: {exc}") from None
        finally:
            env.close()


__all__ = ["RunSpec", "derive_seed", "game_fingerprint", "plan_runs", "run_cost", "limit_threads", "budget_of",
           "train_agent", "plan_episode_seeds", "evaluate_policy_episodes", "run_one", "check_runs"]
