"""jaxguard: attacks on a PPO driving agent and detectors on its hidden states, in JAX.

A reimplementation of Pintor et al., "Detecting attacks against deep reinforcement learning for
autonomous driving" (ICMLC 2023). Submodules are imported lazily so that simulator worker
processes do not pay for JAX.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"
__all__ = ["Policy", "envs", "load_policy", "metrics", "policy", "ppo", "rollouts"]


def load_policy(path=None):
    """Load a policy checkpoint (``None``: the shipped policy). See ``jaxguard.policy``."""
    from jaxguard.policy import load_policy as _load

    return _load(path)


def __getattr__(name):
    if name == "Policy":
        from jaxguard.policy import Policy

        return Policy
    if name in __all__:
        return importlib.import_module(f"jaxguard.{name}")
    raise AttributeError(f"module 'jaxguard' has no attribute {name!r}")
