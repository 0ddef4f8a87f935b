"""The paper's claims (Sec. IV-B to IV-D) checked against the measured runs.

Definitions (also in docs/benchmark.md):

* a run's **final reward** is its normalized reward averaged over the last ``final_iterations``
  iterations; an algorithm's is the mean over seeds, with a 95% percentile-bootstrap interval over
  seeds (:func:`eval.report.bootstrap_interval`);
* **explored states** of a planner's run: the states its searches expanded (each expanded node's
  distinct successors, summed), in total at its last iteration; where a claim speaks of
  iterations ("since first iterations", "during last iterations") the states expanded *in* each
  iteration (``expanded_states``), from the second iteration on (in the first, ``Q-hat = 0``
  and every planner that ranks by it admits every action); algorithms are compared by their
  means over seeds;
* reward A is **comparable** to reward B when ``|A - B| <= 10% of B`` or their 95% CIs overlap;
* **remarkably fewer** states: at most 75% of the other's (25% fewer or more);
* **poor** reward: below every other planner's mean and not comparable to Q-CP's;
* "**about** x%" thresholds get 5 percentage points of slack (under about 45% -> <= 50%,
  about 60% fewer -> at least 55% fewer).

Door passing success: each planner's final agent acts ``plan_episodes`` full episodes by its
searches (``agent.plan``, how the team acts) and ``info["is_success"]`` (both robots through the
door and home) is counted; "fails to pass the door" is decided on that success rate, pooled over
seeds. The reward over 5- or 10-step iterations does not decide it: on the door the deadlock pays
more in the first steps than the detour of the crossing (docs/benchmark.md, "DoorPassing").
"""

from __future__ import annotations

import json
import pathlib
from typing import Any, Callable, Mapping

import numpy as np
import pandas as pd

from eval.experiment import atomic_write_text
from eval.report import Estimate, bootstrap_interval, success_interval

COMPARABLE_RELATIVE = 0.10
REMARKABLY_FEWER = 0.75
ABOUT_SLACK = 0.05
#: "TD-search fails to pass the door": its searches succeed in at most this share of episodes
TD_FAILS_SUCCESS = 0.20

COOPNAV, HANDOVER, DOOR = "qcp/CoopNav-3-v0", "qcp/YoubotHandover-v0", "qcp/DoorPassing-v0"


class _Game:
    """Per-algorithm statistics of one game's runs."""

    def __init__(self, frame: pd.DataFrame, runs: pd.DataFrame, final_iterations: int) -> None:
        self.frame, self.runs, self.k = frame, runs, final_iterations

    def has(self, *algos: str) -> bool:
        return all(a in set(self.runs["algo"]) for a in algos)

    def reward(self, algo: str) -> Estimate:
        return bootstrap_interval(self.runs.loc[self.runs["algo"] == algo, "final_reward"].tolist())

    def states(self, algo: str) -> float:
        return float(self.runs.loc[self.runs["algo"] == algo, "explored_states"].mean())

    def states_last(self, algo: str) -> float:
        """Mean states expanded per iteration over the last ``k`` iterations (means over seeds)."""
        per_it = self.states_by_iteration(algo)
        return float(per_it.iloc[-max(1, min(self.k, len(per_it))):].mean())

    def states_by_iteration(self, algo: str) -> pd.Series:
        """States expanded in each iteration after the first, mean over seeds (``expanded_states``;
        the new states of the iteration for results written before that column existed)."""
        rows = self.frame[self.frame["algo"] == algo]
        column = "expanded_states" if "expanded_states" in rows and rows["expanded_states"].notna().all() else "new_states"
        per_it = rows.groupby("iteration")[column].mean().sort_index()
        return per_it[per_it.index > per_it.index.min()] if len(per_it) > 1 else per_it

    def success(self, algo: str, mode: str = "eval") -> float | None:
        """Success rate of ``algo``'s ``eval`` (greedy policy) or ``plan`` (searches) episodes,
        pooled over seeds; None when none were played."""
        rate, count = f"{mode}_success_rate", f"{mode}_episodes"
        if rate not in self.runs:
            return None
        r = self.runs[self.runs["algo"] == algo]
        if r[rate].isna().all():
            return None
        return float(success_interval(r[rate].tolist(), r[count].tolist() if count in r else None)[0])


def comparable(a: tuple, b: tuple) -> bool:
    """Reward ``a`` comparable to ``b`` (``(mean, lo, hi, n)``): within 10% of b or CIs overlap."""
    (ma, la, ha, _), (mb, lb, hb, _) = a, b
    if not (np.isfinite(ma) and np.isfinite(mb)):
        return False
    return bool(abs(ma - mb) <= COMPARABLE_RELATIVE * abs(mb) or (la <= hb and lb <= ha))


def _r(t: tuple) -> dict[str, float]:
    return {"mean": round(t[0], 4), "ci95": [round(t[1], 4), round(t[2], 4)], "seeds": t[3]}


