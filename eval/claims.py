"""The paper's claims (Sec. IV-B to IV-D), decided by paired statistics over seeds.

Seed k of a game gives every algorithm the same start states and evaluation episodes, so each
claim is a statement about quantities computed **per seed** (a reward difference, a ratio of
expanded states, a success rate) and averaged over the seeds every algorithm it names has run.
Its interval is a **paired percentile bootstrap over seeds**: each of 10,000 resamples draws n of
the n seeds with replacement and recomputes the statistic from the resampled seeds of every
algorithm at once (fixed seed 0, so the same CSVs always give the same verdicts).

A claim is one or more one-sided tests ``statistic <= threshold`` (or ``>=``, ``<``, ``>``), each:

* **HELD** when the whole 95 % interval lies on the claimed side of the threshold;
* **NOT HELD** when the whole interval lies on the other side;
* **INCONCLUSIVE** when it straddles the threshold (or there is one seed: no interval).

A claim of several tests is NOT HELD when any test is, HELD when every test is, INCONCLUSIVE
otherwise. Definitions (also in docs/benchmark.md, "The claims"):

* a run's **final reward** is its normalized reward averaged over the last ``final_iterations``
  iterations;
* **states expanded per iteration** (``new_expanded_states``, the paper's "explored states";
  docs/metrics.md) from the second iteration on (in the
  first, Q-hat = 0 and every planner that ranks by it admits every action); a per-seed **ratio**
  is the two algorithms' sums over the same iterations;
* A's reward is **comparable** to (competitive with) B's when A is not worse than B by more than
  10 % of B's mean: ``(mean(A - B)) / mean(B) >= -0.10`` (a non-inferiority test);
* **remarkably fewer** states: a ratio of at most 0.75;
* **poor** / **lower** reward: below by more than 10 % of the other's mean / below;
* "**about** x %" thresholds get 5 percentage points of slack (under about 45 % -> <= 0.50,
  about 60 % fewer -> at least 0.55 fewer);
* door passing is counted on the episodes acted by the searches (``plan_success_rate`` per seed):
  the reward of a T-step iteration cannot decide it (the deadlock pays more in the first steps
  than the crossing's detour; docs/benchmark.md, "DoorPassing").
"""

from __future__ import annotations

import dataclasses
import json
import math
import operator
import pathlib
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from eval.files import atomic_write_text
from eval.stats import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, CONFIDENCE

COMPARABLE_RELATIVE = 0.10
REMARKABLY_FEWER = 0.75
ABOUT_SLACK = 0.05
#: "TD-search fails to pass the door": its searches succeed in at most this share of episodes
TD_FAILS_SUCCESS = 0.20

COOPNAV, HANDOVER, DOOR = "qcp/CoopNav-3-v0", "qcp/YoubotHandover-v0", "qcp/DoorPassing-v1"
HELD, NOT_HELD, INCONCLUSIVE, NOT_EVALUATED = "HELD", "NOT HELD", "INCONCLUSIVE", "NOT EVALUATED"
VERDICTS = (HELD, NOT_HELD, INCONCLUSIVE, NOT_EVALUATED)
_SIDES = {"<=": operator.le, "<": operator.lt, ">=": operator.ge, ">": operator.gt}


# ---------------------------------------------------------------------- paired statistics
def paired_bootstrap(per_seed: Mapping[str, np.ndarray], statistic: Callable[[Mapping[str, np.ndarray]], Any],
                     confidence: float = CONFIDENCE, resamples: int = BOOTSTRAP_RESAMPLES,
                     seed: int = BOOTSTRAP_SEED) -> tuple[float, float, float, int]:
    """``statistic`` of the per-seed quantities and its paired percentile bootstrap interval.

    ``per_seed`` maps names to arrays whose first axis is the seed (the same seeds, in the same
    order, for every name); ``statistic`` receives the **means over seeds** of each array, with a
    leading resample axis in the bootstrap (shape ``(resamples, ...)``) and without it for the
    point estimate, and returns a float (or an array over the resamples). Every resample draws one
    set of seed indices for all names: the pairing. Returns ``(point, lo, hi, n_seeds)``; no
    interval (NaN) for one seed."""
    arrays = {k: np.asarray(v, dtype=float) for k, v in per_seed.items()}
    n = {len(a) for a in arrays.values()}
    if len(n) != 1:
        raise ValueError(f"every quantity needs one value per seed, got lengths {sorted(n)}")
    n_seeds = n.pop()
    if n_seeds == 0:
        return math.nan, math.nan, math.nan, 0
    point = float(statistic({k: a.mean(axis=0) for k, a in arrays.items()}))
    if n_seeds == 1:
        return point, math.nan, math.nan, 1
    idx = np.random.default_rng(seed).integers(0, n_seeds, size=(resamples, n_seeds))
    stats = np.asarray(statistic({k: a[idx].mean(axis=1) for k, a in arrays.items()}), dtype=float)
    lo, hi = np.quantile(stats, [(1 - confidence) / 2, (1 + confidence) / 2])
    return point, float(lo), float(hi), n_seeds


