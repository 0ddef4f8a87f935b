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

What compiles (anything else runs the Python search, with the same results):

* games that give a kernel description (:func:`game_kernel`): CoopNav, DoorPassing and
  YoubotHandover;
* the team policy ``MlpPolicy`` with ``action_variance="gap"`` (with or without a
  ``support_radius``, whose test walks scikit-learn's own KD-tree arrays), every agent's network
  either unfitted (``Q-hat = 0``) or fitted with samples of every output;
* the four expansion rules of :mod:`qcp_agents.expansion` and the roll-out evaluator.

numba caches the compiled search on disk (``__pycache__``) and checks only this file's time
stamp: after editing a game's kernel or ``q_functions/kernels.py`` in a checkout, touch this
file (or clear ``__pycache__``) so that the search is compiled again with the new code.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from qcp_agents.expansion import AllActions, EpsilonGreedySearch, OneRandomAction, QCPAdmissible
from qcp_agents.q_functions import MLPQFunction
from qcp_agents.q_functions.kernels import ensemble_stats, mlp_members
from qcp_agents.uct import Edge, RootSummary, SearchResult, UCTSearch
from qcp_envs.kernels import njit
from qcp_envs.scenarios import _youbot_kernel, coop_nav, door_passing, youbot_handover

#: game kernels the compiled search dispatches to (one branch each in :func:`_dynamics`)
COOP_NAV, DOOR_PASSING, YOUBOT_HANDOVER = 0, 1, 2
#: expansion rules (one branch each in :func:`_admissible` / :func:`_select`)
RULE_ALL, RULE_RANDOM, RULE_QCP, RULE_TD = 0, 1, 2, 3
#: slots of the compiled search's caches of Q-hat, by state and by input row, kept between
#: searches until a refit (each is emptied when half full)
CACHE_SIZE = 1 << 15


# ---------------------------------------------------------------------------------------- game
def game_kernel(model):
    """The compiled search's description of ``model``: ``(kind, n_actions, idle action (-1: none),
    slip probability, state resolution, scalars, and the game's tables: two float, one int and one
    bool array)``, or None when the game has no compiled dynamics."""
    f0, i0, b0 = np.zeros((1, 1)), np.zeros((1, 1), dtype=np.int64), np.zeros((1, 1), dtype=np.bool_)
    head = (int(model.n_actions), -1 if model.idle_action is None else int(model.idle_action), float(model.slip_prob),
            np.ascontiguousarray(model.state_resolution, dtype=np.float64))
    if type(model) is coop_nav.CoopNavScenario and coop_nav._compiled_step is not None:
        scalars = np.array([float(model.grid_size), model.distance_scale * model.n_agents,
                            model.collision_penalty / model.n_agents])
        return (COOP_NAV, *head, scalars, coop_nav.MOVES, f0, i0, b0)
    if type(model) is door_passing.DoorPassingScenario and door_passing._compiled_step is not None:
        return (DOOR_PASSING, *head, np.array(model._constants(), dtype=np.float64),
                np.ascontiguousarray(model.clearance), f0, door_passing.MOVES, model.free)
    if type(model) is youbot_handover.YoubotHandoverScenario and _youbot_kernel.dynamics.compiled:
        tolerance = math.inf if model.success_base_tolerance is None else model.success_base_tolerance
        scalars = np.array([model.arena_half_size, model.max_joint_step, model.base_weight, model.ee_weight,
                            model.desired_base_distance, model.base_scale, model.ee_scale, model.handover_distance,
                            tolerance], dtype=np.float64)
        return (YOUBOT_HANDOVER, *head, scalars, np.ascontiguousarray(model._base_dirs),
                np.ascontiguousarray(model._arm_dirs), i0, b0)
    return None


@njit
def _dynamics(game, states, actions, out, reward, success):
    kind, c, f2a, f2b, i2, b2 = game[0], game[5], game[6], game[7], game[8], game[9]
    if kind == COOP_NAV:
        coop_nav._step_kernel(states, actions, f2a, c[0], c[1], c[2], out, reward, success)
    elif kind == DOOR_PASSING:
        door_passing._step_kernel(states, actions, i2, b2, f2a, c[0], c[1], c[2], c[3], c[4], out, reward, success)
    else:
        _youbot_kernel.dynamics(states, actions, f2a, f2b, c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8],
                                out, reward, success)


@njit
def _features(game, states):
    """The game's ``features`` of a batch of states (the lattice games' are their states)."""
    if game[0] == YOUBOT_HANDOVER:
        out = np.empty((states.shape[0], 5))
        _youbot_kernel.features(states, out)
        return out
    return states.copy()


