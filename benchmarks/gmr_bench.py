"""Speed and quality of qcp_agents' Q-functions against the ``gmr`` package.

Usage::

    python -m benchmarks.gmr_bench          # full run (fit timings up to 100k samples)
    python -m benchmarks.gmr_bench --quick  # < 20 s (fit at 1k only)

:func:`run` returns one dict per measurement. Kinds of rows (``row["bench"]``):

* ``predict_batch`` -- predictions per second on 10,000 (state, action) rows of a mixture with
  K=6 over 12 features + action + Q; ``gmr`` is ``gmr.GMM(...).predict`` (mean only) on the
  *same* mixture (``GMRQFunction.mixture_``), ours returns mean and variance.
* ``predict_node`` -- microseconds per UCT-node call: 1 state x 5 actions,
  ``q.predict(features[None])`` against ``gmr.GMM.predict`` on the 5 (state, action) rows, and
  against ``gmr.GMM.condition`` per action (the gmr way to get a variance too).
* ``fit`` -- seconds to fit, at 1k / 10k / 100k samples: ours with the BIC selection over
  K = 1..6 (joint and per-action), a single scikit-learn EM with K = 6, and
  ``gmr.GMM.from_samples`` (K = 6, k-means++ init).
* ``quality`` -- joint vs per-action GMR (and the MLP ensemble) on a synthetic Q-learning-like
  dataset: RMSE of the mean, greedy-action agreement with the true Q, and the calibration of the
  variance (mean of ``err^2 / var``; 1 is calibrated).

All timings are medians over repeats of ``time.perf_counter`` differences, measured in the same
process and run.

``python -m benchmarks.gmr_bench --refit [--game door] [--iterations 12] [--peer DIR]`` measures
instead one refit of ``qcp-paper``'s team policy (``GMMPolicy``: every robot's GMR, the held-out
BIC over K = 1..Kmax per action, at the experiment's settings of ``eval/experiments/paper.yaml``)
on the datasets of ``iterations`` iterations of a run of that game grown by this tree, in child
processes that take turns with the checkout ``--peer`` (``rounds`` each, process CPU time,
medians): ``cpu_ms_per_refit`` for both, ``x_peer_cpu`` (peer over this tree), the refit's share
of an iteration in the grown run (and the same with the peer's refit), the split of one refit
(k-means with its preparation, EM, held-out BIC scoring, the rest) and whether both trees fitted
the same parameters to the bit (a digest of every mixture) and the same K. ``--em compiled`` fits
this tree's side with ``GMRQFunction(em="compiled")`` (the peer keeps its default).
"""

from __future__ import annotations

import time

import numpy as np

from benchmarks._cli import bench_main, markdown_tables, run_in_tree
from qcp_agents.q_functions import GMRQFunction, MLPQFunction

N_FEATURES = 12
N_ACTIONS = 5
K = 6


def _median_time(fn, repeats: int, inner: int = 1) -> float:
    """Median over ``repeats`` of the mean time of ``inner`` back-to-back calls (seconds)."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - start) / inner)
    return float(np.median(times))


def true_q(states: np.ndarray, actions: np.ndarray, n_actions: int = N_ACTIONS,
           seed: int = 7) -> np.ndarray:
    """A navigation-like Q: a bump around an action-specific goal in the first two features,
    an action-dependent ripple in the third, the other features irrelevant."""
    rng = np.random.default_rng(seed)
    goals = rng.uniform(-0.8, 0.8, (n_actions, 2))
    phase = rng.uniform(0, np.pi, n_actions)
    d2 = ((states[:, :2] - goals[actions]) ** 2).sum(axis=1)
    return 2.0 * np.exp(-d2 / 0.3) + 0.4 * np.sin(3.0 * states[:, 2] + phase[actions])


def synthetic_dataset(n: int, seed: int = 0, n_features: int = N_FEATURES,
                      noise: float = 0.05, greedy: float = 0.5):
    """(features, actions, targets) from :func:`true_q` plus noise. A share ``greedy`` of the
    actions is the true greedy action (as in data collected by a planner), the rest uniform."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, (n, n_features))
    a = rng.integers(0, N_ACTIONS, n)
    all_q = np.stack([true_q(x, np.full(n, j)) for j in range(N_ACTIONS)], axis=1)
    pick = rng.random(n) < greedy
    a[pick] = all_q[pick].argmax(axis=1)
    y = all_q[np.arange(n), a] + noise * rng.normal(size=n)
    return x, a, y


