"""SB3 models from a run configuration, and the zero initialisation that makes a residual agent start as its base."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecEnv
from torch import nn


def algo_class(algo: str) -> type[BaseAlgorithm]:
    """The SB3 class of ``algo`` (TQC from sb3-contrib).

    :raises ValueError: unknown algorithm.
    """
    if algo in ("bc", "dagger", "ars"):  # a distilled student, and one moved by agents.search: PPO policies
        return PPO
    if algo == "tqc":
        from sb3_contrib import TQC

        return TQC
    classes = {"ppo": PPO, "sac": SAC, "td3": TD3}
    if algo not in classes:
        # The names built here, in agents.config.ALGOS's order: agents.config imports this module, not back.
        raise ValueError(f"algo={algo!r} is not known; valid choices: {[*classes, 'tqc', 'bc', 'dagger', 'ars']}")
    return classes[algo]


_ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU}


def _policy_kwargs(raw: dict[str, Any]) -> dict[str, Any]:
    kwargs = dict(raw)
    if "activation_fn" in kwargs:
        name = kwargs["activation_fn"]
        if name not in _ACTIVATIONS:
            raise ValueError(f"policy_kwargs.activation_fn={name!r} is not known; valid choices: {list(_ACTIVATIONS)}")
        kwargs["activation_fn"] = _ACTIVATIONS[name]
    return kwargs


def make_model(
    algo: str,
    env: VecEnv,
    hyperparams: dict[str, Any],
    policy_kwargs: dict[str, Any],
    seed: int,
    device: str = "cpu",
    tensorboard_log: str | None = None,
    cls: type[BaseAlgorithm] | None = None,
) -> BaseAlgorithm:
    """A fresh SB3 model with an ``MlpPolicy``.

    :param algo: ``ppo``, ``sac``, ``td3`` or ``tqc``.
    :param env: the (normalized) training vec env.
    :param hyperparams: the constructor's arguments; ``action_noise_sigma`` becomes a ``NormalActionNoise``.
    :param policy_kwargs: ``policy_kwargs`` (``activation_fn`` by name).
    :param seed: the model's seed.
    :param device: torch device (CPU by default: these networks are small).
    :param tensorboard_log: TensorBoard directory, or None.
    :param cls: the class to build instead of ``algo``'s (e.g. :class:`TeacherRegularizedPPO`).
    """
    params = dict(hyperparams)
    sigma = params.pop("action_noise_sigma", None)
    if sigma is not None:
        dim = env.action_space.shape[0]
        params["action_noise"] = NormalActionNoise(np.zeros(dim), float(sigma) * np.ones(dim))
    cls = cls or algo_class(algo)
    try:
        return cls(
            "MlpPolicy",
            env,
            policy_kwargs=_policy_kwargs(policy_kwargs),
            seed=seed,
            device=device,
            tensorboard_log=tensorboard_log,
            verbose=0,
            **params,
        )
    except TypeError as exc:
        raise ValueError(
            f"a [hyperparams] or [policy_kwargs] entry is not an argument of {cls.__name__} or its MlpPolicy: {exc}"
        ) from exc
    except (AssertionError, ValueError) as exc:
        # SB3 checks some values by assert (PPO's batch_size > 1) or on use (SAC's ent_coef "auto_<number>"):
        # still a config error of one line, not a traceback.
        raise ValueError(
            f"{cls.__name__} refused the run's [hyperparams] or [policy_kwargs]: "
            f"{' '.join(str(exc).split()) or type(exc).__name__}"
        ) from None


def _last_linear(module: nn.Module) -> nn.Linear:
    layers = [m for m in module.modules() if isinstance(m, nn.Linear)]
    if not layers:
        raise ValueError(f"no linear layer in {module!r}")
    return layers[-1]


def mean_action_layer(model: BaseAlgorithm) -> nn.Linear:
    """The last linear layer of the actor's mean (deterministic) action: PPO's ``action_net``, SAC/TQC's
    ``actor.mu``, TD3's last layer of ``actor.mu`` (before its tanh)."""
    policy = model.policy
    if hasattr(policy, "action_net"):
        return policy.action_net
    actor = getattr(model, "actor", None)
    if actor is not None and hasattr(actor, "mu"):
        return _last_linear(actor.mu)
    raise ValueError(f"do not know the actor's output layer of {type(model).__name__}")


