"""The compiled arithmetic of an MLP ensemble's prediction, shared by :class:`MLPQFunction`, the
team policy and the compiled search (:mod:`qcp_agents.compiled_search`): one definition of the
numbers, so the Python search and the compiled one see bit-identical ``Q-hat`` values.

Each input row is computed on its own, in a fixed order (every sum runs over its terms in index
order, in float32 for the layers as the networks were trained), so a row's value does not depend
on the batch it came in, on the BLAS library or on the CPU.
"""

from __future__ import annotations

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