def one_sided_verdict(lo: float, hi: float, side: str, threshold: float) -> str:
    """HELD when the interval ``[lo, hi]`` lies wholly on the claimed ``side`` of ``threshold``
    (``statistic <side> threshold``), NOT HELD when it lies wholly on the other, else INCONCLUSIVE."""
    holds = _SIDES[side]
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return INCONCLUSIVE
    if holds(hi, threshold) and holds(lo, threshold):
        return HELD
    if not holds(hi, threshold) and not holds(lo, threshold):
        return NOT_HELD
    return INCONCLUSIVE


def combine_verdicts(verdicts: Sequence[str]) -> str:
    """A conjunction: NOT HELD if any part is, HELD if every part is, else INCONCLUSIVE."""
    if NOT_HELD in verdicts:
        return NOT_HELD
    if verdicts and all(v == HELD for v in verdicts):
        return HELD
    return INCONCLUSIVE


@dataclasses.dataclass(frozen=True)
class Test:
    """One one-sided test of a claim: ``statistic(means) <side> threshold`` (see :func:`paired_bootstrap`)."""

    name: str  # what the statistic is, e.g. "Q-CP / vanilla-UCT expanded states"
    quantities: Callable[["_Game", Sequence[int]], dict[str, np.ndarray]]  # per-seed arrays on the given seeds
    statistic: Callable[[Mapping[str, np.ndarray]], Any]
    side: str
    threshold: float

    def run(self, game: "_Game", seeds: Sequence[int]) -> dict[str, Any]:
        point, lo, hi, n = paired_bootstrap(self.quantities(game, seeds), self.statistic)
        return {"test": f"{self.name} {self.side} {_num(self.threshold)}", "statistic": self.name, "side": self.side,
                "threshold": self.threshold, "estimate": point, "ci95": [lo, hi], "seeds": n,
                "verdict": one_sided_verdict(lo, hi, self.side, self.threshold)}


# ---------------------------------------------------------------------- per-seed quantities
class _Game:
    """Per-seed quantities of one game's runs (``frame``: per iteration; ``runs``: per run)."""

    def __init__(self, frame: pd.DataFrame, runs: pd.DataFrame, final_iterations: int) -> None:
        self.frame, self.runs, self.k = frame, runs, final_iterations

    def has(self, *algos: str) -> bool:
        return all(a in set(self.runs["algo"]) for a in algos)

    def seeds(self, *algos: str) -> list[int]:
        """The seeds every one of ``algos`` has run (the pairs)."""
        sets = [set(self.runs.loc[self.runs["algo"] == a, "seed"]) for a in algos]
        return sorted(set.intersection(*sets)) if sets else []

    def run_value(self, algo: str, column: str, seeds: Sequence[int]) -> np.ndarray:
        r = self.runs[self.runs["algo"] == algo].drop_duplicates("seed").set_index("seed")
        return r[column].reindex(list(seeds)).to_numpy(dtype=float)

    def expanded(self, algo: str, seeds: Sequence[int]) -> np.ndarray:
        """States expanded in each iteration after the first, shape ``(seeds, iterations - 1)``."""
        rows = self.frame[self.frame["algo"] == algo]
        table = rows.pivot_table(index="seed", columns="iteration", values="new_expanded_states", aggfunc="first").sort_index(axis=1)
        table = table.reindex(list(seeds))
        return table.to_numpy(dtype=float)[:, 1:] if table.shape[1] > 1 else table.to_numpy(dtype=float)


def _reward(algo: str) -> Callable[[_Game, Sequence[int]], np.ndarray]:
    return lambda g, seeds: g.run_value(algo, "final_reward", seeds)


def _relative_difference(a: str, b: str, name: str, side: str, threshold: float) -> Test:
    """``mean(A - B) / mean(B)`` of the final rewards, per seed paired."""
    return Test(name, lambda g, s: {"a": _reward(a)(g, s), "b": _reward(b)(g, s)},
                lambda m: (m["a"] - m["b"]) / m["b"], side, threshold)


def _difference(a: str, b: str, column: str, name: str, side: str, threshold: float = 0.0) -> Test:
    return Test(name, lambda g, s: {"d": g.run_value(a, column, s) - g.run_value(b, column, s)},
                lambda m: m["d"], side, threshold)