def _mixture_dataset(n: int, seed: int = 0):
    """Clearly multimodal data so that the fitted mixture really has K=6 components."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(0, 3, (K, N_FEATURES))
    comp = rng.integers(0, K, n)
    x = centres[comp] + rng.normal(0, 0.5, (n, N_FEATURES))
    a = rng.integers(0, N_ACTIONS, n)
    y = np.sin(x[:, 0]) + 0.3 * a * (comp % 2) + 0.1 * rng.normal(size=n)
    return x, a, y


def _fitted_joint(n: int = 5000) -> GMRQFunction:
    x, a, y = _mixture_dataset(n)
    q = GMRQFunction(N_FEATURES, N_ACTIONS, max_components=K, mode="joint", seed=0,
                     held_out_fraction=0.25)
    q.fit(x, a, y)
    if q.n_components_ != K:  # pragma: no cover - the data is built to have K clusters
        raise RuntimeError(f"benchmark mixture has K={q.n_components_}, expected {K}")
    return q


def bench_predict(quick: bool) -> list[dict]:
    import gmr

    rows = []
    q = _fitted_joint()
    mix = q.mixture_
    g = gmr.GMM(n_components=mix.n_components, priors=mix.weights, means=mix.means,
                covariances=mix.covariances, random_state=0)
    inputs = np.arange(N_FEATURES + 1)
    xb, ab, _ = _mixture_dataset(10_000, seed=1)
    xa = np.hstack([xb, ab[:, None]])
    # the same mixture: same answers
    ours_mean, _ = q.predict_actions(xb, ab)
    err = float(np.abs(ours_mean - g.predict(inputs, xa)[:, 0]).max())

    rep = 5 if quick else 15
    t_gmr = _median_time(lambda: g.predict(inputs, xa), rep)
    t_ours = _median_time(lambda: q.predict_actions(xb, ab), rep * 4)
    qp = GMRQFunction(N_FEATURES, N_ACTIONS, max_components=K, mode="per_action", seed=0)
    qp.fit(*_mixture_dataset(5000))
    t_pa = _median_time(lambda: qp.predict_actions(xb, ab), rep * 4)
    n = xb.shape[0]
    rows.append(dict(bench="predict_batch", impl="gmr.GMM.predict (mean only)", K=K,
                     batch=n, seconds=t_gmr, per_s=n / t_gmr, ratio=1.0))
    # gmr with default BLAS threads suffers badly from other processes on a loaded 2-core
    # machine (ours stays single-threaded); the 1-thread peer is the load-robust comparison
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        t_gmr1 = _median_time(lambda: g.predict(inputs, xa), rep)
    rows.append(dict(bench="predict_batch", impl="gmr.GMM.predict, 1 BLAS thread", K=K,
                     batch=n, seconds=t_gmr1, per_s=n / t_gmr1, ratio=t_gmr / t_gmr1))
    rows.append(dict(bench="predict_batch", impl="ours joint predict_actions (mean+var)", K=K,
                     batch=n, seconds=t_ours, per_s=n / t_ours, ratio=t_gmr / t_ours,
                     max_abs_diff_vs_gmr=err))
    rows.append(dict(bench="predict_batch", impl="ours per_action predict_actions (mean+var)",
                     K=int(qp.n_components_.max()), batch=n, seconds=t_pa, per_s=n / t_pa,
                     ratio=t_gmr / t_pa))
    for row in rows[-3:]:
        if row["impl"].startswith("ours"):
            row["ratio_vs_gmr_1thread"] = t_gmr1 / row["seconds"]
    # the planner's shape: 2,000 states x all 5 actions = the same number of predictions
    xs = xb[: n // N_ACTIONS]
    xa_all = np.hstack([np.repeat(xs, N_ACTIONS, axis=0),
                        np.tile(np.arange(N_ACTIONS), xs.shape[0])[:, None]])
    t_gmr2 = _median_time(lambda: g.predict(inputs, xa_all), rep)
    t_all = _median_time(lambda: q.predict(xs), rep * 4)
    rows.append(dict(bench="predict_batch", impl="gmr.GMM.predict, 2,000 states x 5 actions",
                     K=K, batch=n, seconds=t_gmr2, per_s=n / t_gmr2, ratio=1.0))
    rows.append(dict(bench="predict_batch", impl="ours joint predict, 2,000 states x 5 actions",
                     K=K, batch=n, seconds=t_all, per_s=n / t_all, ratio=t_gmr2 / t_all))

    # one UCT node: 1 state, all 5 actions
    s = xb[:1]
    node = np.hstack([np.repeat(s, N_ACTIONS, axis=0), np.arange(N_ACTIONS)[:, None]])
    inner = 20 if quick else 50
    rep = 15 if quick else 40
    t_gmr = _median_time(lambda: g.predict(inputs, node), rep, inner // 5)
    with threadpool_limits(limits=1):
        t_gmr_node1 = _median_time(lambda: g.predict(inputs, node), rep, inner // 5)

    def gmr_condition():
        for j in range(N_ACTIONS):
            c = g.condition(inputs, node[j]).to_mvn()
            c.mean, c.covariance  # noqa: B018

    t_cond = _median_time(gmr_condition, rep, max(1, inner // 25))
    t_ours = _median_time(lambda: q.predict(s), rep, inner * 10)
    t_pa = _median_time(lambda: qp.predict(s), rep, inner * 10)
    rows.append(dict(bench="predict_node", impl="gmr.GMM.predict (mean only)", K=K,
                     us=t_gmr * 1e6, ratio=1.0))
    rows.append(dict(bench="predict_node", impl="gmr.GMM.condition x5 (mean+var)", K=K,
                     us=t_cond * 1e6, ratio=t_gmr / t_cond))
    rows.append(dict(bench="predict_node", impl="gmr.GMM.predict, 1 BLAS thread", K=K,
                     us=t_gmr_node1 * 1e6, ratio=t_gmr / t_gmr_node1))
    rows.append(dict(bench="predict_node", impl="ours joint predict (mean+var)", K=K,
                     us=t_ours * 1e6, ratio=t_gmr / t_ours,
                     ratio_vs_gmr_1thread=t_gmr_node1 / t_ours))
    rows.append(dict(bench="predict_node", impl="ours per_action predict (mean+var)",
                     K=int(qp.n_components_.max()), us=t_pa * 1e6, ratio=t_gmr / t_pa,
                     ratio_vs_gmr_1thread=t_gmr_node1 / t_pa))
    return rows


def bench_fit(quick: bool) -> list[dict]:
    import warnings

    import gmr
    from sklearn.mixture import GaussianMixture

    rows = []
    # quick: 1k only (benchmarks.fit_bench measures the refit cost as the dataset grows)
    sizes = (1_000,) if quick else (1_000, 10_000, 100_000)
    for n in sizes:
        x, a, y = _mixture_dataset(n)
        data = np.hstack([x, a[:, None], y[:, None]])
        data = (data - data.mean(0)) / data.std(0)
        rep = 1 if (quick or n >= 100_000) else 3

        def ours(mode):
            GMRQFunction(N_FEATURES, N_ACTIONS, max_components=K, mode=mode, seed=0).fit(x, a, y)

        def sk():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                GaussianMixture(K, covariance_type="full", init_params="kmeans", reg_covar=1e-4,
                                random_state=0, tol=1e-3).fit(data)

        def gm():
            gmr.GMM(K, random_state=0).from_samples(data, init_params="kmeans++")

        impls = [("ours joint (BIC over K=1..6 + refit)", lambda: ours("joint")),
                 ("ours per_action (BIC over K=1..6 x 5 actions)", lambda: ours("per_action")),
                 ("sklearn EM, K=6 only", sk)]
        if n <= (1_000 if quick else 10_000):  # gmr's EM is slow: ~20 s at 10k
            impls.append(("gmr.GMM.from_samples, K=6 only", gm))
        for impl, fn in impls:
            times = []
            for _ in range(rep):
                start = time.perf_counter()
                fn()
                times.append(time.perf_counter() - start)
            rows.append(dict(bench="fit", impl=impl, n=n, seconds=float(np.median(times))))
    return rows


def bench_quality(quick: bool) -> list[dict]:
    rows = []
    sizes = (2_000,) if quick else (1_000, 3_000, 10_000)
    xt, at, _ = synthetic_dataset(5_000, seed=99)
    all_true = np.stack([true_q(xt, np.full(len(xt), j)) for j in range(N_ACTIONS)], axis=1)
    truth = all_true[np.arange(len(xt)), at]
    seeds = (0,) if quick else (0, 1, 2)
    for n in sizes:
        for name, make in (
            ("gmr joint", lambda s: GMRQFunction(N_FEATURES, N_ACTIONS, 5, mode="joint", seed=s)),
            ("gmr per_action",
             lambda s: GMRQFunction(N_FEATURES, N_ACTIONS, 5, mode="per_action", seed=s)),
            ("gmr joint, criterion=nll",
             lambda s: GMRQFunction(N_FEATURES, N_ACTIONS, 5, mode="joint", seed=s,
                                    criterion="nll")),
            ("gmr per_action, criterion=nll",
             lambda s: GMRQFunction(N_FEATURES, N_ACTIONS, 5, mode="per_action", seed=s,
                                    criterion="nll")),
            ("mlp ensemble", lambda s: MLPQFunction(N_FEATURES, N_ACTIONS, seed=s)),
        ):
            rmse, agree, calib, ks, fit_s = [], [], [], [], []
            for s in seeds:
                x, a, y = synthetic_dataset(n, seed=s)
                q = make(s).fit(x, a, y)
                mean, var = q.predict_actions(xt, at)
                allm, _ = q.predict(xt)
                rmse.append(np.sqrt(np.mean((mean - truth) ** 2)))
                agree.append(np.mean(allm.argmax(1) == all_true.argmax(1)))
                calib.append(np.mean((mean - truth) ** 2 / var))
                fit_s.append(q.fit_seconds_)
                k = getattr(q, "n_components_", None)
                ks.append("-" if k is None else str(k if np.isscalar(k) else list(map(int, k))))
            rows.append(dict(bench="quality", impl=name, n=n, rmse=float(np.mean(rmse)),
                             greedy_agreement=float(np.mean(agree)),
                             z2=float(np.mean(calib)), fit_seconds=float(np.mean(fit_s)),
                             K=ks[0], target_std=float(truth.std())))
    return rows


def run(quick: bool = False) -> list[dict]:
    """Run every benchmark and return its rows (see the module docstring)."""
    return bench_predict(quick) + bench_fit(quick) + bench_quality(quick)


# ------------------------------------------------------------------ --refit: qcp-paper's refit

# The child: builds qcp-paper at the experiment's settings in its own tree (the current directory
# first on sys.path), refits on the given datasets, prints the CPU seconds of each timed refit, the
# split of one more refit and a digest of the fitted mixtures.
REFIT_CHILD = r"""
import collections, hashlib, json, sys, time
import numpy as np
import gymnasium as gym
import qcp_envs  # noqa: F401
from baselines import make_agent
from eval.configs import algorithm_settings, load_experiment
import qcp_agents.gmr as G
import sklearn.cluster
import sklearn.cluster._kmeans as KM