@njit
def _view(game, features, agent, out):
    """The game's ``agent_view`` of one feature row into ``out``."""
    kind = game[0]
    base = 4 * agent
    if kind == YOUBOT_HANDOVER:
        out[:] = features
    elif kind == COOP_NAV:
        out[0] = features[base + 2] - features[base]
        out[1] = features[base + 3] - features[base + 1]
    else:
        other = 4 * (1 - agent)
        out[0] = features[base + 2] - features[base]
        out[1] = features[base + 3] - features[base + 1]
        out[2] = features[base]
        out[3] = features[base + 1]
        out[4] = features[other] - features[base]
        out[5] = features[other + 1] - features[base + 1]


@njit
def _keys(game, features, out):
    resolution = game[4]
    for i in range(features.shape[0]):
        out[i] = np.int64(np.floor(features[i] / resolution[i] + 0.5))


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
    _replace_at_random(rng, joint, game[3], game[1])
    out = np.empty_like(states)
    reward = np.empty(states.shape[0])
    success = np.empty(states.shape[0], dtype=np.bool_)
    _dynamics(game, states, joint, out, reward, success)
    return out, _features(game, out), reward, success


# ---------------------------------------------------------------------------------------- Q-hat
@njit
def _hash(game, features):
    """FNV-1a over the state's cells (its keys), without an array of them."""
    resolution = game[4]
    h = np.uint64(1469598103934665603)
    for i in range(features.shape[0]):
        key = np.int64(np.floor(features[i] / resolution[i] + 0.5))
        h = (h ^ np.uint64(key & 0xFFFFFFFF)) * np.uint64(1099511628211)
    return h


@njit
def _row_hash(agent, row):
    h = np.uint64(1469598103934665603) ^ np.uint64(agent)
    for v in row:
        h = (h ^ np.uint64(np.int64(np.floor(v * 1024.0 + 0.5)) & 0xFFFFFFFF)) * np.uint64(1099511628211)
    return h


@njit
def _within_radius(q, tree, x):
    """Whether some input of the fitted-data KD-tree ``tree`` lies within ``support_radius`` of
    ``x`` (already scaled): a walk over scikit-learn's own tree arrays (exported by
    :meth:`CompiledUCTSearch._support_arrays`), whose distances it computes as the tree computes
    them, so ``not within`` is exactly ``tree.query(x)[0] > r``. A box is skipped only when it is
    clearly farther than ``r``; every point is then checked exactly."""
    radius, meta, points, order, nodes, low, high = q[13], q[15], q[16], q[17], q[18], q[19], q[20]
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


@njit
def _member_outputs(q, cache, agent, view):
    """The slot of the row cache holding agent ``agent``'s members' outputs (target units) for the
    input row ``view``: a game's views repeat across states (CoopNav-3's offsets to the targets
    take 49 values), and a row's outputs do not depend on the batch it is computed in."""
    weights, biases, n_members, s_mean, s_std, q_mean, q_std = q[5], q[6], q[7], q[8], q[9], q[10], q[11]
    rkeys, rused, rvals, rcount = cache[6], cache[7], cache[8], cache[9]
    capacity = rused.shape[0]
    D = view.shape[0]
    slot = np.int64(_row_hash(agent, view) & np.uint64(capacity - 1))
    while rused[slot]:
        same = rkeys[slot, 0] == agent
        for d in range(D):
            if rkeys[slot, d + 1] != view[d]:
                same = False
                break
        if same:
            return slot
        slot = (slot + 1) & (capacity - 1)
    if rcount[0] + 1 > capacity // 2:
        rused[:] = False
        rcount[0] = 0
        slot = np.int64(_row_hash(agent, view) & np.uint64(capacity - 1))
    rused[slot] = True
    rcount[0] += 1
    rkeys[slot, 0] = agent
    rkeys[slot, 1:] = view
    x = np.empty((1, D), dtype=np.float32)
    for d in range(D):
        x[0, d] = np.float32((view[d] - s_mean[agent, d]) / s_std[agent, d])
    outputs = rvals.shape[2]
    out = np.empty((n_members, 1, outputs), dtype=np.float32)
    mlp_members(weights, biases, agent * n_members, x, out)
    for e in range(n_members):
        for k in range(outputs):
            rvals[slot, e, k] = q_mean[agent] + q_std[agent] * np.float64(out[e, 0, k])
    far = cache[10]
    if q[12][agent]:  # support_radius: which of the row's groups (one, or one per action) lack data near it
        groups = far.shape[1]
        scaled = np.empty(D)
        for d in range(D):
            scaled[d] = view[d] / q[14][agent, d]
        for group in range(groups):
            far[slot, group] = not _within_radius(q, agent * groups + group, scaled)
    return slot


