"""A trained policy out of a checkpoint: ``glucorl.load_policy(path)`` (docs/controllers.md).

A :class:`Policy` is one run's actor network with the environment settings it was trained
with (observation, action map), read safely from its checkpoint
(:func:`glucorl.agents.checkpoints.load`: ``torch.load(weights_only=True)``; an old or foreign
file that needs the full pickle only with ``trust=True``). It acts deterministically, as in
the paper's tests (protocol §6: a = tanh(μ), BatchNorm in eval mode), in three places:

* as a controller of the test protocol: ``policy(sim)`` (also ``policy.controller(sim)``) is
  a controller of the simulator's rows with ``act(sim)`` → insulin [B] (U/min) and
  ``reset(sim, rows)``, so ``policy`` itself is a controller factory for
  :func:`glucorl.evaluation.run_rollouts` and :func:`glucorl.evaluate_controller`;
* in the Gymnasium envs: ``gymnasium.make("glucorl/T1D-v0", patient=..., config=policy.env)``
  (the observation and action map it was trained with), then ``policy.action(obs)``: a
  float32 array of shape (1,) in [−1, 1] for an observation of shape ``policy.obs_shape``
  (or [N, 1] for [N, *obs_shape], e.g. a vector env's batch);
* in the TorchRL env: ``GlucoseEnv(patients, policy.env).rollout(steps, policy.module())``,
  a ``TensorDictModule`` that reads ``observation`` and writes ``action``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torch import Tensor, nn

from glucorl.agents import checkpoints, stacked
from glucorl.agents.networks import NetConfig
from glucorl.agents.sac import stacked_policy
from glucorl.envs import ActionMap, EnvConfig, observation, oracle_reference


@dataclass(frozen=True)
class Policy:
    """One run's trained policy (a checkpoint's actor) and the settings that shaped it.

    ``env``: the environment settings it was trained with (what it observes and how its
    action a ∈ (−1, 1) becomes insulin, U/min); ``net``: its network; ``weights``: its actor
    as the stacked policy weights of one run ([1]); ``record``: the checkpoint's epoch record
    (epoch, validation figures); ``patient`` / ``train_patients``: whom it was trained for."""

    method: str
    patient: str
    train_patients: tuple[str, ...]
    env: EnvConfig
    net: NetConfig
    weights: TensorDict
    record: dict[str, Any]
    path: str = ""

    @property
    def name(self) -> str:
        """Its row name in result tables: the training method (``rl-scratch``, ...)."""
        return self.method

    @property
    def obs_shape(self) -> tuple[int, ...]:
        """The observation it reads: (2, 48) (CGM and insulin windows), (9, 48) with the
        patient context, (13,) for Oracle."""
        return self.env.obs_shape

    # -------------------------------------------------------------- the controller face
    def controller(self, sim) -> PolicyController:
        """A controller of ``sim``'s rows (a :class:`~glucorl.simulation.simulator.Simulator`
        or a view of some of its rows)."""
        return PolicyController(self, sim)

    __call__ = controller

    # -------------------------------------------------------------- the env faces
    def action(self, obs: np.ndarray | Tensor) -> np.ndarray | Tensor:
        """The deterministic action tanh(μ) ∈ (−1, 1) for one observation of shape
        :attr:`obs_shape` (→ shape (1,)) or a batch [N, *obs_shape] (→ [N, 1]); a numpy
        array in, a float32 numpy array out, a tensor in, a tensor out."""
        is_numpy = not isinstance(obs, Tensor)
        x = torch.as_tensor(np.asarray(obs) if is_numpy else obs, dtype=torch.float32)
        single = tuple(x.shape) == self.obs_shape
        if not single and tuple(x.shape[1:]) != self.obs_shape:
            raise ValueError(
                f"observation of shape {tuple(x.shape)}: this policy reads "
                f"{self.obs_shape} or [N, *{self.obs_shape}]"
            )
        x = x[None] if single else x
        a = stacked_policy(self.weights.to(x.device), self.net, x[None])[0]  # [N, 1]
        a = a[0] if single else a
        return a.cpu().numpy() if is_numpy else a

    def module(self):
        """A TensorDictModule for the TorchRL env (:class:`glucorl.envs.GlucoseEnv` built with
        ``policy.env``): ``observation`` [N, *obs_shape] → ``action`` [N, 1]."""
        from tensordict.nn import TensorDictModule

        return TensorDictModule(_ActionNet(self), in_keys=["observation"], out_keys=["action"])


class _ActionNet(nn.Module):
    def __init__(self, policy: Policy):
        super().__init__()
        self.policy = policy

    def forward(self, obs: Tensor) -> Tensor:
        return self.policy.action(obs)


class PolicyController:
    """A :class:`Policy` as a controller of a simulator's rows (the interface of
    :mod:`glucorl.controllers`): ``act(sim)`` observes every row (:func:`glucorl.envs.observation`),
    acts with tanh(μ) and maps the action to insulin (U/min, [B]) by the policy's action map
    (RL-MA: its announced bolus too); ``reset(sim, rows)`` clears the action map's state of
    rows that start afresh."""

    def __init__(self, policy: Policy, sim):
        minutes = policy.env.sim.control_minutes
        if sim.config.control_minutes != minutes:
            raise ValueError(
                f"the policy acts every {minutes} minutes; the simulator's control "
                f"step is {sim.config.control_minutes}"
            )
        self.policy, self.name = policy, policy.name
        self.weights = policy.weights.to(sim.device)
        self.actions = ActionMap(sim, policy.env)
        self._ref = oracle_reference(sim) if policy.env.variant == "oracle" else None

    def reset(self, sim, rows: Tensor | None = None) -> None:
        self.actions.reset(rows)

    def act(self, sim) -> Tensor:
        obs = observation(sim, self.policy.env, self._ref)
        a = stacked_policy(self.weights, self.policy.net, obs[None])[0]
        return self.actions(sim, a.reshape(-1, 1))


def load_policy(path: str | Path, *, trust: bool = False) -> Policy:
    """The policy of the checkpoint at ``path`` (``runs/JOB/PATIENT/restart_R/checkpoints/
    epoch_EEEE.pt``; a job's selected one is named in ``PATIENT/selection.json``), read with
    ``torch.load(weights_only=True)``. A checkpoint that holds more than tensors and plain
    data (an old or foreign file) raises :class:`~glucorl.agents.checkpoints.UntrustedCheckpointError`
    unless ``trust=True``, which reads it with the full pickle (its code runs) after a
    warning; a missing, corrupt or foreign file raises
    :class:`~glucorl.agents.checkpoints.CheckpointError`. A checkpoint trained on a patients
    file (docs/patients.md) carries them (``env.sim.cohort``: ``glucorl.patients.table`` of it
    knows their names)."""
    state = checkpoints.load(path, trust=trust)
    try:
        env = EnvConfig.from_saved(state["env"])
        net = NetConfig(**state["net"])
        if tuple(state["obs_shape"]) != env.obs_shape:
            raise ValueError(
                f"observation {state['obs_shape']} does not match its settings' {list(env.obs_shape)}"
            )
        weights = checkpoints.policy_weights(*stacked.load_states([state], net, env.obs_shape))
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise checkpoints.CheckpointError(
            f"checkpoint {str(path)!r} cannot be used as a policy: {type(exc).__name__}: {exc}"
        ) from None
    return Policy(
        method=str(state["method"]),
        patient=str(state["patient"]),
        train_patients=tuple(state.get("train_patients") or [state["patient"]]),
        env=env,
        net=net,
        weights=weights,
        record=dict(state.get("record") or {}),
        path=str(path),
    )


__all__ = ["Policy", "PolicyController", "load_policy"]