def _states_ratio(a: str, b: str, name: str, side: str, threshold: float, last: bool = False) -> Test:
    """Mean over seeds of each seed's ratio of states expanded (after the first iteration; over the
    last ``final_iterations`` iterations with ``last``)."""
    def quantities(g, seeds):
        qa, qb = g.expanded(a, seeds), g.expanded(b, seeds)
        if last:
            k = max(1, min(g.k, qa.shape[1]))
            qa, qb = qa[:, -k:], qb[:, -k:]
        return {"r": qa.sum(axis=1) / qb.sum(axis=1)}
    return Test(name, quantities, lambda m: m["r"], side, threshold)


def _fewer_states_total(a: str, b: str, name: str, side: str, threshold: float) -> Test:
    """Mean over seeds of each seed's ratio of total expanded states at the end of the run."""
    return Test(name, lambda g, s: {"r": g.run_value(a, "expanded_states", s) / g.run_value(b, "expanded_states", s)},
                lambda m: m["r"], side, threshold)


def _worst_iteration_ratio(a: str, b: str, name: str, side: str, threshold: float) -> Test:
    """The largest, over the iterations after the first, of the mean over seeds of each seed's
    ratio of states expanded in that iteration."""
    return Test(name, lambda g, s: {"r": g.expanded(a, s) / g.expanded(b, s)},
                lambda m: np.max(m["r"], axis=-1), side, threshold)


def _success(algo: str, name: str, side: str, threshold: float) -> Test:
    return Test(name, lambda g, s: {"p": g.run_value(algo, "plan_success_rate", s)}, lambda m: m["p"], side, threshold)


@dataclasses.dataclass(frozen=True)
class Claim:
    game: str  # gymnasium id
    id: str
    claim: str  # the paper's words
    definition: str
    needs: tuple[str, ...]
    tests: tuple[Test, ...]
    qcp: str = "qcp"  # the Q-CP row the claim is decided on (the library's, or the paper's qcp-paper)


#: the Q-CP rows the claims are decided on: the headline (the library's default Q-hat, the MLP
#: ensemble) and the paper's own (GMR), each with its label; docs/benchmark.md says why two
QCP_ROWS = {"qcp": "Q-CP", "qcp-paper": "Q-CP (GMR)"}


def _coopnav_claims(q: str, Q: str) -> list[Claim]:
    G, m = COOPNAV, -COMPARABLE_RELATIVE
    return [
        Claim(G, "coopnav-qcp-reward-comparable-to-vanilla", f"{Q}'s reward is comparable to vanilla-UCT's",
              f"({Q} - vanilla-UCT) final reward / vanilla-UCT's >= -0.10", (q, "vanilla-uct"),
              (_relative_difference(q, "vanilla-uct", f"({Q} - vanilla-UCT) / vanilla-UCT reward", ">=", m),)),
        Claim(G, "coopnav-qcp-fewer-states-than-vanilla", f"{Q} explores remarkably fewer states than vanilla-UCT",
              f"{Q} / vanilla-UCT expanded states (per seed, at the end of the run) <= 0.75", (q, "vanilla-uct"),
              (_fewer_states_total(q, "vanilla-uct", f"{Q} / vanilla-UCT expanded states", "<=",
                                   REMARKABLY_FEWER),)),
        Claim(G, "coopnav-td-fewer-states-than-qcp", f"TD-search explores fewer states than {Q}",
              f"TD-search / {Q} expanded states < 1", ("td-search", q),
              (_fewer_states_total("td-search", q, f"TD-search / {Q} expanded states", "<", 1.0),)),
        Claim(G, "coopnav-td-reward-comparable-to-qcp", f"TD-search's reward is comparable to {Q}'s",
              f"(TD-search - {Q}) final reward / {Q}'s >= -0.10", ("td-search", q),
              (_relative_difference("td-search", q, f"(TD-search - {Q}) / {Q} reward", ">=", m),)),
        Claim(G, "coopnav-random-few-states", "random-UCT explores a low number of states",
              "random-UCT / vanilla-UCT expanded states < 1", ("random-uct", "vanilla-uct"),
              (_fewer_states_total("random-uct", "vanilla-uct", "random-UCT / vanilla-UCT expanded states", "<",
                                   1.0),)),
        Claim(G, "coopnav-random-poor-reward", "random-UCT performs poorly",
              f"(random-UCT - X) final reward / X's < -0.10 for X = {Q}, vanilla-UCT, TD-search",
              ("random-uct", q, "vanilla-uct", "td-search"),
              tuple(_relative_difference("random-uct", x, f"(random-UCT - {label}) / {label} reward", "<", m)
                    for x, label in ((q, Q), ("vanilla-uct", "vanilla-UCT"), ("td-search", "TD-search")))),
    ]