args = json.loads(sys.argv[1])
config = load_experiment()
settings = algorithm_settings(config, args["game"], "qcp-paper")["hyperparameters"]
if args.get("em"):
    settings = {**settings, "policy_kwargs": {**settings.get("policy_kwargs", {}), "em": args["em"]}}
agent = make_agent("qcp-paper", gym.make(config["games"][args["game"]]["env"]), seed=0, **settings)
data = np.load(args["data"], allow_pickle=False)
jobs = [(j, data[f"features{j}"], data[f"actions{j}"], data[f"targets{j}"]) for j in range(int(data["n_agents"]))]
policy = agent.policy
policy.fit_all(jobs)  # from scratch: the first refit of a run
policy.fit_all(jobs)  # what every later refit starts from
cpu = []
for _ in range(args["repeats"]):
    start = time.process_time()
    policy.fit_all(jobs)
    cpu.append(time.process_time() - start)
digest = hashlib.sha256()
for q in policy.q_functions:
    for m in q._std_mixtures:
        for a in (m.weights, m.means, m.covariances):
            digest.update(np.ascontiguousarray(a).tobytes())
# the split, in one more refit: wrappers count process CPU time in each part
spent = collections.defaultdict(float)
def timed(owner, name, part):
    f = getattr(owner, name)
    def wrapper(*a, **k):
        start = time.process_time()
        try:
            return f(*a, **k)
        finally:
            spent[part] += time.process_time() - start
    setattr(owner, name, wrapper)
