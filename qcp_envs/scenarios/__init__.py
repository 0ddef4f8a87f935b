"""The games' pure planning models, one small file per game (see :mod:`qcp_envs.core`)."""