def _handover_claims(q: str, Q: str) -> list[Claim]:
    G = HANDOVER

    def lower(algo: str, label: str) -> tuple[Test, ...]:
        return tuple(_difference(algo, x, "final_reward", f"{label} - {xl} final reward", "<")
                     for x, xl in ((q, Q), ("vanilla-uct", "vanilla-UCT")))

    return [
        Claim(G, "handover-vanilla-competitive", "vanilla-UCT has competitive reward values",
              f"(vanilla-UCT - {Q}) final reward / {Q}'s >= -0.10", ("vanilla-uct", q),
              (_relative_difference("vanilla-uct", q, f"(vanilla-UCT - {Q}) / {Q} reward", ">=",
                                    -COMPARABLE_RELATIVE),)),
        Claim(G, "handover-qcp-under-45pct-states", f"{Q} expands under about 45% of vanilla-UCT's nodes since "
              f"the first iterations", f"the largest over iterations 2.. of {Q} / vanilla-UCT states expanded in the "
              "iteration (mean over seeds of the per-seed ratios) <= 0.50", (q, "vanilla-uct"),
              (_worst_iteration_ratio(q, "vanilla-uct", f"worst iteration's {Q} / vanilla-UCT expanded states",
                                      "<=", 0.45 + ABOUT_SLACK),)),
        Claim(G, "handover-td-lower-reward", "TD-search reports a lower reward",
              f"TD-search - {Q} and TD-search - vanilla-UCT final reward < 0", ("td-search", q, "vanilla-uct"),
              lower("td-search", "TD-search")),
        Claim(G, "handover-random-lower-reward", "random-UCT reports a lower reward",
              f"random-UCT - {Q} and random-UCT - vanilla-UCT final reward < 0", ("random-uct", q, "vanilla-uct"),
              lower("random-uct", "random-UCT")),
    ]


def _door_claims(q: str, Q: str) -> list[Claim]:
    G = DOOR
    return [
        Claim(G, "door-qcp-60pct-fewer-states", f"{Q} explores about 60% fewer states than vanilla-UCT in the last "
              "iterations", f"{Q} / vanilla-UCT states expanded over the last iterations (per seed) <= 0.45, i.e. "
              "at least 55 % fewer", (q, "vanilla-uct"),
              (_states_ratio(q, "vanilla-uct", f"{Q} / vanilla-UCT expanded states, last iterations", "<=",
                             1 - (0.60 - ABOUT_SLACK), last=True),)),
        Claim(G, "door-td-fails", "TD-search fails to pass the door (no competitive policy)",
              f"TD-search's searches get both robots through the door and home in <= {TD_FAILS_SUCCESS:.0%} of "
              f"their episodes (mean over seeds of the per-seed success by plan), and less often than {Q}'s",
              ("td-search", q),
              (_success("td-search", "TD-search success by plan", "<=", TD_FAILS_SUCCESS),
               _difference(q, "td-search", "plan_success_rate", f"{Q} - TD-search success by plan", ">"))),
    ]


def all_claims(qcp: str = "qcp") -> list[Claim]:
    """The paper's claims decided on the Q-CP row ``qcp`` (one of :data:`QCP_ROWS`); for the paper's
    ``qcp-paper`` only the claims that name Q-CP (the others are the headline's)."""
    if qcp not in QCP_ROWS:
        raise ValueError(f"claims are decided on one of the Q-CP rows {sorted(QCP_ROWS)}, not {qcp!r}")
    claims = [dataclasses.replace(c, qcp=qcp) for make in (_coopnav_claims, _handover_claims, _door_claims)
              for c in make(qcp, QCP_ROWS[qcp])]
    return claims if qcp == "qcp" else [c for c in claims if qcp in c.needs]