@njit
def _team_q(game, q, cache, features, with_variance):
    """The cache slot holding every agent's ``Q-hat(s, .)`` mean and variance at ``features``
    (computed on a miss as :meth:`QPolicy._predict_team` computes it)."""
    fitted, prior_var, min_var, afterstate, view_dim, n_members = q[0], q[1], q[2], q[3], q[4], q[7]
    keys, used, means, variances, has_var, count, rvals = cache[0], cache[1], cache[2], cache[3], cache[4], cache[5], cache[8]
    n_agents, n_actions = means.shape[1], means.shape[2]
    capacity = used.shape[0]
    slot = np.int64(_hash(game, features) & np.uint64(capacity - 1))
    while used[slot]:
        same = True
        for i in range(features.shape[0]):
            if keys[slot, i] != features[i]:
                same = False
                break
        if same:
            if has_var[slot] or not with_variance:
                return slot
            break
        slot = (slot + 1) & (capacity - 1)
    if not used[slot]:
        if count[0] + 1 > capacity // 2:  # full: start again, as the policy's cache does
            used[:] = False
            count[0] = 0
            slot = np.int64(_hash(game, features) & np.uint64(capacity - 1))
        used[slot] = True
        count[0] += 1
        keys[slot] = features
    has_var[slot] = with_variance
    rows = n_actions if afterstate else 1
    outputs = 1 if afterstate else n_actions
    states = np.empty((rows, features.shape[0]))
    for r in range(rows):
        states[r] = features
    members = np.empty((n_members, 1, n_actions))
    mean = np.empty((1, n_actions))
    var = np.empty((1, n_actions))
    view = np.empty(view_dim)
    after = states
    far = cache[10]
    unsupported = np.zeros(n_actions, dtype=np.bool_)
    for j in range(n_agents):
        if not fitted[j]:
            means[slot, j] = 0.0
            variances[slot, j] = prior_var[j]
            continue
        if afterstate:  # every action of agent j, teammates idle, no slip
            joint = np.full((rows, n_agents), game[2], dtype=np.int64)
            for a in range(n_actions):
                joint[a, j] = a
            after = np.empty_like(states)
            reward = np.empty(rows)
            success = np.empty(rows, dtype=np.bool_)
            _dynamics(game, states, joint, after, reward, success)
        for r in range(rows):
            _view(game, after[r], j, view)
            row = _member_outputs(q, cache, j, view)
            for e in range(n_members):
                for k in range(outputs):
                    members[e, 0, r * outputs + k] = rvals[row, e, k]
            # copied now, as the outputs are: a later row may empty the row cache and take this slot
            for k in range(far.shape[1]):
                unsupported[r + k] = far[row, k]
        ensemble_stats(members, min_var[j], with_variance, mean, var)
        if with_variance and q[12][j]:  # no data near an action's input: infinite variance (admitted)
            for a in range(n_actions):
                if unsupported[a]:
                    var[0, a] = np.inf
        means[slot, j] = mean[0]
        if with_variance:
            variances[slot, j] = var[0]
    return slot


@njit
def _greedy(means, slot, agent):
    row = means[slot, agent]
    g = 0
    for k in range(1, row.shape[0]):
        if row[k] > row[g]:
            g = k
    return g


