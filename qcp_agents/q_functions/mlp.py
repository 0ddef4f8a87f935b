"""A bootstrap ensemble of small DQN-style torch Q-networks (the paper's future-work direction):
:class:`MLPQFunction`, and the loop that trains the ensembles of several approximators as one
batched network (:func:`_train_ensembles`, single-threaded torch inside a fit)."""

from __future__ import annotations

import contextlib
import math

import numpy as np

from qcp_envs.checks import check_choice, check_positive_float, check_positive_int

from .base import CodedRows, QFunction, scale_guard, standardiser
from .kernels import coded_moments, mlp_members, row_codes, train_members


@contextlib.contextmanager
def _torch_threads(n: int):
    import torch

    old = torch.get_num_threads()
    if old != n:
        torch.set_num_threads(n)
    try:
        yield torch
    finally:
        if old != n:
            torch.set_num_threads(old)


class MLPQFunction(QFunction):
    """Bootstrap ensemble of small DQN-style Q-networks (one output per action).

    Each of ``n_ensemble`` members is an MLP ``F -> hidden -> A`` (ReLU) trained with Adam on its
    own bootstrap resample of the dataset, the squared error counted only on the taken action's
    output. The ensemble is trained as one batched network (``torch.bmm``), single-threaded
    inside :meth:`fit` (restored afterwards), with every random draw from a seeded
    ``torch.Generator`` (the global RNG is never touched). Inputs and targets are standardised.

    Prediction runs in numpy on the stored weights:

    * mean = average of the members' outputs;
    * variance (``variance="epistemic"``, default) = the variance across members: how uncertain
      ``Q-hat(s, a)`` is as an estimate of ``Q(s, a)``, which shrinks with data; with
      ``variance="predictive"`` plus ``noise_var[a]``, the mean squared out-of-bag residual of the
      samples of action ``a`` (the spread of single returns around Q, which does not shrink; in-sample
      residual where no sample is out of bag). Floored at ``min_variance``.

    An action without any sample answers the prior ``(0, prior_variance)``.

    :param hidden: hidden layer widths.
    :param n_ensemble: members (1 = no bootstrap, variance = residual noise only).
    :param epochs: passes over the data (in mini-batches), capped by ``max_steps``.
    :param batch_size: mini-batch size per member.
    :param lr: Adam learning rate.
    :param weight_decay: Adam L2 penalty.
    :param max_steps: upper bound on gradient steps (keeps big datasets cheap).
    :param min_steps: lower bound on gradient steps (keeps tiny datasets learnable).
    :param min_variance: floor of the predictive variance, in squared target units.
    :param warm_start: refit from the previous fit's weights (re-expressed exactly in the new
        data's standardisation) for ``warm_steps`` gradient steps, instead of from a fresh
        initialisation for ``min_steps``-``max_steps``: the dataset grows by a few percent per
        Q-CP iteration, so the previous networks are close (docs/performance.md measures both).
    :param warm_steps: gradient steps of a warm-started refit.
    :param variance: ``"epistemic"`` or ``"predictive"`` (see above). Q-CP's delta margin draws from
        it (docs/algorithm.md measures both).

    A fit takes its features also as :class:`~qcp_agents.q_functions.base.CodedRows` (what a
    planner keeps of its dataset): the standardisation, the scaled inputs and their distinct rows
    are then computed on the table's rows, with the same numbers as on the rows gathered.
    """

    takes_coded_rows = True

    def __init__(self, n_features: int, n_actions: int, hidden: tuple = (32, 32),
                 n_ensemble: int = 5, epochs: int = 30, batch_size: int = 128,
                 lr: float = 5e-3, weight_decay: float = 0.0, max_steps: int = 600,
                 min_steps: int = 200, seed: int | None = None, prior_variance: float = 1.0,
                 min_variance: float = 1e-6, warm_start: bool = True, warm_steps: int = 30,
                 variance: str = "epistemic") -> None:
        super().__init__(n_features, n_actions, seed, prior_variance)
        self.variance = check_choice("variance", variance, ("epistemic", "predictive"))
        self.hidden = tuple(check_positive_int("hidden[i]", h) for h in hidden)
        self.n_ensemble = check_positive_int("n_ensemble", n_ensemble)
        self.epochs = check_positive_int("epochs", epochs)
        self.batch_size = check_positive_int("batch_size", batch_size)
        self.lr = check_positive_float("lr", lr)
        self.weight_decay = check_positive_float("weight_decay", weight_decay, allow_zero=True)
        self.max_steps = check_positive_int("max_steps", max_steps)
        self.min_steps = check_positive_int("min_steps", min_steps, minimum=0)
        self.min_variance = check_positive_float("min_variance", min_variance)
        self.warm_start = bool(warm_start)
        self.warm_steps = check_positive_int("warm_steps", warm_steps)
        self._n_fits = 0               # fits done (each draws its own bootstrap and mini-batches)
        self._weights: list = []       # [(W (E, in, out), b (E, 1, out)) ...] float32 numpy
        self._scaling: dict = {}
        self.noise_var_ = np.full(self.n_actions, self.prior_variance)
        self.n_steps_ = 0
        self.final_loss_ = float("nan")

    def _rescaled_weights(self, new: dict) -> list:
        """The previous fit's weights computing the same function of raw inputs and targets in the
        new standardisation ``new``: the first layer absorbs the inputs' new mean and scale, the
        last layer the targets'."""
        old = self._scaling
        layers = [(W.astype(np.float64), b.astype(np.float64)) for W, b in self._weights]
        W, b = layers[0]
        ratio = (new["s_std"] / old["s_std"])[None, :, None]           # x_old = x_new * ratio + shift
        shift = ((new["s_mean"] - old["s_mean"]) / old["s_std"])[None, None, :]
        layers[0] = (W * ratio, b + shift @ W)
        W, b = layers[-1]
        scale = old["q_std"] / new["q_std"]
        layers[-1] = (W * scale, b * scale + (old["q_mean"] - new["q_mean"]) / new["q_std"])
        return [(W.astype(np.float32), b.astype(np.float32)) for W, b in layers]

    def _fit(self, x, a, y):
        type(self)._fit_many([(self, x, a, y)])

    def _batch_key(self) -> tuple:
        """Approximators with equal keys can be trained in one loop (:meth:`_fit_many`)."""
        return (self.n_features, self.n_actions, self.hidden, self.lr, self.weight_decay, self.batch_size)

    @classmethod
    def _fit_many(cls, checked: list) -> None:
        """Train the ensembles of several approximators as one batched network (their members
        side by side), each member on a bootstrap of its own approximator's data."""
        groups: dict[tuple, list] = {}
        for job in checked:
            groups.setdefault(job[0]._batch_key(), []).append(job)
        for jobs in groups.values():
            prepared = [q._prepare(x, a, y) for q, x, a, y in jobs]
            _train_ensembles(prepared)
            for (q, _, a, _), job in zip(jobs, prepared):
                q._finish(job, a)

    def _prepare(self, x, a, y) -> dict:
        """Standardise this fit's data and set up its members' start (warm or fresh) and seed.
        Coded rows (:class:`CodedRows`) are scaled on their table alone (``xs_table``; element by
        element, so ``xs_table[codes]`` is the scaled rows' very bits), their column moments by
        numpy's own arithmetic on the rows (:func:`~qcp_agents.q_functions.kernels.coded_moments`)."""
        coded = isinstance(x, CodedRows)
        if coded and x.table.shape[1] >= 2 and coded_moments.compiled:
            mean, std = np.empty(x.table.shape[1]), np.empty(x.table.shape[1])
            coded_moments(x.table, x.codes, mean, std)
            s_mean, s_std = scale_guard(mean, std)
        else:
            s_mean, s_std = standardiser(x.rows() if coded else x)
        q_mean, q_std = standardiser(y[:, None])
        q_mean, q_std = float(q_mean[0]), float(q_std[0])
        scaling = dict(s_mean=s_mean, s_std=s_std, q_mean=q_mean, q_std=q_std)
        warm = self.warm_start and bool(self._weights) and self._weights[0][0].shape[0] == self.n_ensemble
        previous = self._rescaled_weights(scaling) if warm else None
        self._scaling = scaling
        seed = self.seed if self.seed is not None else int(np.random.SeedSequence().entropy % 2**63)
        if self.warm_start:  # successive fits draw fresh bootstraps and mini-batches
            seed = int(np.random.SeedSequence([seed, self._n_fits]).generate_state(1)[0])
        self._n_fits += 1
        N = len(a)
        bs = min(self.batch_size, N)
        steps = self.epochs * math.ceil(N / bs)
        steps = self.warm_steps if previous is not None else max(self.min_steps, min(self.max_steps, steps))
        job = dict(q=self, n=N, a=a, ys=((y - q_mean) / q_std).astype(np.float32), previous=previous, seed=seed,
                   steps=steps)
        if coded:
            job.update(xs_table=((x.table - s_mean) / s_std).astype(np.float32), codes=x.codes)
        else:
            job.update(xs=((x - s_mean) / s_std).astype(np.float32))
        return job

    def _finish(self, job: dict, a: np.ndarray) -> None:
        """Keep the trained weights; the residual noise per action from out-of-bag predictions (only
        ``variance="predictive"`` uses it: the epistemic default skips that pass over the data)."""
        self._weights, self.n_steps_, self.final_loss_ = job["weights"], job["steps"], job["loss"]
        if self.variance != "predictive":
            return
        xs, ys, counts = _job_inputs(job), job["ys"], job["counts"]
        N, E = xs.shape[0], self.n_ensemble
        out = self._members(xs)[:, np.arange(N), a]                    # (E, N) standardised
        oob = counts == 0 if E > 1 else np.zeros((E, N), dtype=bool)
        n_oob = oob.sum(axis=0)
        pred_oob = np.where(n_oob > 0, (out * oob).sum(axis=0) / np.maximum(n_oob, 1),
                            out.mean(axis=0))
        resid2 = ((pred_oob - ys) * self._scaling["q_std"]) ** 2
        overall = float(resid2.mean())
        noise = np.full(self.n_actions, self.prior_variance)
        for act in range(self.n_actions):
            r = resid2[a == act]
            if r.size:
                # shrink towards the overall residual when an action has few samples
                noise[act] = (r.sum() + overall) / (r.size + 1)
        self.noise_var_ = np.maximum(noise, self.min_variance)

    def _members(self, xs: np.ndarray) -> np.ndarray:
        """Standardised outputs of every member, ``(E, B, A)``, float32: the compiled forward pass
        (:func:`~qcp_agents.q_functions.kernels.mlp_members`), row by row in a fixed order."""
        out = np.empty((self.n_ensemble, xs.shape[0], self.n_actions), dtype=np.float32)
        weights, biases = self.layers()
        mlp_members(weights, biases, 0, np.ascontiguousarray(xs, dtype=np.float32), out)
        return out

    def layers(self) -> tuple[tuple, tuple]:
        """The fitted networks as ``(weights, biases)``: layer ``l``'s ``(E, in, out)`` and
        ``(E, 1, out)`` float32 arrays (what the compiled search reads)."""
        return tuple(W for W, _ in self._weights), tuple(b for _, b in self._weights)

    def member_arrays(self) -> tuple | None:
        """What a compiled search needs to compute this ensemble's members itself: ``(weights,
        biases, s_mean, s_std, q_mean, q_std)`` (:meth:`layers` and the standardisation: a member's
        ``Q-hat`` is ``q_mean + q_std * net((x - s_mean) / s_std)``), or None before the first
        fit or where a subclass computes its members otherwise."""
        own = type(self)._members is MLPQFunction._members and \
            type(self).predict_members_many.__func__ is MLPQFunction.predict_members_many.__func__
        if not own or not self.n_samples_fitted:
            return None
        s = self._scaling
        return (*self.layers(), s["s_mean"], s["s_std"], s["q_mean"], s["q_std"])

    def predict_members(self, features) -> np.ndarray:
        """Every ensemble member's ``Q-hat(s, a)``, ``(E, B, A)`` in target units (before the first
        fit: ``(1, B, A)`` zeros), from which a policy can measure how certain a ranking is."""
        return type(self).predict_members_many([self], [features])[0]

    @classmethod
    def predict_members_many(cls, qs: list, features: list) -> list[np.ndarray]:
        """:meth:`predict_members` of several approximators, one input batch each."""
        xs = [q._check_features(f) for q, f in zip(qs, features)]
        if not all(q.n_samples_fitted for q in qs):
            return [q.predict_members(x) if q.n_samples_fitted else np.zeros((1, x.shape[0], q.n_actions))
                    for q, x in zip(qs, xs)]
        scaled = [((x - q._scaling["s_mean"]) / q._scaling["s_std"]).astype(np.float32) for q, x in zip(qs, xs)]
        return [q._scaling["q_mean"] + q._scaling["q_std"] * q._members(x).astype(np.float64)
                for q, x in zip(qs, scaled)]

    def predict_mean(self, features) -> np.ndarray:
        """:meth:`predict`'s mean (the same bits) without the variance."""
        x = self._check_features(features)
        if not self.n_samples_fitted:
            return np.zeros((x.shape[0], self.n_actions))
        return self._mean_of(x)[0]

    def _mean_of(self, x) -> tuple[np.ndarray, np.ndarray]:
        """The ensemble's mean in target units (actions without a sample at 0) and every member's
        standardised output ``(E, B, A)``."""
        s = self._scaling
        xs = ((x - s["s_mean"]) / s["s_std"]).astype(np.float32)
        out = self._members(xs).astype(np.float64)                  # (E, B, A)
        mean = s["q_mean"] + s["q_std"] * out.mean(axis=0)
        unseen = self.samples_per_action_ == 0
        if unseen.any():
            mean[:, unseen] = 0.0
        return mean, out

    def _predict(self, x):
        s = self._scaling
        mean, out = self._mean_of(x)
        if out.shape[0] > 1:
            spread = (s["q_std"] ** 2) * out.var(axis=0)
        else:
            spread = np.zeros(mean.shape)
        var = np.maximum(spread + self.noise_var_ if self.variance == "predictive" else spread, self.min_variance)
        unseen = self.samples_per_action_ == 0
        if unseen.any():
            var[:, unseen] = self.prior_variance
        return mean, var


