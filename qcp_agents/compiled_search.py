"""The UCT search compiled: :class:`CompiledUCTSearch` runs :class:`~qcp_agents.uct.UCTSearch`'s
algorithm as one numba call per team step, on trees held as preallocated arrays (node x action:
visits, value sums, children; node: state, depth, reward), mctx's layout.

It is the same search, not an approximation of it: every step of :mod:`qcp_agents.uct` is done
in the same order, every random number is drawn from the same ``numpy.random.Generator`` in the
same order and shape (numba's Generator is numpy's bit stream), the game's dynamics are the
game's own compiled kernel, and ``Q-hat`` comes from the same compiled forward pass and ensemble
statistics as the team policy's (:mod:`qcp_agents.q_functions.kernels`). So on the same seed the
compiled search and the Python one build the same trees and return the same results
(tests/test_compiled_search.py checks visits, values, samples and counts on fixed seeds). The
Python :class:`~qcp_agents.uct.UCTSearch` stays the readable reference, and the fallback.

It names no game, no policy and no rule: each brings its compiled form through a public method,
and anything else runs the Python search, with the same results:

* the game: :meth:`Scenario.compiled_kernel`, a :class:`qcp_envs.kernels.GameKernel` (its
  dynamics, features and agent views, compiled; numba resolves them by the class of the kernel's
  params, so one search serves every game, built-in or registered: docs/planning_model.md, "A
  compiled kernel");
* the team policy: :meth:`QPolicy.compiled_kernel`, an
  :class:`~qcp_agents.q_functions.kernels.EnsembleKernel` (``MlpPolicy`` with
  ``action_variance="gap"``) or a :class:`~qcp_agents.q_functions.kernels.GMRKernel` (the
  paper's GMR per action, ``GMMPolicy``), with or without a ``support_radius``, whose test walks
  scikit-learn's own KD-tree arrays; an input row's values are cached by row for either;
* the expansion rule: :meth:`ExpansionRule.compiled`, a
  :class:`~qcp_agents.expansion.CompiledRule` (the four rules of :mod:`qcp_agents.expansion`),
  and the roll-out evaluator.

The trees are a :class:`Tree` of named arrays, the caches of Q-hat a :class:`Cache`; the compiled
code takes them, and the policy's kernel, by reference (:func:`by_reference`: numba structrefs of
the same arrays under the same names), which the Python side keeps reading as named tuples.

numba caches the compiled search on disk (``__pycache__``), one index per game kernel, keyed by
this file's time stamp and the kernel's source files (:mod:`qcp_envs.kernels`); after editing
``q_functions/kernels.py`` in a checkout, touch this file (or clear ``__pycache__``). The first
search of a game in a process that finds no cached copy says on stderr that it compiles (about a
minute, once).
"""

from __future__ import annotations

import math
import sys
import threading
from typing import NamedTuple

import numpy as np

from qcp_agents.expansion import RULE_QCP, RULE_RANDOM, RULE_TD
from qcp_agents.q_functions.kernels import EnsembleKernel, GMRKernel, ensemble_stats, gmr_into, gmr_rows, mlp_members
from qcp_agents.uct import Edge, RootSummary, SearchResult, UCTSearch
from qcp_envs.kernels import kernel_features, kernel_step, kernel_view, njit

try:  # pragma: no cover - exercised where numba is (or is not) installed
    from numba.core import datamodel as _datamodel
    from numba.core import types as _types
    from numba.experimental import structref as _structref
    from numba.extending import overload as _overload
except ImportError:  # pragma: no cover
    _overload = None
#: slots of the compiled search's caches of Q-hat, by state and by input row, kept between
#: searches until a refit (each is emptied when half full)
CACHE_SIZE = 1 << 15


# ---------------------------------------------------------------------------------------- by reference
def by_reference(value):
    """``value`` (a :class:`Tree`, a :class:`Cache` or a policy's kernel) as the compiled search
    takes it: a numba structref of the same arrays, under the same field names. numba passes a
    named tuple by value, each of its arrays a separate argument with its own reference count at
    every call that is not inlined, which made the compile grow with (fields x call sites); a
    structref is one pointer. The Python side keeps reading the named tuple (an attribute of a
    structref read from Python is a compiled call). Without numba, ``value`` itself."""
    return value if _overload is None else _struct_of(value)


def _as_struct(value):
    """Compiled only (:func:`by_reference`)."""
    raise NotImplementedError


if _overload is not None:  # pragma: no branch
    class _Payload(_types.StructRefPayload):
        """numba's struct payload type, told apart by its fields' types (see :class:`_Struct`)."""

        @property
        def key(self):
            return self._typename, self._fields

    _datamodel.register_default(_Payload)(_datamodel.models.StructPayloadModel)

    class _Struct(_types.StructRef):
        """numba's structref type, told apart by its fields' types, not by their names as printed:
        two games' params classes of one name (a module imported again, or from two folders)
        print alike, and numba would take the second struct type for the first."""

        @property
        def key(self):
            return self._typename, self._fields

        def get_data_type(self):
            return _Payload(typename=self.__class__.__name__, fields=self._fields)

    @_structref.register
    class TreeStruct(_Struct):
        """The numba type of a :class:`Tree` by reference."""

    @_structref.register
    class CacheStruct(_Struct):
        """The numba type of a :class:`Cache` by reference."""

    @_structref.register
    class VisitedStruct(_Struct):
        """The numba type of a :class:`Visited` by reference."""

    @_structref.register
    class EnsembleStruct(_Struct):
        """The numba type of an :class:`~qcp_agents.q_functions.kernels.EnsembleKernel` by reference."""

    @_structref.register
    class GMRStruct(_Struct):
        """The numba type of a :class:`~qcp_agents.q_functions.kernels.GMRKernel` by reference."""

    class ByReference(_structref.StructRefProxy):
        """A struct of :func:`by_reference` in Python: handed to the compiled search, never read."""

    for _struct in (TreeStruct, CacheStruct, EnsembleStruct, GMRStruct):
        _structref.define_boxing(_struct, ByReference)

    @_overload(_as_struct)
    def _as_struct_impl(value):
        struct = {Tree: TreeStruct, Cache: CacheStruct, Visited: VisitedStruct, EnsembleKernel: EnsembleStruct,
                  GMRKernel: GMRStruct}.get(getattr(value, "instance_class", None))
        if struct is None:
            return None
        code = ("def impl(value):\n    out = new(struct)\n"
                + "".join(f"    out.{name} = value.{name}\n" for name in value.fields) + "    return out\n")
        scope = {"new": _structref.new, "struct": struct(list(zip(value.fields, value.types)))}
        exec(code, scope)  # one assignment a field: a structref's fields are set by name
        return scope["impl"]


@njit
def _struct_of(value):
    return _as_struct(value)


# ---------------------------------------------------------------------------------------- game
class Game(NamedTuple):
    """The game as the compiled search reads it: its kernel's params (which name the kernel's
    functions to numba, :mod:`qcp_envs.kernels`) and what the search needs of its model."""

    params: tuple
    n_actions: int
    idle_action: int  #: -1: none
    slip_prob: float
    resolution: np.ndarray  #: state_resolution, the state key's rounding


def game_of(model) -> Game | None:
    """``model``'s compiled game (:meth:`Scenario.compiled_kernel`), or None: it has no kernel."""
    kernel = model.compiled_kernel()
    if kernel is None:
        return None
    return Game(kernel.params, int(model.n_actions), -1 if model.idle_action is None else int(model.idle_action),
                float(model.slip_prob), np.ascontiguousarray(model.state_resolution, dtype=np.float64))


_FNV_SEED = np.uint64(1469598103934665603)


@njit(inline=True)
def _key_hash(h, keys, r, first):
    """FNV-1a from ``h`` over the int64 keys ``keys[r, first:]``: the hash of the visited set (``h``
    the seed xor the tree) and of the Q-hat cache by state (the seed). The row indexed, not viewed."""
    for i in range(first, keys.shape[1]):
        h = (h ^ np.uint64(keys[r, i] & 0xFFFFFFFF)) * np.uint64(1099511628211)
    return h


