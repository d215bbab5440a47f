"""jaxguard: attacks on a PPO driving agent and detectors on its hidden states, in JAX.

A reimplementation of Pintor et al., "Detecting attacks against deep reinforcement learning for
autonomous driving" (ICMLC 2023), grown into a tool for evaluating attacks and defences. The
modules follow the paper's pipeline, bottom to top (docs/architecture.md):

* foundation: ``envs`` (one vector-env interface over highway-env and envpool), ``policy`` (the
  actor with its hidden states z1 ‖ z2), ``detectors`` (the eleven PyOD detectors in JAX),
  ``metrics`` (intervals), ``files`` (atomic writes, caches), ``progress``, ``cli``, ``seeds``
  (the named, disjoint slot-seed streams);
* ``attacks`` (the one PGD loop, losses, schedules) and ``episodes`` (the episode book);
* ``adaptive`` (detector-aware objectives), ``guard`` (the guarded agent), ``rollouts``
  (seeded episodes), ``attacked_rollouts`` (batched attacked rollouts), ``ppo`` (training);
* reporting: ``tables``, ``figures``, ``reports`` (each study's REPORT.md);
* ``studies``: the sweep (the paper's protocol), detection, security and parity studies.

Submodules are imported lazily (``jaxguard.attacks`` works after ``import jaxguard``) so that
simulator worker processes do not pay for JAX.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

MODULES = ("envs", "policy", "detectors", "metrics", "files", "progress", "cli", "seeds",
           "calibration", "sb3", "torch_agent", "noise", "dynamics", "threats", "pgd",
           "combinators", "attacks", "episodes",
           "adaptive", "guard", "rollouts", "attacked_rollouts", "consistency_guard",
           "history_aware", "executors",
           "ppo", "sappo", "smoothing", "wrappers", "shield", "shield_attacks", "untargeted",
           "timed", "adversary", "attackers", "tables", "figures", "reports", "studies")
__all__ = ["MODULES", "RENAMED", "Policy", "adaptive", "adversary", "attacked_rollouts",
           "attackers", "attacks", "calibration", "cli", "combinators", "consistency_guard",
           "detectors", "dynamics", "envs", "episodes", "executors", "figures", "files", "guard",
           "history_aware", "load_policy", "metrics", "noise", "pgd", "policy", "ppo",
           "progress", "reports", "rollouts", "sappo", "sb3", "seeds", "shield",
           "shield_attacks", "smoothing", "studies", "tables", "threats", "timed", "torch_agent",
           "untargeted", "wrappers"]

RENAMED = {"campaign": "attacked_rollouts", "history": "history_aware",
           "consistency": "consistency_guard"}
"""Old module names and the ones that now say their stage (issue 36): ``jaxguard.campaign``
and ``from jaxguard import campaign`` still work and are the renamed module itself."""


def load_policy(path=None):
    """Load a policy: ``None`` or ``"shipped"`` (the shipped policy), ``"robust"`` (the robust,
    SA-PPO one), a checkpoint path, or
    ``"sb3:PATH.zip"`` (a Stable-Baselines3 agent), or ``"torch:PATH.pt"`` (a described
    PyTorch agent). See ``jaxguard.policy``."""
    from jaxguard.policy import load_policy as _load

    return _load(path)


def __getattr__(name):
    if name == "Policy":
        from jaxguard.policy import Policy

        return Policy
    if name in MODULES or name in RENAMED:
        return importlib.import_module(f"jaxguard.{RENAMED.get(name, name)}")
    raise AttributeError(f"module 'jaxguard' has no attribute {name!r}")


def __dir__():
    return sorted({*globals(), *__all__})
