"""The learner's loss: the Double-DQN target and Huber loss per member, twice.

`double_dqn_loss` is the readable, executable definition in plain torch (in the spirit of
DeepMind Acme's losses.py): what the update computes, written as a reader would check it
against the SPEC.  Differentiable with autograd.

`double_dqn_loss_and_grad` is what the update runs: the same numbers and, written directly,
the gradient with respect to the online head output on s, from one compiled kernel
(kernels.double_dqn_loss; ~30 tiny torch ops would cost more than the loss itself).  It names
the kernel's fourteen positional arguments and returns a small result.
tests/test_losses.py checks the kernel against the reference, ties and terminal transitions
and TD errors beyond the Huber delta included.

Both work on head outputs [K, B, 11] = (V, A_0..A_9) (Q = V + A - mean A, network.dueling)
and on the fixed prior's Q p [K, B, 10] (zeros for the DQN baseline, beta = 0), member k on its
own B transitions.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from rpf.learner import kernels
from rpf.learner import network as net
from rpf.policy.spaces import N_ACTIONS, N_HEAD
from rpf.wire.batches import BatchError


@dataclass
class LossTerms:
    """Per-member results of the Double-DQN loss."""
    loss: torch.Tensor       # [K] mean Huber loss of each member's minibatch (the update minimises loss.sum())
    q_mean: torch.Tensor     # [K] mean Q_k(s, a) over the minibatch
    td_target: torch.Tensor  # [K, B] y, no gradient


def double_dqn_loss(target_next: torch.Tensor, online_next: torch.Tensor, online: torch.Tensor,
                    prior_next: torch.Tensor, prior_s: torch.Tensor, beta: float, action: torch.Tensor,
                    reward: torch.Tensor, terminated: torch.Tensor, gamma: float, delta: float,
                    legal_next: torch.Tensor | None = None) -> LossTerms:
    """The reference.  Head outputs of the target on s' (`target_next`) and of the online
    network on s' and on s (`online_next`, `online`), each [K, B, 11]; the prior's Q on s' and
    on s [K, B, 10].  Per member k:

        a*     = argmax_a [f_k(s', a) + beta p_k(s', a)]       (online + prior choose, first maximum;
                                                                among the actions legal in s', legal_next
                                                                [K, B, 10] bool, where given)
        y      = r + gamma (1 - terminated) [f_k^-(s', a*) + beta p_k(s', a*)]   (target + prior evaluate)
        loss_k = mean_b Huber_delta(f_k(s, a) + beta p_k(s, a) - y)

    Summing loss_k over members (not averaging) gives every member exactly its own
    single-network gradient."""
    with torch.no_grad():
        choose = net.dueling(online_next) + beta * prior_next
        if legal_next is not None:
            choose = choose.masked_fill(~legal_next, -torch.inf)
        a_star = choose.argmax(-1, keepdim=True)
        q_next = (net.dueling(target_next) + beta * prior_next).gather(-1, a_star).squeeze(-1)
        y = torch.where(terminated, reward, reward + gamma * q_next)
    q_sa = (net.dueling(online) + beta * prior_s).gather(-1, action.unsqueeze(-1)).squeeze(-1)
    loss = torch.nn.functional.huber_loss(q_sa, y, reduction="none", delta=delta).mean(1)
    return LossTerms(loss=loss, q_mean=q_sa.detach().mean(1), td_target=y)


_ALL_LEGAL: dict[tuple[int, int], np.ndarray] = {}


def _all_legal(k: int, b: int) -> np.ndarray:
    """An all-True [K, B, 10] mask, made once per shape."""
    if (k, b) not in _ALL_LEGAL:
        _ALL_LEGAL[(k, b)] = np.ones((k, b, N_ACTIONS), np.bool_)
    return _ALL_LEGAL[(k, b)]


@dataclass
class LossAndGrad:
    """What the update needs from the loss: numpy statistics and the head-output gradient."""
    loss: np.ndarray          # [K] float32, as LossTerms.loss
    q_mean: np.ndarray        # [K] float32
    td_target: np.ndarray     # [K, B] float32
    grad_online: torch.Tensor  # [K, B, 11] dLoss/d(online head output on s), loss = sum over members


def double_dqn_loss_and_grad(*, online_out: torch.Tensor, target_next: torch.Tensor, prior_next: torch.Tensor,
                             prior_s: torch.Tensor, beta: float, action: torch.Tensor, reward: torch.Tensor,
                             terminated: torch.Tensor, gamma: float, delta: float,
                             legal_next: np.ndarray | None = None) -> LossAndGrad:
    """`double_dqn_loss` and its gradient by the compiled kernel, no autograd.

    online_out [K, 2B, 11]: the online pass over [s' | s] (rows :B on s', rows B: on s, the
    learner's one fused pass); target_next [K, B, 11]; prior_next / prior_s [K, B, 10]
    contiguous float32 (ignored when beta == 0); legal_next [K, B, 10] bool, C-contiguous (None:
    every action).  Raises BatchError, computing nothing, if an action is outside 0..9 (the
    kernel indexes unchecked)."""
    k, b = action.shape
    if legal_next is None:
        legal_next = _all_legal(k, b)
    grad = torch.empty(k, b, N_HEAD)
    loss, q_mean, y = np.empty(k, np.float32), np.empty(k, np.float32), np.empty((k, b), np.float32)
    status = kernels.double_dqn_loss(
        target_next.numpy(), online_out.numpy(), prior_next.numpy(), prior_s.numpy(), np.float32(beta),
        np.ascontiguousarray(action.numpy()), np.ascontiguousarray(reward.numpy()),
        np.ascontiguousarray(terminated.numpy()), legal_next, np.float32(gamma), np.float32(delta),
        grad.numpy(), loss, q_mean, y)
    if status < 0:
        raise BatchError(f"field 'action': values must be in 0..{N_ACTIONS - 1}")
    return LossAndGrad(loss=loss, q_mean=q_mean, td_target=y, grad_online=grad)