def check_claims(frame: pd.DataFrame, runs: pd.DataFrame, final_iterations: int,
                 config: Mapping[str, Any] | None = None) -> list[dict[str, Any]]:
    """Evaluate every claim whose game was run: a three-way verdict with each test's estimate,
    paired 95 % interval and number of seeds, or NOT EVALUATED when the game or an algorithm it
    needs is missing. The headline claims are decided on ``qcp``; when the paper's ``qcp-paper``
    ran, its claims follow (``"qcp": "qcp-paper"`` in each result).

    An experiment ``config`` that states its own ``claims:`` has those decided instead of the
    paper's (:func:`check_config_claims`): the scaling experiment's CoopNav-3 is the paper's game,
    but not the paper's experiment."""
    if config is not None and config.get("claims"):
        return check_config_claims(frame, runs, final_iterations, config)
    env_of_game = frame.groupby("game")["env"].first().to_dict()
    claims = all_claims() + (all_claims("qcp-paper") if "qcp-paper" in set(frame["algo"]) else [])
    results = []
    for c in claims:
        games = [g for g, e in env_of_game.items() if e == c.game]
        out = {"id": c.id, "qcp": c.qcp, "claim": c.claim, "definition": c.definition, "env": c.game}
        if not games:
            results.append({**out, "verdict": NOT_EVALUATED, "reason": "game not run", "tests": []})
            continue
        gk = games[0]
        g = _Game(frame[frame["game"] == gk], runs[runs["game"] == gk], final_iterations)
        missing = [a for a in c.needs if not g.has(a)]
        if missing:
            results.append({**out, "game": gk, "verdict": NOT_EVALUATED, "reason": f"algorithms not run: {missing}",
                            "tests": []})
            continue
        seeds = g.seeds(*c.needs)
        tests = [t.run(g, seeds) for t in c.tests]
        results.append({**out, "game": gk, "verdict": combine_verdicts([t["verdict"] for t in tests]),
                        "seeds": len(seeds), "tests": _plain(tests)})
    return results


# ---------------------------------------------------------------------- an experiment file's own claims
#: the kinds of claim an experiment file may state (``claims:``; eval/experiments/scaling.yaml):
#: per-game kinds give one test per game of the claim (all must hold), ``trend`` and ``exponent``
#: one test across its games
PER_GAME_KINDS = ("states_ratio", "success_difference", "reward_relative", "difference")
ACROSS_GAME_KINDS = ("trend", "exponent")
CLAIM_KEYS = ("id", "claim", "definition", "kind", "a", "b", "column", "of", "side", "threshold", "games")


@dataclasses.dataclass(frozen=True)
class AcrossTest:
    """A test over several games at once: each game's per-seed quantities are resampled on their
    own (the games' seeds are different start states: there is nothing to pair across them; within
    a game the names share the draw, paired as in :func:`paired_bootstrap`), ``per_game`` turns each
    game's means into one value (with a leading resample axis in the bootstrap) and ``combine``
    turns the games' values and their x into the statistic: x = log N to the base ``log_base``
    (2 for a trend per doubling of N; e for an exponent, the slope of log y on log N)."""

    name: str
    quantities: Callable[["_Game", Sequence[int]], dict[str, np.ndarray]]
    per_game: Callable[[Mapping[str, np.ndarray]], Any]
    combine: Callable[[np.ndarray, np.ndarray], Any]  # (values of shape (games,) or (resamples, games), x) -> stat
    side: str
    threshold: float
    log_base: float = 2.0

    def run_across(self, games: Sequence[tuple["_Game", Sequence[int], float]]) -> dict[str, Any]:
        """``games``: (game, its paired seeds, its team size N) per game."""
        rng = np.random.default_rng(BOOTSTRAP_SEED)
        x = np.log(np.array([n for _, _, n in games], dtype=float)) / math.log(self.log_base)
        points, draws, n_seeds = [], [], []
        for g, seeds, _ in games:
            arrays = {k: np.asarray(v, dtype=float) for k, v in self.quantities(g, seeds).items()}
            n = len(seeds)
            n_seeds.append(n)
            points.append(float(self.per_game({k: a.mean(axis=0) for k, a in arrays.items()})) if n else math.nan)
            if n >= 2:
                idx = rng.integers(0, n, size=(BOOTSTRAP_RESAMPLES, n))
                draws.append(np.asarray(self.per_game({k: a[idx].mean(axis=1) for k, a in arrays.items()}), dtype=float))
            else:
                draws.append(np.full(BOOTSTRAP_RESAMPLES, math.nan))
        point = float(self.combine(np.array(points), x)) if len(games) >= 2 else math.nan
        lo = hi = math.nan
        if len(games) >= 2 and min(n_seeds) >= 2:
            stats = np.asarray(self.combine(np.stack(draws, axis=1), x), dtype=float)
            lo, hi = (float(v) for v in np.quantile(stats, [(1 - CONFIDENCE) / 2, (1 + CONFIDENCE) / 2]))
        return {"test": f"{self.name} {self.side} {_num(self.threshold)}", "statistic": self.name, "side": self.side,
                "threshold": self.threshold, "estimate": point, "ci95": [lo, hi], "seeds": int(sum(n_seeds)),
                "per_game": [None if not np.isfinite(v) else float(v) for v in points], "x": x.tolist(),
                "verdict": one_sided_verdict(lo, hi, self.side, self.threshold)}