def _train_ensembles(jobs: list) -> None:
    """Adam on the members of every job at once: job ``j``'s ``E`` members each see their own
    bootstrap of job ``j``'s rows and mini-batches of ``batch_size`` of them, for the largest of the
    jobs' step counts. Every random draw comes from a generator seeded by the jobs' seeds, in the
    order of :func:`_train_ensembles_torch` (the same initialisation, bootstraps and mini-batches);
    the steps themselves run in one compiled call (:func:`~qcp_agents.q_functions.kernels.train_members`),
    each distinct input row of a mini-batch propagated once. Without numba: the torch loop. Fills
    ``weights``, ``counts`` and ``loss`` of every job."""
    if not getattr(train_members, "compiled", False):
        _train_ensembles_torch(jobs)
        return
    first = jobs[0]["q"]
    E = first.n_ensemble
    with _torch_threads(1) as torch:
        g = torch.Generator().manual_seed(int(np.random.SeedSequence([job["seed"] for job in jobs]).generate_state(1)[0]))
        sizes = (first.n_features, *first.hidden, first.n_actions)
        weights, biases = [], []
        for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            Ws, bs_ = [], []
            for job in jobs:
                if job["previous"] is not None:
                    W, b = job["previous"][i]
                else:
                    bound = 1.0 / math.sqrt(fan_in)
                    W = ((torch.rand(E, fan_in, fan_out, generator=g) * 2 - 1) * bound).numpy()
                    b = ((torch.rand(E, 1, fan_out, generator=g) * 2 - 1) * bound).numpy()
                Ws.append(W)
                bs_.append(b)
            weights.append(np.ascontiguousarray(np.concatenate(Ws), dtype=np.float32))
            biases.append(np.ascontiguousarray(np.concatenate(bs_), dtype=np.float32))
        sizes_n = [job["n"] for job in jobs]
        offsets = np.concatenate([[0], np.cumsum(sizes_n)[:-1]]).astype(np.int64)
        boot = np.zeros((len(jobs) * E, max(sizes_n)), dtype=np.int64)
        for j, (job, n, off) in enumerate(zip(jobs, sizes_n, offsets)):
            rows = (torch.randint(0, n, (E, n), generator=g) if E > 1 else torch.arange(n)[None, :]).numpy()
            if job["q"].variance == "predictive":  # the out-of-bag pass's counts
                job["counts"] = np.stack([np.bincount(row, minlength=n) for row in rows])
            boot[j * E:(j + 1) * E, :n] = rows + off
        bs = min(first.batch_size, min(sizes_n))
        steps = max(job["steps"] for job in jobs)
        if len(set(sizes_n)) == 1:  # one draw: the same stream as one draw per step and job
            draws = torch.randint(0, sizes_n[0], (steps, len(jobs) * E, bs), generator=g).numpy()
        else:
            draws = np.stack([np.concatenate([torch.randint(0, n, (E, bs), generator=g).numpy() for n in sizes_n])
                              for _ in range(steps)])
    if all("xs_table" in job for job in jobs):  # each table's distinct rows: the rows' partition
        inputs, codes = _distinct_coded(jobs)
    else:
        inputs, codes = _distinct_rows(np.concatenate([_job_inputs(job) for job in jobs]))
    loss = np.zeros(len(jobs) * E)
    train_members(tuple(weights), tuple(biases), inputs, codes, np.concatenate([job["a"] for job in jobs]).astype(np.int64),
                  np.concatenate([job["ys"] for job in jobs]).astype(np.float32), boot, draws,
                  first.lr, 0.9, 0.999, 1e-8, first.weight_decay, loss)
    for j, job in enumerate(jobs):
        part = slice(j * E, (j + 1) * E)
        job["weights"] = [(W[part].copy(), b[part].copy()) for W, b in zip(weights, biases)]
        job["loss"] = float(loss[part].astype(np.float32).mean())
        job["steps"] = steps


