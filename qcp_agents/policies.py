"""Team policies: one learned Q-function per agent, greedy (the policy pi_j) or epsilon-greedy
(teammates and roll-outs inside a search).

The name given to an agent (``QCP("GMMPolicy", env)``) picks the approximator: ``"GMMPolicy"``
is the paper's Gaussian Mixture Regression, ``"MlpPolicy"`` a small torch Q-network ensemble.
What the approximator is fitted on is the policy's ``inputs`` and ``view`` (docs/q_functions.md):

* ``inputs="afterstate"`` (the default where the game has afterstates): ``Q-hat_j(s, a)`` is one
  regression over the features of the state that ``a`` leads to (the model's deterministic step,
  teammates idle), shared by all actions, so every sample teaches every action;
* ``inputs="state"`` (the paper's reading): one regression per action over the state's features;
* ``view="agent"`` (default): the regression sees the game's :meth:`~qcp_envs.core.Scenario.agent_view`
  of those features (e.g. a robot's offset to its target); ``view="team"``: the raw team features.

The paper's configuration is ``inputs="state", view="team"``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from qcp_agents.q_functions import GMRQFunction, MLPQFunction, QFunction
from qcp_agents.gmr import PAD_LOG_WEIGHT
from qcp_agents.q_functions.kernels import EnsembleKernel, GMRKernel, ensemble_stats, row_codes
from qcp_envs.checks import check_choice, check_positive_float


INPUTS = ("auto", "afterstate", "state")


class AgentQFunction:
    """One agent's ``Q-hat_j`` on team features, whatever its approximator is fitted on:
    ``mean, var = q.predict(features)`` gives ``(B, n_actions)`` each for ``(B, n_features)``
    team features; ``q.approximator`` is the fitted :class:`~qcp_agents.q_functions.QFunction`
    (whose own inputs are the policy's :meth:`QPolicy.inputs_of`)."""

    def __init__(self, policy: "QPolicy", agent: int) -> None:
        self.policy, self.agent = policy, agent

    @property
    def approximator(self) -> QFunction:
        return self.policy.q_functions[self.agent]

    def predict(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.policy.q_values(self.agent, features)

    __call__ = predict

    def __repr__(self) -> str:
        return f"AgentQFunction(agent={self.agent}, approximator={self.approximator!r})"
VIEWS = ("agent", "team")


class QPolicy:
    """The agents' Q-functions ``Q-hat_j`` and the greedy policies ``pi_j(s) = argmax_a Q-hat_j(s, a)``.

    :param n_agents, n_features, n_actions: the game's sizes.
    :param seed: seeds agent ``j``'s approximator with ``seed + j``.
    :param game: the game's :class:`~qcp_envs.core.Scenario`, which defines the agents' views and
        afterstates (None: ``inputs="state", view="team"`` only).
    :param inputs: ``"afterstate"``, ``"state"`` or ``"auto"`` (afterstates where the game has them).
    :param view: ``"agent"`` (the game's per-agent view) or ``"team"`` (the raw team features).
    :param action_variance: what :meth:`q_values` reports as the variance of ``Q-hat(s, a)``:
        ``"gap"`` (default where the approximator is an ensemble), the variance across its members
        of ``a``'s value minus the greedy action's at the same state, i.e. how uncertain it is
        that ``a`` is worse (a common offset of all actions does not count); ``"approximator"``,
        the approximator's own variance of ``Q-hat(s, a)`` (GMR: Eq. 4's conditional variance).
    :param support_radius: None (default) or a distance ``r``: an action whose input row (its
        afterstate's view, or the state's for state inputs with that action) lies farther than ``r``
        from every input ``Q-hat_j`` was fitted on reports an **infinite** variance, per dimension
        in standard deviations of those inputs. Its value there is extrapolation, and Q-CP's margin
        (``delta ~ sigma^2``) then admits it; once expanded it is a sample, and within ``r`` of it
        the fitted value is trusted (docs/algorithm.md, "Where Q-CP's searches lose the task").
    :param q_function_kwargs: keyword arguments of the approximator class.
    """

    q_function_class: type[QFunction] = QFunction

    def __init__(self, n_agents: int, n_features: int, n_actions: int, seed: int | None = None,
                 game: Any = None, inputs: str = "auto", view: str = "agent", action_variance: str = "gap",
                 support_radius: float | None = None, **q_function_kwargs: Any) -> None:
        self.support_radius = None if support_radius is None else check_positive_float("support_radius", support_radius)
        self._support: dict[int, tuple] = {}
        self._cache: dict[bytes, tuple] = {}  # features row -> (means, variances, greedy action); see _lookup
        self.action_variance = check_choice("action_variance", action_variance, ("gap", "approximator"))
        check_choice("inputs", inputs, INPUTS)
        check_choice("view", view, VIEWS)
        if inputs == "auto":
            inputs = "afterstate" if game is not None and game.has_afterstates else "state"
        if inputs == "afterstate" and (game is None or not game.has_afterstates):
            raise ValueError(f"inputs='afterstate' needs a game with afterstates; "
                             f"{type(game).__name__ if game is not None else 'no game'} has none: use inputs='state'")
        if game is None:
            view = "team"
        self.n_agents, self.n_features, self.n_actions = n_agents, n_features, n_actions
        self.game, self.inputs, self.view = game, inputs, view
        self.q_function_kwargs = dict(q_function_kwargs)
        n_inputs = self._view(np.zeros((1, n_features)), 0).shape[1]
        outputs = 1 if inputs == "afterstate" else n_actions
        self.q_functions = [
            self.q_function_class(n_inputs, outputs, seed=None if seed is None else seed + j, **q_function_kwargs)
            for j in range(n_agents)
        ]
        if game is not None and game.idle_action is not None:
            # every agent's every action with the others idle, (n_agents * A, n_agents), row j * A + a
            joint = np.full((n_agents, n_actions, n_agents), game.idle_action, dtype=np.int64)
            joint[np.arange(n_agents), :, np.arange(n_agents)] = np.arange(n_actions)
            self._solo_moves = joint.reshape(-1, n_agents)

    # ------------------------------------------------------------------ inputs
    def _view(self, features: np.ndarray, agent: int) -> np.ndarray:
        return features if self.view == "team" else self.game.agent_view(features, agent)

    def inputs_of(self, agent: int, features: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """What ``Q-hat_agent`` is fitted on for the pairs ``(features[i], actions[i])``: ``(N, D)``
        (afterstate inputs) or ``(N, D)`` with the action kept apart (state inputs)."""
        if self.inputs == "state":
            return self._view(features, agent)
        joint = np.full((len(features), self.n_agents), self.game.idle_action, dtype=np.int64)
        joint[:, agent] = actions
        return self._view(self.game.afterstate_features(features, joint), agent)

    def _afterstates(self, features: np.ndarray) -> np.ndarray:
        """Afterstate features of every agent's every action: ``(B, n_agents, A, F)``, one model call."""
        B, n, A = len(features), self.n_agents, self.n_actions
        rows = np.repeat(features, n * A, axis=0)
        after = self.game.afterstate_features(rows, np.tile(self._solo_moves, (B, 1)))
        return after.reshape(B, n, A, -1)

    def _inputs(self, agent: int, features: np.ndarray, after: np.ndarray | None) -> np.ndarray:
        """Agent's approximator inputs for every action of a batch: ``(B, D)`` (state inputs) or
        ``(B * A, D)`` (afterstate inputs, row ``b * A + a``)."""
        if self.inputs == "state":
            return self._view(features, agent)
        return self._view(after[:, agent].reshape(len(features) * self.n_actions, -1), agent)

    def _uses_gap(self, agents) -> bool:
        return self.action_variance == "gap" and all(
            hasattr(q, "predict_members") and q.is_fitted and q.samples_per_action_.all()
            for q in (self.q_functions[j] for j in agents))

    def _from_members(self, members: np.ndarray, B: int, min_variance: float, variance: bool = True):
        """Mean over an ensemble's members and the gap variance (see ``action_variance``; None
        without ``variance``), by the compiled search's own arithmetic (:func:`ensemble_stats`)."""
        members = np.ascontiguousarray(members.reshape(-1, B, self.n_actions))   # (E, B, A)
        mean = np.empty((B, self.n_actions))
        var = np.empty((B, self.n_actions)) if variance else mean
        ensemble_stats(members, float(min_variance), variance, mean, var)
        return mean, (var if variance else None)

    def _predict(self, agent: int, features: np.ndarray, after: np.ndarray | None = None):
        """Mean and variance of ``Q-hat_agent(s, .)``, ``(B, A)`` each."""
        if after is None and self.inputs == "afterstate":
            after = self._afterstates(features)
        q, x, B = self.q_functions[agent], self._inputs(agent, features, after), len(features)
        if self._uses_gap([agent]):
            return self._from_members(q.predict_members(x), B, q.min_variance)
        # row by row where the approximator can (GMR): the compiled search computes the same bits
        mean, var = getattr(q, "predict_rows", q.predict)(x)
        return mean.reshape(B, self.n_actions), var.reshape(B, self.n_actions)

    def _predict_team(self, features: np.ndarray, variance: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`_predict` for every agent, ``(B, n_agents, A)`` each: one model call for the
        afterstates and, for ensembles, one batched forward pass of every agent's members (the
        variance only if asked: roll-outs need the greedy actions alone)."""
        after = self._afterstates(features) if self.inputs == "afterstate" else None
        agents = range(self.n_agents)
        many = getattr(self.q_function_class, "predict_members_many", None)
        if many is not None and self._uses_gap(agents):
            members = many(self.q_functions, [self._inputs(j, features, after) for j in agents])
            pairs = [self._from_members(m, len(features), self.q_functions[j].min_variance, variance)
                     for j, m in zip(agents, members)]
        else:
            pairs = [self._predict(j, features, after) for j in agents]
        mean = np.stack([m for m, _ in pairs], axis=1)
        if not variance:
            return mean, None
        var = np.stack([v for _, v in pairs], axis=1)
        if self.support_radius is not None:
            for j in agents:
                var[:, j] = np.where(self.unsupported(j, features, after), np.inf, var[:, j])
        return mean, var

    def q_values(self, agent: int, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance of ``Q-hat_agent(s, .)`` for a batch of team features, each ``(B, A)``."""
        features = np.asarray(features, dtype=np.float64)
        if features.ndim != 2 or features.shape[1] != self.n_features or not np.isfinite(features).all():
            raise ValueError(f"features must be finite team features of shape (B, {self.n_features}), "
                             f"got shape {features.shape}")
        if len(features) == 0:  # an empty batch has empty answers
            empty = np.empty((0, self.n_actions))
            return empty, empty.copy()
        after = self._afterstates(features) if self.inputs == "afterstate" else None  # once, for both
        mean, var = self._predict(agent, features, after)
        if self.support_radius is not None:
            var = np.where(self.unsupported(agent, features, after), np.inf, var)
        return mean, var

    def value_inputs(self, agent: int, features: np.ndarray, actions: np.ndarray | None = None) -> np.ndarray:
        """The input rows :meth:`values` predicts: with afterstate inputs one row per pair
        ``(features[i], actions[i])``, or without ``actions`` one per (state, action) (row
        ``b * A + a``); with state inputs the state's view (the action picks an output column)."""
        features = np.asarray(features, dtype=np.float64)
        if self.inputs == "state":
            return self._view(features, agent)
        if actions is None:  # this agent's afterstates only, not every agent's as the searches need
            B, A = len(features), self.n_actions
            features, actions = np.repeat(features, A, axis=0), np.tile(np.arange(A), B)
        return self.inputs_of(agent, features, np.asarray(actions, dtype=np.int64))

    def values_from(self, predicted: np.ndarray, actions: np.ndarray | None = None) -> np.ndarray:
        """:meth:`values`' answer from the predicted means of :meth:`value_inputs`' rows."""
        if self.inputs == "afterstate":
            return predicted[:, 0] if actions is not None else predicted[:, 0].reshape(-1, self.n_actions)
        return predicted if actions is None else predicted[np.arange(len(actions)), actions]

    def values(self, agent: int, features: np.ndarray, actions: np.ndarray | None = None) -> np.ndarray:
        """``Q-hat_agent`` means without their variance: of every action, ``(B, A)``, or with
        ``actions`` of the pairs ``(features[i], actions[i])`` only, ``(B,)`` (with afterstate
        inputs one input row per pair instead of one per action)."""
        x = self.value_inputs(agent, features, actions)
        return self.values_from(_predict_distinct(self.q_functions[agent], x), actions)

    #: cached states at most; the cache is dropped when full or when a Q-function is refit
    cache_size = 50_000  # about 25 MB for 3 agents x 5 actions

    def all_q_values(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance for every agent, each ``(B, n_agents, A)``.

        Searches ask for the same states again and again (roll-outs revisit them, blocked moves
        repeat them) while ``Q-hat`` is fixed, so answers are cached by the exact feature bytes
        until the next :meth:`fit` (runs stay deterministic: the cache fills in the same order).
        """
        entries = self._lookup(features)
        if len(entries) == 1:
            return entries[0][0][None], entries[0][1][None]
        return np.stack([e[0] for e in entries]), np.stack([e[1] for e in entries])

    def all_q_means(self, features: np.ndarray) -> np.ndarray:
        """:meth:`all_q_values`' means alone, ``(B, n_agents, A)``, from the same cache without
        computing variances (what a roll-out's tail needs)."""
        return np.stack([e[0] for e in self._lookup(features, variance=False)])

    def _lookup(self, features: np.ndarray, variance: bool = True) -> list[tuple]:
        """``(mean (n, A), variance (n, A), greedy joint action (n,))`` per row, cached; without
        ``variance`` an entry may hold None for it (computed when it is first asked for)."""
        features = np.ascontiguousarray(features, dtype=np.float64)
        cache = self._cache
        keys = [row.tobytes() for row in features]
        missing = [i for i, k in enumerate(keys) if k not in cache or (variance and cache[k][1] is None)]
        if missing:
            if len(cache) + len(missing) > self.cache_size:
                cache.clear()  # then every row of this batch is missing
                missing = range(len(keys))
            missing = list({keys[i]: i for i in reversed(missing)}.values())  # each distinct row once
            mean, var = self._predict_team(features[missing], variance)
            greedy = mean.argmax(axis=2)
            for j, i in enumerate(missing):
                cache[keys[i]] = (mean[j], None if var is None else var[j], greedy[j])
        return [cache[k] for k in keys]

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_cache"] = {}  # derived, rebuilt on demand
        state.pop("_compiled", None)
        return state

    def greedy(self, features: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Joint greedy action ``(B, n_agents)``. Ties go to the lowest index, or to a uniform
        choice among the tied actions when ``rng`` is given (so an untrained team still moves)."""
        mean, _ = self.all_q_values(features)
        if rng is None:
            return mean.argmax(axis=2)
        best = mean >= mean.max(axis=2, keepdims=True) - 1e-12
        noise = rng.random(best.shape)
        return np.where(best, noise, -1.0).argmax(axis=2)

    def epsilon_greedy(self, features: np.ndarray, rng: np.random.Generator, epsilon: float) -> np.ndarray:
        actions = np.array([e[2] for e in self._lookup(features, variance=False)])
        explore = rng.random(actions.shape) < epsilon
        if explore.any():
            actions = np.where(explore, rng.integers(0, self.n_actions, actions.shape), actions)
        return actions

    def state_dict(self) -> dict[str, dict]:
        """``{"q_functions.j": agent j's QFunction.state_dict()}`` (what ``get_parameters`` returns)."""
        return {f"q_functions.{j}": q.state_dict() for j, q in enumerate(self.q_functions)}

    def load_state_dict(self, state: dict[str, dict], strict: bool = True) -> None:
        """Load :meth:`state_dict`'s output; with ``strict=False`` only the agents it holds."""
        expected = {f"q_functions.{j}" for j in range(self.n_agents)}
        unexpected, missing = sorted(set(state) - expected), sorted(expected - set(state))
        if unexpected or (strict and missing):
            raise ValueError(f"the policy's parameters are {sorted(expected)}; got unexpected {unexpected}, "
                             f"missing {missing if strict else []}")
        for key, q_state in state.items():
            self.q_functions[int(key.rsplit(".", 1)[1])].load_state_dict(q_state)
        self._cache.clear()

    # ------------------------------------------------------------------ data support
    def update_support(self, agent: int, features: np.ndarray, actions: np.ndarray) -> None:
        """Remember where ``Q-hat_agent`` has data: the inputs of the pairs ``(features[i],
        actions[i])`` it is fitted on (:meth:`fit_all` calls this; a loaded planner calls it with
        its datasets). Only with ``support_radius``."""
        if self.support_radius is None or len(features) == 0:
            return
        from sklearn.neighbors import KDTree

        actions = np.asarray(actions, dtype=np.int64)
        x = self.inputs_of(agent, np.asarray(features, dtype=np.float64), actions)
        scale = x.std(axis=0)
        scale = np.where(scale > 1e-9, scale, 1.0)
        groups = range(self.n_actions) if self.inputs == "state" else [None]
        trees = {}
        for a in groups:  # state inputs: one regression per action, so the support of each action apart
            rows = x if a is None else x[actions == a]
            trees[a] = KDTree(np.unique(rows / scale, axis=0)) if len(rows) else None
        self._support[agent] = (scale, trees)

    def unsupported(self, agent: int, features: np.ndarray, after: np.ndarray | None = None) -> np.ndarray:
        """``(B, A)`` bool: the actions whose input row is farther than ``support_radius`` from
        ``Q-hat_agent``'s data (all False without ``support_radius`` or before any data)."""
        B = len(features)
        if self.support_radius is None or agent not in self._support:
            return np.zeros((B, self.n_actions), dtype=bool)
        scale, trees = self._support[agent]
        if self.inputs == "state":
            x = self._view(features, agent) / scale
            out = np.ones((B, self.n_actions), dtype=bool)
            for a, tree in trees.items():
                if tree is not None:
                    out[:, a] = tree.query(x, k=1)[0][:, 0] > self.support_radius
            return out
        if after is None:
            after = self._afterstates(features)
        x = self._inputs(agent, features, after) / scale
        return (trees[None].query(x, k=1)[0][:, 0] > self.support_radius).reshape(B, self.n_actions)

    # ------------------------------------------------------------------ the compiled search's Q-hat
    def compiled_kernel(self) -> EnsembleKernel | GMRKernel | None:
        """The team's ``Q-hat`` as a compiled search computes it (:mod:`qcp_agents.compiled_search`),
        bit for bit as :meth:`all_q_values` does, the same object until a refit: an
        :class:`EnsembleKernel` (MLP ensembles computed by the compiled forward pass,
        ``member_arrays``, with ``action_variance="gap"``) or a :class:`GMRKernel` (GMR in
        per-action mode, ``row_tables``). None where the search cannot compute it: other
        approximators, a fitted ensemble without samples of every output, ensembles of different
        shapes, or a subclass that predicts otherwise."""
        if any(getattr(type(self), m) is not getattr(QPolicy, m) for m in _PREDICTION):
            return None
        qs = self.q_functions
        if all(hasattr(q, "member_arrays") for q in qs) and self.action_variance == "gap":
            exported, build = [q.member_arrays() for q in qs], self._export
        elif all(hasattr(q, "row_tables") for q in qs):
            exported, build = [q.row_tables() for q in qs], self._export_gmr
        else:
            return None
        source = tuple((None if m is None else (m[0][0] if isinstance(m[0], tuple) else m[0]), q.n_samples_fitted, self._support.get(j))
                       for j, (q, m) in enumerate(zip(qs, exported)))
        known = getattr(self, "_compiled", None)
        if known is not None and all(a is b and m == n and u is v for (a, m, u), (b, n, v) in zip(source, known[0])):
            return known[1]
        kernel = build(qs, exported)
        self._compiled = (source, kernel)
        return kernel

    def _export_gmr(self, qs, exported) -> GMRKernel | None:
        fitted = [m is not None for m in exported]
        if any(q.n_samples_fitted and m is None for q, m in zip(qs, exported)):
            return None  # joint mode, or no numba
        D = self._view(np.zeros((1, self.n_features)), 0).shape[1]
        G = 1 if self.inputs == "afterstate" else self.n_actions
        K = max([m[3] for m in exported if m is not None], default=1)
        WT = np.zeros((len(qs), G, D + 1, K * D + K))
        log_norm = np.full((len(qs), G, K), PAD_LOG_WEIGHT)
        var = np.ones((len(qs), G, K))
        q_mean = np.zeros(len(qs))
        for j, m in enumerate(exported):
            if m is None:
                continue
            wt, ln, v, k, kd, qm = m
            WT[j, :, :, :kd] = wt[:, :, :kd]  # the half-whitened inputs of k components, then their means
            WT[j, :, :, K * D:K * D + k] = wt[:, :, kd:]
            log_norm[j, :, :k], var[j, :, :k], q_mean[j] = ln, v, qm
        return GMRKernel(np.array(fitted), np.array([q.prior_variance for q in qs], dtype=np.float64),
                         self.inputs == "afterstate", D, self.view == "team", True, WT, log_norm, var, K, K * D, q_mean,
                         *self._support_arrays(D))

    def _export(self, qs, exported) -> EnsembleKernel | None:
        fitted = [m is not None for m in exported]
        if any(q.n_samples_fitted and m is None for q, m in zip(qs, exported)):
            return None  # fitted, but its members are computed otherwise
        if any(f and not q.samples_per_action_.all() for f, q in zip(fitted, qs)):
            return None
        D = self._view(np.zeros((1, self.n_features)), 0).shape[1]
        shapes = {tuple(W.shape for W in m[0]) for m in exported if m is not None}
        if len(shapes) > 1:
            return None
        E = qs[0].n_ensemble
        if shapes:
            template = next(m for m in exported if m is not None)
            if template[0][0].shape[0] != E:
                return None
            layers = [m if m is not None else (tuple(np.zeros_like(W) for W in template[0]),
                                               tuple(np.zeros_like(b) for b in template[1])) for m in exported]
            weights = tuple(np.ascontiguousarray(np.concatenate([agent[0][i] for agent in layers]))
                            for i in range(len(template[0])))
            biases = tuple(np.ascontiguousarray(np.concatenate([agent[1][i] for agent in layers]))
                           for i in range(len(template[0])))
        else:  # nothing fitted yet: zero networks of the same shape (the kernel's types stay the same)
            sizes = (D, *qs[0].hidden, 1 if self.inputs == "afterstate" else self.n_actions)
            weights = tuple(np.zeros((len(qs) * E, i, o), dtype=np.float32) for i, o in zip(sizes[:-1], sizes[1:]))
            biases = tuple(np.zeros((len(qs) * E, 1, o), dtype=np.float32) for o in sizes[1:])
        s_mean = np.stack([m[2] if m is not None else np.zeros(D) for m in exported]).astype(np.float64)
        s_std = np.stack([m[3] if m is not None else np.ones(D) for m in exported]).astype(np.float64)
        q_mean = np.array([m[4] if m is not None else 0.0 for m in exported], dtype=np.float64)
        q_std = np.array([m[5] if m is not None else 1.0 for m in exported], dtype=np.float64)
        return EnsembleKernel(np.array(fitted), np.array([q.prior_variance for q in qs], dtype=np.float64),
                              np.array([q.min_variance for q in qs], dtype=np.float64), self.inputs == "afterstate",
                              D, self.view == "team", False, weights, biases, E, np.ascontiguousarray(s_mean), np.ascontiguousarray(s_std),
                              q_mean, q_std, *self._support_arrays(D))

    def _support_arrays(self, D: int) -> tuple:
        """The support test (``support_radius``) as :class:`EnsembleKernel` holds it: per agent
        whether it applies and the inputs' scale, and every fitted-data KD-tree's own arrays,
        concatenated (``meta`` row ``agent * groups + group``: point offset, node offset, points;
        one group per action for state inputs, one for afterstates)."""
        n, groups = self.n_agents, (self.n_actions if self.inputs == "state" else 1)
        active = np.zeros(n, dtype=np.bool_)
        scale = np.ones((n, D))
        meta = np.zeros((n * groups, 3), dtype=np.int64)
        points, order, nodes, low, high = [np.zeros((0, D))], [np.zeros(0, dtype=np.int64)], \
            [np.zeros((0, 3), dtype=np.int64)], [np.zeros((0, D))], [np.zeros((0, D))]
        n_points = n_nodes = 0
        for j in range(n):
            if self.support_radius is None or j not in self._support:
                continue
            active[j] = True
            scale[j], trees = self._support[j]
            for g in range(groups):
                tree = trees.get(g if self.inputs == "state" else None)
                if tree is None:
                    continue
                data, index, node_data, bounds = tree.get_arrays()
                meta[j * groups + g] = (n_points, n_nodes, len(data))
                points.append(np.asarray(data, dtype=np.float64))
                order.append(np.asarray(index, dtype=np.int64) + n_points)
                nodes.append(np.stack([node_data["idx_start"] + n_points, node_data["idx_end"] + n_points,
                                       node_data["is_leaf"]], axis=1).astype(np.int64))
                low.append(np.asarray(bounds[0], dtype=np.float64))
                high.append(np.asarray(bounds[1], dtype=np.float64))
                n_points += len(data)
                n_nodes += len(node_data)
        radius = float(self.support_radius) if self.support_radius is not None else 0.0
        return (active, radius, np.ascontiguousarray(scale), meta, *(np.ascontiguousarray(np.concatenate(a))
                                                                     for a in (points, order, nodes, low, high)))

    def fit(self, agent: int, features: np.ndarray, actions: np.ndarray, targets: np.ndarray) -> None:
        """Fit ``Q-hat_agent`` on the pairs ``(features[i], actions[i])`` with ``targets[i]``."""
        self.fit_all([(agent, features, actions, targets)])

    def fit_all(self, jobs: list) -> None:
        """:meth:`fit` for several ``(agent, features, actions, targets)`` at once (the approximator
        may batch them: MLPQFunction trains every agent's ensemble in one loop)."""
        inputs = []
        for agent, features, actions, targets in jobs:
            actions = np.asarray(actions, dtype=np.int64)
            inputs.append((agent, self.inputs_of(agent, np.asarray(features, dtype=np.float64), actions), features,
                           actions, targets))
        self.fit_inputs(inputs)

    def fit_inputs(self, jobs: list) -> None:
        """:meth:`fit_all` of ``(agent, inputs, features, actions, targets)`` whose approximator
        inputs are given: ``inputs_of(agent, features, actions)``, as an array or as
        :class:`~qcp_agents.q_functions.base.CodedRows` of the same rows (what a planner keeps of
        its dataset, :class:`~qcp_agents.dataset.InputCodes`, instead of recomputing every
        sample's afterstate at every refit)."""
        work = []
        for agent, x, _, actions, targets in jobs:
            actions = np.asarray(actions, dtype=np.int64)
            work.append((self.q_functions[agent], x, actions if self.inputs == "state" else np.zeros_like(actions),
                         targets))
        self.q_function_class.fit_many(work)
        for agent, _, features, actions, _ in jobs:
            self.update_support(agent, features, actions)
        self._cache.clear()

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(n_agents={self.n_agents}, inputs={self.inputs!r}, view={self.view!r}, "
                f"q_function={self.q_functions[0]!r})")


#: the methods by which a policy computes Q-hat: a subclass that overrides one gets no compiled kernel
_PREDICTION = ("_view", "inputs_of", "_afterstates", "_inputs", "_uses_gap", "_from_members", "_predict", "_predict_team",
               "unsupported", "greedy", "epsilon_greedy", "_lookup")


def _predict_distinct(q: QFunction, x: np.ndarray) -> np.ndarray:
    """``q.predict(x)``'s mean, each distinct input row computed once: an agent's view of a lattice
    game takes few values (CoopNav-3: 45 distinct rows in 8,000), so the relabel of a whole
    dataset costs a fraction of a forward pass over it."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    if len(x) < 64 or not row_codes.compiled:
        return q.predict(x)[0]
    codes, first = np.empty(len(x), dtype=np.int64), np.empty(len(x), dtype=np.int64)
    n = row_codes(x.view(np.uint32), codes, first)
    return q.predict(x[first[:n]])[0][codes]


class GMMPolicy(QPolicy):
    """The paper's approximator: Gaussian Mixture Regression over the aggregated samples."""

    q_function_class = GMRQFunction


class MlpPolicy(QPolicy):
    """A small torch Q-network ensemble fitted on the same samples (the paper's future work)."""

    q_function_class = MLPQFunction