def ols_slope(values: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The least-squares slope of ``values`` (last axis: the games) on ``x``."""
    xc = np.asarray(x, dtype=float) - np.mean(x)
    v = np.asarray(values, dtype=float)
    return ((v - v.mean(axis=-1, keepdims=True)) * xc).sum(axis=-1) / (xc ** 2).sum()


def cpu_per_decision(g: "_Game", algo: str, seeds: Sequence[int]) -> np.ndarray:
    """Each seed's training CPU seconds per team step (``cpu_seconds / timesteps``): for a planner,
    one team decision (N searches, one per robot) and its refits; for a learner, one env step of training."""
    return g.run_value(algo, "cpu_seconds", seeds) / g.run_value(algo, "timesteps", seeds)


@dataclasses.dataclass(frozen=True)
class ConfigClaim:
    """A claim of an experiment file: per-game ``tests`` on each of ``games`` (keys of its games:),
    or one ``across`` test over them, whose x is each game's ``x`` (log2 of its team size)."""

    id: str
    claim: str
    definition: str
    needs: tuple[str, ...]
    games: tuple[str, ...]
    tests: tuple[Test, ...] = ()
    across: AcrossTest | None = None
    qcp: str = "qcp"


def _claim_error(i: int, spec: Any, message: str) -> ValueError:
    name = spec.get("id", f"#{i + 1}") if isinstance(spec, Mapping) else f"#{i + 1}"
    return ValueError(f"claims[{i}] ({name}): {message}")


def _per_game_test(i: int, spec: Mapping[str, Any], kind: str, a: str, b: str, side: str, threshold: float) -> Test:
    if kind == "states_ratio":
        return _states_ratio(a, b, f"{a} / {b} expanded states", side, threshold)
    if kind == "success_difference":
        return _difference(a, b, "plan_success_rate", f"{a} - {b} success by plan", side, threshold)
    if kind == "reward_relative":
        return _relative_difference(a, b, f"({a} - {b}) / {b} final reward", side, threshold)
    if kind == "difference":
        column = spec.get("column")
        if not isinstance(column, str):
            raise _claim_error(i, spec, "kind difference needs column: (a per-run column, e.g. episode_reward)")
        return _difference(a, b, column, f"{a} - {b} {column}", side, threshold)
    raise _claim_error(i, spec, f"kind {kind!r} is not one of {', '.join(PER_GAME_KINDS + ACROSS_GAME_KINDS)}")


def claims_from_config(config: Mapping[str, Any]) -> list[ConfigClaim]:
    """The claims an experiment file states (``claims:``), to be decided instead of the paper's.

    Each entry: ``id``, ``claim`` (the words), ``kind``, ``a`` and ``b`` (algorithms), ``side``
    (``<=``, ``<``, ``>=``, ``>``), ``threshold``, optional ``games`` (keys of ``games:``; default:
    all) and ``definition``. Kinds, each a statistic of per-seed quantities paired within a game:

    * ``states_ratio``: a / b states expanded after the first iteration (per game);
    * ``success_difference``: a - b success by plan (per game);
    * ``reward_relative``: (a - b) / b final reward (per game);
    * ``difference``: a - b of a per-run ``column`` (per game);
    * ``trend``: the least-squares slope over the games' log2 team size of a per-game statistic
      ``of: {kind: states_ratio, ...}`` (one of the per-game kinds, with its own a and b);
    * ``exponent``: the log-log slope on team size of a's mean CPU per team decision, minus b's
      (b omitted: a's exponent itself).

    ``trend`` and ``exponent`` need ``team_size`` in each game and at least two games. A
    ValueError names the entry and what is wrong."""
    specs = config.get("claims") or []
    if not isinstance(specs, list):
        raise ValueError(f"claims must be a list of claims (id, claim, kind, a, b, side, threshold), got {excerpt_value(specs)}")
    all_games = list(config.get("games") or {})
    out, seen = [], set()
    for i, spec in enumerate(specs):
        if not isinstance(spec, Mapping):
            raise _claim_error(i, spec, f"a claim is a mapping, got {excerpt_value(spec)}")
        unknown = sorted(set(spec) - set(CLAIM_KEYS))
        if unknown:
            raise _claim_error(i, spec, f"unknown keys {unknown}; a claim has {', '.join(CLAIM_KEYS)}")
        for key in ("id", "claim", "kind", "a", "side", "threshold"):
            if key not in spec:
                raise _claim_error(i, spec, f"no {key!r}")
        cid, kind, a, b, side = spec["id"], spec["kind"], spec["a"], spec.get("b"), spec["side"]
        if not isinstance(cid, str) or cid in seen:
            raise _claim_error(i, spec, "id must be a string, unique in the file")
        seen.add(cid)
        if side not in _SIDES:
            raise _claim_error(i, spec, f"side must be one of {', '.join(_SIDES)}, got {excerpt_value(side)}")
        threshold = spec["threshold"]
        if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not math.isfinite(threshold):
            raise _claim_error(i, spec, f"threshold must be a number, got {excerpt_value(threshold)}")
        games = spec.get("games", all_games)
        if not isinstance(games, list) or not games or any(g not in all_games for g in games):
            raise _claim_error(i, spec, f"games must be a list of the experiment's games {all_games}, got "
                               f"{excerpt_value(games)}")
        if kind != "exponent" and kind != "trend" and not isinstance(b, str):
            raise _claim_error(i, spec, f"kind {kind!r} needs b: (the algorithm a is compared with)")
        text = spec.get("definition") or f"{kind} of {a}" + (f" vs {b}" if b else "") + f" {side} {threshold}"
        needs = tuple(x for x in (a, b) if x)
        if kind in ACROSS_GAME_KINDS:
            if len(games) < 2:
                raise _claim_error(i, spec, f"kind {kind} needs at least two games")
            for g in games:
                if "team_size" not in config["games"][g]:
                    raise _claim_error(i, spec, f"kind {kind} needs team_size in games.{g}")
            if kind == "trend":
                of = spec.get("of")
                if not isinstance(of, Mapping) or "kind" not in of:
                    raise _claim_error(i, spec, "kind trend needs of: {kind: states_ratio, a: ..., b: ...} "
                                       "(the per-game statistic whose slope on log2 N is tested)")
                oa, ob = of.get("a", a), of.get("b", b)
                inner = _per_game_test(i, {**spec, **of}, of["kind"], oa, ob, side, threshold)
                needs = tuple(x for x in (oa, ob) if x)
                across = AcrossTest(f"slope on log2 N of {inner.name}", inner.quantities, inner.statistic,
                                    ols_slope, side, float(threshold))
            elif kind == "exponent":
                def quantities(g, seeds, a=a, b=b):
                    q = {"a": cpu_per_decision(g, a, seeds)}
                    if b:
                        q["b"] = cpu_per_decision(g, b, seeds)
                    return q

                def per_game(m, b=b):
                    la = np.log(m["a"])
                    return la - np.log(m["b"]) if b else la  # slope of log(a/b) = exponent(a) - exponent(b)

                name = f"exponent of {a}'s CPU per team decision on N" + (f" minus {b}'s" if b else "")
                across = AcrossTest(name, quantities, per_game, ols_slope, side, float(threshold), log_base=math.e)
            out.append(ConfigClaim(cid, str(spec["claim"]), text, needs, tuple(games), across=across))
        else:
            test = _per_game_test(i, spec, kind, a, b, side, float(threshold))
            out.append(ConfigClaim(cid, str(spec["claim"]), text, needs, tuple(games), tests=(test,)))
    return out


def check_claims_config(config: Mapping[str, Any]) -> None:
    """The experiment's own ``claims:`` (:func:`claims_from_config`), checked before any run: a
    ConfigError naming the claim and what is wrong."""
    from eval.configs import ConfigError

    if config.get("claims"):
        try:
            claims_from_config(config)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None


def excerpt_value(value: Any) -> str:
    from qcp_envs.checks import excerpt

    return excerpt(value)


def check_config_claims(frame: pd.DataFrame, runs: pd.DataFrame, final_iterations: int,
                        config: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Decide the experiment file's own claims (:func:`claims_from_config`) on the runs: per-game
    tests combined with :func:`combine_verdicts`, across-game tests by :class:`AcrossTest`; NOT
    EVALUATED where a game or an algorithm is missing."""
    results = []
    ran = set(frame["game"]) if len(frame) else set()
    env_of = {g: spec.get("env", g) for g, spec in config["games"].items()}
    if "timesteps" not in runs and "timesteps_budget" in frame:
        runs = runs.assign(timesteps=runs.apply(lambda r: _timesteps(frame, r), axis=1))
    for c in claims_from_config(config):
        out = {"id": c.id, "qcp": c.qcp, "claim": c.claim, "definition": c.definition,
               "env": ", ".join(env_of[g] for g in c.games), "game": ", ".join(c.games)}
        missing_games = [g for g in c.games if g not in ran]
        if missing_games:
            results.append({**out, "verdict": NOT_EVALUATED, "reason": f"games not run: {missing_games}", "tests": []})
            continue
        parts = [(g, _Game(frame[frame["game"] == g], runs[runs["game"] == g], final_iterations)) for g in c.games]
        missing = sorted({a for _, gm in parts for a in c.needs if not gm.has(a)})
        if missing:
            results.append({**out, "verdict": NOT_EVALUATED, "reason": f"algorithms not run: {missing}", "tests": []})
            continue
        if c.across is not None:
            triples = [(gm, gm.seeds(*c.needs), float(config["games"][g]["team_size"])) for g, gm in parts]
            tests = [c.across.run_across(triples)]
            seeds = min(len(s) for _, s, _ in triples)
        else:
            tests = []
            for g, gm in parts:
                seeds_g = gm.seeds(*c.needs)
                for t in c.tests:
                    tests.append({**t.run(gm, seeds_g), "game": g})
            seeds = min(t["seeds"] for t in tests)
        results.append({**out, "verdict": combine_verdicts([t["verdict"] for t in tests]), "seeds": seeds,
                        "tests": _plain(tests)})
    return results


def _timesteps(frame: pd.DataFrame, run: pd.Series) -> float:
    rows = frame[(frame["game"] == run["game"]) & (frame["algo"] == run["algo"]) & (frame["seed"] == run["seed"])]
    return float(rows["timesteps_budget"].iloc[-1]) if len(rows) else math.nan


def headline(results: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """The claims decided on the headline Q-CP row (results of files from before issue 36 name none)."""
    return [r for r in results if r.get("qcp", "qcp") == "qcp"]


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not np.isfinite(x) else round(float(x), 4)
    if isinstance(x, np.integer):
        return int(x)
    return x


def _num(value: float | None) -> str:
    """The claims' one rounding rule (the table's for rewards and rates): 3 decimals, or a whole
    number with thousands separators from 100 up."""
    if value is None or not np.isfinite(value):
        return "n/a"
    return f"{value:,.0f}" if abs(value) >= 100 else f"{value:.3f}"


def _test_text(t: Mapping[str, Any]) -> str:
    lo, hi = t["ci95"]
    interval = f"[{_num(lo)}, {_num(hi)}]" if lo is not None and hi is not None else "(no interval)"
    where = f"{t['game']}: " if t.get("game") else ""
    return (f"{where}{t['statistic']} {_num(t['estimate'])} {interval} "
            f"({t['verdict']}: {t['side']} {_num(t['threshold'])})")


def verdict_counts(results: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    return {v: sum(r["verdict"] == v for r in results) for v in VERDICTS if any(r["verdict"] == v for r in results)}


def _claims_table(results: Sequence[Mapping[str, Any]]) -> list[str]:
    lines = ["| game | claim | verdict | seeds | test | measured (estimate [95 % interval]) |", "|---|---|---|---|---|---|"]
    for r in results:
        measured = "; ".join(_test_text(t) for t in r["tests"]) or r.get("reason", "")
        lines.append(f"| {r.get('game', r['env'])} | {r['claim']} | **{r['verdict']}** | {r.get('seeds', '')} | "
                     f"{r['definition']} | {measured} |")
    return lines


def _counted(results: Sequence[Mapping[str, Any]]) -> str:
    return f"{len(results)} claims: " + ", ".join(f"{n} {v}" for v, n in verdict_counts(results).items())


def claims_markdown(results: list[dict[str, Any]], header: str = "", title: str = "The paper's claims") -> str:
    main = headline(results)
    paper = [r for r in results if r.get("qcp", "qcp") == "qcp-paper"]
    lines = ([header, ""] if header else []) + [
        f"## {title}", "",
        f"{_counted(main)}. Each test is a paired 95 % bootstrap interval over the seeds "
        "(HELD: the interval is on the claimed side of the threshold; NOT HELD: on the other; INCONCLUSIVE: "
        "it straddles it; definitions: docs/benchmark.md, eval/claims.py).", "", *_claims_table(main)]
    if paper:
        lines += ["", "### The same claims on the paper's Q-CP (GMR)", "",
                  f"{_counted(paper)}: the claims that name Q-CP, decided on `qcp-paper` (the paper's Gaussian "
                  "Mixture Regression Q-hat) instead of the headline `qcp` (the library's default, an MLP ensemble; "
                  "docs/benchmark.md, \"Which Q-CP\").", "", *_claims_table(paper)]
    return "\n".join(lines) + "\n"


def write_claims(results: list[dict[str, Any]], out: pathlib.Path, header: str = "") -> str:
    text = claims_markdown(results, header)
    atomic_write_text(pathlib.Path(out) / "claims.md", text)
    atomic_write_text(pathlib.Path(out) / "claims.json", json.dumps(results, indent=2) + "\n")
    return text


__all__ = ["check_claims", "check_config_claims", "check_claims_config", "claims_from_config", "ConfigClaim", "AcrossTest", "ols_slope",
           "cpu_per_decision", "write_claims", "claims_markdown", "all_claims", "headline", "QCP_ROWS", "paired_bootstrap", "one_sided_verdict",
           "combine_verdicts", "verdict_counts", "HELD", "NOT_HELD", "INCONCLUSIVE", "NOT_EVALUATED", "VERDICTS"]
