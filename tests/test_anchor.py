"""The anchored student (agents.anchor): its residual is zero on the reference, its saved network computes it, and
the numpy export runs that network as its two branches."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from gymnasium import spaces  # noqa: E402
from stable_baselines3.common.policies import ActorCriticPolicy  # noqa: E402

from agents.algos import mean_action  # noqa: E402
from agents.anchor import AnchoredFeedback, anchored_policy_kwargs, reference_entries  # noqa: E402
from wmr_gym.observation import ObservationLayout  # noqa: E402

LAYOUT = ObservationLayout(preview_steps=3, preview_dt=0.1)


def anchored_policy(widths: list[int], seed: int = 0) -> tuple[ActorCriticPolicy, AnchoredFeedback]:
    """A policy of doubled widths holding a randomized anchored branch (weights far from SB3's small output init)."""
    torch.manual_seed(seed)
    kwargs = anchored_policy_kwargs({"net_arch": widths})
    policy = ActorCriticPolicy(
        spaces.Box(-10, 10, (LAYOUT.size,), np.float32), spaces.Box(-1, 1, (2,), np.float32), lambda _: 1e-3, **kwargs
    )
    columns, _ = reference_entries(LAYOUT)
    anchor = AnchoredFeedback.from_policy(policy, columns, np.array([0.4, -0.3, 0.2, 1.1], np.float32))
    with torch.no_grad():
        for p in anchor.branch.parameters():
            p.normal_(0.0, 0.5)
    anchor.write(policy)
    return policy, anchor


def test_reference_entries_are_the_pose_error_on_the_reference() -> None:
    columns, values = reference_entries(LAYOUT)
    names = LAYOUT.field_names()
    assert [names[c] for c in columns] == ["x_e", "y_e", "sin_theta_e", "cos_theta_e"]
    assert values.tolist() == [0.0, 0.0, 0.0, 1.0]


def test_the_saved_network_is_the_anchored_residual_and_zero_on_the_reference() -> None:
    policy, anchor = anchored_policy([16, 8])
    x = torch.randn(64, LAYOUT.size) * 2
    with torch.no_grad():
        torch.testing.assert_close(mean_action(policy, x), anchor(x), atol=1e-5, rtol=0)
        on_reference = anchor.on_reference(x)
        assert torch.equal(on_reference[:, 4:], x[:, 4:])  # only the pose error moves
        assert mean_action(policy, on_reference).abs().max() < 1e-5
        assert anchor(x).abs().min() > 0  # and off the reference it is not zero
    # Reading the branch back from the saved network gives the same function.
    again = AnchoredFeedback.from_policy(policy, anchor.columns.numpy(), anchor.values.numpy())
    with torch.no_grad():
        torch.testing.assert_close(again(x), anchor(x), atol=1e-6, rtol=0)


def test_the_anchor_refuses_a_network_it_cannot_hold() -> None:
    assert anchored_policy_kwargs({"net_arch": [8, 4], "log_std_init": -2.0}) == {
        "net_arch": {"pi": [16, 8], "vf": [8, 4]},
        "log_std_init": -2.0,
    }
    assert anchored_policy_kwargs({"net_arch": {"pi": [8], "vf": [32]}})["net_arch"] == {"pi": [16], "vf": [32]}
    with pytest.raises(ValueError, match="net_arch"):
        anchored_policy_kwargs({"net_arch": "wide"})
    with pytest.raises(ValueError, match="at least one"):
        anchored_policy_kwargs({"net_arch": []})
    _, anchor = anchored_policy([16, 8])
    plain = ActorCriticPolicy(
        spaces.Box(-10, 10, (LAYOUT.size,), np.float32),
        spaces.Box(-1, 1, (2,), np.float32),
        lambda _: 1e-3,
        net_arch=[16, 8],
    )
    with pytest.raises(ValueError, match="anchored_policy_kwargs"):
        anchor.write(plain)  # a policy of the branch's own widths, not doubled


def actor_layers(policy: ActorCriticPolicy) -> list[tuple]:
    """A PPO policy's actor as a NumpyActor layer list (its hidden activations tanh)."""
    return [
        ("linear", m.weight.detach().numpy().T, m.bias.detach().numpy())
        if isinstance(m, torch.nn.Linear)
        else ("act", "tanh")
        for m in [*policy.mlp_extractor.policy_net, policy.action_net]
    ]


def torch_action(policy: ActorCriticPolicy, obs: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """The policy's clipped mean action on ``obs`` normalized as VecNormalize does (clip 10)."""
    x = np.clip((obs - mean) / std, -10, 10).astype(np.float32)
    with torch.no_grad():
        return np.clip(mean_action(policy, torch.as_tensor(x)).numpy(), -1, 1)


def test_the_numpy_actor_runs_the_anchored_network_as_two_branches(tmp_path: Path) -> None:
    from agents.export import NumpyActor, load_actor, twin_branch

    policy, _ = anchored_policy([16, 8], seed=1)
    layers = actor_layers(policy)
    rng = np.random.default_rng(2)
    mean, std = rng.normal(size=LAYOUT.size), rng.uniform(0.5, 2.0, size=LAYOUT.size)
    actor = NumpyActor(layers, mean, std, compiled=False)
    assert actor.twin is not None
    obs = (rng.normal(size=(100, LAYOUT.size)) * 2).astype(np.float32)
    expected = torch_action(policy, obs, mean, std)
    np.testing.assert_allclose(actor(obs), expected, atol=2e-6)
    np.testing.assert_allclose(np.stack([actor.one(o) for o in obs]), expected, atol=2e-6)
    assert load_actor(actor.save(tmp_path / "actor.npz")).twin is not None
    # A network that is not exactly the pair runs as the dense network it is.
    broken = [tuple(layer) for layer in layers]
    w = broken[2][1].copy()
    w[0, -1] = 1e-3
    broken[2] = ("linear", w, broken[2][2])
    assert twin_branch(broken) is None and NumpyActor(broken, mean, std).twin is None
    assert twin_branch([*layers, ("act", "tanh")]) is None  # a last activation does not commute with the difference
    plain = [
        ("linear", rng.normal(size=(LAYOUT.size, 8)).astype(np.float32), np.zeros(8, np.float32)),
        ("act", "tanh"),
        ("linear", rng.normal(size=(8, 2)).astype(np.float32), np.zeros(2, np.float32)),
    ]
    assert twin_branch(plain) is None
