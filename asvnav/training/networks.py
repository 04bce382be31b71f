"""IQN and DQN networks (torch), laid out like the paper's reference networks.

Observation [B, 39] is split into the self part [0:4], the static obstacles [4:19] and the
other vessels [19:39]; each part has its own encoder (Linear + ReLU): 4 -> 32, 15 -> 120,
20 -> 160. The 312 concatenated features go through 312 -> 156 -> 156 (ReLU) -> 9.

The IQN multiplies the 312 features elementwise by a quantile embedding
ReLU(Linear(64 -> 312)(cos(pi * i * tau'))), i = 0..63, before the hidden layers. Quantile
samples are an *input* of `IQN.forward` (already distorted, tau' = phi * tau), so the
forward pass is deterministic and exportable; `IQNExportWrapper` forms tau' inside the
graph from raw taus and the CVaR threshold phi.

Parameter names equal the reference implementation's (`self_encoder.0`, `static_encoder.0`,
`dynamic_encoder.0`, `cos_embedding`, `hidden_layer`, `hidden_layer_2`, `output_layer`), so
a reference `state_dict` loads with `load_state_dict` directly, no key mapping needed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, cast

import torch
from torch import nn

from asvnav.sim.layout import DYNAMIC_SLICE, N_ACTIONS, OBS_DIM, SELF_DIM, STATIC_SLICE

#: Number of cosine basis functions of the quantile embedding.
N_COS = 64

#: Constructor parameters of the paper's networks (same keys as the reference json files).
DEFAULT_NET_PARAMS: dict[str, int] = {
    "self_dimension": SELF_DIM,
    "static_dimension": STATIC_SLICE.stop - STATIC_SLICE.start,
    "dynamic_dimension": DYNAMIC_SLICE.stop - DYNAMIC_SLICE.start,
    "self_feature_dimension": 32,
    "static_feature_dimension": 120,
    "dynamic_feature_dimension": 160,
    "hidden_dimension": 156,
    "action_size": N_ACTIONS,
}

ALGOS = ("iqn", "dqn")


class _Encoders(nn.Module):
    """Shared observation encoders and hidden layers of IQN and DQN."""

    def __init__(
        self,
        self_dimension: int = 4,
        static_dimension: int = 15,
        dynamic_dimension: int = 20,
        self_feature_dimension: int = 32,
        static_feature_dimension: int = 120,
        dynamic_feature_dimension: int = 160,
        hidden_dimension: int = 156,
        action_size: int = 9,
    ) -> None:
        super().__init__()
        if self_dimension + static_dimension + dynamic_dimension != OBS_DIM:
            raise ValueError(
                f"encoder input dimensions must add up to {OBS_DIM}, got "
                f"{self_dimension}+{static_dimension}+{dynamic_dimension}"
            )
        self.net_params: dict[str, int] = {
            "self_dimension": self_dimension,
            "static_dimension": static_dimension,
            "dynamic_dimension": dynamic_dimension,
            "self_feature_dimension": self_feature_dimension,
            "static_feature_dimension": static_feature_dimension,
            "dynamic_feature_dimension": dynamic_feature_dimension,
            "hidden_dimension": hidden_dimension,
            "action_size": action_size,
        }
        self._s0 = self_dimension
        self._s1 = self_dimension + static_dimension
        self.feature_dimension = (
            self_feature_dimension + static_feature_dimension + dynamic_feature_dimension
        )
        self.self_encoder = nn.Sequential(
            nn.Linear(self_dimension, self_feature_dimension), nn.ReLU()
        )
        self.static_encoder = nn.Sequential(
            nn.Linear(static_dimension, static_feature_dimension), nn.ReLU()
        )
        self.dynamic_encoder = nn.Sequential(
            nn.Linear(dynamic_dimension, dynamic_feature_dimension), nn.ReLU()
        )
        self.hidden_layer = nn.Linear(self.feature_dimension, hidden_dimension)
        self.hidden_layer_2 = nn.Linear(hidden_dimension, hidden_dimension)
        self.output_layer = nn.Linear(hidden_dimension, action_size)

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [B, 39] -> concatenated features [B, 312]."""
        return torch.cat(
            (
                self.self_encoder(obs[:, : self._s0]),
                self.static_encoder(obs[:, self._s0 : self._s1]),
                self.dynamic_encoder(obs[:, self._s1 :]),
            ),
            dim=-1,
        )

    def encoder_linears(self) -> tuple[nn.Linear, nn.Linear, nn.Linear]:
        """The Linear layers of the self, static and dynamic encoders (not copies)."""
        return (cast(nn.Linear, self.self_encoder[0]), cast(nn.Linear, self.static_encoder[0]),
                cast(nn.Linear, self.dynamic_encoder[0]))

    def fused_encoder(self) -> nn.Linear:
        """The three encoders as one block-diagonal Linear 39 -> 312 (a copy of the current
        weights; ReLU not included). Same function, fewer graph nodes for export."""
        encoders = self.encoder_linears()
        fused = nn.Linear(sum(e.in_features for e in encoders), self.feature_dimension)
        with torch.no_grad():
            fused.weight.zero_()
            row = col = 0
            for enc in encoders:
                fused.weight[row : row + enc.out_features, col : col + enc.in_features] = enc.weight
                fused.bias[row : row + enc.out_features] = enc.bias
                row += enc.out_features
                col += enc.in_features
        return fused.to(self.output_layer.weight.device)

    def head(self, x: torch.Tensor) -> torch.Tensor:
        """features [..., 312] -> action values [..., 9]."""
        x = torch.relu(self.hidden_layer(x))
        x = torch.relu(self.hidden_layer_2(x))
        return self.output_layer(x)


