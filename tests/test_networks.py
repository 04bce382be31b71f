"""IQN/DQN torch networks: reference weights load directly, forward parity, export wrappers."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from asvnav.training.networks import (
    DQN,
    IQN,
    DQNExportWrapper,
    IQNExportWrapper,
    build_network,
    detect_algo,
    export_wrapper,
)

DATA = Path(__file__).parent / "data"
REF = DATA / "reference_pretrained"


@pytest.fixture(scope="module")
def forward() -> dict[str, np.ndarray]:
    with gzip.open(DATA / "forward_seed5.json.gz", "rt") as fh:
        raw = json.load(fh)
    return {k: np.asarray(v) for k, v in raw.items() if k != "note"}


def _load(algo: str) -> IQN | DQN:
    d = REF / algo.upper()
    name = "network_params.pth" if algo == "iqn" else "dqn_network_params.pth"
    params = json.loads(next(d.glob("*.json")).read_text())
    net = build_network(algo, params)
    net.load_state_dict(torch.load(d / name, map_location="cpu", weights_only=True))
    return net.eval()


def _within(ours: np.ndarray, ref: np.ndarray, rel: float = 1e-5) -> float:
    """max abs diff, asserted <= rel * max(1, max|ref|); returns the diff."""
    diff = float(np.max(np.abs(ours - ref)))
    assert diff <= rel * max(1.0, float(np.max(np.abs(ref)))), diff
    return diff


def test_reference_state_dicts_load_without_key_mapping() -> None:
    for algo in ("iqn", "dqn"):
        d = REF / algo.upper()
        sd = torch.load(next(d.glob("*.pth")), map_location="cpu", weights_only=True)
        net = build_network(algo)
        assert set(net.state_dict()) == set(sd)
        net.load_state_dict(sd, strict=True)
        assert detect_algo(sd) == algo


def test_iqn_forward_matches_reference(forward: dict[str, np.ndarray]) -> None:
    net = _load("iqn")
    obs = torch.tensor(forward["observations"], dtype=torch.float32)
    taus = torch.tensor(forward["taus"], dtype=torch.float32)
    cvar = torch.tensor(forward["cvar"], dtype=torch.float32)
    with torch.no_grad():
        quantiles = net(obs, taus * cvar[:, None]).numpy()
    assert quantiles.shape == (256, 32, 9)
    _within(quantiles, forward["iqn_quantiles"])
    greedy = quantiles.mean(axis=1).argmax(axis=1)
    np.testing.assert_array_equal(greedy, forward["iqn_greedy_action"])


def test_dqn_forward_matches_reference(forward: dict[str, np.ndarray]) -> None:
    net = _load("dqn")
    with torch.no_grad():
        q = net(torch.tensor(forward["observations"], dtype=torch.float32)).numpy()
    _within(q, forward["dqn_q"])
    np.testing.assert_array_equal(q.argmax(axis=1), forward["dqn_greedy_action"])


def test_iqn_quantile_samples_are_an_input() -> None:
    torch.manual_seed(0)
    net = build_network("iqn").eval()
    obs = torch.randn(3, 39)
    taus = torch.rand(3, 5)
    with torch.no_grad():
        torch.manual_seed(1)
        a = net(obs, taus)
        torch.manual_seed(2)  # a network that drew its own samples would now differ
        b = net(obs, taus.clone())
        c = net(obs, torch.rand(3, 5))
        # each row depends on its own taus only: change row 1's, rows 0 and 2 stay
        other = taus.clone()
        other[1] = torch.rand(5)
        d = net(obs, other)
        rows = [net(obs[i : i + 1], taus[i : i + 1])[0] for i in range(3)]
    assert a.shape == (3, 5, 9)
    assert torch.equal(a, b)  # a function of (obs, taus) alone, no hidden sampling
    assert not torch.allclose(a, c)
    assert torch.equal(d[[0, 2]], a[[0, 2]]) and not torch.allclose(d[1], a[1])
    torch.testing.assert_close(torch.stack(rows), a)


def test_export_wrapper_forms_distorted_taus_and_mean() -> None:
    torch.manual_seed(1)
    net = build_network("iqn").eval()
    wrapper = export_wrapper(net)
    assert isinstance(wrapper, IQNExportWrapper)
    obs, taus, cvar = torch.randn(4, 39), torch.rand(4, 6), torch.rand(4)
    with torch.no_grad():
        quantiles, q = wrapper(obs, taus, cvar)
        expected = net(obs, taus * cvar[:, None])
    torch.testing.assert_close(quantiles, expected, rtol=0, atol=1e-5)
    torch.testing.assert_close(q, expected.mean(dim=1), rtol=0, atol=1e-5)


def test_fused_encoder_equals_the_three_encoders() -> None:
    net = _load("iqn")
    obs = torch.tensor(np.random.default_rng(0).normal(0, 10, (64, 39)), dtype=torch.float32)
    with torch.no_grad():
        fused = torch.relu(net.fused_encoder()(obs))
        torch.testing.assert_close(fused, net.encode(obs), rtol=0, atol=1e-4)
        dqn = _load("dqn")
        wrapped = DQNExportWrapper(dqn)(obs)
        torch.testing.assert_close(wrapped, dqn(obs), rtol=0, atol=1e-4)


def test_build_network_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="unknown algorithm"):
        build_network("ppo")
    with pytest.raises(ValueError, match="'self_dimension' is 5; asvnav's observation"):
        build_network("dqn", {"self_dimension": 5})  # refused before any layer is made
    with pytest.raises(ValueError, match="add up to 39"):  # the constructor's own check
        DQN(self_dimension=5)
    for bad in ({"hidden_dimension": 10**12}, {"hidden_dimension": "8"}, [1]):
        with pytest.raises(ValueError, match="network parameter"):
            build_network("dqn", bad)  # type: ignore[arg-type]
    assert build_network("dqn", {"seed": 7, "hidden_dimension": 16}).hidden_layer.out_features == 16