@njit(inline=True)
def _reserve(visited, extra):
    """Room in ``visited`` (the distinct keys the trees' transitions produced: rows ``[t, key...]``
    in the order first seen, an open-addressing index over them) for ``extra`` more rows with the
    index under half full: grown (doubled until so, and indexed again) before a batch of
    :func:`_visit`, which then never grows them (the grown arrays put in the struct's fields).
    Returns its rows and index."""
    rows, index = visited.rows, visited.index
    n = visited.count[0]
    if 2 * (n + extra) < index.shape[0]:
        return rows, index
    capacity = index.shape[0]
    while 2 * (n + extra) >= capacity:
        capacity *= 2
    grown = np.empty((capacity // 2, rows.shape[1]), dtype=np.int64)
    for r in range(n):
        for d in range(rows.shape[1]):
            grown[r, d] = rows[r, d]
    new_index = np.full(capacity, -1, dtype=np.int64)
    new_mask = np.uint64(capacity - 1)
    for r in range(n):
        at = np.int64(_key_hash(_FNV_SEED ^ np.uint64(grown[r, 0]), grown, r, 1) & new_mask)
        while new_index[at] >= 0:
            at = np.int64((np.uint64(at) + np.uint64(1)) & new_mask)
        new_index[at] = r
    visited.rows = grown
    visited.index = new_index
    return grown, new_index


@njit
def _feature_keys(resolution, features, n):
    """:meth:`Scenario.feature_keys` of ``features[:n]``: each feature rounded to its
    ``state_resolution`` step. Once a batch, for the visited set, the Q-hat cache and the tree."""
    F = features.shape[1]
    keys = np.empty((n, F), dtype=np.int64)
    for j in range(n):
        for i in range(F):
            keys[j, i] = np.int64(np.floor(features[j, i] / resolution[i] + 0.5))
    return keys


@njit
def _visit(visited, owners, keys, n):
    """Add each state key of ``keys[:n]`` (:func:`_feature_keys`) to the distinct keys its tree
    ``owners[i]``'s search visited, in order: one call a batch (the set grown first by
    :func:`_reserve`), as a call per state paid the reference counts of its arrays each time."""
    rows, index = _reserve(visited, n)
    count = visited.count
    F = keys.shape[1]
    mask = np.uint64(index.shape[0] - 1)
    for j in range(n):
        t = owners[j]
        slot = np.int64(_key_hash(_FNV_SEED ^ np.uint64(t), keys, j, 0) & mask)
        seen = False
        while index[slot] >= 0:
            r = index[slot]
            same = rows[r, 0] == t
            if same:
                for i in range(F):
                    if rows[r, i + 1] != keys[j, i]:
                        same = False
                        break
            if same:
                seen = True
                break
            slot = np.int64((np.uint64(slot) + np.uint64(1)) & mask)
        if seen:
            continue
        c = count[0]
        rows[c, 0] = t
        for i in range(F):
            rows[c, i + 1] = keys[j, i]
        index[slot] = c
        count[0] = c + 1


@njit
def _replace_at_random(rng, joint, probability, n_actions):
    """Each action of ``joint`` replaced, with ``probability``, by a uniform one, drawn as numpy
    draws it (``rng.random(shape) < p``, then ``rng.integers`` only if any is replaced): the
    slips of :meth:`Scenario.slip` and the exploration of :meth:`QPolicy.epsilon_greedy`."""
    u = rng.random(joint.shape)
    replaced = False
    for i in range(joint.shape[0]):
        for j in range(joint.shape[1]):
            if u[i, j] < probability:
                replaced = True
    if replaced:
        drawn = rng.integers(0, n_actions, size=joint.shape)
        for i in range(joint.shape[0]):
            for j in range(joint.shape[1]):
                if u[i, j] < probability:
                    joint[i, j] = drawn[i, j]


@njit
def _step(game, rng, states, joint):
    """:meth:`Scenario.step_batch`: the 5 % slips drawn as numpy draws them, then the dynamics.
    ``joint`` is replaced by the executed actions."""
    _replace_at_random(rng, joint, game.slip_prob, game.n_actions)
    out = np.empty_like(states)
    reward = np.empty(states.shape[0])
    success = np.empty(states.shape[0], dtype=np.bool_)
    kernel_step(game.params, states, joint, out, reward, success)
    return out, kernel_features(game.params, out), reward, success


# ---------------------------------------------------------------------------------------- Q-hat
@njit
def _within_radius(radius, meta, points, order, nodes, low, high, tree, x):
    """Whether some input of the fitted-data KD-tree ``tree`` lies within ``support_radius`` of
    ``x`` (already scaled): a walk over scikit-learn's own tree arrays (exported by
    :meth:`CompiledUCTSearch._support_arrays`), whose distances it computes as the tree computes
    them, so ``not within`` is exactly ``tree.query(x)[0] > r``. A box is skipped only when it is
    clearly farther than ``r``; every point is then checked exactly. It takes the policy kernel's
    ``support_*`` arrays, not the kernel, so that either kernel's search calls the same code."""
    if meta[tree, 2] == 0:  # no data for this group: nothing supports it
        return False
    first = meta[tree, 1]
    D = x.shape[0]
    bound = radius * radius * (1.0 + 1e-9)
    stack = np.empty(128, dtype=np.int64)
    stack[0] = 0
    top = 1
    while top > 0:
        top -= 1
        i = stack[top]
        g = first + i
        gap = 0.0
        for d in range(D):
            if x[d] < low[g, d]:
                t = low[g, d] - x[d]
                gap += t * t
            elif x[d] > high[g, d]:
                t = x[d] - high[g, d]
                gap += t * t
        if gap > bound:
            continue
        if nodes[g, 2]:
            for p in range(nodes[g, 0], nodes[g, 1]):
                k = order[p]
                rdist = 0.0
                for d in range(D):
                    t = x[d] - points[k, d]
                    rdist += t * t
                if np.sqrt(rdist) <= radius:
                    return True
        else:
            stack[top] = 2 * i + 1
            stack[top + 1] = 2 * i + 2
            top += 2
    return False


@njit(inline=True)
def _member_outputs(q, cache, agent, views, slots):
    """Fill the free slots ``slots`` of the row cache (:func:`_row_slots`) with agent ``agent``'s
    members' outputs (target units) for the input rows ``views`` ``(M, D)``, and with which of each
    row's groups lack data near it (``support_radius``): one call for a batch's missing rows. A game's
    views repeat across states (CoopNav-3's offsets to the targets take 49 values), and a row's
    outputs do not depend on the batch it is computed in (:func:`mlp_members` is row by row)."""
    weights, biases, n_members, s_mean, s_std, q_mean, q_std = q.weights, q.biases, q.n_members, q.s_mean, q.s_std, q.q_mean, q.q_std
    rvals = cache.row_values
    M, D = views.shape
    x = np.empty((M, D), dtype=np.float32)
    for m in range(M):
        for d in range(D):
            x[m, d] = np.float32((views[m, d] - s_mean[agent, d]) / s_std[agent, d])
    outputs = rvals.shape[2]
    out = np.empty((n_members, M, outputs), dtype=np.float32)
    mlp_members(weights, biases, agent * n_members, x, out)
    for m in range(M):
        slot = slots[m]
        for e in range(n_members):
            for k in range(outputs):
                rvals[slot, e, k] = q_mean[agent] + q_std[agent] * np.float64(out[e, m, k])
    _mark_unsupported(q, cache.row_far, agent, views, slots)


@njit
def _mark_unsupported(q, far, agent, views, slots):
    """Which of each input row's groups (one, or one per action) lack data near it into
    ``far[slots]`` (the row cache's, or a batch's own; ``support_radius``; nothing without a
    support test): either kernel's."""
    if not q.support_active[agent]:
        return
    groups = far.shape[1]
    scaled = np.empty(views.shape[1])
    radius, scale, meta, points, order, nodes, low, high = (q.support_radius, q.support_scale, q.support_meta,
                                                             q.support_points, q.support_order, q.support_nodes,
                                                             q.support_low, q.support_high)
    for m in range(views.shape[0]):
        for d in range(views.shape[1]):
            scaled[d] = views[m, d] / scale[agent, d]
        for group in range(groups):
            far[slots[m], group] = not _within_radius(radius, meta, points, order, nodes, low, high,
                                                      agent * groups + group, scaled)


@njit(inline=True)
def _row_slots(game, q, cache, j, after):
    """Agent ``j``'s input rows of the states' rows ``after`` (``R x F``), their slots in the row
    cache, and which rows it lacks (their slots taken now: a repeat of a row in the batch finds
    it); the cache starts again when the batch's rows might not fit."""
    rkeys, rused, rcount, params, team_view = cache.row_keys, cache.row_used, cache.row_count, game.params, q.team_view
    R = after.shape[0]
    if rcount[0] + R > rused.shape[0] // 2:  # no room for the batch's rows: start again (each row is computed anew)
        rused[:] = False
        rcount[0] = 0
    views = np.empty((R, q.view_dim))
    slot_of = np.empty(R, dtype=np.int64)
    missing = np.empty(R, dtype=np.int64)
    n_missing = 0
    capacity = rused.shape[0]
    D = views.shape[1]
    for r in range(R):  # agent j's approximator input: the team features (QPolicy._view "team") or its view
        if team_view:
            for d in range(D):
                views[r, d] = after[r, d]
        else:
            kernel_view(params, after[r], j, views[r])
        # the row's slot, else the free slot to fill: written out, the row indexed (as the states'
        # lookup of _team_q_rows, and for its reason)
        h = _FNV_SEED ^ np.uint64(j)  # _key_hash of the row's values rounded to 1/1024
        for d in range(D):
            h = (h ^ np.uint64(np.int64(np.floor(views[r, d] * 1024.0 + 0.5)) & 0xFFFFFFFF)) * np.uint64(1099511628211)
        slot = np.int64(h & np.uint64(capacity - 1))
        found = False
        while rused[slot]:
            same = rkeys[slot, 0] == j
            for d in range(D):
                if rkeys[slot, d + 1] != views[r, d]:
                    same = False
                    break
            if same:
                found = True
                break
            slot = (slot + 1) & (capacity - 1)
        if not found:
            rused[slot] = True
            rcount[0] += 1
            rkeys[slot, 0] = j
            for d in range(D):
                rkeys[slot, d + 1] = views[r, d]
            missing[n_missing] = r
            n_missing += 1
        slot_of[r] = slot
    return views, slot_of, missing[:n_missing]


@njit
def _ensemble_q(game, q, cache, j, after, with_variance, mean, var, unsupported):
    """Agent ``j``'s ensemble ``Q-hat`` of ``B`` states, whose input rows are ``after`` (``B x
    rows``: one per action for afterstates, one for states), into ``mean`` and ``var`` ``(B, A)``
    and which actions lack data near them into ``unsupported`` ``(B, A)``: the members' outputs of
    each row (cached by row; the batch's missing rows computed in one call), then
    :func:`ensemble_stats`, as :meth:`QPolicy._from_members` computes them."""
    B, n_actions = mean.shape
    rows = after.shape[0] // B
    outputs = n_actions // rows
    rvals, far = cache.row_values, cache.row_far
    views, slot_of, missing = _row_slots(game, q, cache, j, after)
    if missing.shape[0] > 0:
        _member_outputs(q, cache, j, views[missing], slot_of[missing])
    E = q.n_members
    members = np.empty((E, B, n_actions))
    for b in range(B):
        for r in range(rows):
            row = slot_of[b * rows + r]
            for e in range(E):
                for k in range(outputs):
                    members[e, b, r * outputs + k] = rvals[row, e, k]
            for k in range(far.shape[1]):
                unsupported[b, r + k] = far[row, k]
    ensemble_stats(members, q.min_variance[j], with_variance, mean, var)


@njit
def _gmr_q(game, q, cache, j, after, with_variance, mean, var, unsupported):
    """Agent ``j``'s GMR ``Q-hat`` of ``B`` states (the input rows ``after``, as
    :func:`_ensemble_q`) into ``mean``, ``var`` and ``unsupported``: each row's mean and variance
    as :func:`gmr_into` computes them for the team policy, cached by row (as the members' outputs
    are) unless the rows are the states themselves (the team view of states), which the cache by
    state already keys."""
    B, n_actions = mean.shape
    rows = after.shape[0] // B
    outputs = n_actions // rows
    WT, log_norm, comp_var, K, KD, q_mean = q.WT[j], q.log_norm[j], q.var[j], q.K, q.KD, q.q_mean[j]
    if q.team_view and rows == 1:
        gmr_rows(WT, log_norm, comp_var, K, KD, q_mean, after, mean, var)
        if q.support_active[j]:
            _mark_unsupported(q, unsupported, j, after, np.arange(B))
        return
    rvals, far = cache.row_values, cache.row_far
    views, slot_of, missing = _row_slots(game, q, cache, j, after)
    gmr_into(WT, log_norm, comp_var, K, KD, q_mean, views, missing, rvals, slot_of)
    if missing.shape[0] > 0 and q.support_active[j]:
        _mark_unsupported(q, far, j, views[missing], slot_of[missing])
    groups = far.shape[1]
    for b in range(B):
        for r in range(rows):
            row = slot_of[b * rows + r]
            for k in range(outputs):
                mean[b, r * outputs + k] = rvals[row, 0, k]
                var[b, r * outputs + k] = rvals[row, 1, k]
            for k in range(groups):
                unsupported[b, r + k] = far[row, k]


def agent_q(game, q, cache, j, after, with_variance, mean, var, unsupported):
    """Agent ``j``'s ``Q-hat`` of a batch of states by the policy's kernel: :func:`_ensemble_q` or
    :func:`_gmr_q` (numba picks one by the kernel's class when it compiles the search)."""
    (_gmr_q if isinstance(q, GMRKernel) else _ensemble_q)(game, q, cache, j, after, with_variance, mean, var,
                                                          unsupported)


if _overload is not None:  # pragma: no branch
    @_overload(agent_q)
    def _agent_q(game, q, cache, j, after, with_variance, mean, var, unsupported):
        # the kernel by reference (as the search takes it) or its named tuple
        kind = type(q) if isinstance(q, _types.StructRef) else getattr(q, "instance_class", None)
        impl = {GMRStruct: _gmr_q, GMRKernel: _gmr_q, EnsembleStruct: _ensemble_q,
                EnsembleKernel: _ensemble_q}.get(kind)
        # its Python function, compiled as this overload and called (once an agent and batch of
        # states, not once a state): inlined, numba compiles it for its types, then again inlined
        return None if impl is None else getattr(impl, "py_func", impl)


@njit
def _q_batch(cache):
    """The most states :func:`_team_q_rows` takes at once: their rows (up to A a state) fill at
    most a quarter of the caches, so no slot of the batch is taken by another before it is read."""
    return max(1, cache.used.shape[0] // (4 * cache.means.shape[2]))


@njit
def _team_q_rows(game, q, cache, features, state_keys, lo, hi, with_variance, slots):
    """The cache slots holding every agent's ``Q-hat(s, .)`` mean and variance at the states
    ``features[lo:hi]`` (their :func:`_feature_keys` ``state_keys``, which the lookup hashes; at
    most :func:`_q_batch` of them) into ``slots[lo:hi]``, valid until the next call: looked up in
    order, the missing states then computed together (:func:`_fill_team_q`), as
    :meth:`QPolicy._predict_team` computes them. One call a batch (a call's own work cost more than
    a hand-over state's lookup). A state's values do not depend on the batch, nor on the caches'
    contents."""
    keys, used, has_var, count = cache.keys, cache.used, cache.has_variance, cache.count
    capacity = used.shape[0]
    F = features.shape[1]
    full = with_variance  # the variances kept: also unasked where they cost nothing (variance_free)
    if q.variance_free and not with_variance:
        full = True
        for j in range(q.support_active.shape[0]):
            full = full and not q.support_active[j]
    if count[0] + (hi - lo) > capacity // 2:  # no room for the batch: start again, as the policy's cache does
        used[:] = False
        count[0] = 0
    missing = np.empty(hi - lo, dtype=np.int64)
    n_missing = 0
    for i in range(lo, hi):  # a missing state's slot taken now: a repeat of it in the batch finds it
        # the state's slot (with its variance if asked), else the slot to fill: a free one or the
        # state's own without a variance. Written out, rows indexed: an array handed to a function
        # (inlined too) or a row viewed is an atomic reference count taken and dropped, once a state
        slot = np.int64(_key_hash(_FNV_SEED, state_keys, i, 0) & np.uint64(capacity - 1))
        found = False
        while used[slot]:
            same = True
            for d in range(F):
                if keys[slot, d] != features[i, d]:
                    same = False
                    break
            if same:
                found = has_var[slot] or not with_variance
                break
            slot = (slot + 1) & (capacity - 1)
        if not found:
            if not used[slot]:
                used[slot] = True
                count[0] += 1
                for d in range(F):
                    keys[slot, d] = features[i, d]
            has_var[slot] = full
            missing[n_missing] = i
            n_missing += 1
        slots[i] = slot
    if n_missing > 0:
        _fill_team_q(game, q, cache, features, missing[:n_missing], slots, full)


@njit
def _team_q(game, q, cache, features, with_variance):
    """The cache slot holding every agent's ``Q-hat(s, .)`` at the state ``features``
    (:func:`_team_q_rows` of one state)."""
    slots = np.empty(1, dtype=np.int64)
    rows = features.reshape(1, -1)
    _team_q_rows(game, q, cache, rows, _feature_keys(game.resolution, rows, 1), 0, 1, with_variance, slots)
    return slots[0]


@njit(inline=True)
def _fill_team_q(game, q, cache, features, missing, slots, with_variance):
    """:func:`_team_q_rows`' misses: every agent's Q-hat at the states ``features[missing]`` into
    their ``slots``, agent by agent over the batch."""
    fitted, prior_var, afterstate, support_active = q.fitted, q.prior_variance, q.afterstate, q.support_active
    means, variances = cache.means, cache.variances
    n_agents, n_actions = means.shape[1], means.shape[2]
    B = missing.shape[0]
    rows = n_actions if afterstate else 1
    F = features.shape[1]
    states = np.empty((B * rows, F))
    for b in range(B):  # rows indexed, not viewed (a view is a reference count taken and dropped)
        for r in range(rows):
            for d in range(F):
                states[b * rows + r, d] = features[missing[b], d]
    mean = np.empty((B, n_actions))
    var = np.empty((B, n_actions))
    unsupported = np.zeros((B, n_actions), dtype=np.bool_)
    after = states
    for j in range(n_agents):
        if not fitted[j]:
            for b in range(B):
                means[slots[missing[b]], j] = 0.0
                variances[slots[missing[b]], j] = prior_var[j]
            continue
        if afterstate:  # every action of agent j, teammates idle, no slip
            joint = np.full((B * rows, n_agents), game.idle_action, dtype=np.int64)
            for b in range(B):
                for a in range(n_actions):
                    joint[b * rows + a, j] = a
            after = np.empty_like(states)
            reward = np.empty(B * rows)
            success = np.empty(B * rows, dtype=np.bool_)
            kernel_step(game.params, states, joint, after, reward, success)
        agent_q(game, q, cache, j, after, with_variance, mean, var, unsupported)
        for b in range(B):
            slot = slots[missing[b]]
            if with_variance and support_active[j]:  # no data near an action's input: infinite variance (admitted)
                for a in range(n_actions):
                    if unsupported[b, a]:
                        var[b, a] = np.inf
            for a in range(n_actions):
                means[slot, j, a] = mean[b, a]
                if with_variance:
                    variances[slot, j, a] = var[b, a]


@njit
def _greedy_rows(means, slots, lo, hi, joint):
    """The greedy joint action of the states in the cache's ``slots[lo:hi]`` into ``joint[lo:hi]``:
    each agent's first action of the highest mean. One call a batch: a call per state and agent
    cost its reference counts and call each time."""
    n_agents, n_actions = means.shape[1], means.shape[2]
    for i in range(lo, hi):
        slot = slots[i]
        for j in range(n_agents):
            g = 0
            for k in range(1, n_actions):
                if means[slot, j, k] > means[slot, j, g]:
                    g = k
            joint[i, j] = g


# ---------------------------------------------------------------------------------------- roll-outs
@njit(inline=True)
def _rollouts(tree, q, cache, rng, states, agents, owners, settings):
    """:class:`~qcp_agents.evaluators.RolloutEvaluator`: the value of each state for its agent and
    the model steps each valuation took; every state a roll-out reaches is visited by the tree of
    its state in ``owners``."""
    game = tree.game
    visited, resolution = tree.visited, game.resolution
    n_rollouts, length, gamma, epsilon, tail_value = settings.n_rollouts, settings.rollout_length, settings.gamma, settings.epsilon, settings.tail_value
    means = cache.means
    n_agents, n_actions = means.shape[1], means.shape[2]
    m = np.int64(n_rollouts)
    scale = 1.0 / (1.0 - gamma)
    K = states.shape[0]
    if K == 0:
        return np.zeros(0), np.zeros(0, dtype=np.int64)
    R = K * m
    cur = np.empty((R, states.shape[1]))
    for r in range(R):
        for d in range(states.shape[1]):
            cur[r, d] = states[r // m, d]
    feats = kernel_features(game.params, cur)
    keys = _feature_keys(resolution, feats, R)
    total = np.zeros(R)
    steps = np.zeros(R, dtype=np.int64)
    alive = np.arange(R)
    n_alive = R
    discount = 1.0
    slots = np.empty(R, dtype=np.int64)
    owner = np.empty(R, dtype=np.int64)  # the tree each roll-out state is visited by
    batch = _q_batch(cache)
    joints = np.empty((R, n_agents), dtype=np.int64)
    for _ in range(np.int64(length)):
        joint = joints[:n_alive]
        for lo in range(0, n_alive, batch):
            hi = min(n_alive, lo + batch)
            _team_q_rows(game, q, cache, feats, keys, lo, hi, False, slots)
            _greedy_rows(means, slots, lo, hi, joint)
        _replace_at_random(rng, joint, epsilon, n_actions)
        nxt, nxt_feats, reward, success = _step(game, rng, cur[:n_alive], joint)
        going = 0
        for i in range(n_alive):
            owner[i] = owners[alive[i] // m]
        nxt_keys = _feature_keys(resolution, nxt_feats, n_alive)
        _visit(visited, owner, nxt_keys, n_alive)
        for i in range(n_alive):
            row = alive[i]
            steps[row] += 1
            total[row] += discount * (reward[i] * scale if success[i] else reward[i])
        discount *= gamma
        for i in range(n_alive):
            if not success[i]:  # rows indexed, not viewed: a view is a reference count taken and dropped
                alive[going] = alive[i]
                for d in range(cur.shape[1]):
                    cur[going, d] = nxt[i, d]
                for d in range(feats.shape[1]):
                    feats[going, d] = nxt_feats[i, d]
                    keys[going, d] = nxt_keys[i, d]
                going += 1
        n_alive = going
        if n_alive == 0:
            break
    if tail_value and n_alive > 0:  # cut by the cap: the learned value of the rest
        for lo in range(0, n_alive, batch):
            hi = min(n_alive, lo + batch)
            _team_q_rows(game, q, cache, feats, keys, lo, hi, False, slots)
            for i in range(lo, hi):
                slot = slots[i]
                owner = agents[alive[i] // m]
                best = means[slot, owner, 0]
                for k in range(1, n_actions):
                    best = max(best, means[slot, owner, k])
                total[alive[i]] += discount * best
    values = np.empty(K)
    counts = np.zeros(K, dtype=np.int64)
    for k in range(K):
        s = total[k * m]
        for i in range(1, m):
            s += total[k * m + i]
        values[k] = s / m
        for i in range(m):
            counts[k] += steps[k * m + i]
    return values, counts


# ---------------------------------------------------------------------------------------- tree
@njit
def _values(tree, t, node, out):
    prior, counts, sums = tree.prior, tree.counts, tree.sums
    for a in range(out.shape[0]):
        out[a] = (1.0 * prior[t, node, a] + sums[t, node, a]) / max(1.0 + counts[t, node, a], 1e-12)


@njit
def _select(tree, t, node, rng, rule, exploration):
    """:meth:`ExpansionRule.select` (Eq. 8; ties to the higher Q-hat, then at random) or
    TD-search's epsilon-greedy choice."""
    adm, n_adm, prior, counts = tree.admissible, tree.n_admissible, tree.prior, tree.counts
    n_actions = prior.shape[2]
    values = np.empty(n_actions)
    _values(tree, t, node, values)
    k = n_adm[t, node]
    best = np.empty(k, dtype=np.int64)
    n_best = 0
    if rule.kind == RULE_TD:
        if rng.random() < rule.epsilon:
            return adm[t, node, rng.integers(0, k)]
        top = -np.inf
        for i in range(k):
            top = max(top, values[adm[t, node, i]])
        for i in range(k):
            if values[adm[t, node, i]] == top:
                best[n_best] = i
                n_best += 1
        return adm[t, node, best[rng.integers(0, n_best)] if n_best > 1 else best[0]]
    total = 0.0
    for i in range(k):
        total += counts[t, node, adm[t, node, i]]
    log_total = math.log(max(total, 1.0))
    scores = np.empty(k)
    top = -np.inf
    for i in range(k):
        a = adm[t, node, i]
        n = counts[t, node, a]
        scores[i] = values[a] + exploration * math.sqrt(log_total / n) if n > 0 else np.inf
        top = max(top, scores[i])
    for i in range(k):
        if scores[i] == top:
            best[n_best] = adm[t, node, i]
            n_best += 1
    if n_best > 1:
        high = -np.inf
        for i in range(n_best):
            high = max(high, prior[t, node, best[i]])
        kept = 0
        for i in range(n_best):
            if prior[t, node, best[i]] == high:
                best[kept] = best[i]
                kept += 1
        n_best = kept
    return best[rng.integers(0, n_best)] if n_best > 1 else best[0]


@njit(inline=True)
def _admissible(rule, rng, mean, variance, out):
    """:meth:`ExpansionRule.admissible` into ``out`` (ascending); returns how many."""
    kind, lam, threshold_range, delta_variance, random_each, eps_admissible, _ = rule
    n = mean.shape[0]
    if kind == RULE_RANDOM:
        out[0] = rng.integers(0, n)
        return 1
    if kind != RULE_QCP:
        for a in range(n):
            out[a] = a
        return n
    # np.maximum(variance, 0.0), then the margins, written out: numba compiles each array expression
    # (np.maximum, np.abs, np.sqrt, *) as a function of its own, with numpy's broadcasting and its errors
    var = np.empty(n)
    for a in range(n):
        v = variance[a]
        var[a] = v if v >= 0.0 or np.isnan(v) else 0.0  # np.maximum's: a nan kept
    delta = np.empty(n)
    if delta_variance:
        for a in range(n):
            delta[a] = var[a]
    else:
        noise = rng.standard_normal(n)
        for a in range(n):
            delta[a] = np.abs(noise[a]) * np.sqrt(var[a])
    top = mean[0]
    low = mean[0]
    greedy = 0
    for a in range(1, n):
        if mean[a] > top:
            top = mean[a]
            greedy = a
        low = min(low, mean[a])
    bar = top - (1.0 - lam) * (top - low) if threshold_range else lam * top
    allowed = np.empty(n, dtype=np.bool_)
    for a in range(n):
        margin = np.inf if np.isinf(var[a]) else delta[a]
        allowed[a] = mean[a] >= bar - margin
    allowed[greedy] = True
    if random_each:
        u = rng.random(n)
        for a in range(n):
            allowed[a] = allowed[a] or u[a] < eps_admissible
    elif rng.random() < eps_admissible:
        shut = 0
        for a in range(n):
            shut += not allowed[a]
        if shut > 0:
            pick = rng.integers(0, shut)
            for a in range(n):
                if not allowed[a]:
                    if pick == 0:
                        allowed[a] = True
                        break
                    pick -= 1
    k = 0
    for a in range(n):
        if allowed[a]:
            out[k] = a
            k += 1
    return k


@njit
def _add_nodes(tree, at, actions, states, features, state_keys, reward, success, reuse, children):
    """The transitions ``i`` from node ``at[i, 1]`` of tree ``at[i, 0]`` by ``actions[i]`` to
    ``states[i]`` (``features[i]``, keys ``state_keys[i]``), in order, as :class:`UCTSearch` adds
    them, their nodes into ``children``: with ``reuse``, the action's child of the same state key if it has one; else a new
    node, counted as a successor of its parent unless a child of another action has its key, and
    made the action's last child. A parent of -1 makes a root (depth 0). One call a batch, the
    tree's arrays read once: a field read or a call is an atomic reference count each time."""
    keys, first_child, last_child, next_sibling, order, n_order = (tree.keys, tree.first_child, tree.last_child,
                                                                   tree.next_sibling, tree.order, tree.n_order)
    succ_keys, n_succ, n_nodes, depth = tree.successor_keys, tree.n_successors, tree.n_nodes, tree.depth
    tree_states, tree_features, rewards, terminal = tree.states, tree.features, tree.rewards, tree.terminal
    visits, expanded = tree.visits, tree.expanded
    S, F = states.shape[1], features.shape[1]
    for i in range(at.shape[0]):
        t, parent, action = at[i, 0], at[i, 1], actions[i]
        child = -1
        seen = False  # a child of the parent has the key
        if parent >= 0:
            for o in range(n_order[t, parent]):
                a = order[t, parent, o]
                c = first_child[t, parent, a]
                while c >= 0:
                    same = True
                    for d in range(F):
                        if keys[t, c, d] != state_keys[i, d]:
                            same = False
                            break
                    if same:
                        break
                    c = next_sibling[t, c]
                if c >= 0:
                    seen = True
                    if not reuse:
                        break
                    if a == action:  # the action's first child of the key
                        child = c
                        break
        if child < 0:
            if parent >= 0 and not seen:
                for d in range(F):
                    succ_keys[t, n_succ[t], d] = state_keys[i, d]
                n_succ[t] += 1
            child = n_nodes[t]
            n_nodes[t] += 1
            for d in range(S):
                tree_states[t, child, d] = states[i, d]
            for d in range(F):
                tree_features[t, child, d] = features[i, d]
                keys[t, child, d] = state_keys[i, d]
            rewards[t, child] = reward[i]
            terminal[t, child] = success[i]
            depth[t, child] = depth[t, parent] + 1 if parent >= 0 else 0
            visits[t, child] = 0
            expanded[t, child] = False
            next_sibling[t, child] = -1
            n_order[t, child] = 0
            if parent >= 0:
                if first_child[t, parent, action] < 0:
                    first_child[t, parent, action] = child
                    order[t, parent, n_order[t, parent]] = action
                    n_order[t, parent] += 1
                else:
                    next_sibling[t, last_child[t, parent, action]] = child
                last_child[t, parent, action] = child
        children[i] = child


@njit
def _joint_rows(tree, nodes, agents, actions):
    """The joint actions of a batch: each node's teammates greedy, the searching agent's as given."""
    greedy, tree_states = tree.greedy, tree.states
    n_agents = greedy.shape[2]
    joint = np.empty((nodes.shape[0], n_agents), dtype=np.int64)
    states = np.empty((nodes.shape[0], tree_states.shape[2]))
    for i in range(nodes.shape[0]):
        t, node = nodes[i, 0], nodes[i, 1]
        for j in range(n_agents):
            joint[i, j] = greedy[t, node, j]
        joint[i, agents[t]] = actions[i]
        for d in range(states.shape[1]):
            states[i, d] = tree_states[t, node, d]
    return states, joint


@njit(inline=True)
def _expand(tree, q, cache, rng, rule, settings, agents, expand, n_expand, horizon, n_horizon, leaf):
    """:meth:`UCTSearch._expand` of the trees in ``expand[:n_expand]`` at their current node, with
    the valuation of the horizon leaves in one batch (alone when ``n_expand`` is 0); the values go
    to ``leaf``."""
    game = tree.game
    cur = tree.current
    adm, n_adm, prior, greedy, counts, sums, expanded = tree.admissible, tree.n_admissible, tree.prior, tree.greedy, tree.counts, tree.sums, tree.expanded
    tree_states, tree_features, visits, expansions = tree.states, tree.features, tree.visits, tree.expansions
    means, variances = cache.means, cache.variances
    n_actions = prior.shape[2]
    gamma = settings.gamma
    scale = 1.0 / (1.0 - gamma)
    generated = np.empty((n_expand, n_actions), dtype=np.int64)
    n_generated = np.empty(n_expand, dtype=np.int64)
    variance = np.empty((n_expand, n_actions))  # the searching agent's, kept: a later lookup may empty the cache
    node_features = np.empty((n_expand, tree_features.shape[2]))
    node_keys = np.empty((n_expand, tree_features.shape[2]), dtype=np.int64)  # the nodes' own keys
    tree_keys = tree.keys
    for i in range(n_expand):
        for d in range(node_features.shape[1]):
            node_features[i, d] = tree_features[expand[i], cur[expand[i]], d]
            node_keys[i, d] = tree_keys[expand[i], cur[expand[i]], d]
    slots = np.empty(n_expand, dtype=np.int64)
    node_greedy = np.empty((n_expand, greedy.shape[2]), dtype=np.int64)
    batch = _q_batch(cache)
    for lo in range(0, n_expand, batch):  # Q-hat of every node first, as the Python search asks it in one batch
        hi = min(n_expand, lo + batch)
        _team_q_rows(game, q, cache, node_features, node_keys, lo, hi, True, slots)
        _greedy_rows(means, slots, lo, hi, node_greedy)
        for i in range(lo, hi):
            t = expand[i]
            node = cur[t]
            slot = slots[i]
            for j in range(greedy.shape[2]):
                greedy[t, node, j] = node_greedy[i, j]
            for a in range(n_actions):
                variance[i, a] = variances[slot, agents[t], a]
                prior[t, node, a] = means[slot, agents[t], a]
                counts[t, node, a] = 0.0
                sums[t, node, a] = 0.0
    for i in range(n_expand):
        t = expand[i]
        node = cur[t]
        n_adm[t, node] = _admissible(rule, rng, prior[t, node], variance[i], adm[t, node])
    for i in range(n_expand):
        t = expand[i]
        node = cur[t]
        if rule.kind == RULE_TD:  # only what the selection picks is generated
            generated[i, 0] = _select(tree, t, node, rng, rule, settings.exploration)
            n_generated[i] = 1
        else:
            n_generated[i] = n_adm[t, node]
            for k in range(n_adm[t, node]):
                generated[i, k] = adm[t, node, k]
    rows = 0
    for i in range(n_expand):
        rows += n_generated[i]
    at = np.empty((rows, 2), dtype=np.int64)
    actions = np.empty(rows, dtype=np.int64)
    r = 0
    for i in range(n_expand):
        for k in range(n_generated[i]):
            at[r, 0], at[r, 1] = expand[i], cur[expand[i]]
            actions[r] = generated[i, k]
            r += 1
    states, joint = _joint_rows(tree, at, agents, actions)
    nxt, nxt_feats, reward, success = _step(game, rng, states, joint)
    returns = np.empty(rows)
    n_alive = 0
    for r in range(rows):
        returns[r] = reward[r] * scale if success[r] else reward[r]
        n_alive += not success[r]
    value_states = np.empty((n_alive + n_horizon, states.shape[1]))
    value_agents = np.empty(n_alive + n_horizon, dtype=np.int64)
    value_owners = np.empty(n_alive + n_horizon, dtype=np.int64)
    alive = np.empty(n_alive, dtype=np.int64)
    k = 0
    for r in range(rows):
        if not success[r]:
            alive[k] = r
            for d in range(value_states.shape[1]):
                value_states[k, d] = nxt[r, d]
            value_agents[k] = agents[at[r, 0]]
            value_owners[k] = at[r, 0]
            k += 1
    for i in range(n_horizon):
        t = horizon[i]
        for d in range(value_states.shape[1]):
            value_states[n_alive + i, d] = tree_states[t, cur[t], d]
        value_agents[n_alive + i] = agents[t]
        value_owners[n_alive + i] = t
    values, steps = _rollouts(tree, q, cache, rng, value_states, value_agents, value_owners, settings)
    tree_steps = tree.simulator_steps
    for k in range(n_alive + n_horizon):
        owner = at[alive[k], 0] if k < n_alive else horizon[k - n_alive]
        tree_steps[owner] += steps[k]
    for k in range(n_alive):
        returns[alive[k]] += gamma * values[k]
    node_values = np.empty(n_actions)
    nxt_keys = _feature_keys(game.resolution, nxt_feats, rows)
    _visit(tree.visited, at[:, 0].copy(), nxt_keys, rows)
    children = np.empty(rows, dtype=np.int64)
    _add_nodes(tree, at, actions, nxt, nxt_feats, nxt_keys, reward, success, False, children)
    r = 0
    for i in range(n_expand):
        t = expand[i]
        node = cur[t]
        tree_steps[t] += n_generated[i]
        expansions[t] += 1
        for g in range(n_generated[i]):
            a = generated[i, g]
            visits[t, children[r]] = 1
            counts[t, node, a] = 1.0
            sums[t, node, a] = returns[r]
            r += 1
        expanded[t, node] = True
        _values(tree, t, node, node_values)
        best = -np.inf
        for g in range(n_generated[i]):
            best = max(best, node_values[generated[i, g]])
        leaf[t] = best
    for i in range(n_horizon):
        leaf[horizon[i]] = values[n_alive + i]


@njit(inline=True)
def _outcomes(tree, rng, agents, going, n_going, actions):
    """:meth:`UCTSearch._outcomes`: draw each selected action's outcome again; a new outcome is a
    new child. Returns the children."""
    game = tree.game
    cur = tree.current
    at = np.empty((n_going, 2), dtype=np.int64)
    for i in range(n_going):
        at[i, 0], at[i, 1] = going[i], cur[going[i]]
    states, joint = _joint_rows(tree, at, agents, actions)
    nxt, nxt_feats, reward, success = _step(game, rng, states, joint)
    children = np.empty(n_going, dtype=np.int64)
    nxt_keys = _feature_keys(game.resolution, nxt_feats, n_going)
    _visit(tree.visited, at[:, 0].copy(), nxt_keys, n_going)
    tree_steps = tree.simulator_steps
    for i in range(n_going):
        tree_steps[at[i, 0]] += 1
    _add_nodes(tree, at, actions, nxt, nxt_feats, nxt_keys, reward, success, True, children)
    return children


@njit(inline=True)
def _start(tree, agents, root):
    """The trees as :meth:`Tree.empty` makes them, each with the node of ``root``: the nodes the
    last search used (the rest were never written) set again to what a search reads of a new
    node, and the visited states emptied (both are kept by the search object between calls)."""
    for t in range(tree.n_nodes.shape[0]):
        used = tree.n_nodes[t]
        tree.n_admissible[t, :used] = 0
        tree.prior[t, :used] = 0.0
        tree.greedy[t, :used] = 0
        tree.counts[t, :used] = 0.0
        tree.sums[t, :used] = 0.0
        tree.first_child[t, :used] = -1
        tree.last_child[t, :used] = -1
        tree.next_sibling[t, :used] = -1
        tree.n_order[t, :used] = 0
    tree.n_nodes[:] = 0
    tree.n_successors[:] = 0
    tree.simulator_steps[:] = 0
    tree.current[:] = 0
    tree.expansions[:] = 0
    visited = tree.visited
    visited.count[0] = 0
    visited.index[:] = -1
    T = agents.shape[0]
    roots = np.empty((T, root.shape[0]))
    at = np.empty((T, 2), dtype=np.int64)
    for t in range(T):
        for d in range(root.shape[0]):
            roots[t, d] = root[d]
        at[t, 0], at[t, 1] = t, -1
    features = kernel_features(tree.game.params, roots)
    _add_nodes(tree, at, np.zeros(T, dtype=np.int64), roots, features, _feature_keys(tree.game.resolution, features, T),
               np.zeros(T), np.zeros(T, dtype=np.bool_), False, np.empty(T, dtype=np.int64))


@njit
def _run(tree, q, cache, rng, rule, settings, agents, root, whole_tree):
    """A search of every tree from ``root``, their simulations in lockstep
    (:meth:`UCTSearch._simulate`, ``settings.n_simulations`` times); returns :func:`_all_edges`
    and the rows of the visited states (grown by the search, :class:`Visited`).
    One compiled function with the steps of a simulation inlined: compiled apart, each caller
    would optimize and emit their code again (numba links a callee's code into its caller's)."""
    _start(tree, agents, root)
    n_simulations, horizon_depth, exploration, gamma = np.int64(settings.n_simulations), settings.horizon, settings.exploration, settings.gamma
    T = agents.shape[0]
    scale = 1.0 / (1.0 - gamma)
    rewards, terminals, depths, visits, expanded, counts, sums, cur = (tree.rewards, tree.terminal, tree.depth, tree.visits, tree.expanded,
                                                                        tree.counts, tree.sums, tree.current)
    path_node = np.empty((T, np.int64(horizon_depth) + 2), dtype=np.int64)
    path_action = np.empty((T, np.int64(horizon_depth) + 2), dtype=np.int64)
    path_len = np.empty(T, dtype=np.int64)
    leaf = np.empty(T)
    descending = np.empty(T, dtype=np.int64)
    going = np.empty(T, dtype=np.int64)
    expand = np.empty(T, dtype=np.int64)
    horizon = np.empty(T, dtype=np.int64)
    actions = np.empty(T, dtype=np.int64)
    for _ in range(n_simulations):
        n_descending = T
        n_expand = 0
        n_horizon = 0
        for t in range(T):
            cur[t] = 0
            path_len[t] = 0
            leaf[t] = 0.0
            descending[t] = t
            visits[t, 0] += 1
        while n_descending > 0:
            n_going = 0
            for i in range(n_descending):
                t = descending[i]
                node = cur[t]
                if terminals[t, node]:
                    leaf[t] = rewards[t, node] * scale
                elif depths[t, node] >= horizon_depth:
                    horizon[n_horizon] = t
                    n_horizon += 1
                elif not expanded[t, node]:
                    expand[n_expand] = t
                    n_expand += 1
                else:
                    going[n_going] = t
                    n_going += 1
            if n_going > 0:
                for i in range(n_going):
                    actions[i] = _select(tree, going[i], cur[going[i]], rng, rule, exploration)
                children = _outcomes(tree, rng, agents, going, n_going, actions[:n_going])
                for i in range(n_going):
                    t = going[i]
                    visits[t, children[i]] += 1
                    path_node[t, path_len[t]] = cur[t]
                    path_action[t, path_len[t]] = actions[i]
                    path_len[t] += 1
                    cur[t] = children[i]
            for i in range(n_going):
                descending[i] = going[i]
            n_descending = n_going
        if n_expand > 0 or n_horizon > 0:
            _expand(tree, q, cache, rng, rule, settings, agents, expand, n_expand, horizon, n_horizon, leaf)
        for t in range(T):
            ret = leaf[t]
            for p in range(path_len[t] - 1, -1, -1):
                parent, action = path_node[t, p], path_action[t, p]
                child = path_node[t, p + 1] if p + 1 < path_len[t] else cur[t]
                ret = rewards[t, child] + gamma * ret
                counts[t, parent, action] += 1.0
                sums[t, parent, action] += ret
    rows, values, offsets, best = _all_edges(tree, whole_tree)
    return rows, values, offsets, best, tree.visited.rows


@njit
def _best_action(tree, t, node):
    """:meth:`UCTSearch._best_action`: the most visited admissible action (ties: the higher
    value, then the lower index)."""
    adm, n_adm, counts = tree.admissible, tree.n_admissible, tree.counts
    values = np.empty(counts.shape[2])
    _values(tree, t, node, values)
    k = n_adm[t, node]
    top = -np.inf
    for i in range(k):
        top = max(top, counts[t, node, adm[t, node, i]])
    high = -np.inf
    for i in range(k):
        a = adm[t, node, i]
        if counts[t, node, a] == top:
            high = max(high, values[a])
    for i in range(k):
        a = adm[t, node, i]
        if counts[t, node, a] == top and values[a] == high:
            return a
    return adm[t, node, 0]


@njit
def _most_visited(tree, t, node, action):
    first_child, next_sibling, visits = tree.first_child, tree.next_sibling, tree.visits
    best = first_child[t, node, action]
    c = next_sibling[t, best]
    while c >= 0:
        if visits[t, c] > visits[t, best]:
            best = c
        c = next_sibling[t, c]
    return best


@njit(inline=True)
def _edges(tree, t, whole_tree):
    """The edges :meth:`UCTSearch._principal_variation` (or, with ``whole_tree``,
    :meth:`UCTSearch._tree_edges`) returns, in its order: rows of (node, action, child,
    on the principal variation) and each edge's value."""
    terminal, expanded, adm, n_adm, first_child, next_sibling, order, n_order = (
        tree.terminal, tree.expanded, tree.admissible, tree.n_admissible, tree.first_child, tree.next_sibling, tree.order, tree.n_order)
    n_nodes = tree.n_nodes[t]
    n_actions = adm.shape[2]
    rows = np.empty((n_nodes * n_actions + 1, 4), dtype=np.int64)
    values_out = np.empty(n_nodes * n_actions + 1)
    values = np.empty(n_actions)
    k = 0
    if not whole_tree:
        node = 0
        while expanded[t, node] and not terminal[t, node]:
            best = _best_action(tree, t, node)
            _values(tree, t, node, values)
            nxt = -1
            for i in range(n_adm[t, node]):
                a = adm[t, node, i]
                if first_child[t, node, a] < 0:
                    continue
                child = _most_visited(tree, t, node, a)
                rows[k, 0], rows[k, 1], rows[k, 2], rows[k, 3] = node, a, child, a == best
                values_out[k] = values[a]
                k += 1
                if a == best:
                    nxt = child
            if nxt < 0:
                break
            node = nxt
        return rows[:k], values_out[:k]
    stack = np.empty(n_nodes + 1, dtype=np.int64)
    stack[0] = 0
    top = 1
    while top > 0:
        top -= 1
        node = stack[top]
        if terminal[t, node] or not expanded[t, node]:
            continue
        _values(tree, t, node, values)
        for i in range(n_order[t, node]):
            a = order[t, node, i]
            rows[k, 0], rows[k, 1], rows[k, 2], rows[k, 3] = node, a, _most_visited(tree, t, node, a), 0
            values_out[k] = values[a]
            k += 1
            c = first_child[t, node, a]
            while c >= 0:
                stack[top] = c
                top += 1
                c = next_sibling[t, c]
    return rows[:k], values_out[:k]


@njit(inline=True)
def _all_edges(tree, whole_tree):
    """:func:`_edges` of every tree, the principal variation's and (``whole_tree``) the whole
    tree's, and each tree's :func:`_best_action` at the root, what :func:`_run` returns: rows and
    values concatenated, tree ``t``'s ``[offsets[t], offsets[t + 1])`` (pv) and
    ``[offsets[T + t], offsets[T + t + 1])``."""
    T = tree.n_nodes.shape[0]
    n_actions = tree.admissible.shape[2]
    capacity = 0
    for t in range(T):
        capacity += 2 * (tree.n_nodes[t] * n_actions + 1)
    rows = np.empty((capacity, 4), dtype=np.int64)
    values = np.empty(capacity)
    offsets = np.zeros(2 * T + 1, dtype=np.int64)
    best = np.empty(T, dtype=np.int64)
    k = 0
    for part in range(2):
        for t in range(T):
            offsets[part * T + t] = k
            if part == 1 and not whole_tree:
                continue
            r, v = _edges(tree, t, part == 1)
            for e in range(r.shape[0]):
                for c in range(4):
                    rows[k + e, c] = r[e, c]
                values[k + e] = v[e]
            k += r.shape[0]
    offsets[2 * T] = k
    for t in range(T):
        best[t] = _best_action(tree, t, 0)
    return rows[:k], values[:k], offsets, best


# ---------------------------------------------------------------------------------------- Python side
class Tree(NamedTuple):
    """The trees of a team search, one per searching agent ``t``, as arrays over nodes (``N`` per
    tree, preallocated): per node, and per node and action ``(T, N, A)``. The search takes them
    by reference (:func:`by_reference` of the same arrays, made once an allocation); Python reads
    the results here."""

    states: np.ndarray  #: (T, N, S)
    features: np.ndarray  #: (T, N, F)
    keys: np.ndarray  #: (T, N, F) int64: the state key (features rounded to state_resolution)
    rewards: np.ndarray  #: (T, N): the reward of the step into the node
    terminal: np.ndarray  #: (T, N) bool
    depth: np.ndarray  #: (T, N) int64
    visits: np.ndarray  #: (T, N) int64
    expanded: np.ndarray  #: (T, N) bool
    admissible: np.ndarray  #: (T, N, A) int64: the admissible actions, ascending
    n_admissible: np.ndarray  #: (T, N) int64
    prior: np.ndarray  #: (T, N, A): Q-hat of the searching agent
    greedy: np.ndarray  #: (T, N, n_agents) int64: every agent's greedy action (teammates act so)
    counts: np.ndarray  #: (T, N, A)
    sums: np.ndarray  #: (T, N, A): returns summed
    first_child: np.ndarray  #: (T, N, A) int64, -1: none
    last_child: np.ndarray  #: (T, N, A) int64
    next_sibling: np.ndarray  #: (T, N) int64: the next outcome of the same (parent, action)
    order: np.ndarray  #: (T, N, A) int64: actions in the order their first child was added
    n_order: np.ndarray  #: (T, N) int64
    n_nodes: np.ndarray  #: (T,) int64
    successor_keys: np.ndarray  #: (T, N, F) int64: the keys of distinct successors, in order
    n_successors: np.ndarray  #: (T,) int64
    simulator_steps: np.ndarray  #: (T,) int64
    current: np.ndarray  #: (T,) int64: the node each simulation is at
    game: Game
    expansions: np.ndarray  #: (T,) int64
    visited: "Visited"  #: the distinct states each tree's transitions produced

    @classmethod
    def empty(cls, game: Game, T: int, N: int, S: int, F: int, A: int, n: int,
              visited: "Visited | None" = None) -> "Tree":
        def e(*shape, dtype=np.float64):
            return np.empty(shape, dtype=dtype)

        def z(*shape, dtype=np.float64):
            return np.zeros(shape, dtype=dtype)

        def none(*shape):
            return np.full(shape, -1, dtype=np.int64)

        i8, b1 = np.int64, np.bool_
        return cls(states=e(T, N, S), features=e(T, N, F), keys=e(T, N, F, dtype=i8), rewards=e(T, N),
                   terminal=e(T, N, dtype=b1), depth=e(T, N, dtype=i8), visits=e(T, N, dtype=i8),
                   expanded=e(T, N, dtype=b1), admissible=e(T, N, A, dtype=i8), n_admissible=z(T, N, dtype=i8),
                   prior=z(T, N, A), greedy=z(T, N, n, dtype=i8), counts=z(T, N, A), sums=z(T, N, A),
                   first_child=none(T, N, A), last_child=none(T, N, A), next_sibling=none(T, N),
                   order=e(T, N, A, dtype=i8), n_order=z(T, N, dtype=i8), n_nodes=z(T, dtype=i8),
                   successor_keys=e(T, N, F, dtype=i8), n_successors=z(T, dtype=i8),
                   simulator_steps=z(T, dtype=i8), current=z(T, dtype=i8), game=game, expansions=z(T, dtype=i8),
                   visited=visited if visited is not None else Visited.empty(F))


class Visited(NamedTuple):
    """The distinct state keys of every tree's transitions (``SearchResult.visited_keys``), grown
    by the search: ``rows`` ``(capacity, 1 + F)`` int64, a row ``[tree, key...]`` per state in the
    order first seen, ``count[0]`` of them; ``index`` an open-addressing table of row numbers (-1:
    free). The search takes it by reference (:func:`by_reference`) and puts grown arrays in the
    struct's fields (a struct's field is set by compiled code without numba's typed List, whose
    operations compiled for a second and a half); :meth:`empty` gives that struct, a
    :class:`VisitedRef`, which Python reads by the rows each search returns."""

    rows: np.ndarray
    index: np.ndarray
    count: np.ndarray

    @classmethod
    def empty(cls, F: int, capacity: int = 1024):
        held = cls(np.empty((capacity // 2, 1 + F), dtype=np.int64), np.full(capacity, -1, dtype=np.int64),
                   np.zeros(1, dtype=np.int64))
        if _overload is None:  # pragma: no cover - no compiled search without numba
            return held
        ref = by_reference(held)
        ref.rows, ref.count = held.rows, held.count  # Python's view: the count is shared, rows set after a search
        return ref

    @property
    def n_features(self) -> int:
        return self.rows.shape[1] - 1

    def keys_by_tree(self, T: int) -> list[list[bytes]]:
        """The keys of each tree ``t < T`` in the order first seen (the rows split once)."""
        rows = self.rows[:int(self.count[0])]
        return [_row_bytes(rows[rows[:, 0] == t, 1:]) for t in range(T)]


if _overload is not None:  # pragma: no branch
    class VisitedRef(ByReference):
        """A :class:`Visited` by reference in Python: its ``rows`` (as the last search returned them)
        and ``count`` (the struct's own array) read as :class:`Visited` reads them."""

        n_features = Visited.n_features
        keys_by_tree = Visited.keys_by_tree

    _structref.define_boxing(VisitedStruct, VisitedRef)


def _row_bytes(keys: np.ndarray) -> list[bytes]:
    """Each row of the int64 array ``keys`` as its bytes (a state key as the Python search makes
    it), split by numpy (one void item a row): a Python slice a row cost 5x more."""
    keys = np.ascontiguousarray(keys, dtype=np.int64)
    return keys.view(f"V{8 * keys.shape[1]}").ravel().tolist()


class Cache(NamedTuple):
    """The compiled search's caches of Q-hat, kept between searches until a refit: by state (every
    agent's mean and variance) and by input row (an agent's members' outputs, and which of the
    row's groups lack data near it); open addressing, each emptied when half full. The search
    takes them by reference (:func:`by_reference`, made once an allocation)."""

    keys: np.ndarray  #: (CACHE_SIZE, F)
    used: np.ndarray
    means: np.ndarray  #: (CACHE_SIZE, n_agents, A)
    variances: np.ndarray
    has_variance: np.ndarray
    count: np.ndarray  #: (1,)
    row_keys: np.ndarray  #: (CACHE_SIZE, 1 + D): the agent, then the row
    row_used: np.ndarray
    row_values: np.ndarray  #: (CACHE_SIZE, E, outputs)
    row_count: np.ndarray
    row_far: np.ndarray  #: (CACHE_SIZE, groups) bool

    @classmethod
    def empty(cls, F: int, n: int, A: int, D: int, E: int, outputs: int, groups: int) -> "Cache":
        C = CACHE_SIZE
        return cls(np.zeros((C, F)), np.zeros(C, dtype=np.bool_), np.zeros((C, n, A)), np.zeros((C, n, A)),
                   np.zeros(C, dtype=np.bool_), np.zeros(1, dtype=np.int64), np.zeros((C, D + 1)),
                   np.zeros(C, dtype=np.bool_), np.zeros((C, E, outputs)), np.zeros(1, dtype=np.int64),
                   np.zeros((C, groups), dtype=np.bool_))

    def clear(self) -> None:
        for used, count in ((self.used, self.count), (self.row_used, self.row_count)):
            used[:] = False
            count[:] = 0


class Settings(NamedTuple):
    """The search's config as the compiled search reads it."""

    n_simulations: float
    horizon: float
    n_rollouts: float
    rollout_length: float
    exploration: float
    gamma: float
    epsilon: float
    tail_value: bool


#: (params class, layers) of the searches this process has run: the first of each says when it compiles
_ANNOUNCED: set = set()
_ANNOUNCE_LOCK = threading.Lock()


def _announce(game_name: str, key, args) -> None:
    """One line on stderr the first time this process runs a search that numba has not cached on
    disk: it then compiles for about a minute (once; later runs load it in seconds)."""
    with _ANNOUNCE_LOCK:
        if key in _ANNOUNCED:
            return
        _ANNOUNCED.add(key)
        try:
            sig = tuple(_run.typeof_pyval(a) for a in args)
            if sig in _run.overloads:
                return
            cache = _run._cache
            cached = cache._index_key(sig, _run.targetctx.codegen()) in cache.file_for(sig)._load_index()
        except Exception:  # numba without these internals (or no numba): say nothing
            return
        if not cached:
            print(f"qcp_agents: compiling the search for {game_name} (about a minute, once: numba caches it on "
                  f"disk)", file=sys.stderr, flush=True)


class CompiledUCTSearch(UCTSearch):
    """:class:`~qcp_agents.uct.UCTSearch` with the team search compiled where the game, the team
    policy and the rule allow it (see the module docstring), and the Python search elsewhere:
    the same results either way."""

    def __init__(self, model, config, rule, evaluator=None) -> None:
        super().__init__(model, config, rule, evaluator)
        self._custom_evaluator = evaluator is not None
        self._visited = None  # the visited-state set the compiled searches fill, one at a time
        self._tree = self._tree_shape = None  # the trees, reused by the searches
        self._tree_ref = None  # the same trees by reference, as _run takes them (by_reference)
        self._types: dict = {}  # argument name -> (the argument, its numba type): see _call
        self._array_types: dict = {}  # an array's dtype, dimensions and flags -> its numba type
        self._entries: dict = {}  # the ids of a function and its argument types -> its compiled entry point
        self._game = game_of(model) if evaluator is None else None
        self._q_source = None  # the policy's exported kernel the cached Q-hat values came from
        self._q_ref = None  # the same by reference, as _run takes it (by_reference)
        self._cache = self._cache_ref = None  # the caches, and the same by reference (by_reference)
        self._cache_shapes = None
        self._lock = threading.Lock()  # the cache is shared by the calls: one at a time writes it

    # ------------------------------------------------------------ what compiles
    def _policy_kernel(self, policy):
        """The team policy's exported kernel (:meth:`QPolicy.compiled_kernel`) with this search's
        caches for it, or None: the policy's game must be this search's."""
        export = getattr(policy, "compiled_kernel", None)
        if export is None or not _same_game(policy.game, self.model):
            return None
        q = export()
        if q is None:
            return None
        if q is self._q_source:
            return q
        self._q_source = q
        self._q_ref = by_reference(q)
        n, A, F, D, E = policy.n_agents, policy.n_actions, policy.n_features, q.view_dim, q.row_width()
        shapes = (F, n, A, D, E, 1 if q.afterstate else A, 1 if q.afterstate else A)
        if self._cache is not None and self._cache_shapes == shapes:  # new networks: empty the caches
            self._cache.clear()
        else:
            self._cache_shapes = shapes
            self._cache = Cache.empty(*shapes)
            self._cache_ref = by_reference(self._cache)
        return q

    def compiles(self, policy, iteration: int = 1) -> bool:
        """Whether :meth:`run_team` runs compiled for this policy."""
        return self.why_python(policy, iteration) is None

    def why_python(self, policy, iteration: int = 1) -> str | None:
        """Why :meth:`run_team` runs the Python search for this policy (a phrase), or None: it
        runs compiled."""
        if self._game is None:
            if self._custom_evaluator:
                return "the search has a leaf evaluator of its own"
            return f"the game {type(self.model).__name__} has no compiled kernel (Scenario.compiled_kernel)"
        if self.rule.compiled(iteration) is None:
            return f"the expansion rule {type(self.rule).__name__} has no compiled form (ExpansionRule.compiled)"
        with self._lock:
            if self._policy_kernel(policy) is None:
                return (f"the team policy {type(policy).__name__}'s Q-hat has no compiled kernel "
                        f"(QPolicy.compiled_kernel)")
        return None

    def backend(self, policy, iteration: int = 1) -> str:
        """``"compiled"`` or ``"python"``: the search :meth:`run_team` runs for this policy."""
        return "python" if self.why_python(policy, iteration) else "compiled"

    # ------------------------------------------------------------ the search
    def run_team(self, root_state, policy, rng, iteration=1, agents=None):
        rule = self.rule.compiled(iteration) if self._game is not None else None
        with self._lock:  # the exported networks and their caches are shared by the calls
            q = self._policy_kernel(policy) if rule is not None else None
            if q is not None:
                return self._run_compiled(root_state, policy, rng, rule, q, agents)
        return super().run_team(root_state, policy, rng, iteration, agents)

    def _run_compiled(self, root_state, policy, rng, rule, q, agents):
        cfg = self.config
        root_state = np.ascontiguousarray(root_state, dtype=np.float64)
        agents = np.array(range(policy.n_agents) if agents is None else agents, dtype=np.int64)
        T, A, n, S = len(agents), policy.n_actions, policy.n_agents, root_state.shape[0]
        N = 1 + cfg.n_simulations * (A + cfg.horizon + 1)
        if self._visited is None or self._visited.n_features != policy.n_features:
            self._visited = Visited.empty(policy.n_features)  # grown by the searches, reused (under the lock)
        shape = (T, N, S, policy.n_features, A, n)
        if self._tree is None or self._tree_shape != shape or self._tree.visited is not self._visited:
            # kept for the next searches (under the lock), emptied by the search: allocated and typed once
            self._tree = Tree.empty(self._game, T, N, S, policy.n_features, A, n, self._visited)
            self._tree_ref = by_reference(self._tree)
            self._tree_shape = shape
        tree = self._tree
        settings = Settings(float(cfg.n_simulations), float(cfg.horizon), float(cfg.n_rollouts),
                            float(cfg.rollout_length), float(cfg.exploration), float(cfg.gamma), float(cfg.epsilon),
                            cfg.rollout_tail == "value")
        args = (self._tree_ref, self._q_ref, self._cache_ref, rng, rule, settings, agents, root_state, self.config.samples == "tree")
        _announce(type(self.model).__name__, (type(self._game.params), type(q), q.afterstate), args)
        *edges, self._visited.rows = self._call(_run, args, ("tree", "q", "cache", "rng", "rule", "settings", None, None,
                                                             None))  # the visited rows: perhaps grown
        visited = self._visited.keys_by_tree(T)
        return [self._result(tree, t, edges, visited[t]) for t in range(T)]

    def _call(self, function, args, held):
        """``function(*args)`` through its compiled entry point for these arguments' types, the types
        of the long-lived ones (``held``: the trees, the kernels, the caches) computed once: numba's
        dispatcher types every argument on every call, and typing the trees' and kernels' named
        tuples of arrays cost a quarter of a millisecond a call. A signature not yet compiled goes
        through the dispatcher (which compiles or loads it)."""
        if not hasattr(function, "overloads"):  # not numba's (no numba)
            return function(*args)
        types = []
        for arg, name in zip(args, held):
            if name is None:
                if type(arg) is np.ndarray:  # numba types an array by these alone; typeof_pyval costs ~10 us
                    flags = arg.flags
                    name = (arg.dtype, arg.ndim, flags.c_contiguous, flags.f_contiguous, flags.writeable,
                            flags.aligned)
                    known = self._array_types.get(name)
                    if known is None:
                        known = self._array_types[name] = function.typeof_pyval(arg)
                    types.append(known)
                else:
                    types.append(function.typeof_pyval(arg))
                continue
            known = self._types.get(name)
            if known is None or not _same_object(known[0], arg):
                known = (arg, function.typeof_pyval(arg))
                self._types[name] = known
            types.append(known[1])
        key = (id(function), *map(id, types))  # numba's types are interned: hashing them walks them
        entry = self._entries.get(key)
        if entry is None:
            compiled = function.overloads.get(tuple(types))
            if compiled is None:
                return function(*args)
            entry = self._entries[key] = (function, tuple(types), compiled.entry_point)  # holds what the ids name
        return entry[2](*args)

    # ------------------------------------------------------------ results, as UCTSearch gives them
    def _result(self, tree, t, edges, visited_keys) -> SearchResult:
        features, rewards, terminal = tree.features[t], tree.rewards[t], tree.terminal[t]
        all_rows, all_values, offsets, best = edges
        T = len(best)

        def part(whole: bool) -> tuple[list[Edge], list[int]]:
            """The edges of the pv (or the whole tree) and whether each is on the pv: the
            conversions done by numpy for all edges at once (copies: the trees are reused)."""
            lo, hi = offsets[T * whole + t], offsets[T * whole + t + 1]
            rows = all_rows[lo:hi]
            nodes, actions, children = rows[:, 0], rows[:, 1].tolist(), rows[:, 2]
            edges = list(map(Edge, features[nodes], actions, rewards[children].tolist(), features[children],
                             terminal[children].tolist(), all_values[lo:hi].tolist()))
            return edges, rows[:, 3].tolist()

        samples, on_pv = part(self.config.samples == "tree")
        pv = [edge for edge, on in zip(samples, on_pv) if on]
        if self.config.samples == "tree":  # the principal variation apart
            edges, on_pv = part(False)
            pv = [edge for edge, on in zip(edges, on_pv) if on]
        n_adm, counts, prior = int(tree.n_admissible[t, 0]), tree.counts[t, 0].copy(), tree.prior[t, 0].copy()
        root_values = (1.0 * prior + tree.sums[t, 0]) / np.maximum(1.0 + counts, 1e-12)
        summary = RootSummary(tree.admissible[t, 0, :n_adm].copy(), prior, counts, root_values, tree.greedy[t, 0].copy())
        n_succ = int(tree.n_successors[t])
        return SearchResult(pv, samples, n_succ, _row_bytes(tree.successor_keys[t, :n_succ]),
                            int(tree.simulator_steps[t]), int(tree.expansions[t]),
                            int(best[t]), summary, visited_keys)


def _same_object(known, arg) -> bool:
    """Whether ``arg`` has ``known``'s numba type for sure: it is ``known``, or a tuple of the same
    class whose items are the same scalars of the same types (a rule's or settings' values)."""
    if known is arg:
        return True
    if type(known) is not type(arg) or not isinstance(arg, tuple) or len(known) != len(arg):
        return False
    return all(type(a) is type(b) and isinstance(a, (bool, int, float)) and a == b for a, b in zip(known, arg))


def _same_game(a, b) -> bool:
    """Whether the policy's game (its afterstates and views) is the search's, as the kernels see them."""
    if a is b:
        return True
    ka, kb = (g.compiled_kernel() if g is not None else None for g in (a, b))
    if ka is None or kb is None or ka[1:] != kb[1:] or type(ka.params) is not type(kb.params):
        return False
    return all(np.array_equal(x, y) for x, y in zip(ka.params, kb.params))
