"""Q-function approximators for Q-CP: ``Q-hat(s, a)`` with a predictive variance.

Public names (one module per job):

* :class:`QFunction` (``base.py``) -- the base class / protocol every approximator follows, with
  :func:`blocked_matmul`, the single-threaded BLAS blocking their predictions share.
* :class:`GMRQFunction` (``gmr_q.py``) -- the paper's approximator (Sec. III-A): a Gaussian
  mixture over (state, action, Q) fitted by EM with K chosen by held-out BIC, queried by Gaussian
  Mixture Regression (Eqs. 2-7).
* :class:`MLPQFunction` (``mlp.py``) -- a small bootstrap ensemble of DQN-style torch Q-networks
  (the paper's future-work direction), with ensemble spread plus residual noise as its variance.

All of them take ``(features (N, F), actions (N,), targets (N,))`` in :meth:`QFunction.fit`,
refit on the whole (aggregated) dataset (from scratch by default; GMRQFunction has opt-in
warm starts and subsampling, docs/performance.md), and answer
:meth:`QFunction.predict` for all actions of a batch of states at once (one UCT node = one row).
Before the first fit they predict the paper's ``Q^0 = 0`` with variance ``prior_variance``.
"""

from .base import QFunction, blocked_matmul
from .gmr_q import GMRQFunction
from .mlp import MLPQFunction

__all__ = ["QFunction", "GMRQFunction", "MLPQFunction", "blocked_matmul"]
