"""The Policy interface and the policy registry.

A policy maps a batch of observations to a batch of action indices:

    actions = policy.act(obs)        # obs: float [B, 39] -> actions: int64 [B], values 0..8

`act_with_info(obs)` returns `(actions, info)`, where `info` is a dict of arrays with a
leading B dimension that tells what the policy saw in its decision (APF forces, the RVO
velocity, IQN quantiles, DQN values, ...).

Policies are created by name through `make_policy(name, **params)`. Entries of the
registry are "module:attribute" strings, resolved on first use, so that asking for `apf`
never imports onnxruntime and the registry itself imports nothing heavy.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np

from asvnav.sim.layout import OBS_DIM


@runtime_checkable
class Policy(Protocol):
    """Decides actions for a batch of observations."""

    #: Registry name of the policy ("apf", "iqn", ...).
    name: str

    def act(self, obs: np.ndarray) -> np.ndarray:
        """obs: float [B, 39] -> int64 [B] action indices in 0..8."""
        ...

    def act_with_info(self, obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Like `act`, plus a dict of per-observation arrays (leading dim B)."""
        ...


def is_stochastic(policy: Policy) -> bool:
    """Whether the policy's decisions depend on its seed: its `stochastic` attribute (the
    IQN policies with random quantile samples, also behind the safety layer), False for a
    policy without one (DQN, APF, RVO, steer-to-goal decide deterministically)."""
    return bool(getattr(policy, "stochastic", False))


def check_obs(obs: np.ndarray) -> np.ndarray:
    """Validate and return obs as a float64 [B, 39] array (a single [39] vector becomes B=1)."""
    arr = np.asarray(obs, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != OBS_DIM:
        raise ValueError(f"observations must have shape [B, {OBS_DIM}], got {arr.shape}")
    return arr


# name -> "module:attribute" (a callable taking **params and returning a Policy)
_REGISTRY: dict[str, str | Callable[..., Policy]] = {
    "apf": "asvnav.policies.apf:APFPolicy",
    "rvo": "asvnav.policies.rvo:RVOPolicy",
    "steer": "asvnav.policies.steer:SteerToGoalPolicy",
    "iqn": "asvnav.policies.learned:make_iqn",
    "adaptive-iqn": "asvnav.policies.learned:make_adaptive_iqn",
    "dqn": "asvnav.policies.learned:make_dqn",
}


def register_policy(name: str, factory: str | Callable[..., Policy]) -> None:
    """Register a policy factory (a callable or a lazy "module:attribute" string)."""
    _REGISTRY[name] = factory


#: Suffix of a policy name that puts the policy behind the safety layer
#: (`asvnav.policies.shield`), e.g. "adaptive-iqn+shield".
SHIELD_SUFFIX = "+shield"
#: The policies a vessel process (`asvnav vessel`) runs: each base policy, also behind the
#: safety layer (docs/safety.md).
VESSEL_BASE_POLICIES = ("adaptive-iqn", "iqn", "dqn", "apf", "rvo")
VESSEL_POLICIES = VESSEL_BASE_POLICIES + tuple(p + SHIELD_SUFFIX for p in VESSEL_BASE_POLICIES)


def policy_names() -> list[str]:
    """Names accepted by `make_policy` (each registered name also with "+shield")."""
    return sorted(list(_REGISTRY) + [n + SHIELD_SUFFIX for n in _REGISTRY])


def _shielded_factory(base_name: str) -> Callable[..., Policy]:
    def factory(**params: Any) -> Policy:
        from asvnav.policies.shield import ShieldedPolicy, split_shield_params

        base_params, shield_params = split_shield_params(params)
        base = resolve_factory(base_name)
        if "seed" in base_params and unexpected_params(base_name, {"seed": 0}):
            del base_params["seed"]  # a harness passes a seed to every policy that takes one
        return ShieldedPolicy(base(**base_params), **shield_params)

    factory.__doc__ = f"{base_name} behind the safety layer (shield_* parameters)"
    return factory


def resolve_factory(name: str) -> Callable[..., Policy]:
    """The factory registered as `name` (importing its module on first use); a name with
    the "+shield" suffix gives its base policy behind the safety layer."""
    if name.endswith(SHIELD_SUFFIX) and name[: -len(SHIELD_SUFFIX)] in _REGISTRY:
        return _shielded_factory(name[: -len(SHIELD_SUFFIX)])
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise ValueError(
            f"unknown policy {name!r}; choose one of {', '.join(policy_names())}"
        ) from None
    if isinstance(factory, str):
        module_name, _, attr = factory.partition(":")
        factory = getattr(importlib.import_module(module_name), attr)
        _REGISTRY[name] = factory
    return factory


def unexpected_params(name: str, params: Mapping[str, Any]) -> list[str]:
    """The keys of `params` that policy `name`'s factory does not take (none if it takes
    **kwargs). Raises ValueError for an unknown name."""
    if name.endswith(SHIELD_SUFFIX):
        from asvnav.policies.shield import SHIELD_PARAMS

        resolve_factory(name)  # unknown base names raise here
        base = {k: v for k, v in params.items() if not k.startswith("shield_")}
        return (unexpected_params(name[: -len(SHIELD_SUFFIX)], base)
                + [k for k in params if k.startswith("shield_") and k not in SHIELD_PARAMS])
    factory = resolve_factory(name)
    try:
        sig = inspect.signature(factory)
    except (TypeError, ValueError):
        return []
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in sig.parameters.values()):
        return []
    return [k for k in params if k not in sig.parameters]


def make_policy(name: str, **params: Any) -> Policy:
    """Create the policy registered as `name` with the given parameters."""
    return resolve_factory(name)(**params)