class DQN(_Encoders):
    """Deep Q-network: obs [B, 39] -> Q [B, 9]."""

    algo = "dqn"

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """obs float32 [B, 39] -> Q values [B, 9]."""
        return self.head(self.encode(obs))


class IQN(_Encoders):
    """Implicit quantile network: (obs [B, 39], taus [B, K]) -> quantiles [B, K, 9]."""

    algo = "iqn"
    cos_basis: torch.Tensor  # a buffer: pi * i, i = 0..63, float32 [64]

    def __init__(self, **params: int) -> None:
        super().__init__(**params)
        self.cos_embedding = nn.Linear(N_COS, self.feature_dimension)
        # pi * i, i = 0..63; not persistent, so state_dict keys match the reference.
        self.register_buffer(
            "cos_basis", math.pi * torch.arange(N_COS, dtype=torch.float32), persistent=False
        )

    def quantile_embedding(self, taus: torch.Tensor) -> torch.Tensor:
        """taus [B, K] (already distorted) -> embedding [B, K, 312]."""
        cos = torch.cos(taus.unsqueeze(-1) * self.cos_basis)  # [B, K, 64]
        return torch.relu(self.cos_embedding(cos))

    def forward(self, obs: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        """obs float32 [B, 39], taus float32 [B, K] (tau' = phi * tau) -> quantiles [B, K, 9]."""
        features = self.encode(obs).unsqueeze(1)  # [B, 1, 312]
        return self.head(features * self.quantile_embedding(taus))


class IQNExportWrapper(nn.Module):
    """Graph for export: (obs [B,39], taus [B,K], cvar [B]) -> (quantiles [B,K,9], q [B,9]).

    tau' = cvar * tau is formed inside the graph; q is the mean of the quantiles over K.
    The encoders are fused into one block-diagonal Linear (`fused_encoder`), a snapshot of
    the weights at construction: build the wrapper right before exporting.
    """

    def __init__(self, net: IQN) -> None:
        super().__init__()
        self.net = net
        self.encoder = net.fused_encoder()

    def forward(
        self, obs: torch.Tensor, taus: torch.Tensor, cvar: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """See the class docstring."""
        features = torch.relu(self.encoder(obs)).unsqueeze(1)  # [B, 1, 312]
        embedding = self.net.quantile_embedding(taus * cvar.unsqueeze(-1))  # [B, K, 312]
        quantiles = self.net.head(features * embedding)
        return quantiles, quantiles.mean(dim=1)


class DQNExportWrapper(nn.Module):
    """Graph for export: obs [B, 39] -> q [B, 9] (encoders fused as in IQNExportWrapper)."""

    def __init__(self, net: DQN) -> None:
        super().__init__()
        self.net = net
        self.encoder = net.fused_encoder()

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """obs float32 [B, 39] -> Q values [B, 9]."""
        return self.net.head(torch.relu(self.encoder(obs)))


#: The widest feature or hidden layer a checkpoint may ask for (the paper's is 160).
MAX_WIDTH = 4096


def check_net_params(net_params: Any) -> dict[str, int]:
    """The network's constructor parameters from a checkpoint or a reference json (which
    may come from anywhere): each known key an integer, the observation layout and action
    count asvnav's, the widths in 1..MAX_WIDTH; extra keys (the reference's "seed") are
    ignored. Raises ValueError naming the key."""
    if not isinstance(net_params, Mapping):
        raise ValueError(f"network parameters must be an object, got "
                         f"{type(net_params).__name__}")
    params = dict(DEFAULT_NET_PARAMS)
    for k, v in net_params.items():
        if k not in DEFAULT_NET_PARAMS:
            continue
        if type(v) is not int:
            raise ValueError(f"network parameter {k!r} must be an integer, got "
                             f"{str(v)[:40]!r}")
        if k.endswith("_feature_dimension") or k == "hidden_dimension":
            if not 1 <= v <= MAX_WIDTH:
                raise ValueError(f"network parameter {k!r} must be 1 to {MAX_WIDTH}, got {v}")
        elif v != DEFAULT_NET_PARAMS[k]:
            raise ValueError(f"network parameter {k!r} is {v}; asvnav's observation layout "
                             f"and action table need {DEFAULT_NET_PARAMS[k]}")
        params[k] = v
    return params


def build_network(algo: str, net_params: Mapping[str, Any] | None = None) -> IQN | DQN:
    """Create an untrained IQN or DQN. net_params: constructor parameters (checked by
    `check_net_params`; a ValueError says what is wrong)."""
    params = check_net_params(net_params or {})
    if algo == "iqn":
        return IQN(**params)
    if algo == "dqn":
        return DQN(**params)
    raise ValueError(f"unknown algorithm {algo!r}; expected one of {', '.join(ALGOS)}")


def detect_algo(state_dict: dict[str, Any]) -> str:
    """'iqn' if the state_dict has the quantile embedding (cos_embedding.*), else 'dqn'."""
    return "iqn" if any(isinstance(k, str) and k.startswith("cos_embedding.")
                        for k in state_dict) else "dqn"


def export_wrapper(net: IQN | DQN) -> IQNExportWrapper | DQNExportWrapper:
    """The module that `asvnav export` traces for `net`."""
    if isinstance(net, IQN):
        return IQNExportWrapper(net)
    if isinstance(net, DQN):
        return DQNExportWrapper(net)
    raise TypeError(f"expected an IQN or DQN network, got {type(net).__name__}")
