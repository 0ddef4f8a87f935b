"""One factory for every algorithm of the benchmark: ``make_agent(name, env, seed=..., ...)``.

An algorithm enters by one call to :func:`register` with a builder ``(env, seed, tensorboard_log,
**overrides) -> agent`` whose agent has the SB3 surface (``learn``, ``predict``, ``save``, ``load``)
and logs the shared tags of :mod:`qcp_agents.metrics`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

from qcp_envs.checks import check_seed, excerpt, reject_unknown


@dataclass(frozen=True)
class AlgorithmSpec:
    name: str
    builder: Callable[..., Any]
    agent_class: type  # what ``load`` is called on
    description: str = ""
    defaults: dict[str, Any] = field(default_factory=dict)


_REGISTRY: dict[str, AlgorithmSpec] = {}


def register(name: str, builder: Callable[..., Any], agent_class: type, description: str = "",
             **defaults: Any) -> None:
    """Add an algorithm to the factory (``defaults`` are overridable keyword arguments) under the
    string ``name``. ``eval`` and ``train`` make folders of it, and check it is a plain name
    before they write (:func:`eval.configs.check_file_name`)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"an algorithm name must be a non-empty string, got {excerpt(name)}")
    if name in _REGISTRY:
        raise ValueError(f"algorithm {name!r} is already registered")
    _REGISTRY[name] = AlgorithmSpec(name, builder, agent_class, description, dict(defaults))


def check_hyperparameter_names(name: str, overrides: dict[str, Any], accepted: Iterable[str],
                               policy_options: Iterable[str] | None = None, policy_label: str = "") -> None:
    """A ValueError for a builder's keyword that algorithm ``name`` does not take (with the close
    matches), a ``policy_kwargs`` that is not a dict, or, when ``policy_options`` is given, a
    ``policy_kwargs`` entry not among them (``policy_label`` names what takes them)."""
    reject_unknown(overrides, accepted, f"hyperparameter {{key!r}} for {name!r}")
    policy_kwargs = overrides.get("policy_kwargs") or {}
    if not isinstance(policy_kwargs, dict):
        raise ValueError(f"policy_kwargs for {name!r} must be a dict, got {policy_kwargs!r}")
    if policy_options is not None:
        reject_unknown(policy_kwargs, policy_options, f"policy_kwargs entry {{key!r}} for {name!r} ({policy_label})")


def algorithm_names() -> list[str]:
    return list(_REGISTRY)


def get_spec(name: str) -> AlgorithmSpec:
    if name not in _REGISTRY:
        raise ValueError(f"unknown algorithm {name!r}; the algorithms are {algorithm_names()}")
    return _REGISTRY[name]


def make_agent(name: str, env, seed: int | None = None, tensorboard_log: str | None = None, **overrides: Any):
    """Build algorithm ``name`` on ``env`` (a qcp team env or its id) with its registered defaults,
    updated by ``overrides`` (a dict override, ``policy_kwargs``, ``learning``, ..., updates the registered dict)."""
    spec = get_spec(name)
    kwargs = {**spec.defaults, **overrides}
    for key, registered in spec.defaults.items():  # a dict override updates the registered dict (e.g. K on top)
        if isinstance(registered, dict) and overrides.get(key) is not None:
            if not isinstance(overrides[key], dict):  # an object would replace it whole, silently
                raise ValueError(f"{name!r} registers {key}={registered!r}: pass {key} as a dict of the fields to "
                                 f"change (got {overrides[key]!r}, which would replace it)")
            kwargs[key] = {**registered, **overrides[key]}
    return spec.builder(env, seed=check_seed(seed), tensorboard_log=tensorboard_log, **kwargs)


def load_agent(name: str, path, env=None):
    """Load an agent saved by algorithm ``name``."""
    return get_spec(name).agent_class.load(path, env=env)