timed(KM, "_kmeans_plusplus", "kmeans++")
timed(KM, "_kmeans_single_lloyd", "lloyd")
timed(sklearn.cluster.KMeans, "fit", "kmeans")            # the public KMeans (a tree without KMeansStage)
if hasattr(G, "KMeansStage"):
    G._SKLEARN_KMEANS = None                                # looked up again: through the wrappers above
    timed(G.KMeansStage, "__init__", "kmeans")
    timed(G.KMeansStage, "labels", "kmeans")
timed(G, "em_from", "em")
timed(G, "log_likelihood", "bic")
start = time.process_time()
policy.fit_all(jobs)
spent["refit"] = time.process_time() - start
ks = [int(k) for q in policy.q_functions for k in np.atleast_1d(q.n_components_)]
print("RESULT " + json.dumps({"cpu_seconds": cpu, "digest": digest.hexdigest(), "split": spent, "K": ks,
                              "file": __import__("qcp_agents").__file__}))
"""


def grow(game: str, iterations: int, path: str) -> dict:
    """``iterations`` iterations of qcp-paper on ``game`` at the experiment's settings (this tree);
    its datasets saved to ``path``; the refit's share of an iteration over the last five."""
    from benchmarks.refit_bench import grow_datasets

    grown = grow_datasets("qcp-paper", iterations, path, game=game)
    return {k: grown[k] for k in ("env", "samples", "refit_share")}


