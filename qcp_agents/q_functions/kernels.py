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