def _job_inputs(job: dict) -> np.ndarray:
    """A prepared job's scaled input rows, ``(N, D)`` float32 (gathered from its table if coded)."""
    return job["xs"] if "xs" in job else job["xs_table"][job["codes"]]


def _distinct_coded(jobs: list) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_distinct_rows` of the jobs' rows from their tables: each table's distinct scaled
    rows, one after the other, and every row's code among them. Two rows of a job get one code
    exactly when their scaled bits are equal, as with the rows themselves; rows of different jobs
    never share a member's mini-batch, so their codes need not meet."""
    inputs, codes, offset = [], [], 0
    for job in jobs:
        table_inputs, table_codes = _distinct_rows(job["xs_table"])
        inputs.append(table_inputs)
        codes.append(table_codes[job["codes"]] + offset)
        offset += len(table_inputs)
    return np.ascontiguousarray(np.concatenate(inputs)), np.concatenate(codes)


def _distinct_rows(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(inputs, codes)``: the distinct rows of ``x`` (float32) and each row's index among them,
    so that ``inputs[codes] == x``."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    codes, first = np.empty(len(x), dtype=np.int64), np.empty(len(x), dtype=np.int64)
    n = row_codes(x.view(np.uint32), codes, first)  # train_members reads codes as labels: any numbering
    return np.ascontiguousarray(x[first[:n]]), codes


def _train_ensembles_torch(jobs: list) -> None:
    """The training loop in torch (one ``torch.bmm`` per layer for all members, ``torch.optim.Adam``):
    the reference the compiled loop is tested against, and the loop where numba is missing."""
    first = jobs[0]["q"]
    E = first.n_ensemble
    with _torch_threads(1) as torch:
        g = torch.Generator().manual_seed(int(np.random.SeedSequence([job["seed"] for job in jobs]).generate_state(1)[0]))
        sizes = (first.n_features, *first.hidden, first.n_actions)
        params = []
        for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            Ws, bs_ = [], []
            for job in jobs:
                if job["previous"] is not None:
                    W, b = (torch.from_numpy(v.copy()) for v in job["previous"][i])
                else:
                    bound = 1.0 / math.sqrt(fan_in)
                    W = (torch.rand(E, fan_in, fan_out, generator=g) * 2 - 1) * bound
                    b = (torch.rand(E, 1, fan_out, generator=g) * 2 - 1) * bound
                Ws.append(W)
                bs_.append(b)
            params += [torch.cat(Ws).requires_grad_(), torch.cat(bs_).requires_grad_()]
        X = torch.from_numpy(np.concatenate([_job_inputs(job) for job in jobs]))
        Y = torch.from_numpy(np.concatenate([job["ys"] for job in jobs]))
        Aidx = torch.from_numpy(np.concatenate([job["a"] for job in jobs]))
        sizes_n = [job["n"] for job in jobs]
        offsets = np.concatenate([[0], np.cumsum(sizes_n)[:-1]])
        boots = []
        for job, n, off in zip(jobs, sizes_n, offsets):
            boot = torch.randint(0, n, (E, n), generator=g) if E > 1 else torch.arange(n)[None, :]
            job["counts"] = np.stack([np.bincount(row.numpy(), minlength=n) for row in boot])
            boots.append(boot + int(off))
        bs = min(first.batch_size, min(sizes_n))
        opt = torch.optim.Adam(params, lr=first.lr, weight_decay=first.weight_decay, fused=True)
        member = torch.arange(E)[:, None]
        steps = max(job["steps"] for job in jobs)
        loss = torch.zeros(len(jobs))
        for _ in range(steps):
            rows = torch.cat([boot[member, torch.randint(0, n, (E, bs), generator=g)]
                              for boot, n in zip(boots, sizes_n)])            # (len(jobs) E, bs)
            h = X[rows]
            for li in range(0, len(params), 2):
                h = torch.baddbmm(params[li + 1], h, params[li])
                if li + 2 < len(params):
                    h = torch.relu(h)
            pred = h.gather(2, Aidx[rows].unsqueeze(-1)).squeeze(-1)
            per_member = ((pred - Y[rows]) ** 2).mean(dim=1)
            opt.zero_grad(set_to_none=True)
            per_member.sum().backward()
            opt.step()
            loss = per_member.detach()
        for j, job in enumerate(jobs):
            part = slice(j * E, (j + 1) * E)
            job["weights"] = [(params[i].detach()[part].numpy().copy(), params[i + 1].detach()[part].numpy().copy())
                              for i in range(0, len(params), 2)]
            job["loss"] = float(loss[part].mean())
            job["steps"] = steps