@torch.no_grad()
def zero_init_actor(model: BaseAlgorithm) -> None:
    """Zero the weights and bias of the actor's mean-action layer, so the deterministic action is exactly 0
    (PPO: the Gaussian's mean; SAC/TQC: ``tanh(0)``; TD3: ``tanh(0)``), whatever the observation.

    The residual over the base is then 0 and the agent's trajectory is the base's, bit for bit. Gradients to this
    layer are non-zero (they depend on the hidden activations), so learning starts at once. TD3's target actor is
    synchronised so its first targets are the base's too.
    """
    layer = mean_action_layer(model)
    layer.weight.zero_()
    if layer.bias is not None:
        layer.bias.zero_()
    target = getattr(model, "actor_target", None)
    if target is not None:
        target.load_state_dict(model.actor.state_dict())


def mean_action(policy: Any, obs: torch.Tensor) -> torch.Tensor:
    """The deterministic action (the Gaussian's mean) of an SB3 ``ActorCriticPolicy`` on normalized ``obs``."""
    features = policy.pi_features_extractor(obs)
    return policy.action_net(policy.mlp_extractor.forward_actor(features))


def actor_parameters(policy: Any) -> list[nn.Parameter]:
    """The parameters of an ``ActorCriticPolicy``'s deterministic action: the actor's MLP and its output layer."""
    return [
        *policy.mlp_extractor.policy_net.parameters(),
        *policy.action_net.parameters(),
        *policy.pi_features_extractor.parameters(),
    ]


class FrozenRunningMeanStd(RunningMeanStd):
    """Observation statistics that ``VecNormalize`` no longer updates: a fine-tuned student and its teacher must
    see the observation normalized as in distillation (drifting statistics move both away from what was taught)."""

    @classmethod
    def of(cls, rms: RunningMeanStd) -> FrozenRunningMeanStd:
        frozen = cls(shape=rms.mean.shape)
        frozen.mean, frozen.var, frozen.count = rms.mean.copy(), rms.var.copy(), rms.count
        return frozen

    def update(self, arr: np.ndarray) -> None:
        return None


class TeacherRegularizedPPO(PPO):
    """PPO that, after every update, pulls the actor's mean action toward a frozen teacher's on the rollout's
    observations: ``coef * ||mu(o) - mu_teacher(o)||^2`` minimized for ``n_epochs`` passes of ``batch_size``
    minibatches, with ``coef`` decaying linearly from ``teacher_coef`` to 0 over ``teacher_decay_steps`` env steps
    (never, when 0).

    For two Gaussians of the same standard deviation ``sigma`` the KL divergence is ``||mu - mu_t||^2 / (2
    sigma^2)``, so this is a cloning term toward the teacher, kept out of PPO's clipped objective so that PPO's
    own statistics (its ratio, its clip fraction) stay what they are. The teacher is a copy of the policy when
    :meth:`set_teacher` is called (after ``--init-from``: the distilled student), so fine-tuning starts at the
    teacher and may leave it as the term fades; ``agents.train`` then freezes the observation statistics
    (:class:`FrozenRunningMeanStd`), which student and teacher share. Saved and loaded as a plain PPO model (the
    teacher is not saved).
    """

    teacher: Any = None
    teacher_coef: float = 0.0
    teacher_decay_steps: int = 0

    def set_teacher(self, coef: float, decay_steps: int = 0) -> None:
        """Freeze a copy of the current policy as the teacher."""
        import copy

        self.teacher = copy.deepcopy(self.policy)
        self.teacher.set_training_mode(False)
        for p in self.teacher.parameters():
            p.requires_grad_(False)
        self.teacher_coef, self.teacher_decay_steps = float(coef), int(decay_steps)

    def current_teacher_coef(self) -> float:
        """The cloning term's weight now."""
        if self.teacher is None or self.teacher_coef <= 0:
            return 0.0
        if self.teacher_decay_steps <= 0:
            return self.teacher_coef
        return self.teacher_coef * max(0.0, 1.0 - self.num_timesteps / self.teacher_decay_steps)

    def train(self) -> None:
        super().train()
        coef = self.current_teacher_coef()
        self.logger.record("train/teacher_coef", coef)
        if coef <= 0.0:
            return
        obs = torch.as_tensor(
            self.rollout_buffer.observations.reshape(-1, *self.observation_space.shape), device=self.device
        ).float()
        with torch.no_grad():
            target = mean_action(self.teacher, obs)
        self.policy.set_training_mode(True)
        losses = []
        for _ in range(self.n_epochs):
            order = torch.randperm(len(obs), device=self.device)
            for start in range(0, len(obs), self.batch_size):
                idx = order[start : start + self.batch_size]
                err = mean_action(self.policy, obs[idx]) - target[idx]
                loss = coef * (err * err).sum(dim=1).mean()
                self.policy.optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()
                losses.append(loss.item())
        self.policy.set_training_mode(False)
        self.logger.record("train/teacher_loss", float(np.mean(losses)))

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "teacher"]
