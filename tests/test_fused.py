"""The compiled single-observation path of the numpy actor (agents.fused) against the numpy path and torch."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")

from agents import fused  # noqa: E402
from agents.export import NumpyActor  # noqa: E402

pytestmark = pytest.mark.skipif(not fused.available(), reason="the compiled path needs numba (the 'fast' extra)")


def _dense(rng: np.random.Generator, widths: list[int], activation: str) -> list[tuple]:
    layers: list[tuple] = []
    for n_in, n_out in zip(widths[:-1], widths[1:], strict=True):
        w = (rng.normal(size=(n_in, n_out)) / np.sqrt(n_in)).astype(np.float32)
        layers += [("linear", w, rng.normal(size=n_out).astype(np.float32) * 0.1), ("act", activation)]
    return layers[:-1]  # no activation after the output layer


@pytest.mark.parametrize("activation", ["tanh", "relu"])
@pytest.mark.parametrize("widths", [[7, 2], [7, 16, 2], [7, 32, 16, 8, 2]])
def test_the_compiled_path_equals_the_numpy_path(widths: list[int], activation: str) -> None:
    rng = np.random.default_rng(len(widths))
    layers = _dense(rng, widths, activation)
    mean, std = rng.normal(size=widths[0]), rng.uniform(0.2, 2.0, size=widths[0])
    compiled, plain = NumpyActor(layers, mean, std, clip_obs=3.0), NumpyActor(layers, mean, std, 3.0, compiled=False)
    assert compiled.backend == "numba" and plain.backend == "numpy"
    obs = (rng.normal(size=(200, widths[0])) * 4).astype(np.float32)  # some entries beyond the clip
    expected = plain(obs)
    np.testing.assert_allclose(np.stack([compiled.one(o) for o in obs]), expected, atol=2e-6)
    np.testing.assert_allclose(np.stack([plain.one(o) for o in obs]), expected, atol=2e-6)


def test_the_compiled_tanh_is_numpys_to_float32_rounding() -> None:
    # One unit: tanh(1 * x + 0) through an identity output layer, so the action is the activation itself.
    one = np.ones((1, 1), np.float32)
    layers = [("linear", one, np.zeros(1, np.float32)), ("act", "tanh"), ("linear", one, np.zeros(1, np.float32))]
    actor = NumpyActor(layers, clip_obs=20.0)
    x = np.concatenate([np.linspace(-20, 20, 40001), np.geomspace(1e-12, 1e-2, 200), -np.geomspace(1e-12, 1e-2, 200)])
    x = x.astype(np.float32)
    got = np.array([actor.one(v.reshape(1))[0] for v in x])
    expected = np.tanh(x)
    assert np.abs(got - expected).max() <= 3e-7
    tiny = np.abs(x) < 1e-2
    np.testing.assert_allclose(got[tiny], expected[tiny], rtol=4e-7)  # relative accuracy near zero too


def test_the_compiled_path_runs_a_twin_network_as_its_two_branches() -> None:
    from test_anchor import LAYOUT, actor_layers, anchored_policy, torch_action

    for widths in ([16, 8], [16, 8, 8]):
        policy, _ = anchored_policy(widths, seed=3)
        layers = actor_layers(policy)
        rng = np.random.default_rng(4)
        mean, std = rng.normal(size=LAYOUT.size), rng.uniform(0.5, 2.0, size=LAYOUT.size)
        actor = NumpyActor(layers, mean, std)
        assert actor.twin is not None and actor.backend == "numba"
        obs = (rng.normal(size=(100, LAYOUT.size)) * 2).astype(np.float32)
        expected = torch_action(policy, obs, mean, std)
        np.testing.assert_allclose(np.stack([actor.one(o) for o in obs]), expected, atol=2e-6)
        # The anchored first layer is stored once (the second branch drops the pose error's rows)...
        assert len(actor._dropped) == 4 and actor._table[0, 2] == widths[0]
        # ...and a twin whose first layer's halves are unrelated is run with both halves.
        first = layers[0][1].copy()
        first[:, widths[0] :] = rng.normal(size=(LAYOUT.size, widths[0]))
        unrelated = [("linear", first, layers[0][2]), *layers[1:]]
        compiled, plain = NumpyActor(unrelated, mean, std), NumpyActor(unrelated, mean, std, compiled=False)
        assert compiled.twin is not None and len(compiled._dropped) == 0 and compiled._table[0, 5] == -1
        np.testing.assert_allclose(
            np.stack([compiled.one(o) for o in obs]), np.stack([plain.one(o) for o in obs]), atol=2e-6
        )


def test_layers_the_compiled_path_does_not_know_run_in_numpy() -> None:
    rng = np.random.default_rng(5)
    elu = _dense(rng, [4, 8, 2], "elu")
    assert fused.pack(elu, None, None, 10.0) is None and NumpyActor(elu).backend == "numpy"
    with pytest.raises(ValueError, match="tanh and relu"):
        NumpyActor(elu, compiled=True)
    with pytest.raises(ValueError, match=r"compiled='yes'.*None, True, False"):
        NumpyActor(elu, compiled="yes")  # type: ignore[arg-type]
    twice = [*_dense(rng, [4, 8, 2], "tanh"), ("act", "tanh")]
    assert NumpyActor(twice, squash="tanh").backend == "numpy"  # two activations in a row
    # SAC's squash is one more tanh after the output layer, compiled with it.
    layers = _dense(rng, [4, 8, 2], "relu")
    squashed = NumpyActor(layers, squash="tanh")
    assert squashed.backend == "numba"
    obs = rng.normal(size=(50, 4)).astype(np.float32)
    np.testing.assert_allclose(np.stack([squashed.one(o) for o in obs]), squashed(obs), atol=2e-6)


def test_the_compiled_path_keeps_the_numpy_paths_rules_at_the_edges() -> None:
    rng = np.random.default_rng(7)
    layers = _dense(rng, [3, 8, 2], "tanh")
    # Without normalization nothing is clipped, on either path.
    bare, bare_numpy = NumpyActor(layers), NumpyActor(layers, compiled=False)
    big = np.array([50.0, -30.0, 12.0], np.float32)
    np.testing.assert_allclose(bare.one(big), bare_numpy.one(big), atol=2e-6)
    # A NaN observation gives the action numpy gives (no ZeroDivisionError from the compiled tanh).
    mean, std = rng.normal(size=3), np.ones(3)
    compiled, plain = NumpyActor(layers, mean, std), NumpyActor(layers, mean, std, compiled=False)
    nan = np.array([np.nan, 0.0, 0.0], np.float32)
    np.testing.assert_array_equal(np.isnan(compiled.one(nan)), np.isnan(plain.one(nan)))
    # An observation of another size is refused, not read past its end.
    with pytest.raises(ValueError, match="input size"):
        compiled.one(np.zeros(4, np.float32))


def test_compiled_true_without_numba_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(fused, "available", lambda: False)
    layers = _dense(np.random.default_rng(6), [4, 8, 2], "tanh")
    assert NumpyActor(layers).backend == "numpy"
    with pytest.raises(ValueError, match="numba"):
        NumpyActor(layers, compiled=True)
