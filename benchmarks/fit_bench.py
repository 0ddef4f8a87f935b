"""Refit cost of the GMR Q-function as the aggregated dataset grows, and what the incremental
options of :class:`qcp_agents.q_functions.GMRQFunction` trade for it.

Usage::

    python -m benchmarks.fit_bench          # 1k / 10k / 100k samples + a 30-iteration run
    python -m benchmarks.fit_bench --quick  # 1k / 10k + a 6-iteration run, 3 configurations

Data: :func:`benchmarks.gmr_bench.synthetic_dataset` (12 features, 5 actions, a navigation-like
Q, noise 0.05), per_action mode, ``max_components=5``. Quality is measured on 5,000 held-out
samples: RMSE of the mean against the true Q, and the mean predictive log-likelihood
``log N(y; Q-hat, sigma^2)`` of the noisy held-out targets (higher is better).

Configurations (``row["config"]``):

* ``scratch`` -- the paper: held-out BIC over K = 1..5 from k-means, every fit (the default).
* ``reselect_every=5`` -- BIC on every 5th fit, otherwise k-means EM at the kept K.
* ``warm`` -- ``warm_start=True``: EM from the previous mixture at the kept K, K re-selected
  when a mixture's data has doubled since its last selection.
* ``warm+reselect_every=5`` -- warm EM, K re-selected every 5th fit.
* ``cap=3000`` -- ``max_fit_samples=3000`` (per mixture, from scratch on a seeded subsample).
* ``warm+cap=3000`` -- both.

Kinds of rows (``row["bench"]``):

* ``fit_size`` -- seconds of one refit at N = 1k / 10k / 100k samples. For the incremental
  options the object was first fitted on the first ``N - min(1500, N // 2)`` samples (one Q-CP
  iteration's growth) and the refit on all N is timed; ``amortised_s`` spreads the selection
  fits over the schedule (``(t_select + 4 t_kept) / 5`` for ``reselect_every=5``).
* ``fit_run`` -- a simulated Q-CP run: the dataset grows by 1,500 samples per iteration (the
  greedy share of the actions rising from 0.2 to 0.8, as the policy improves), every
  configuration refits after every iteration (interleaved, so machine load hits all alike).
  ``early_s`` / ``late_s`` are the mean refit seconds over iterations 6-15 / 21-30 (spikes of
  re-selections included); ``exponent`` is ``log(late_s / early_s) / log(N_late / N_early)``:
  1 = linear in the dataset size, 0 = constant, < 1 = sublinear (quick: iterations 2-3 / 5-6,
  too short to mean much). ``vs_scratch`` is the total
  refit time of the run relative to ``scratch`` in the same run.

All timings are ``time.perf_counter`` differences in one process; sizes use the median of repeats.
"""

from __future__ import annotations

import copy
import math
import time

import numpy as np

from benchmarks._cli import bench_main, markdown_tables
from benchmarks.gmr_bench import N_ACTIONS, N_FEATURES, synthetic_dataset, true_q
from qcp_agents.q_functions import GMRQFunction

K_MAX = 5
CAP = 3000
STEP = 1500

CONFIGS: dict[str, dict] = {
    "scratch": {},
    "reselect_every=5": dict(reselect_every=5),
    "warm": dict(warm_start=True),
    "warm+reselect_every=5": dict(warm_start=True, reselect_every=5),
    f"cap={CAP}": dict(max_fit_samples=CAP),
    f"warm+cap={CAP}": dict(warm_start=True, max_fit_samples=CAP),
}


def make(config: str, seed: int = 0) -> GMRQFunction:
    return GMRQFunction(N_FEATURES, N_ACTIONS, max_components=K_MAX, mode="per_action",
                        seed=seed, **CONFIGS[config])


def _test_set(n: int = 5000):
    xt, at, yt = synthetic_dataset(n, seed=99)
    return xt, at, yt, true_q(xt, at)


def quality(q: GMRQFunction, test) -> tuple[float, float]:
    """(RMSE against the true Q, mean predictive log-likelihood of the noisy targets)."""
    xt, at, yt, truth = test
    mean, var = q.predict_actions(xt, at)
    rmse = float(np.sqrt(np.mean((mean - truth) ** 2)))
    ll = float(np.mean(-0.5 * np.log(2 * np.pi * var) - 0.5 * (mean - yt) ** 2 / var))
    return rmse, ll


def _ks(q: GMRQFunction) -> str:
    return ",".join(str(int(k)) for k in q.n_components_)


