"""A saved MLP agent as a plain numpy forward pass: its observation normalization, its actor's layers and its output
squashing, with no torch and no SB3 at call time.

SB3's ``predict`` on one observation costs about half a millisecond (tensor conversion, distribution objects,
checks), as much as ADRC+MPC's whole solve; the same network as a numpy float32 forward pass takes a few tens of
microseconds. :class:`NumpyActor` is what :class:`agents.saved.AgentPolicy` calls (``wmr-benchmark``, the robustness
suite, the videos), and what a user's loop can call::

    from agents.export import NumpyActor
    from agents.saved import load_agent

    actor = NumpyActor.from_agent(load_agent("agents/models/dagger-mpc/seed0"))
    action = actor(observation)          # the model's deterministic action, as SB3's predict gives it

It equals ``model.predict(vecnormalize.normalize_obs(obs), deterministic=True)`` to float32 rounding (tested for
PPO, SAC, TD3 and TQC). A network that is the difference of two equal branches (an anchored student's,
:mod:`agents.anchor`: block-diagonal hidden layers of equal blocks, an output layer ``(C, -C)`` without bias) is
recognized from its weights and runs as its two branches. :meth:`NumpyActor.save` writes it as one ``.npz`` file
(the arrays and the layer list), and :func:`load_actor` reads it back without torch.

:meth:`NumpyActor.one`, a control loop's single observation, is one compiled call where numba is installed
(:mod:`agents.fused`: 0.45-0.6 of numpy's time at a student's sizes); ``actor.backend`` says which path runs.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

#: Activations a layer list may name, as numpy functions that work in place on float32 arrays.
ACTIVATIONS = ("tanh", "relu", "elu", "leaky_relu")


def _activate(name: str, x: np.ndarray) -> np.ndarray:
    if name == "tanh":
        return np.tanh(x, out=x)
    if name == "relu":
        return np.maximum(x, 0.0, out=x)
    if name == "elu":
        return np.where(x > 0, x, np.expm1(np.minimum(x, 0.0))).astype(np.float32)
    if name == "leaky_relu":
        return np.where(x > 0, x, np.float32(0.01) * x).astype(np.float32)
    raise ValueError(f"activation {name!r} is not known; valid choices: {list(ACTIVATIONS)}")


class NumpyActor:
    """The deterministic action of an MLP actor: ``squash(layers(clip((obs - mean) / std, -clip, clip)))``, then
    clipped to ``[-1, 1]`` (the agents' action space).

    :param layers: ``("linear", W, b)`` (``x @ W + b``, float32) and ``("act", name)`` entries, in order.
    :param mean: the observation's normalization mean, or None (no normalization).
    :param std: ``sqrt(var + epsilon)`` of the normalization.
    :param clip_obs: the normalized observation's bound.
    :param squash: ``"none"`` (PPO: the Gaussian's mean) or ``"tanh"`` (SAC, TQC; TD3's last layer is a tanh
        activation of its own).
    :param compiled: :meth:`one` as one compiled call (:mod:`agents.fused`); None (default): where numba is
        installed and not turned off, for the layers it knows (tanh and relu). ``backend`` says which runs.
    :raises ValueError: an unknown squash or activation, or ``compiled=True`` without numba.
    """

    def __init__(
        self,
        layers: list[tuple],
        mean: np.ndarray | None = None,
        std: np.ndarray | None = None,
        clip_obs: float = 10.0,
        squash: str = "none",
        compiled: bool | None = None,
    ) -> None:
        from agents import fused

        if compiled not in (None, True, False):
            raise ValueError(f"compiled={compiled!r} is not known; valid choices: [None, True, False]")
        if compiled and not fused.available():
            raise ValueError("compiled=True needs numba (pip install 'wmrtrack[fast]') and WMR_GYM_NUMBA not 0")
        if squash not in ("none", "tanh"):
            raise ValueError(f"squash={squash!r} is not known; valid choices: ['none', 'tanh']")
        for layer in layers:
            if layer[0] == "act" and layer[1] not in ACTIVATIONS:
                raise ValueError(f"activation {layer[1]!r} is not known; valid choices: {list(ACTIVATIONS)}")
        self.layers = [
            (kind, *(np.ascontiguousarray(a, dtype=np.float32) for a in rest)) if kind == "linear" else (kind, *rest)
            for kind, *rest in layers
        ]
        self.mean = None if mean is None else np.asarray(mean, dtype=np.float64)
        self.inv_std = None if std is None else 1.0 / np.asarray(std, dtype=np.float64)
        self.clip_obs = float(clip_obs)
        self.squash = squash
        self.input_size = int(self.layers[0][1].shape[0])
        # The single-observation path (:meth:`one`): the normalization in float32 and buffers kept between calls.
        self._mean32 = None if self.mean is None else self.mean.astype(np.float32)
        self._inv32 = None if self.inv_std is None else self.inv_std.astype(np.float32)
        self._buffers = [np.empty(layer[1].shape[1], np.float32) for layer in self.layers if layer[0] == "linear"]
        # W transposed and contiguous: a matrix-vector product over rows is a fifth faster than x @ W.
        self._transposed = [np.ascontiguousarray(layer[1].T) for layer in self.layers if layer[0] == "linear"]
        self._input = np.empty(self.input_size, np.float32)
        #: The layers after the first of one branch, when the network is a difference of two (:func:`twin_branch`).
        self.twin = twin_branch(self.layers) if squash == "none" else None
        if self.twin is not None:
            self._twin_transposed = [np.ascontiguousarray(layer[1].T) for layer in self.twin if layer[0] == "linear"]
            self._twin_buffers = [
                (np.empty(w.shape[0], np.float32), np.empty(w.shape[0], np.float32)) for w in self._twin_transposed
            ]
        self._fused: Any = None
        if compiled or (compiled is None and fused.available()):
            own = self.layers if self.twin is None else self.layers[:1] + self.twin
            packed = fused.pack(
                own + ([("act", "tanh")] if squash == "tanh" else []),
                self._mean32,
                self._inv32,
                self.clip_obs,
                twin=self.twin is not None,
            )
            if packed is None and compiled:
                raise ValueError("compiled=True: the compiled path runs tanh and relu layers only")
            if packed is not None:
                self._fused = fused.forward_one()
                self._params, self._table, self._dropped = packed
                self._work = fused.work_buffer(self._table)
        #: ``"numba"`` where :meth:`one` is one compiled call, ``"numpy"`` otherwise.
        self.backend = "numpy" if self._fused is None else "numba"

    def __call__(self, observation: Any) -> np.ndarray:
        """The action(s) for one observation ``(dim,)`` or a batch ``(n, dim)``, float32 in ``[-1, 1]``."""
        x = np.asarray(observation)
        if x.shape[-1:] != (self.input_size,):
            raise ValueError(
                f"observation has shape {x.shape}; this actor takes {self.input_size} entries on the last axis"
            )
        if self.mean is not None:
            # Normalized in float64 and cast, as SB3's VecNormalize.normalize_obs and AgentPolicy do.
            x = np.clip((x - self.mean) * self.inv_std, -self.clip_obs, self.clip_obs)
        x = x.astype(np.float32)
        if self.twin is not None:
            return np.clip(self._twin_forward(x), -1.0, 1.0)
        x = _forward(self.layers, x)
        if self.squash == "tanh":
            x = np.tanh(x)
        return np.clip(x, -1.0, 1.0)

    def one(self, observation: np.ndarray) -> np.ndarray:
        """The action for one float32 observation ``(dim,)``, unchecked and four times faster than :meth:`__call__`
        (the normalization in float32, no new arrays but the result): what a control loop calls every step. One
        compiled call where ``backend`` is ``"numba"`` (:mod:`agents.fused`), numpy's calls otherwise. Equal to
        :meth:`__call__` to float32 rounding."""
        if self._fused is not None:
            return self._fused(observation, self._params, self._table, self._dropped, self.twin is not None, self._work)
        x = self._input
        x[:] = observation
        if self._mean32 is not None:
            # ufuncs in place: np.clip's own overhead is three times a minimum and a maximum on these sizes.
            np.subtract(x, self._mean32, out=x)
            np.multiply(x, self._inv32, out=x)
            np.minimum(x, self.clip_obs, out=x)
            np.maximum(x, -self.clip_obs, out=x)
        if self.twin is not None:
            return np.maximum(np.minimum(self._twin_one(x), 1.0), -1.0)
        k = 0
        for layer in self.layers:
            if layer[0] == "linear":
                out = self._buffers[k]
                np.dot(self._transposed[k], x, out=out)
                np.add(out, layer[2], out=out)
                x = out
                k += 1
            else:
                x = _activate(layer[1], x)
        if self.squash == "tanh":
            x = np.tanh(x)
        return np.maximum(np.minimum(x, 1.0), -1.0)

    def _twin_forward(self, x: np.ndarray) -> np.ndarray:
        """The output of a twin network on normalized float32 ``x`` (``(dim,)`` or ``(n, dim)``): the first layer
        whole, then each branch's rows through the branch's layers, and the first branch's output less the
        second's."""
        assert self.twin is not None
        h = _forward(self.layers[:1], x)
        h = _forward(self.twin, h.reshape(h.shape[:-1] + (2, -1)))
        return h[..., 0, :] - h[..., 1, :]

    def _twin_one(self, x: np.ndarray) -> np.ndarray:
        """:meth:`_twin_forward` of one observation: each branch's matrix-vector products apart (a batch of two is
        no faster at these sizes), and one output product of the two branches' difference (the output layer is
        linear, so ``C h - C h' = C (h - h')``)."""
        assert self.twin is not None
        first = self._buffers[0]
        np.dot(self._transposed[0], x, out=first)
        np.add(first, self.layers[0][2], out=first)
        half = first.shape[0] // 2
        a, b = first[:half], first[half:]
        k = 0
        for layer in self.twin:
            if layer[0] != "linear":
                a, b = _activate(layer[1], a), _activate(layer[1], b)
            elif k < len(self._twin_transposed) - 1:
                out_a, out_b = self._twin_buffers[k]
                np.dot(self._twin_transposed[k], a, out=out_a)
                np.dot(self._twin_transposed[k], b, out=out_b)
                np.add(out_a, layer[2], out=out_a)
                np.add(out_b, layer[2], out=out_b)
                a, b = out_a, out_b
                k += 1
            else:
                out, _ = self._twin_buffers[k]
                np.subtract(a, b, out=a)
                np.dot(self._twin_transposed[k], a, out=out)
                return out  # the caller's clip makes the array it returns
        raise AssertionError("a twin network ends with its output layer")

    # --- from SB3 ------------------------------------------------------------------------------------------------

    @classmethod
    def from_agent(cls, agent: Any, compiled: bool | None = None) -> NumpyActor:
        """The actor of a loaded :class:`agents.saved.SavedAgent` (PPO, SAC, TD3 or TQC with an ``MlpPolicy``).

        :param compiled: as :class:`NumpyActor`'s.

        :raises ValueError: a policy that is not an MLP of known layers.
        """
        mean = std = None
        clip_obs = 10.0
        vn = agent.vecnormalize
        if vn is not None and getattr(vn, "norm_obs", True):
            mean, std, clip_obs = vn.obs_rms.mean, np.sqrt(vn.obs_rms.var + vn.epsilon), vn.clip_obs
        return cls(_sb3_layers(agent.model), mean=mean, std=std, clip_obs=clip_obs, compiled=compiled)

    # --- to and from a file --------------------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write the actor to one ``.npz`` file that :func:`load_actor` reads without torch."""
        arrays: dict[str, np.ndarray] = {}
        spec = []
        for i, layer in enumerate(self.layers):
            if layer[0] == "linear":
                arrays[f"W{i}"], arrays[f"b{i}"] = layer[1], layer[2]
                spec.append(["linear", i])
            else:
                spec.append(["act", layer[1]])
        if self.mean is not None:
            arrays["mean"], arrays["std"] = self.mean, 1.0 / self.inv_std
        meta = {"layers": spec, "clip_obs": self.clip_obs, "squash": self.squash}
        path = Path(path)
        np.savez(path, meta=np.array(json.dumps(meta)), **arrays)
        return path


def load_actor(path: str | Path) -> NumpyActor:
    """Read an actor written by :meth:`NumpyActor.save`.

    :raises ValueError: the file is not such an actor, naming it.
    """
    try:
        with np.load(path) as data:
            meta = json.loads(str(data["meta"]))
            layers = [
                ("linear", data[f"W{i}"], data[f"b{i}"]) if kind == "linear" else ("act", i)
                for kind, i in meta["layers"]
            ]
            mean = data["mean"] if "mean" in data else None
            std = data["std"] if "std" in data else None
    except (OSError, KeyError, ValueError, json.JSONDecodeError) as exc:
        raise ValueError(f"{str(path)!r} is not an actor written by NumpyActor.save ({exc})") from None
    return NumpyActor(layers, mean, std, meta["clip_obs"], meta["squash"])


def _forward(layers: list[tuple], x: np.ndarray) -> np.ndarray:
    """``layers`` on float32 ``x``, batched on the leading axes."""
    for layer in layers:
        if layer[0] == "linear":
            x = x @ layer[1]
            x += layer[2]
        else:
            x = _activate(layer[1], x)
    return x


def twin_branch(layers: list[tuple]) -> list[tuple] | None:
    """One branch's layers after the first when ``layers`` compute ``g(x) = f(x) - f'(x)`` with ``f`` and ``f'`` equal
    but for their first layer: every hidden linear layer block-diagonal with two equal blocks and equal biases,
    the output layer ``(C, -C)`` with zero bias and last; None otherwise (any other network). Exact equality: a
    network that merely comes close, such as an anchored student after PPO fine-tuning, runs as the dense network
    it is.

    :param layers: a :class:`NumpyActor`'s layer list (``("linear", W, b)`` with ``x @ W + b``, and ``("act", name)``).
    :return: the branch's layers after the first, or None.
    """
    linears = [k for k, layer in enumerate(layers) if layer[0] == "linear"]
    # Nothing may follow the output layer: a last activation of each branch does not commute with the difference.
    if len(linears) < 2 or layers[0][0] != "linear" or layers[0][1].shape[1] % 2 or linears[-1] != len(layers) - 1:
        return None
    branch: list[tuple] = []
    for k in range(1, len(layers)):
        layer = layers[k]
        if layer[0] != "linear":
            branch.append(layer)
            continue
        w, b = layer[1], layer[2]
        n_in = w.shape[0] // 2
        if w.shape[0] % 2:
            return None
        top, bottom = w[:n_in], w[n_in:]
        if k == linears[-1]:
            if b.any() or not np.array_equal(bottom, -top):
                return None
            branch.append(("linear", top, b))
            continue
        n_out = w.shape[1] // 2
        if w.shape[1] % 2 or top[:, n_out:].any() or bottom[:, :n_out].any():
            return None
        if not (np.array_equal(top[:, :n_out], bottom[:, n_out:]) and np.array_equal(b[:n_out], b[n_out:])):
            return None
        branch.append(("linear", np.ascontiguousarray(top[:, :n_out]), b[:n_out].copy()))
    return branch


def _sequential_layers(module: Any) -> list[tuple]:
    from torch import nn

    names = {nn.Tanh: "tanh", nn.ReLU: "relu", nn.ELU: "elu", nn.LeakyReLU: "leaky_relu"}
    out: list[tuple] = []
    for m in module if isinstance(module, nn.Sequential) else [module]:
        if isinstance(m, nn.Linear):
            bias = m.bias.detach().numpy() if m.bias is not None else np.zeros(m.out_features, np.float32)
            out.append(("linear", m.weight.detach().numpy().T, bias))
        elif isinstance(m, nn.Flatten | nn.Identity):
            continue
        elif type(m) in names:
            if isinstance(m, nn.LeakyReLU) and m.negative_slope != 0.01:
                raise ValueError(f"LeakyReLU with slope {m.negative_slope} is not supported (only 0.01)")
            out.append(("act", names[type(m)]))
        elif isinstance(m, nn.Sequential):
            out += _sequential_layers(m)
        else:
            raise ValueError(
                f"cannot export a {type(m).__name__} layer; only Linear layers and {sorted(names.values())} activations"
            )
    return out


def _sb3_layers(model: Any) -> list[tuple]:
    """The layers of an SB3 model's deterministic action (SAC's and TQC's tanh as a last activation)."""
    policy = model.policy
    if hasattr(policy, "action_net"):  # PPO's ActorCriticPolicy: the Gaussian's mean
        if getattr(policy, "squash_output", False):
            raise ValueError("cannot export a PPO policy with squash_output=True (a gSDE option)")
        return _sequential_layers(policy.mlp_extractor.policy_net) + _sequential_layers(policy.action_net)
    actor = getattr(policy, "actor", None)
    if actor is not None and hasattr(actor, "latent_pi"):  # SAC, TQC: tanh(mu(latent_pi(x)))
        return _sequential_layers(actor.latent_pi) + _sequential_layers(actor.mu) + [("act", "tanh")]
    if actor is not None and hasattr(actor, "mu"):  # TD3: mu ends with its own tanh
        return _sequential_layers(actor.mu)
    raise ValueError(f"cannot export the policy of {type(model).__name__}: not an MLP actor of a known shape")