def _refit_child(tree: str, game: str, data: str, repeats: int, em: str | None = None) -> dict:
    return run_in_tree(tree, REFIT_CHILD, {"game": game, "data": data, "repeats": repeats, "em": em}, timeout=3600)


def refit_rows(game: str = "door", iterations: int = 12, peer: str | None = None, rounds: int = 3,
               repeats: int = 3, em: str | None = None) -> list[dict]:
    import os
    import tempfile

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    trees = [("this tree", here)] + ([("peer", os.path.abspath(peer))] if peer else [])
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, f"{game}-{iterations}.npz")
        grown = grow(game, iterations, path)
        results = {name: [] for name, _ in trees}
        for _ in range(rounds):  # the trees take turns
            for name, tree in trees:
                results[name].append(_refit_child(tree, game, path, repeats, em if name == "this tree" else None))
    rows = []
    for name, _ in trees:
        cpu = float(np.median([s for r in results[name] for s in r["cpu_seconds"]]))
        split = {k: float(np.median([r["split"].get(k, 0.0) for r in results[name]])) for k in
                 ("refit", "kmeans", "kmeans++", "lloyd", "em", "bic")}
        refit = split["refit"]
        rows.append({"bench": "refit", "tree": name + (f" (em={em})" if em and name == "this tree" else ""),
                     "game": game, "iterations": iterations,
                     "samples_per_robot": "/".join(map(str, grown["samples"])), "cpu_ms_per_refit": 1000 * cpu,
                     "kmeans_share": split["kmeans"] / refit,
                     "of_which_prep_share": (split["kmeans"] - split["kmeans++"] - split["lloyd"]) / refit,
                     "em_share": split["em"] / refit, "bic_share": split["bic"] / refit,
                     "rest_share": (refit - split["kmeans"] - split["em"] - split["bic"]) / refit,
                     "digest": results[name][0]["digest"][:12],
                     "same_digest_every_round": len({r["digest"] for r in results[name]}) == 1,
                     "K": results[name][0]["K"]})
    share = grown["refit_share"]
    rows[0]["refit_share_of_iteration"] = share
    if peer:
        x = rows[1]["cpu_ms_per_refit"] / rows[0]["cpu_ms_per_refit"]
        rows[0]["x_peer_cpu"] = x
        # the grown run's iteration with the peer's refit in place of this tree's
        rows[1]["refit_share_of_iteration"] = share * x / (share * x + 1.0 - share)
        rows[0]["bit_equal_to_peer"] = rows[0]["digest"] == rows[1]["digest"]
        rows[0]["same_K_as_peer"] = rows[0]["K"] == rows[1]["K"]
    return rows


def main(argv=None) -> None:
    import argparse
    import sys

    argv = sys.argv[1:] if argv is None else list(argv)
    if "--refit" not in argv:
        bench_main(__doc__, run, markdown_tables, argv, quick_help='skip 100k fits, fewer repeats')
        return
    parser = argparse.ArgumentParser(prog="python -m benchmarks.gmr_bench --refit",
                                     description="one refit of qcp-paper's GMR team policy, against a peer checkout")
    parser.add_argument("--refit", action="store_true")
    parser.add_argument("--game", default="door")
    parser.add_argument("--iterations", type=int, default=12)
    parser.add_argument("--peer", default=None, help="another checkout measured in the same run, turn about")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3, help="timed refits per child")
    parser.add_argument("--em", default=None, help="this tree's GMRQFunction(em=...), e.g. compiled (default: the experiment's)")
    args = parser.parse_args(argv)
    markdown_tables(refit_rows(args.game, args.iterations, args.peer, args.rounds, args.repeats, args.em))


if __name__ == "__main__":
    main()