def _claim(game: str, cid: str, text: str, definition: str, needs: tuple[str, ...],
           check: Callable[["_Game"], tuple[bool, dict[str, Any]]]) -> dict[str, Any]:
    return {"game": game, "id": cid, "claim": text, "definition": definition, "needs": needs, "check": check}


def _coopnav_claims() -> list[dict[str, Any]]:
    def c1(g):
        q, v = g.reward("qcp"), g.reward("vanilla-uct")
        return comparable(q, v), {"qcp_reward": _r(q), "vanilla_reward": _r(v)}

    def c2(g):
        q, v = g.states("qcp"), g.states("vanilla-uct")
        return q <= REMARKABLY_FEWER * v, {"qcp_states": q, "vanilla_states": v, "ratio": round(q / v, 3)}

    def c3(g):
        t, q = g.states("td-search"), g.states("qcp")
        return t < q, {"td_states": t, "qcp_states": q, "ratio": round(t / q, 3)}

    def c4(g):
        t, q = g.reward("td-search"), g.reward("qcp")
        return comparable(t, q), {"td_reward": _r(t), "qcp_reward": _r(q)}

    def c5(g):
        r, v = g.states("random-uct"), g.states("vanilla-uct")
        return r < v, {"random_states": r, "vanilla_states": v, "ratio": round(r / v, 3)}

    def c6(g):
        r = g.reward("random-uct")
        others = {a: g.reward(a) for a in ("qcp", "vanilla-uct", "td-search") if g.has(a)}
        held = all(r[0] < o[0] for o in others.values()) and not comparable(r, g.reward("qcp"))
        return held, {"random_reward": _r(r), **{f"{a}_reward": _r(o) for a, o in others.items()}}

    G = COOPNAV
    return [
        _claim(G, "coopnav-qcp-reward-comparable-to-vanilla", "Q-CP's reward is comparable to vanilla-UCT's",
               "final reward within 10% of vanilla-UCT's or 95% CIs overlap", ("qcp", "vanilla-uct"), c1),
        _claim(G, "coopnav-qcp-fewer-states-than-vanilla", "Q-CP explores remarkably fewer states than vanilla-UCT",
               "Q-CP's total explored states <= 75% of vanilla-UCT's", ("qcp", "vanilla-uct"), c2),
        _claim(G, "coopnav-td-fewer-states-than-qcp", "TD-search explores fewer states than Q-CP",
               "TD-search's total explored states < Q-CP's", ("td-search", "qcp"), c3),
        _claim(G, "coopnav-td-reward-comparable-to-qcp", "TD-search's reward is comparable to Q-CP's",
               "final reward within 10% of Q-CP's or 95% CIs overlap", ("td-search", "qcp"), c4),
        _claim(G, "coopnav-random-few-states", "random-UCT explores a low number of states",
               "random-UCT's total explored states < vanilla-UCT's", ("random-uct", "vanilla-uct"), c5),
        _claim(G, "coopnav-random-poor-reward", "random-UCT performs poorly",
               "random-UCT's final reward below every other planner's and not comparable to Q-CP's",
               ("random-uct", "qcp"), c6),
    ]


def _handover_claims() -> list[dict[str, Any]]:
    def h1(g):
        v, q = g.reward("vanilla-uct"), g.reward("qcp")
        return v[0] >= q[0] or comparable(v, q), {"vanilla_reward": _r(v), "qcp_reward": _r(q)}

    def h2(g):
        q, v = g.states_by_iteration("qcp"), g.states_by_iteration("vanilla-uct")
        ratio = (q / v).dropna()
        limit = 0.45 + ABOUT_SLACK
        return bool(len(ratio) and (ratio <= limit).all()), {
            "ratio_by_iteration": [round(float(x), 3) for x in ratio], "limit": limit}

    def lower(algo):
        def h(g):
            a, q, v = g.reward(algo), g.reward("qcp"), g.reward("vanilla-uct")
            return a[0] < q[0] and a[0] < v[0], {f"{algo}_reward": _r(a), "qcp_reward": _r(q),
                                                  "vanilla_reward": _r(v)}
        return h

    G = HANDOVER
    return [
        _claim(G, "handover-vanilla-competitive", "vanilla-UCT has competitive reward values",
               "vanilla-UCT's final reward >= Q-CP's or comparable (within 10% / CIs overlap)",
               ("vanilla-uct", "qcp"), h1),
        _claim(G, "handover-qcp-under-45pct-states", "Q-CP expands under about 45% of vanilla-UCT's nodes since "
               "the first iterations", "Q-CP / vanilla-UCT states expanded per iteration (means over seeds) <= 0.50 "
               "in every iteration after the first", ("qcp", "vanilla-uct"), h2),
        _claim(G, "handover-td-lower-reward", "TD-search reports a lower reward",
               "TD-search's final reward below Q-CP's and vanilla-UCT's", ("td-search", "qcp", "vanilla-uct"),
               lower("td-search")),
        _claim(G, "handover-random-lower-reward", "random-UCT reports a lower reward",
               "random-UCT's final reward below Q-CP's and vanilla-UCT's", ("random-uct", "qcp", "vanilla-uct"),
               lower("random-uct")),
    ]


