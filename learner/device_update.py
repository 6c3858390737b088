"""The update in plain torch on any device: the learner's path on a GPU (`learner.device = "cuda"`).

Why a second path: the CPU fast path (fast_pass.py, kernels.py, adam_step.py) is numba and
numpy over host memory, a hand-made backward on ragged vehicle rows, made for one core.  A GPU
wants the opposite: few, large kernels over dense [K, 2B, ...] tensors.  So this is the update
written as reference.py defines it, arranged for a device:

    target pass on s'        network.head_outputs on the target weights (no grad)
    online pass on [s' | s]  network.head_outputs once over both halves, with grad
    prior on s and s'        given with the batch (the actors' outputs), else network.forward_members
    target, loss             losses.double_dqn_loss (the readable definition itself)
    gradient, step           autograd, torch.optim.Adam (fused on a GPU: one kernel for all weights)

Batches travel host -> device through pinned staging buffers (non_blocking copies), so the copy
overlaps what is still queued on the device; the legal actions of s' are computed on the host
(policy/legal_actions.py, a table lookup) and travel the same way.  The weights stay on the
device; actors get them from a host copy made at each broadcast (EnsembleAgent.acting_state) and
checkpoints hold host tensors, so a GPU run's checkpoint loads anywhere.

The same code runs on the CPU in the test suite (tests/test_device_update.py, against
reference.reference_step and the fast path), so it cannot rot on a machine without a GPU.
CUDA graphs and torch.compile are not used: whether they pay has to be measured on a GPU, and
none was lent while this was built (docs/benchmarks.md).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from rpf.learner import losses
from rpf.learner import network as net
from rpf.policy.legal_actions import legal
from rpf.policy.spaces import N_ACTIONS

if TYPE_CHECKING:
    from rpf.learner.agent import EnsembleAgent


def check_device(name: str) -> torch.device:
    """The torch device `learner.device` names, or ValueError saying why it cannot be used."""
    try:
        dev = torch.device(name)
    except RuntimeError as e:
        raise ValueError(f"learner.device = {name!r}: {e}") from None
    if dev.type == "cpu":
        return dev
    if dev.type != "cuda":
        raise ValueError(f"learner.device = {name!r}: expected 'cpu', 'cuda' or 'cuda:<index>'")
    if torch.version.cuda is None:
        raise ValueError(f"learner.device = {name!r}, but this torch ({torch.__version__}) is built without CUDA: "
                         "install a CUDA build of torch, or set learner.device = 'cpu'")
    if not torch.cuda.is_available():
        raise ValueError(f"learner.device = {name!r}, but torch {torch.__version__} (CUDA {torch.version.cuda}) "
                         "sees no GPU (driver missing, or CUDA_VISIBLE_DEVICES hides them): "
                         "set learner.device = 'cpu'")
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"learner.device = {name!r}, but only {torch.cuda.device_count()} GPU(s) are visible")
    return dev


class DeviceUpdate:
    """The K-member Double-DQN step of `agent` (its online, target and prior flat tensors, its
    Adam, its config) in torch ops on the device those tensors are on."""

    def __init__(self, agent: EnsembleAgent):
        self.agent = agent
        self.device = agent.online.device
        self._pin = self.device.type == "cuda"
        self._staging: dict[tuple[str, tuple[int, ...], torch.dtype], torch.Tensor] = {}

    def _to_device(self, name: str, x: np.ndarray | torch.Tensor) -> torch.Tensor:
        """x on the device: through a pinned host buffer of its shape (reused) on a GPU."""
        t = torch.from_numpy(np.ascontiguousarray(x)) if isinstance(x, np.ndarray) else x
        if not self._pin:
            return t.to(self.device)
        key = (name, tuple(t.shape), t.dtype)
        buf = self._staging.get(key)
        if buf is None:
            buf = self._staging[key] = torch.empty(t.shape, dtype=t.dtype, pin_memory=True)
        buf.copy_(t)
        return buf.to(self.device, non_blocking=True)

    def step(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray, next_obs: np.ndarray,
             terminated: np.ndarray, prior: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One gradient step of every member on its own minibatch (host arrays, [K, B, ...] as
        EnsembleAgent.update checked them; `prior` [K, B, 2, 10] = (p(s), p(s')) or None).
        Returns the host copies of loss [K], q_mean [K] and td_target [K, B]."""
        a = self.agent
        cfg, k, b = a.cfg, a.k, action.shape[1]
        s, s_next = self._to_device("obs", obs), self._to_device("next_obs", next_obs)
        act = self._to_device("action", action)
        rew = self._to_device("reward", reward)
        term = self._to_device("terminated", terminated)
        legal_next = None if a.legal_lanes is None else self._to_device("legal", legal(next_obs, a.legal_lanes))
        with torch.no_grad():
            target_next = net.head_outputs(net.views(a.target, k), s_next)
            if not a.has_prior:
                prior_s = prior_next = torch.zeros(k, b, N_ACTIONS, device=self.device)
            elif prior is not None:
                p = self._to_device("prior", prior)
                prior_s, prior_next = p[:, :, 0], p[:, :, 1]
            else:
                pv = net.views(a.prior, k)
                prior_next, prior_s = net.forward_members(pv, torch.cat((s_next, s), dim=1)).split(b, dim=1)
        with torch.enable_grad():
            online_next, online_s = net.head_outputs(net.views(a.online, k), torch.cat((s_next, s), dim=1)).split(
                b, dim=1)
            terms = losses.double_dqn_loss(target_next, online_next, online_s, prior_next, prior_s, a.beta, act,
                                           rew, term, cfg.gamma, cfg.huber_delta, legal_next)
            a.optimizer.zero_grad(set_to_none=True)
            terms.loss.sum().backward()
        a.optimizer.step()
        return (terms.loss.detach().cpu().numpy(), terms.q_mean.cpu().numpy(),
                terms.td_target.detach().cpu().numpy())
