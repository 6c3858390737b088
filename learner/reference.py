"""The update's executable reference: one whole K-member step in plain torch with autograd.

Why it lives here, beside the update: `EnsembleAgent.update` is a hand-written fast path (no
autograd, compiled kernels, a hand-made backward, a compiled Adam).  This module is the same
step written the obvious way (Acme keeps its `losses.py` beside the learner for the same
reason), so that what the fast path computes has a definition one can read and run:

    online, target, prior  network.head_outputs / forward_members on the stacked weights
    target and loss        losses.double_dqn_loss (Double DQN, the prior in both terms, Huber)
    gradient               torch.autograd on the summed loss
    optimiser step         torch.optim.Adam (the agent's lr), fresh state: the agent's first step

tests/test_agent.py compares one agent update with `reference_step` on the same weights and
batch: loss, gradient and the weights after the step.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from rpf.learner import losses
from rpf.learner import network as net
from rpf.policy import spaces
from rpf.policy.legal_actions import legal
from rpf.wire.batches import SampledBatch


def reference_loss(agent, online: torch.Tensor, batch: SampledBatch) -> torch.Tensor:
    """The update's loss with autograd for the flat `online` weights (the agent's target and
    prior, its config): network.head_outputs into losses.double_dqn_loss, summed over members."""
    cfg, k = agent.cfg, agent.k
    t = {f: torch.from_numpy(getattr(batch, f)) for f in ("obs", "action", "reward", "next_obs", "terminated")}
    with torch.no_grad():
        target_next = net.head_outputs(agent.target_params(), t["next_obs"])
        if agent.has_prior:
            prior_next, prior_s = (net.forward_members(agent.prior_params(), t[f]) for f in ("next_obs", "obs"))
        else:
            prior_next = prior_s = torch.zeros(k, batch.batch_size, spaces.N_ACTIONS)
    po = net.views(online, k)
    legal_next = None if agent.legal_lanes is None else torch.from_numpy(legal(batch.next_obs, agent.legal_lanes))
    terms = losses.double_dqn_loss(target_next, net.head_outputs(po, t["next_obs"]), net.head_outputs(po, t["obs"]),
                                   prior_next, prior_s, agent.beta, t["action"], t["reward"], t["terminated"],
                                   cfg.gamma, cfg.huber_delta, legal_next)
    return terms.loss.sum()


@dataclass
class ReferenceStep:
    loss: float                 # the summed loss before the step
    grad: torch.Tensor          # d loss / d online (flat)
    online: torch.Tensor        # the online weights after one Adam step from fresh state


def reference_step(agent, batch: SampledBatch) -> ReferenceStep:
    """One update of `agent`'s online weights on `batch` the plain way; the agent is not changed."""
    online = agent.online.detach().clone().requires_grad_(True)
    loss = reference_loss(agent, online, batch)
    loss.backward()
    grad = online.grad.detach().clone()
    torch.optim.Adam([online], lr=agent.cfg.lr).step()
    return ReferenceStep(float(loss.item()), grad, online.detach())
