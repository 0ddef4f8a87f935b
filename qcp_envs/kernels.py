"""Compiled kernels for the games' hot loops, when numba is installed.

Each game keeps its numpy implementation as the reference (``dynamics_numpy``) and the tests
check the compiled kernel against it. Without numba, :func:`njit` returns the function unchanged
and marked as not compiled, and the games use their numpy path.

A game hands its kernel to compiled searches as a :class:`GameKernel` (through
:meth:`Scenario.compiled_kernel`): the search calls :func:`kernel_step`, :func:`kernel_features` and
:func:`kernel_view`, which numba resolves, by the class of the kernel's ``params``, to the game's own
functions when it compiles the search. So the search names no game.
"""

from __future__ import annotations

import inspect
import os
from typing import Callable, NamedTuple

try:  # pragma: no cover - exercised where numba is (or is not) installed
    import numba
except ImportError:  # pragma: no cover
    numba = None


def njit(func: Callable | None = None, *, inline: bool = False) -> Callable:
    """``numba.njit(cache=True)`` of ``func`` with ``compiled = True``, or ``func`` itself with
    ``compiled = False`` when numba is missing. The on-disk cache is numba's, keyed also by the
    source files of the game kernels a compiled search was built for (:class:`_KernelCache`).

    ``@njit(inline=True)`` has numba inline the function into its compiled callers, for a
    function called from one place: compiled apart, every caller above it would optimize and emit
    its machine code again (numba links a callee's code into each caller's and compiles the whole),
    which for the search's nested calls was most of a first compile."""
    if func is None:
        return lambda f: njit(f, inline=inline)
    if numba is None:
        func.compiled = False
        return func
    compiled = numba.njit(nogil=True, error_model="numpy", inline="always" if inline else "never")(func)
    try:
        compiled._cache = _KernelCache(func)
    except (ImportError, AttributeError, TypeError):  # pragma: no cover - another numba's internals: its own cache
        compiled.enable_caching()
    _typed_by_class(compiled)
    compiled.compiled = True
    return compiled


def _typed_by_class(dispatcher) -> None:
    """Make compiled callers compile ``dispatcher`` for their arguments' types, not their values.
    numba types a constant argument (``0``, ``False``) as a literal and compiles the callee once
    for it, and a counter set to 0 before a loop reaches the callee first as the literal ``0``,
    then as ``int64``: every search function was compiled twice, a fifth of a cold first compile.
    No kernel here branches on an argument's value at compile time."""
    from numba.core import types

    template = dispatcher.get_call_template

    def get_call_template(args, kws):
        return template(tuple(types.unliteral(a) for a in args), {k: types.unliteral(v) for k, v in kws.items()})

    dispatcher.get_call_template = get_call_template


# ---------------------------------------------------------------------------------------- the game kernel protocol
class GameKernel(NamedTuple):
    """A game's compiled model, what :meth:`Scenario.compiled_kernel` returns and a compiled search
    runs (docs/planning_model.md, "A compiled kernel"). Each function takes the game's ``params``
    first:

    * ``step(params, states, actions, out, reward, success)``: :meth:`Scenario.dynamics` of a batch,
      ``states`` ``(B, state_dim)`` float64 and ``actions`` ``(B, n_agents)`` int64 into ``out``,
      ``reward`` ``(B,)`` and ``success`` ``(B,)`` bool (no slips: the search draws them);
    * ``features(params, states)``: :meth:`Scenario.features`, a new ``(B, n_features)`` array;
    * ``agent_view(params, features, agent, out)``: :meth:`Scenario.agent_view` of one feature row
      ``(n_features,)`` into ``out`` ``(D,)``.

    ``params`` is an instance of a NamedTuple class of the game's own (its constants: floats and
    arrays), which names the kernel to numba: the functions are registered for that class, and a
    search compiled for it is cached on disk like any numba function. The state key of the search
    is :meth:`Scenario.feature_keys` (the rounding to ``state_resolution``), computed by the search.
    """

    params: tuple
    step: Callable
    features: Callable
    agent_view: Callable


def model_of(scenario, base: type, *methods: str) -> bool:
    """Whether ``scenario`` computes ``base``'s model: none of ``methods`` (default: dynamics,
    features, agent_view) is overridden below ``base``. A built-in game's kernel is its model's,
    so a subclass that changes the model gets no kernel (and runs the Python search)."""
    return isinstance(scenario, base) and all(
        getattr(type(scenario), m) is getattr(base, m) for m in (methods or ("dynamics", "features", "agent_view")))


#: params class -> its GameKernel's functions (for the compiled calls below)
_GAME_KERNELS: dict[type, GameKernel] = {}


