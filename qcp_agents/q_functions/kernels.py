"""The compiled arithmetic of an MLP ensemble's prediction, shared by :class:`MLPQFunction`, the
team policy and the compiled search (:mod:`qcp_agents.compiled_search`): one definition of the
numbers, so the Python search and the compiled one see bit-identical ``Q-hat`` values.

Each input row is computed on its own, in a fixed order (every sum runs over its terms in index
order, in float32 for the layers as the networks were trained), so a row's value does not depend
on the batch it came in, on the BLAS library or on the CPU.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from qcp_envs.kernels import njit


@njit
def mlp_members(weights, biases, first, xs, out):
    """``out[e, r]``: member ``first + e``'s output for input row ``xs[r]`` (standardised,
    float32), for ``e < out.shape[0]``. ``weights[l]`` is layer ``l``'s ``(members, in, out)``
    and ``biases[l]`` its ``(members, 1, out)``; ReLU between layers, none after the last."""
    n_layers = len(weights)
    width = xs.shape[1]
    for layer in range(n_layers):
        width = max(width, weights[layer].shape[2])
    cur = np.empty(width, dtype=np.float32)
    nxt = np.empty(width, dtype=np.float32)
    zero = np.float32(0.0)
    for e in range(out.shape[0]):
        m = first + e
        for r in range(xs.shape[0]):
            n_in = xs.shape[1]
            for i in range(n_in):
                cur[i] = xs[r, i]
            for layer in range(n_layers):
                W = weights[layer]
                n_out = W.shape[2]
                for j in range(n_out):
                    nxt[j] = zero
                for i in range(n_in):
                    h = cur[i]
                    for j in range(n_out):
                        nxt[j] += h * W[m, i, j]
                b = biases[layer]
                last = layer == n_layers - 1
                for j in range(n_out):
                    v = nxt[j] + b[m, 0, j]
                    cur[j] = v if last or v > zero else zero
                n_in = n_out
            for j in range(n_in):
                out[e, r, j] = cur[j]


@njit
def ensemble_stats(members, min_variance, with_variance, mean, var):
    """Mean over an ensemble's members ``(E, B, A)`` (target units) into ``mean`` ``(B, A)`` and,
    with ``with_variance``, the gap variance into ``var``: the variance across members of each
    action's value minus the greedy action's (the greedy action of the mean, ties to the lowest
    index), floored at ``min_variance``."""
    E, B, A = members.shape
    for b in range(B):
        for k in range(A):
            s = members[0, b, k]
            for e in range(1, E):
                s += members[e, b, k]
            mean[b, k] = s / E
        if not with_variance:
            continue
        g = 0
        for k in range(1, A):
            if mean[b, k] > mean[b, g]:
                g = k
        for k in range(A):
            s1 = 0.0
            s2 = 0.0
            for e in range(E):
                gap = members[e, b, k] - members[e, b, g]
                s1 += gap
                s2 += gap * gap
            spread = s2 / E - (s1 / E) * (s1 / E)
            var[b, k] = spread if spread > min_variance else min_variance


@njit
def train_members(weights, biases, inputs, codes, actions, targets, boot, draws, lr, beta1, beta2, eps,
                  weight_decay, loss):
    """Adam on every member of a batched MLP ensemble, in place: the training loop of
    :class:`MLPQFunction` in one call (forward, backward and Adam, no per-step framework work).

    Member ``m`` takes at step ``s`` the dataset rows ``boot[m, draws[s, m, :]]`` (its bootstrap's
    mini-batch, drawn by the caller). A row's input is ``inputs[codes[row]]``: equal input rows
    share one code, so each distinct input of a mini-batch is propagated once, and its output
    ``actions[row]`` receives the gradient of the rows' squared errors together (the mean squared
    error's gradient is linear in the rows: the same function as a pass over the ``B`` rows, summed
    in another order). ``loss[m]``: the last step's mean squared error, before its update.

    ``weights[l]`` ``(M, in, out)`` and ``biases[l]`` ``(M, 1, out)`` float32 as in
    :func:`mlp_members`; Adam as ``torch.optim.Adam`` (L2 ``weight_decay`` added to the gradient,
    bias-corrected moments, zero state at the call's start). The layers' products go to BLAS
    (``np.dot``, single-threaded at these sizes)."""
    n_layers = len(weights)
    M = boot.shape[0]
    steps, _, B = draws.shape
    A = weights[n_layers - 1].shape[2]
    f32 = np.float32
    zero = f32(0.0)
    acts = [np.zeros((B, inputs.shape[1]), dtype=f32)]     # each layer's input (post-ReLU), per distinct row
    for W in weights:
        acts.append(np.zeros((B, W.shape[2]), dtype=f32))
    deltas = [np.zeros((B, W.shape[2]), dtype=f32) for W in weights]
    count = np.zeros((B, A), dtype=f32)
    ysum = np.zeros((B, A), dtype=f32)
    slot = np.full(inputs.shape[0], -1, dtype=np.int64)
    touched = np.empty(B, dtype=np.int64)
    m_w = [np.zeros_like(W) for W in weights]       # Adam's moments
    v_w = [np.zeros_like(W) for W in weights]
    m_b = [np.zeros_like(b) for b in biases]
    v_b = [np.zeros_like(b) for b in biases]
    g_w = [np.zeros((W.shape[1], W.shape[2]), dtype=f32) for W in weights]
    g_b = [np.zeros(b.shape[2], dtype=f32) for b in biases]
    scale = f32(2.0 / B)
    one = f32(1.0)
    b1, b2, eps32, wd = f32(beta1), f32(beta2), f32(eps), f32(weight_decay)
    for s in range(steps):
        t = s + 1
        step_size = f32(lr / (1.0 - beta1 ** t))
        bc2_sqrt = f32(np.sqrt(1.0 - beta2 ** t))
        for m in range(M):
            # the mini-batch's distinct inputs, and per (input, action) the rows' count and target sum
            K = 0
            for r in range(B):
                row = boot[m, draws[s, m, r]]
                c = codes[row]
                if slot[c] < 0:
                    slot[c] = K
                    touched[K] = c
                    for a in range(A):
                        count[K, a] = zero
                        ysum[K, a] = zero
                    K += 1
                k = slot[c]
                count[k, actions[row]] += one
                ysum[k, actions[row]] += targets[row]
            x0 = acts[0]
            for k in range(K):
                for i in range(inputs.shape[1]):
                    x0[k, i] = inputs[touched[k], i]
            # forward
            for layer in range(n_layers):
                bm = biases[layer][m, 0]
                o = acts[layer + 1][:K]
                np.dot(acts[layer][:K], weights[layer][m], o)
                last = layer == n_layers - 1
                for k in range(K):
                    for j in range(o.shape[1]):
                        v = o[k, j] + bm[j]
                        o[k, j] = v if last or v > zero else zero
            out = acts[n_layers]
            if s == steps - 1:
                total = 0.0
                for r in range(B):
                    row = boot[m, draws[s, m, r]]
                    e = out[slot[codes[row]], actions[row]] - targets[row]
                    total += e * e
                loss[m] = total / B
            # the squared error's gradient at each distinct output
            d = deltas[n_layers - 1]
            for k in range(K):
                for a in range(A):
                    d[k, a] = scale * (count[k, a] * out[k, a] - ysum[k, a])
            # backward
            for layer in range(n_layers - 1, -1, -1):
                d = deltas[layer][:K]
                x = acts[layer][:K]
                np.dot(x.T, d, g_w[layer])
                gb = g_b[layer]
                for j in range(d.shape[1]):
                    gb[j] = zero
                for k in range(K):
                    for j in range(d.shape[1]):
                        gb[j] += d[k, j]
                if layer > 0:
                    p = deltas[layer - 1][:K]
                    np.dot(d, weights[layer][m].T, p)
                    for k in range(K):
                        for i in range(p.shape[1]):
                            if x[k, i] <= zero:
                                p[k, i] = zero
            # Adam
            for layer in range(n_layers):
                W = weights[layer][m]
                b = biases[layer][m, 0]
                mw, vw, mb, vb = m_w[layer][m], v_w[layer][m], m_b[layer][m, 0], v_b[layer][m, 0]
                gW = g_w[layer]
                gb = g_b[layer]
                for i in range(W.shape[0]):
                    for j in range(W.shape[1]):
                        g = gW[i, j] + wd * W[i, j]
                        mw[i, j] += (one - b1) * (g - mw[i, j])
                        vw[i, j] = b2 * vw[i, j] + (one - b2) * g * g
                        W[i, j] -= step_size * mw[i, j] / (np.sqrt(vw[i, j]) / bc2_sqrt + eps32)
                for j in range(b.shape[0]):
                    g = gb[j] + wd * b[j]
                    mb[j] += (one - b1) * (g - mb[j])
                    vb[j] = b2 * vb[j] + (one - b2) * g * g
                    b[j] -= step_size * mb[j] / (np.sqrt(vb[j]) / bc2_sqrt + eps32)
            for k in range(K):
                slot[touched[k]] = -1


class EnsembleKernel(NamedTuple):
    """A team policy's ``Q-hat`` as a compiled search computes it (``QPolicy.compiled_kernel``):
    every agent's MLP ensemble, stacked, with its standardisation, and the data-support test's
    KD-trees (``support_radius``) as scikit-learn's own arrays, concatenated. Agent ``j``'s members
    are rows ``j * n_members ...`` of each layer; an unfitted agent's are zeros (``Q-hat = 0``)."""

    fitted: np.ndarray  #: (n,) bool
    prior_variance: np.ndarray  #: (n,)
    min_variance: np.ndarray  #: (n,)
    afterstate: bool  #: the inputs are afterstates (one output), not states (one per action)
    view_dim: int  #: D, an agent's input width
    team_view: bool  #: the inputs are the team features (``view="team"``), not the game's agent view
    variance_free: bool  #: False: the variance is computed only when asked for (see GMRKernel)
    weights: tuple  #: layer l: (n * E, in, out) float32
    biases: tuple  #: layer l: (n * E, 1, out) float32
    n_members: int  #: E
    s_mean: np.ndarray  #: (n, D)
    s_std: np.ndarray  #: (n, D)
    q_mean: np.ndarray  #: (n,)
    q_std: np.ndarray  #: (n,)
    support_active: np.ndarray  #: (n,) bool: the agent has a support test
    support_radius: float
    support_scale: np.ndarray  #: (n, D)
    support_meta: np.ndarray  #: (n * groups, 3): point offset, node offset, points of a KD-tree
    support_points: np.ndarray
    support_order: np.ndarray
    support_nodes: np.ndarray  #: idx_start, idx_end, is_leaf
    support_low: np.ndarray
    support_high: np.ndarray

    def row_width(self) -> int:
        """The values a compiled search's row cache keeps of an input row, per output: each
        member's output (their mean and variance follow from them, :func:`ensemble_stats`)."""
        return self.n_members


@njit
def _row_hash(words, i):
    """The open-addressing hash of row ``i`` of ``words`` (a float array's words as unsigned
    integers), shared by :func:`row_codes` and :func:`encode_rows`: every word mixed into all
    bits, since a lattice's floats differ only in their high bits."""
    h = np.uint64(0x9E3779B97F4A7C15)
    for j in range(words.shape[1]):
        h = (h ^ np.uint64(words[i, j])) * np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(31)
    return h


@njit
def row_codes(bits, codes, first):
    """Equal rows of ``bits`` ``(N, W)`` (a float array's words viewed as unsigned integers, so
    rows are equal when their bytes are, as in ``np.unique`` over rows) get one code: ``codes[i]``
    is row ``i``'s, numbered in order of first appearance, and ``first[c]`` the first row with
    code ``c``. Returns the number of distinct rows. One pass of :func:`encode_rows` from an empty
    table (a sort of the rows per refit cost a door run a fifth of its time)."""
    N, W = bits.shape
    size = 16
    while size < 2 * N:
        size *= 2
    n = encode_rows(np.empty((N, W), dtype=bits.dtype), 0, np.full(size, -1, dtype=np.int64), bits, codes)
    seen = 0
    for i in range(N):  # codes are numbered in order of first appearance
        if codes[i] == seen:
            first[seen] = i
            seen += 1
    return n


@njit
def gmr_into(WT, log_norm, var, K, KD, q_mean, xs, rows, out, slots):
    """GMR (Eqs. 4-7) of each input row ``xs[rows[m]]`` ``(F,)`` for every action ``g`` of the
    packed per-action tables (``WT`` ``(G, F + 1, C)``: ``[x, 1] @ WT[g]`` gives the half-whitened
    inputs and the centred component means, see ``GMRQFunction._pack``) into ``out[slot, 0, g]``
    (the mean) and ``out[slot, 1, g]`` (the variance), ``slot = slots[rows[m]]``. A row with a
    result that is not finite is computed again with its inputs' products clipped, as
    ``GMRQFunction._predict`` retries.

    Every sum in index order (``P``'s columns are summed side by side, each in the order constant
    row, then the inputs), each row on its own: its values do not depend on the batch it came in
    (the team policy and the compiled search compute the same bits). One call a batch, rows and
    tables indexed, not viewed: a call or a view is an atomic reference count of each array."""
    G, n_in, C = WT.shape
    din = KD // K
    P = np.empty(C)
    logp = np.empty(K)
    for m in range(rows.shape[0]):
        row = rows[m]
        slot = slots[row]
        clip = False
        g = 0
        while g < G:
            for c in range(C):
                P[c] = WT[g, n_in - 1, c]
            for i in range(n_in - 1):
                xi = xs[row, i]
                for c in range(C):
                    P[c] += xi * WT[g, i, c]
            if clip:
                for c in range(C):
                    P[c] = min(max(P[c], -1e150), 1e150)
            top = -np.inf
            for k in range(K):
                h = 0.0
                for d in range(din):
                    z = P[k * din + d]
                    h += z * z
                logp[k] = log_norm[g, k] - h
                top = max(top, logp[k])
            total = 0.0
            mean = 0.0
            spread = 0.0
            variance = 0.0
            for k in range(K):
                d = logp[k] - top
                beta = math.exp(d) if d > -750.0 else 0.0  # exp is 0.0 there too; its underflow path is slow
                mu = P[KD + k]
                total += beta
                mean += beta * mu
                spread += beta * mu * mu
                variance += beta * var[g, k]
            inv_total = 1.0 / total
            mean *= inv_total
            spread = spread * inv_total - mean * mean
            if spread < 0.0:
                spread = 0.0
            variance = variance * inv_total + spread
            if not clip and not math.isfinite(variance):  # the row again, from its first action, clipped
                clip = True
                g = 0
                continue
            out[slot, 0, g] = mean + q_mean
            out[slot, 1, g] = variance
            g += 1


@njit
def gmr_rows(WT, log_norm, var, K, KD, q_mean, xs, mean, variance):
    """:func:`gmr_into` of every row of ``xs`` ``(B, F)`` into ``mean`` and ``variance`` ``(B, G)``."""
    B, G = xs.shape[0], WT.shape[0]
    out = np.empty((B, 2, G))
    every = np.arange(B)
    gmr_into(WT, log_norm, var, K, KD, q_mean, xs, every, out, every)
    for b in range(B):
        for g in range(G):
            mean[b, g] = out[b, 0, g]
            variance[b, g] = out[b, 1, g]


class GMRKernel(NamedTuple):
    """A team policy's GMR ``Q-hat`` (per-action mixtures) as a compiled search computes it
    (``QPolicy.compiled_kernel``): every agent's packed tables, padded to the largest K (a padded
    component has weight 0 and changes no sum), and the data-support test as in
    :class:`EnsembleKernel`."""

    fitted: np.ndarray  #: (n,) bool
    prior_variance: np.ndarray  #: (n,)
    afterstate: bool
    view_dim: int
    team_view: bool  #: the inputs are the team features (``view="team"``), not the game's agent view
    #: True: a row's variance comes with its mean at no cost, so the search keeps it even when
    #: not asked for (without a support test), and a state first valued in a roll-out is not
    #: valued again when it is expanded
    variance_free: bool
    WT: np.ndarray  #: (n, G, D + 1, C)
    log_norm: np.ndarray  #: (n, G, K)
    var: np.ndarray  #: (n, G, K)
    K: int
    KD: int
    q_mean: np.ndarray  #: (n,)
    support_active: np.ndarray
    support_radius: float
    support_scale: np.ndarray
    support_meta: np.ndarray
    support_points: np.ndarray
    support_order: np.ndarray
    support_nodes: np.ndarray
    support_low: np.ndarray
    support_high: np.ndarray

    def row_width(self) -> int:
        """The values a compiled search's row cache keeps of an input row, per output: its mean
        and its variance."""
        return 2


@njit
def coded_moments(table, codes, mean, std):
    """``x.mean(axis=0)`` and ``x.std(axis=0)`` of ``x = table[codes]`` ``(N, D)`` without
    gathering ``x``, by numpy's own arithmetic for a C-contiguous ``x`` with ``D >= 2``: every
    column summed over the rows in row order from ``+0.0``, divided by ``N``; then the squares of
    ``x - mean``, summed the same way, divided by ``N``, square-rooted (numpy's ``_var``). Only
    for ``D >= 2``: a single column numpy sums pairwise."""
    N = codes.shape[0]
    D = table.shape[1]
    for j in range(D):
        mean[j] = 0.0
        std[j] = 0.0
    for i in range(N):
        c = codes[i]
        for j in range(D):
            mean[j] += table[c, j]
    for j in range(D):
        mean[j] = mean[j] / N
    for i in range(N):
        c = codes[i]
        for j in range(D):
            d = table[c, j] - mean[j]
            std[j] += d * d
    for j in range(D):
        std[j] = np.sqrt(std[j] / N)


@njit
def coded_values(q, pair, after, actions, per_action, q_sa, q_next):
    """The relabel's ``Q-hat(s, a)`` and ``max_a' Q-hat(s', a')`` from the predicted means ``q``
    ``(T, outputs)`` of an input table: sample ``i``'s ``(s, a)`` row is ``pair[i]`` and its ``s'``
    rows ``after[i]`` (afterstate inputs: one per ``a'``, one output each; ``per_action``: the
    state's one row, an output per action, ``actions[i]`` picks ``q_sa``'s). Returns False where
    a maximum may not be numpy's ``max``'s bits: a NaN among the candidates, or a maximum of zero
    (``-0.0`` and ``+0.0`` compare equal, and which one numpy keeps depends on its SIMD loop);
    elsewhere the candidates equal to the maximum have its very bits, whatever the order."""
    exact = True
    for i in range(pair.shape[0]):
        c = pair[i]
        q_sa[i] = q[c, actions[i]] if per_action else q[c, 0]
        if per_action:
            r = after[i, 0]
            m = q[r, 0]
            for k in range(1, q.shape[1]):
                v = q[r, k]
                if v > m:
                    m = v
                elif v != v:
                    exact = False
        else:
            m = q[after[i, 0], 0]
            for k in range(1, after.shape[1]):
                v = q[after[i, k], 0]
                if v > m:
                    m = v
                elif v != v:
                    exact = False
        if m != m or m == 0.0:
            exact = False
        q_next[i] = m
    return exact


@njit
def encode_rows(table, n, slots, rows, codes):
    """:func:`row_codes` kept from call to call: ``codes[i]`` is the code of ``rows[i]`` among the
    distinct rows ``table[:n]`` (words as unsigned integers; a row's code is its index there,
    equal meaning byte for byte), a row not among them appended as ``table[n]`` with code ``n``.
    ``slots`` is their open-addressing table (a power-of-two size, -1 where empty), kept by the
    caller with ``table``: ``len(table) >= n + len(rows)``, ``len(slots) >= 2 (n + len(rows))``.
    Returns the new number of distinct rows."""
    mask = np.uint64(slots.shape[0] - 1)
    W = rows.shape[1]
    for i in range(rows.shape[0]):
        slot = _row_hash(rows, i) & mask
        while True:
            c = slots[slot]
            if c < 0:
                for j in range(W):
                    table[n, j] = rows[i, j]
                slots[slot] = n
                codes[i] = n
                n += 1
                break
            same = True
            for j in range(W):
                if table[c, j] != rows[i, j]:
                    same = False
                    break
            if same:
                codes[i] = c
                break
            slot = (slot + np.uint64(1)) & mask
    return n