# ---------------------------------------------------------------------------------------- roll-outs
@njit
def _rollouts(game, q, cache, rng, states, agents, settings):
    """:class:`~qcp_agents.evaluators.RolloutEvaluator`: the value of each state for its agent and
    the model steps each valuation took."""
    n_rollouts, length, gamma, epsilon, tail_value = settings[2], settings[3], settings[5], settings[6], settings[7]
    means = cache[2]
    n_agents, n_actions = means.shape[1], means.shape[2]
    m = np.int64(n_rollouts)
    scale = 1.0 / (1.0 - gamma)
    K = states.shape[0]
    if K == 0:
        return np.zeros(0), np.zeros(0, dtype=np.int64)
    R = K * m
    cur = np.empty((R, states.shape[1]))
    for r in range(R):
        cur[r] = states[r // m]
    feats = _features(game, cur)
    total = np.zeros(R)
    steps = np.zeros(R, dtype=np.int64)
    alive = np.arange(R)
    n_alive = R
    discount = 1.0
    for _ in range(np.int64(length)):
        joint = np.empty((n_alive, n_agents), dtype=np.int64)
        for i in range(n_alive):
            slot = _team_q(game, q, cache, feats[i], False)
            for j in range(n_agents):
                joint[i, j] = _greedy(means, slot, j)
        _replace_at_random(rng, joint, epsilon, n_actions)
        nxt, nxt_feats, reward, success = _step(game, rng, cur[:n_alive], joint)
        going = 0
        for i in range(n_alive):
            row = alive[i]
            steps[row] += 1
            total[row] += discount * (reward[i] * scale if success[i] else reward[i])
        discount *= gamma
        for i in range(n_alive):
            if not success[i]:
                alive[going] = alive[i]
                cur[going] = nxt[i]
                feats[going] = nxt_feats[i]
                going += 1
        n_alive = going
        if n_alive == 0:
            break
    if tail_value and n_alive > 0:  # cut by the cap: the learned value of the rest
        for i in range(n_alive):
            slot = _team_q(game, q, cache, feats[i], False)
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
    prior, counts, sums = tree[10], tree[12], tree[13]
    for a in range(out.shape[0]):
        out[a] = (1.0 * prior[t, node, a] + sums[t, node, a]) / max(1.0 + counts[t, node, a], 1e-12)


@njit
def _select(tree, t, node, rng, rule, exploration):
    """:meth:`ExpansionRule.select` (Eq. 8; ties to the higher Q-hat, then at random) or
    TD-search's epsilon-greedy choice."""
    adm, n_adm, prior, counts = tree[8], tree[9], tree[10], tree[12]
    n_actions = prior.shape[2]
    values = np.empty(n_actions)
    _values(tree, t, node, values)
    k = n_adm[t, node]
    best = np.empty(k, dtype=np.int64)
    n_best = 0
    if rule[0] == RULE_TD:
        if rng.random() < rule[6]:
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


@njit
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
    var = np.maximum(variance, 0.0)
    if delta_variance:
        delta = var.copy()
    else:
        delta = np.abs(rng.standard_normal(n)) * np.sqrt(var)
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
def _new_node(tree, t, state, features, key, reward, terminal, depth):
    i = tree[19][t]
    tree[19][t] += 1
    tree[0][t, i] = state
    tree[1][t, i] = features
    tree[2][t, i] = key
    tree[3][t, i] = reward
    tree[4][t, i] = terminal
    tree[5][t, i] = depth
    tree[6][t, i] = 0
    tree[7][t, i] = False
    tree[16][t, i] = -1
    tree[18][t, i] = 0
    return i


@njit
def _add_child(tree, t, node, action, child):
    first_child, last_child, next_sibling, order, n_order = tree[14], tree[15], tree[16], tree[17], tree[18]
    if first_child[t, node, action] < 0:
        first_child[t, node, action] = child
        order[t, node, n_order[t, node]] = action
        n_order[t, node] += 1
    else:
        next_sibling[t, last_child[t, node, action]] = child
    last_child[t, node, action] = child


@njit
def _find_outcome(tree, t, node, action, key):
    keys, first_child, next_sibling = tree[2], tree[14], tree[16]
    c = first_child[t, node, action]
    while c >= 0:
        same = True
        for d in range(key.shape[0]):
            if keys[t, c, d] != key[d]:
                same = False
                break
        if same:
            return c
        c = next_sibling[t, c]
    return -1


@njit
def _count_successor(tree, t, node, key):
    """Count ``key`` as a successor of ``node`` unless one of its children has it already."""
    order, n_order, succ_keys, n_succ = tree[17], tree[18], tree[20], tree[21]
    for i in range(n_order[t, node]):
        if _find_outcome(tree, t, node, order[t, node, i], key) >= 0:
            return
    succ_keys[t, n_succ[t]] = key
    n_succ[t] += 1


@njit
def _joint_rows(tree, nodes, agents, actions):
    """The joint actions of a batch: each node's teammates greedy, the searching agent's as given."""
    greedy = tree[11]
    n_agents = greedy.shape[2]
    joint = np.empty((nodes.shape[0], n_agents), dtype=np.int64)
    states = np.empty((nodes.shape[0], tree[0].shape[2]))
    for i in range(nodes.shape[0]):
        t, node = nodes[i, 0], nodes[i, 1]
        joint[i] = greedy[t, node]
        joint[i, agents[t]] = actions[i]
        states[i] = tree[0][t, node]
    return states, joint


@njit
def _expand(tree, q, cache, rng, rule, settings, agents, expand, n_expand, horizon, n_horizon, leaf):
    """:meth:`UCTSearch._expand` of the trees in ``expand[:n_expand]`` at their current node, with
    the valuation of the horizon leaves in one batch; the values go to ``leaf``."""
    game = tree[24]
    cur = tree[23]
    adm, n_adm, prior, greedy, counts, sums, expanded = tree[8], tree[9], tree[10], tree[11], tree[12], tree[13], tree[7]
    means, variances = cache[2], cache[3]
    n_actions = prior.shape[2]
    gamma = settings[5]
    scale = 1.0 / (1.0 - gamma)
    generated = np.empty((n_expand, n_actions), dtype=np.int64)
    n_generated = np.empty(n_expand, dtype=np.int64)
    variance = np.empty((n_expand, n_actions))  # the searching agent's, kept: a later lookup may empty the cache
    for i in range(n_expand):  # Q-hat of every node first, as the Python search asks it in one batch
        t = expand[i]
        node = cur[t]
        slot = _team_q(game, q, cache, tree[1][t, node], True)
        variance[i] = variances[slot, agents[t]]
        for j in range(greedy.shape[2]):
            greedy[t, node, j] = _greedy(means, slot, j)
        prior[t, node] = means[slot, agents[t]]
        counts[t, node] = 0.0
        sums[t, node] = 0.0
    for i in range(n_expand):
        t = expand[i]
        node = cur[t]
        n_adm[t, node] = _admissible(rule, rng, prior[t, node], variance[i], adm[t, node])
    for i in range(n_expand):
        t = expand[i]
        node = cur[t]
        if rule[0] == RULE_TD:  # only what the selection picks is generated
            generated[i, 0] = _select(tree, t, node, rng, rule, settings[4])
            n_generated[i] = 1
        else:
            n_generated[i] = n_adm[t, node]
            generated[i, :n_adm[t, node]] = adm[t, node, :n_adm[t, node]]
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
    alive = np.empty(n_alive, dtype=np.int64)
    k = 0
    for r in range(rows):
        if not success[r]:
            alive[k] = r
            value_states[k] = nxt[r]
            value_agents[k] = agents[at[r, 0]]
            k += 1
    for i in range(n_horizon):
        t = horizon[i]
        value_states[n_alive + i] = tree[0][t, cur[t]]
        value_agents[n_alive + i] = agents[t]
    values, steps = _rollouts(game, q, cache, rng, value_states, value_agents, settings)
    tree_steps = tree[22]
    for k in range(n_alive + n_horizon):
        owner = at[alive[k], 0] if k < n_alive else horizon[k - n_alive]
        tree_steps[owner] += steps[k]
    for k in range(n_alive):
        returns[alive[k]] += gamma * values[k]
    key = np.empty(tree[2].shape[2], dtype=np.int64)
    node_values = np.empty(n_actions)
    r = 0
    for i in range(n_expand):
        t = expand[i]
        node = cur[t]
        tree_steps[t] += n_generated[i]
        tree[25][t] += 1  # expansions
        for g in range(n_generated[i]):
            a = generated[i, g]
            _keys(game, nxt_feats[r], key)
            _count_successor(tree, t, node, key)
            child = _new_node(tree, t, nxt[r], nxt_feats[r], key, reward[r], success[r], tree[5][t, node] + 1)
            tree[6][t, child] = 1
            _add_child(tree, t, node, a, child)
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


@njit
def _outcomes(tree, rng, agents, going, n_going, actions):
    """:meth:`UCTSearch._outcomes`: draw each selected action's outcome again; a new outcome is a
    new child. Returns the children."""
    game = tree[24]
    cur = tree[23]
    at = np.empty((n_going, 2), dtype=np.int64)
    for i in range(n_going):
        at[i, 0], at[i, 1] = going[i], cur[going[i]]
    states, joint = _joint_rows(tree, at, agents, actions)
    nxt, nxt_feats, reward, success = _step(game, rng, states, joint)
    key = np.empty(tree[2].shape[2], dtype=np.int64)
    children = np.empty(n_going, dtype=np.int64)
    for i in range(n_going):
        t, node = at[i, 0], at[i, 1]
        tree[22][t] += 1
        _keys(game, nxt_feats[i], key)
        child = _find_outcome(tree, t, node, actions[i], key)
        if child < 0:
            _count_successor(tree, t, node, key)
            child = _new_node(tree, t, nxt[i], nxt_feats[i], key, reward[i], success[i], tree[5][t, node] + 1)
            _add_child(tree, t, node, actions[i], child)
        children[i] = child
    return children


@njit
def _search(tree, q, cache, rng, rule, settings, agents):
    """Every tree's simulations in lockstep: :meth:`UCTSearch._simulate`, ``settings[0]`` times."""
    n_simulations, horizon_depth, exploration, gamma = np.int64(settings[0]), settings[1], settings[4], settings[5]
    T = agents.shape[0]
    scale = 1.0 / (1.0 - gamma)
    rewards, terminals, depths, visits, expanded, counts, sums, cur = (tree[3], tree[4], tree[5], tree[6], tree[7],
                                                                        tree[12], tree[13], tree[23])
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
            if n_expand > 0:
                _expand(tree, q, cache, rng, rule, settings, agents, expand, n_expand, horizon, n_horizon, leaf)
            else:
                states = np.empty((n_horizon, tree[0].shape[2]))
                value_agents = np.empty(n_horizon, dtype=np.int64)
                for i in range(n_horizon):
                    states[i] = tree[0][horizon[i], cur[horizon[i]]]
                    value_agents[i] = agents[horizon[i]]
                values, steps = _rollouts(tree[24], q, cache, rng, states, value_agents, settings)
                for i in range(n_horizon):
                    tree[22][horizon[i]] += steps[i]
                    leaf[horizon[i]] = values[i]
        for t in range(T):
            ret = leaf[t]
            for p in range(path_len[t] - 1, -1, -1):
                parent, action = path_node[t, p], path_action[t, p]
                child = path_node[t, p + 1] if p + 1 < path_len[t] else cur[t]
                ret = rewards[t, child] + gamma * ret
                counts[t, parent, action] += 1.0
                sums[t, parent, action] += ret


@njit
def _run(tree, q, cache, rng, rule, settings, agents, root):
    features = _features(tree[24], root.reshape(1, -1))[0]
    key = np.empty(features.shape[0], dtype=np.int64)
    _keys(tree[24], features, key)
    for t in range(agents.shape[0]):
        _new_node(tree, t, root, features, key, 0.0, False, 0)
    _search(tree, q, cache, rng, rule, settings, agents)


@njit
def _best_action(tree, t, node):
    """:meth:`UCTSearch._best_action`: the most visited admissible action (ties: the higher
    value, then the lower index)."""
    adm, n_adm, counts = tree[8], tree[9], tree[12]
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
    first_child, next_sibling, visits = tree[14], tree[16], tree[6]
    best = first_child[t, node, action]
    c = next_sibling[t, best]
    while c >= 0:
        if visits[t, c] > visits[t, best]:
            best = c
        c = next_sibling[t, c]
    return best


@njit
def _edges(tree, t, whole_tree):
    """The edges :meth:`UCTSearch._principal_variation` (or, with ``whole_tree``,
    :meth:`UCTSearch._tree_edges`) returns, in its order: rows of (node, action, child,
    on the principal variation) and each edge's value."""
    terminal, expanded, adm, n_adm, first_child, next_sibling, order, n_order = (
        tree[4], tree[7], tree[8], tree[9], tree[14], tree[16], tree[17], tree[18])
    n_nodes = tree[19][t]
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


# ---------------------------------------------------------------------------------------- Python side
class CompiledUCTSearch(UCTSearch):
    """:class:`~qcp_agents.uct.UCTSearch` with the team search compiled where the game, the team
    policy and the rule allow it (see the module docstring), and the Python search elsewhere:
    the same results either way."""

    def __init__(self, model, config, rule, evaluator=None) -> None:
        super().__init__(model, config, rule, evaluator)
        self._game = game_kernel(model) if evaluator is None else None
        self._q_source = None  # the networks the cached Q-hat values came from
        self._q = None
        self._cache = None
        self._cache_shapes = None
        self._lock = threading.Lock()  # the cache is shared by the calls: one at a time writes it

    # ------------------------------------------------------------ what compiles
    def _rule_tuple(self, iteration: int):
        rule = self.rule
        if type(rule) is AllActions:
            return (RULE_ALL, 0.0, False, False, False, 0.0, 0.0)
        if type(rule) is OneRandomAction:
            return (RULE_RANDOM, 0.0, False, False, False, 0.0, 0.0)
        if type(rule) is EpsilonGreedySearch:
            return (RULE_TD, 0.0, False, False, False, 0.0, float(rule.epsilon))
        if type(rule) is QCPAdmissible:
            return (RULE_QCP, float(rule.threshold_multiplier(iteration)), rule.threshold == "range",
                    rule.delta == "variance", rule.random_admission == "each", float(rule.eps_admissible), 0.0)
        return None

    def _q_tuple(self, policy):
        """The team policy as the kernel reads it (exported once per refit), or None."""
        from qcp_agents.policies import MlpPolicy

        if (type(policy) is not MlpPolicy or policy.action_variance != "gap"
                or not _same_game(policy.game, self.model)):
            return None
        qs = policy.q_functions
        if any(type(q) is not MLPQFunction for q in qs):
            return None
        source = tuple((q._weights, q.n_samples_fitted, policy._support.get(j)) for j, q in enumerate(qs))
        if self._q_source is not None and all(a is b and m == n and u is v for (a, m, u), (b, n, v)
                                              in zip(source, self._q_source)):
            return self._q
        fitted = [q.n_samples_fitted > 0 for q in qs]
        if any(f and not q.samples_per_action_.all() for f, q in zip(fitted, qs)):
            return None
        D = policy._view(np.zeros((1, policy.n_features)), 0).shape[1]
        shapes = {tuple(W.shape for W, _ in q._weights) for q, f in zip(qs, fitted) if f}
        if len(shapes) > 1:
            return None
        E = qs[0].n_ensemble
        if shapes:
            template = next(q for q, f in zip(qs, fitted) if f)
            if template._weights[0][0].shape[0] != E:
                return None
            layers = [[(W, b) if f else (np.zeros_like(W), np.zeros_like(b)) for (W, b) in
                       (q._weights if f else template._weights)] for q, f in zip(qs, fitted)]
            weights = tuple(np.ascontiguousarray(np.concatenate([agent[i][0] for agent in layers]))
                            for i in range(len(template._weights)))
            biases = tuple(np.ascontiguousarray(np.concatenate([agent[i][1] for agent in layers]))
                           for i in range(len(template._weights)))
        else:  # nothing fitted yet: zero networks of the same shape (the kernel's types stay the same)
            sizes = (D, *qs[0].hidden, 1 if policy.inputs == "afterstate" else policy.n_actions)
            weights = tuple(np.zeros((len(qs) * E, i, o), dtype=np.float32) for i, o in zip(sizes[:-1], sizes[1:]))
            biases = tuple(np.zeros((len(qs) * E, 1, o), dtype=np.float32) for o in sizes[1:])
        s_mean = np.stack([q._scaling["s_mean"] if f else np.zeros(D) for q, f in zip(qs, fitted)]).astype(np.float64)
        s_std = np.stack([q._scaling["s_std"] if f else np.ones(D) for q, f in zip(qs, fitted)]).astype(np.float64)
        q_mean = np.array([q._scaling["q_mean"] if f else 0.0 for q, f in zip(qs, fitted)])
        q_std = np.array([q._scaling["q_std"] if f else 1.0 for q, f in zip(qs, fitted)])
        self._q = (np.array(fitted), np.array([q.prior_variance for q in qs], dtype=np.float64),
                   np.array([q.min_variance for q in qs], dtype=np.float64), policy.inputs == "afterstate", D,
                   weights, biases, E, np.ascontiguousarray(s_mean), np.ascontiguousarray(s_std), q_mean, q_std,
                   *self._support_arrays(policy, D))
        self._q_source = source
        n, A, F = policy.n_agents, policy.n_actions, policy.n_features
        outputs = 1 if policy.inputs == "afterstate" else A
        groups = A if policy.inputs == "state" else 1
        shapes = ((CACHE_SIZE, F), (CACHE_SIZE, n, A), (CACHE_SIZE, D + 1), (CACHE_SIZE, E, outputs),
                  (CACHE_SIZE, groups))
        if self._cache is not None and self._cache_shapes == shapes:  # new networks: empty the caches
            for used, count in ((self._cache[1], self._cache[5]), (self._cache[7], self._cache[9])):
                used[:] = False
                count[:] = 0
            return self._q
        self._cache_shapes = shapes
        self._cache = (np.zeros((CACHE_SIZE, F)), np.zeros(CACHE_SIZE, dtype=np.bool_), np.zeros((CACHE_SIZE, n, A)),
                       np.zeros((CACHE_SIZE, n, A)), np.zeros(CACHE_SIZE, dtype=np.bool_), np.zeros(1, dtype=np.int64),
                       np.zeros((CACHE_SIZE, D + 1)), np.zeros(CACHE_SIZE, dtype=np.bool_),
                       np.zeros((CACHE_SIZE, E, outputs)), np.zeros(1, dtype=np.int64),
                       np.zeros((CACHE_SIZE, groups), dtype=np.bool_))
        return self._q

    @staticmethod
    def _support_arrays(policy, D: int) -> tuple:
        """The policy's support test (``support_radius``) as the kernel reads it: per agent whether
        it applies and the inputs' scale, and every fitted-data KD-tree's own arrays, concatenated
        (``meta`` row ``agent * groups + group``: point offset, node offset, points; one group per
        action for state inputs, one for afterstates)."""
        n, groups = policy.n_agents, (policy.n_actions if policy.inputs == "state" else 1)
        active = np.zeros(n, dtype=np.bool_)
        scale = np.ones((n, D))
        meta = np.zeros((n * groups, 3), dtype=np.int64)
        points, order, nodes, low, high = [np.zeros((0, D))], [np.zeros(0, dtype=np.int64)], \
            [np.zeros((0, 3), dtype=np.int64)], [np.zeros((0, D))], [np.zeros((0, D))]
        n_points = n_nodes = 0
        for j in range(n):
            if policy.support_radius is None or j not in policy._support:
                continue
            active[j] = True
            scale[j], trees = policy._support[j]
            for g in range(groups):
                tree = trees.get(g if policy.inputs == "state" else None)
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
        radius = float(policy.support_radius) if policy.support_radius is not None else 0.0
        return (active, radius, np.ascontiguousarray(scale), meta, *(np.ascontiguousarray(np.concatenate(a))
                                                                     for a in (points, order, nodes, low, high)))

    def compiles(self, policy, iteration: int = 1) -> bool:
        """Whether :meth:`run_team` runs compiled for this policy."""
        if self._game is None or self._rule_tuple(iteration) is None:
            return False
        with self._lock:
            return self._q_tuple(policy) is not None

    # ------------------------------------------------------------ the search
    def run_team(self, root_state, policy, rng, iteration=1, agents=None):
        rule = self._rule_tuple(iteration) if self._game is not None else None
        with self._lock:  # the exported networks and their caches are shared by the calls
            q = self._q_tuple(policy) if rule is not None else None
            if q is not None:
                return self._run_compiled(root_state, policy, rng, rule, q, agents)
        return super().run_team(root_state, policy, rng, iteration, agents)

    def _run_compiled(self, root_state, policy, rng, rule, q, agents):
        cfg = self.config
        root_state = np.ascontiguousarray(root_state, dtype=np.float64)
        agents = np.array(range(policy.n_agents) if agents is None else agents, dtype=np.int64)
        T, A, n, S = len(agents), policy.n_actions, policy.n_agents, root_state.shape[0]
        F = policy.n_features
        N = 1 + cfg.n_simulations * (A + cfg.horizon + 1)
        tree = (np.empty((T, N, S)), np.empty((T, N, F)), np.empty((T, N, F), dtype=np.int64), np.empty((T, N)),
                np.empty((T, N), dtype=np.bool_), np.empty((T, N), dtype=np.int64), np.empty((T, N), dtype=np.int64),
                np.empty((T, N), dtype=np.bool_), np.empty((T, N, A), dtype=np.int64), np.zeros((T, N), dtype=np.int64),
                np.zeros((T, N, A)), np.zeros((T, N, n), dtype=np.int64), np.zeros((T, N, A)), np.zeros((T, N, A)),
                np.full((T, N, A), -1, dtype=np.int64), np.full((T, N, A), -1, dtype=np.int64),
                np.full((T, N), -1, dtype=np.int64), np.empty((T, N, A), dtype=np.int64),
                np.zeros((T, N), dtype=np.int64), np.zeros(T, dtype=np.int64), np.empty((T, N, F), dtype=np.int64),
                np.zeros(T, dtype=np.int64), np.zeros(T, dtype=np.int64), np.zeros(T, dtype=np.int64), self._game,
                np.zeros(T, dtype=np.int64))
        settings = (float(cfg.n_simulations), float(cfg.horizon), float(cfg.n_rollouts), float(cfg.rollout_length),
                    float(cfg.exploration), float(cfg.gamma), float(cfg.epsilon), cfg.rollout_tail == "value")
        _run(tree, q, self._cache, rng, rule, settings, agents, root_state)
        return [self._result(tree, t) for t in range(T)]

    # ------------------------------------------------------------ results, as UCTSearch gives them
    def _result(self, tree, t) -> SearchResult:
        features, rewards, terminal = tree[1][t], tree[3][t], tree[4][t]
        samples, pv = [], []
        rows, values = _edges(tree, t, self.config.samples == "tree")
        if len(rows):
            parents, children = features[rows[:, 0]], features[rows[:, 2]]  # copies: the tree is freed
            for i, (node, action, child, on_pv) in enumerate(rows.tolist()):
                edge = Edge(parents[i], action, float(rewards[child]), children[i], bool(terminal[child]),
                            float(values[i]))
                samples.append(edge)
                if on_pv:
                    pv.append(edge)
        if self.config.samples == "tree":  # the principal variation apart
            rows, values = _edges(tree, t, False)
            pv = [Edge(features[node].copy(), action, float(rewards[child]), features[child].copy(),
                       bool(terminal[child]), float(values[i]))
                  for i, (node, action, child, on_pv) in enumerate(rows.tolist()) if on_pv]
        n_adm, counts, prior = int(tree[9][t, 0]), tree[12][t, 0].copy(), tree[10][t, 0].copy()
        root_values = (1.0 * prior + tree[13][t, 0]) / np.maximum(1.0 + counts, 1e-12)
        summary = RootSummary(tree[8][t, 0, :n_adm].copy(), prior, counts, root_values, tree[11][t, 0].copy())
        n_succ = int(tree[21][t])
        keys = [row.tobytes() for row in tree[20][t, :n_succ]]
        return SearchResult(pv, samples, n_succ, keys, int(tree[22][t]), int(tree[25][t]),
                            int(_best_action(tree, t, 0)), summary)


def _same_game(a, b) -> bool:
    """Whether the policy's game (its afterstates) is the search's, as the kernel sees them."""
    if a is b:
        return True
    ka, kb = (game_kernel(g) if g is not None else None for g in (a, b))
    return ka is not None and kb is not None and all(np.array_equal(x, y) for x, y in zip(ka, kb))