def register_kernel(kernel: GameKernel) -> GameKernel:
    """Make ``kernel``'s functions the ones :func:`kernel_step`, :func:`kernel_features` and
    :func:`kernel_view` call for its ``params`` class; returns ``kernel``. A class names one kernel:
    registering other functions for it is an error."""
    cls = type(kernel.params)
    if not (isinstance(kernel.params, tuple) and hasattr(cls, "_fields")):
        raise TypeError(f"a GameKernel's params must be an instance of a NamedTuple class of the game's own, "
                        f"got {cls.__name__}")
    functions = (kernel.step, kernel.features, kernel.agent_view)
    if not all(getattr(f, "compiled", False) for f in functions):
        raise TypeError("a GameKernel's step, features and agent_view must be compiled by qcp_envs.kernels.njit")
    known = _GAME_KERNELS.get(cls)
    if known is not None and (known.step, known.features, known.agent_view) != functions:
        raise ValueError(f"params class {cls.__qualname__} already names another kernel: give each kernel its own")
    _GAME_KERNELS[cls] = kernel
    return kernel


def _registered(params) -> GameKernel:
    kernel = _GAME_KERNELS.get(type(params))
    if kernel is None:
        raise TypeError(f"no GameKernel is registered for params of class {type(params).__qualname__}")
    return kernel


def kernel_step(params, states, actions, out, reward, success):
    """The registered kernel's ``step`` (compiled code calls it by ``params``' class)."""
    _registered(params).step(params, states, actions, out, reward, success)


def kernel_features(params, states):
    """The registered kernel's ``features``."""
    return _registered(params).features(params, states)


def kernel_view(params, features, agent, out):
    """The registered kernel's ``agent_view``."""
    _registered(params).agent_view(params, features, agent, out)


if numba is not None:  # pragma: no branch
    from numba.extending import overload

    def _kernel_of(params):
        cls = getattr(params, "instance_class", None)
        return _GAME_KERNELS.get(cls) if cls is not None else None

    @overload(kernel_step)
    def _compiled_step(params, states, actions, out, reward, success):
        kernel = _kernel_of(params)
        if kernel is None:
            return None
        step = kernel.step

        def impl(params, states, actions, out, reward, success):
            step(params, states, actions, out, reward, success)
        return impl

    @overload(kernel_features)
    def _compiled_features(params, states):
        kernel = _kernel_of(params)
        if kernel is None:
            return None
        features = kernel.features

        def impl(params, states):
            return features(params, states)
        return impl

    @overload(kernel_view)
    def _compiled_view(params, features, agent, out):
        kernel = _kernel_of(params)
        if kernel is None:
            return None
        view = kernel.agent_view

        def impl(params, features, agent, out):
            view(params, features, agent, out)
        return impl


# ---------------------------------------------------------------------------------------- the on-disk cache
def _kernels_in(numba_type, out: set) -> None:
    """The params classes of the registered kernels that appear in ``numba_type``."""
    cls = getattr(numba_type, "instance_class", None)
    if cls in _GAME_KERNELS:
        out.add(cls)
    inner = getattr(numba_type, "types", None)
    if inner is None:  # a structref (the compiled search's trees): its fields
        inner = getattr(numba_type, "field_dict", {}).values()
    for t in inner:
        _kernels_in(t, out)


def _kernel_stamps(classes) -> tuple:
    """The source files (and their time stamps) of the kernels of ``classes``."""
    files = set()
    for cls in classes:
        kernel = _GAME_KERNELS[cls]
        for f in (kernel.step, kernel.features, kernel.agent_view, cls):
            try:
                files.add(inspect.getsourcefile(getattr(f, "py_func", f)))
            except TypeError:  # pragma: no cover - built without a file
                pass
    stamps = []
    for name in sorted(f for f in files if f):
        try:
            st = os.stat(name)
            stamps.append((name, st.st_mtime, st.st_size))
        except OSError:  # pragma: no cover
            stamps.append((name, None, None))
    return tuple(stamps)


