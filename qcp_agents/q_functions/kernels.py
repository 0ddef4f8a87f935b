"""The compiled arithmetic of an MLP ensemble's prediction, shared by :class:`MLPQFunction`, the
team policy and the compiled search (:mod:`qcp_agents.compiled_search`): one definition of the
numbers, so the Python search and the compiled one see bit-identical ``Q-hat`` values.

Each input row is computed on its own, in a fixed order (every sum runs over its terms in index
order, in float32 for the layers as the networks were trained), so a row's value does not depend
on the batch it came in, on the BLAS library or on the CPU.
"""

from __future__ import annotations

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
