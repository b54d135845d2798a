"""A distilled student whose feedback is zero on the reference by construction (``[distill] anchored = true``).

On the reference (``x_e = y_e = theta_e = 0``) ADRC+MPC's command is the reference's feed-forward ``u_r``: its
feedback is zero there, to the solver's tolerance. A fitted network's is not: a feedback of a few 1e-4 of the
normalized action moves the student's equilibrium off the reference, and it keeps a steady offset where the MPC
keeps none. The anchored student's residual is

    r(o) = f(o) - f(o on the reference),

``o on the reference`` being ``o`` with the pose error set to zero (:func:`reference_entries`). It is zero there
whatever ``f`` learned (to float32 rounding, about 1e-7 of the normalized action), so the student's command on the
reference is its base's; off it, ``r`` is as free as ``f``.

It is saved as a plain MLP twice as wide, so SB3 loads it as any PPO policy (PPO can fine-tune it, but its
gradients fill the zero blocks, so a fine-tuned student is no longer anchored): the first
layer holds ``f``'s on the observation and ``f``'s on the observation on the reference (the pose error's columns
zero, their normalized on-reference values folded into the bias), every hidden layer is the block-diagonal pair of
``f``'s, and the output layer is ``(C, -C)`` without bias. :mod:`agents.export` recognizes the pair and runs it as
its two branches; its compiled step (:mod:`agents.fused`) shares each pass over the weights between them and stores
the first layer once.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import nn


def reference_entries(layout: Any) -> tuple[np.ndarray, np.ndarray]:
    """The observation's pose-error entries and their values on the reference: ``x_e = y_e = 0``,
    ``sin theta_e = 0``, ``cos theta_e = 1``.

    :param layout: the env's :class:`wmr_gym.observation.ObservationLayout`.
    :return: ``(columns, values)``.
    """
    e, h = layout.tracking_error, layout.heading_error
    columns = np.array([*range(e.start, e.stop), *range(h.start, h.stop)], dtype=np.int64)
    return columns, np.array([0.0, 0.0, 0.0, 1.0])


def anchored_policy_kwargs(policy_kwargs: dict[str, Any]) -> dict[str, Any]:
    """``[policy_kwargs]`` of the saved network: each of the actor's widths doubled (the two branches side by side),
    the critic's unchanged.

    :param policy_kwargs: the config's ``[policy_kwargs]``, the widths of one branch.
    :return: the saved network's, ``net_arch`` as ``{pi = [...], vf = [...]}``.
    :raises ValueError: a ``net_arch`` that is neither a list of widths nor ``{pi = [...], vf = [...]}``.
    """
    kwargs = dict(policy_kwargs)
    arch = kwargs.get("net_arch", [64, 64])  # SB3's default for PPO's MlpPolicy
    if isinstance(arch, dict) and isinstance(arch.get("pi"), list):
        pi, vf = arch["pi"], arch.get("vf", arch["pi"])
    elif isinstance(arch, list):
        pi, vf = arch, arch
    else:
        raise ValueError(
            f"[policy_kwargs] net_arch={arch!r}: an anchored student needs a list of widths or "
            "{pi = [...], vf = [...]}"
        )
    if not pi:
        raise ValueError("[policy_kwargs] net_arch has no actor layer: an anchored student needs at least one")
    kwargs["net_arch"] = {"pi": [2 * int(w) for w in pi], "vf": list(vf)}
    return kwargs


class AnchoredFeedback(nn.Module):
    """``r(x) = f(x) - f(x on the reference)`` on normalized observations ``x``: the function the anchored student's
    fit trains, with ``f`` a copy of one branch of the saved network.

    :param branch: ``f``, linear layers and activations ending in the output layer.
    :param columns: the pose error's entries of the (normalized) observation.
    :param values: their normalized values on the reference.
    """

    def __init__(self, branch: nn.Sequential, columns: np.ndarray, values: np.ndarray) -> None:
        super().__init__()
        self.branch = branch
        self.register_buffer("columns", torch.as_tensor(np.asarray(columns, dtype=np.int64)))
        self.register_buffer("values", torch.as_tensor(np.asarray(values, dtype=np.float32)))

    def on_reference(self, x: torch.Tensor) -> torch.Tensor:
        x0 = x.clone()
        x0[:, self.columns] = self.values
        return x0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.branch(x) - self.branch(self.on_reference(x))

    @property
    def first_layer(self) -> nn.Linear:
        return next(m for m in self.branch if isinstance(m, nn.Linear))

    @classmethod
    def from_policy(cls, policy: Any, columns: np.ndarray, values: np.ndarray) -> AnchoredFeedback:
        """``f`` from the first half of an SB3 ``ActorCriticPolicy`` of doubled widths
        (:func:`anchored_policy_kwargs`): a fresh policy gives ``f`` the top-left blocks of SB3's orthogonal
        initialization (their gain about 1/sqrt(2) of a fresh layer's), a saved anchored one its fitted branch.

        :param policy: the policy.
        :param columns: the pose error's entries (:func:`reference_entries`).
        :param values: their normalized values on the reference.
        """
        layers: list[nn.Module] = []
        modules = [*policy.mlp_extractor.policy_net, policy.action_net]
        linears = [m for m in modules if isinstance(m, nn.Linear)]
        for m in modules:
            if isinstance(m, nn.Linear):
                last = m is linears[-1]
                n_in = m.in_features if m is linears[0] else m.in_features // 2
                n_out = m.out_features if last else m.out_features // 2
                layer = nn.Linear(n_in, n_out)
                with torch.no_grad():
                    layer.weight.copy_(m.weight[:n_out, :n_in])
                    layer.bias.copy_(m.bias[:n_out] if not last else torch.zeros(n_out))
                layers.append(layer)
            else:
                layers.append(copy.deepcopy(m))
        return cls(nn.Sequential(*layers), columns, values)

    @torch.no_grad()
    def write(self, policy: Any) -> None:
        """Set the policy's actor to ``r``: the block form of the module docstring.

        :param policy: an SB3 ``ActorCriticPolicy`` built with :func:`anchored_policy_kwargs` of this branch's widths.
        :raises ValueError: a policy of other widths or depth, naming the layer.
        """
        linears = [m for m in self.branch if isinstance(m, nn.Linear)]
        targets = [m for m in [*policy.mlp_extractor.policy_net, policy.action_net] if isinstance(m, nn.Linear)]
        if len(linears) != len(targets):
            raise ValueError(
                f"the policy has {len(targets)} linear layers, the anchored branch {len(linears)}: build the policy "
                "with anchored_policy_kwargs of the branch's [policy_kwargs]"
            )
        for k, (src, dst) in enumerate(zip(linears, targets)):
            w, b = src.weight, src.bias
            n_out, n_in = w.shape
            if k == 0:
                expected = (2 * n_out, n_in)
            elif k == len(linears) - 1:
                expected = (n_out, 2 * n_in)
            else:
                expected = (2 * n_out, 2 * n_in)
            if tuple(dst.weight.shape) != expected:
                raise ValueError(
                    f"layer {k} of the policy is {tuple(dst.weight.shape)}, the anchored branch needs {expected}: "
                    "build the policy with anchored_policy_kwargs"
                )
            dst.weight.zero_()
            if k == 0:
                dst.weight[:n_out] = w
                dst.weight[n_out:] = w
                dst.weight[n_out:, self.columns] = 0.0
                dst.bias[:n_out] = b
                dst.bias[n_out:] = b + w[:, self.columns] @ self.values
            elif k == len(linears) - 1:
                dst.weight[:, :n_in] = w
                dst.weight[:, n_in:] = -w
                dst.bias.zero_()
            else:
                dst.weight[:n_out, :n_in] = w
                dst.weight[n_out:, n_in:] = w
                dst.bias[:n_out] = b
                dst.bias[n_out:] = b