if numba is not None:  # pragma: no branch
    from numba.core.caching import FunctionCache, IndexDataCacheFile

    class _TolerantIndex(IndexDataCacheFile):
        """numba's cache index, read as empty when it cannot be read here (say a kernel's params
        class from a module this process cannot import): that must cost a compile, not the run."""

        def _load_index(self):
            try:
                return super()._load_index()
            except Exception:
                return {}

    class _KernelCache(FunctionCache):
        """numba's per-function cache, with one index per game kernel in the signature (so that one
        game's entries cannot make another's unreadable), whose entries also depend on the kernels'
        source files: numba checks only the cached function's own file, so an edited game kernel
        would otherwise be run from the old compiled search."""

        def __init__(self, py_func) -> None:
            super().__init__(py_func)
            self._files: dict = {}

        def file_for(self, sig):
            """The index file of ``sig``'s entries."""
            classes: set = set()
            for t in sig:
                _kernels_in(t, classes)
            if not classes:
                return self._cache_file
            suffix = "+".join(sorted("".join(c if c.isalnum() or c in "._" else "_"
                                             for c in f"{k.__module__}.{k.__qualname__}") for k in classes))
            if suffix not in self._files:
                self._files[suffix] = _TolerantIndex(cache_path=self._cache_path,
                                                     filename_base=f"{self._impl.filename_base}-{suffix}",
                                                     source_stamp=self._impl.locator.get_source_stamp())
            return self._files[suffix]

        def _index_key(self, sig, codegen):
            classes: set = set()
            for t in sig:
                _kernels_in(t, classes)
            return super()._index_key(sig, codegen) + (_kernel_stamps(classes),)

        def _load_overload(self, sig, target_context):
            if not self._enabled:
                return None
            data = self.file_for(sig).load(self._index_key(sig, target_context.codegen()))
            return None if data is None else self._impl.rebuild(target_context, data)

        def _save_overload(self, sig, data):
            if not self._enabled or not self._impl.check_cachable(data):
                return
            self._impl.locator.ensure_cache_path()
            key = self._index_key(sig, data.codegen)
            self.file_for(sig).save(key, self._impl.reduce(data))


# ---------------------------------------------------------------------------------------- kernels' common parts
@njit
def state_features(params, states):
    """``features`` of a game whose features are its state (:attr:`Scenario.features_are_state`)."""
    return states.copy()


@njit
def team_view(params, features, agent, out):
    """``agent_view`` of a game whose agents see the team features (the default :meth:`Scenario.agent_view`)."""
    for i in range(out.shape[0]):  # element by element: a slice assignment compiles a shape check and its error
        out[i] = features[i]



# ---------------------------------------------------------------------------------------- checking a kernel
def check_kernel(model, n_states: int = 64, seed: int = 0) -> bool:
    """Check ``model.compiled_kernel()`` against the model itself: on states drawn from
    :meth:`Scenario.sample_initial_states` and a few random team steps from them, with random
    joint actions, the kernel's ``step``, ``features`` and ``agent_view`` must give exactly what
    :meth:`Scenario.dynamics`, :meth:`Scenario.features` and :meth:`Scenario.agent_view` give
    (the compiled search builds the Python search's trees only then). Returns False when the game
    has no kernel; raises AssertionError naming the first difference."""
    import numpy as np

    kernel = model.compiled_kernel()
    if kernel is None:
        return False
    rng = np.random.default_rng(seed)
    states = np.ascontiguousarray(model.sample_initial_states(rng, n_states), dtype=np.float64)
    for _ in range(3):  # and states a few steps in
        moved = model.dynamics(states, rng.integers(0, model.n_actions, (len(states), model.n_agents)))[0]
        states = np.ascontiguousarray(np.concatenate([states, moved])[-4 * n_states:], dtype=np.float64)
    actions = np.ascontiguousarray(rng.integers(0, model.n_actions, (len(states), model.n_agents)), dtype=np.int64)
    out, reward, success = np.empty_like(states), np.empty(len(states)), np.empty(len(states), dtype=np.bool_)
    kernel.step(kernel.params, states, actions, out, reward, success)
    expected = model.dynamics(states, actions)
    for name, got, want in zip(("next states", "rewards", "success"), (out, reward, success), expected):
        want = np.asarray(want).reshape(np.shape(got))
        if not np.array_equal(got, want):
            row = int(np.flatnonzero(np.any((got != want).reshape(len(states), -1), axis=1))[0])
            raise AssertionError(f"{type(model).__name__}'s kernel step differs from dynamics in its {name} at "
                                 f"state {states[row].tolist()} with actions {actions[row].tolist()}: "
                                 f"{got[row]!r} != {want[row]!r}")
    features = kernel.features(kernel.params, states)
    want = model.features(states)
    if not np.array_equal(features, want):
        raise AssertionError(f"{type(model).__name__}'s kernel features differ from features()")
    for agent in range(model.n_agents):
        view = np.asarray(model.agent_view(want, agent))
        got = np.empty_like(view)
        for i in range(len(want)):
            kernel.agent_view(kernel.params, np.ascontiguousarray(want[i]), agent, got[i])
        if not np.array_equal(got, view):
            raise AssertionError(f"{type(model).__name__}'s kernel agent_view of agent {agent} differs from agent_view()")
    return True