def _door_claims() -> list[dict[str, Any]]:
    def d1(g):
        q, v = g.states_last("qcp"), g.states_last("vanilla-uct")
        reduction = 1 - q / v
        return reduction >= 0.60 - ABOUT_SLACK, {"qcp_states_last": q, "vanilla_states_last": v,
                                                 "reduction": round(reduction, 3), "needed": 0.60 - ABOUT_SLACK}

    def d2(g):
        st, sq = g.success("td-search", "plan"), g.success("qcp", "plan")
        if st is None or sq is None:
            return False, {"reason": "plan_episodes = 0: no episodes acted by the searches to count successes in"}
        held = st <= TD_FAILS_SUCCESS and st < sq
        return held, {"td_plan_success_rate": st, "qcp_plan_success_rate": sq, "td_at_most": TD_FAILS_SUCCESS}

    G = DOOR
    return [
        _claim(G, "door-qcp-60pct-fewer-states", "Q-CP explores about 60% fewer states than vanilla-UCT in the last "
               "iterations", "1 - Q-CP / vanilla-UCT states expanded per iteration (mean over the last iterations) "
               ">= 0.55",
               ("qcp", "vanilla-uct"), d1),
        _claim(G, "door-td-fails", "TD-search fails to pass the door (no competitive policy)",
               f"TD-search's searches get both robots through the door and home in <= {TD_FAILS_SUCCESS:.0%} of "
               "their episodes (success by plan, pooled over seeds), and less often than Q-CP's",
               ("td-search", "qcp"), d2),
    ]


def all_claims() -> list[dict[str, Any]]:
    return _coopnav_claims() + _handover_claims() + _door_claims()


def check_claims(frame: pd.DataFrame, runs: pd.DataFrame, final_iterations: int) -> list[dict[str, Any]]:
    """Evaluate every claim whose game was run: HELD / NOT HELD with the measured numbers, or
    NOT EVALUATED when the game or an algorithm it needs is missing."""
    env_of_game = frame.groupby("game")["env"].first().to_dict()
    results = []
    for c in all_claims():
        games = [g for g, e in env_of_game.items() if e == c["game"]]
        out = {k: c[k] for k in ("id", "claim", "definition")}
        out["env"] = c["game"]
        if not games:
            results.append({**out, "verdict": "NOT EVALUATED", "measured": {"reason": "game not run"}})
            continue
        gk = games[0]
        g = _Game(frame[frame["game"] == gk], runs[runs["game"] == gk], final_iterations)
        missing = [a for a in c["needs"] if not g.has(a)]
        if missing:
            results.append({**out, "game": gk, "verdict": "NOT EVALUATED",
                            "measured": {"reason": f"algorithms not run: {missing}"}})
            continue
        held, measured = c["check"](g)
        results.append({**out, "game": gk, "verdict": "HELD" if held else "NOT HELD", "measured": _plain(measured)})
    return results


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return round(float(x), 4)
    if isinstance(x, np.integer):
        return int(x)
    return x


def _measured_text(m: Mapping[str, Any]) -> str:
    parts = []
    for k, v in m.items():
        if isinstance(v, dict) and "mean" in v:
            parts.append(f"{k} {v['mean']:.3f} [{v['ci95'][0]:.3f}, {v['ci95'][1]:.3f}]")
        elif isinstance(v, float):
            parts.append(f"{k} {v:,.3f}" if abs(v) < 100 else f"{k} {v:,.0f}")
        else:
            parts.append(f"{k} {v}")
    return "; ".join(parts)


def claims_markdown(results: list[dict[str, Any]]) -> str:
    held = sum(r["verdict"] == "HELD" for r in results)
    lines = ["## The paper's claims", "",
             f"{held} of {len(results)} claims HELD (definitions: docs/benchmark.md, eval/claims.py).", "",
             "| game | claim | verdict | test | measured |", "|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r.get('game', r['env'])} | {r['claim']} | **{r['verdict']}** | {r['definition']} | "
                     f"{_measured_text(r['measured'])} |")
    return "\n".join(lines) + "\n"


def write_claims(results: list[dict[str, Any]], out: pathlib.Path) -> str:
    text = claims_markdown(results)
    atomic_write_text(pathlib.Path(out) / "claims.md", text)
    atomic_write_text(pathlib.Path(out) / "claims.json", json.dumps(results, indent=2) + "\n")
    return text


__all__ = ["check_claims", "write_claims", "claims_markdown", "comparable", "all_claims"]