def growing_dataset(n: int, iterations: int, seed: int = 1):
    """``n`` samples in ``iterations`` chunks whose greedy share rises from 0.2 to 0.8."""
    parts = []
    per = -(-n // iterations)
    for i in range(iterations):
        greedy = 0.2 + 0.6 * i / max(iterations - 1, 1)
        parts.append(synthetic_dataset(per, seed=seed * 1000 + i, greedy=greedy))
    x, a, y = (np.concatenate(p)[:n] for p in zip(*parts))
    return x, a, y


def _warm_up() -> None:
    """First calls pay imports and caches: run every code path once, untimed."""
    x, a, y = synthetic_dataset(600, seed=5)
    for config in CONFIGS:
        make(config).fit(x[:300], a[:300], y[:300]).fit(x, a, y)


def bench_sizes(quick: bool) -> list[dict]:
    rows = []
    test = _test_set()
    sizes = (1_000, 10_000) if quick else (1_000, 10_000, 100_000)
    _warm_up()
    for n in sizes:
        x, a, y = synthetic_dataset(n, seed=n)
        prev_n = n - min(STEP, n // 2)
        rep = 1 if (quick or n >= 100_000) else 3
        scratch_s = None
        # the first fit of any configuration is a BIC selection that depends only on
        # max_fit_samples: fit one per cap and copy it into the other configurations
        prefit: dict = {}
        for config in CONFIGS:
            base = make(config)
            if config != "scratch":
                cap = base.max_fit_samples
                if cap not in prefit:
                    prefit[cap] = make(config).fit(x[:prev_n], a[:prev_n], y[:prev_n])
                options = {k: getattr(base, k) for k in
                           ("warm_start", "reselect_every", "reselect_growth")}
                base = copy.deepcopy(prefit[cap])
                base.__dict__.update(options)
            times, q = [], None
            for _ in range(rep):
                q = copy.deepcopy(base)
                start = time.perf_counter()
                q.fit(x, a, y)
                times.append(time.perf_counter() - start)
            t = float(np.median(times))
            hows = "".join(s.how[0] for s in q.selection_ if s is not None)
            if config == "scratch":
                scratch_s = t
            # spread the re-selections over the schedule: every N-th fit, or (growth g) once
            # per (g - 1) N / STEP iterations (the dataset grows by STEP per iteration)
            every = CONFIGS[config].get("reselect_every")
            if "b" in hows or config == "scratch":
                amortised = t
            elif every:
                amortised = (scratch_s + (every - 1) * t) / every
            else:
                amortised = t + max(scratch_s - t, 0.0) / max(1.0, (2.0 - 1.0) * n / STEP)
            rmse, ll = quality(q, test)
            rows.append(dict(bench="fit_size", config=config, n=n, seconds=t,
                             amortised_s=amortised, vs_scratch=scratch_s / amortised,
                             how=hows, K=_ks(q), rmse=rmse, pred_ll=ll))
    return rows


def bench_run(quick: bool) -> list[dict]:
    iterations = 6 if quick else 30
    configs = (["scratch", "warm+reselect_every=5", f"warm+cap={CAP}"]
               if quick else list(CONFIGS))
    x, a, y = growing_dataset(STEP * iterations, iterations)
    test = _test_set()
    qs = {c: make(c) for c in configs}
    times = {c: [] for c in configs}
    lls = {c: [] for c in configs}
    ns = []
    for it in range(1, iterations + 1):
        n = STEP * it
        ns.append(n)
        for c in configs:
            start = time.perf_counter()
            qs[c].fit(x[:n], a[:n], y[:n])
            times[c].append(time.perf_counter() - start)
            lls[c].append(quality(qs[c], test)[1])
    if quick:
        early, late = slice(1, 3), slice(iterations - 2, iterations)
    else:
        early, late = slice(5, 15), slice(20, 30)
    n_early, n_late = float(np.mean(ns[early])), float(np.mean(ns[late]))
    total_scratch = sum(times["scratch"])
    rows = []
    for c in configs:
        t = np.asarray(times[c])
        e, l_ = float(t[early].mean()), float(t[late].mean())
        rmse, ll = quality(qs[c], test)
        rows.append(dict(
            bench="fit_run", config=c, iterations=iterations, n_final=ns[-1],
            first_s=float(t[0]), early_s=e, late_s=l_, max_s=float(t.max()),
            exponent=math.log(l_ / e) / math.log(n_late / n_early),
            total_s=float(t.sum()), vs_scratch=total_scratch / float(t.sum()),
            K=_ks(qs[c]), rmse=rmse, pred_ll=ll,
            mean_pred_ll_late=float(np.mean(lls[c][late])),
            per_iteration_s=[round(float(v), 4) for v in t]))
    return rows


def run(quick: bool = False) -> list[dict]:
    """Every fit benchmark's rows (see the module docstring)."""
    return bench_sizes(quick) + bench_run(quick)


def print_table(rows: list[dict]) -> None:
    """Markdown tables, one per kind of row (the per-iteration lists are left out)."""
    markdown_tables(rows, exclude=("per_iteration_s",))
    runs = [r for r in rows if r["bench"] == "fit_run"]
    if runs:
        print("\nfit_run: refit seconds per iteration (every 3rd iteration)\n")
        its = list(range(0, runs[0]["iterations"], 3))
        print("| config | " + " | ".join(f"N={STEP * (i + 1):,}" for i in its) + " |")
        print("| --- | " + " | ".join("---:" for _ in its) + " |")
        for r in runs:
            print(f"| {r['config']} | "
                  + " | ".join(f"{r['per_iteration_s'][i]:.3f}" for i in its) + " |")


def main(argv=None) -> None:
    bench_main(__doc__, run, print_table, argv, quick_help='skip 100k, a 6-iteration run')


if __name__ == "__main__":
    main()
