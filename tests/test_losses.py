"""The compiled Double-DQN loss (losses.double_dqn_loss_and_grad, kernels.double_dqn_loss)
against its plain-torch definition (losses.double_dqn_loss) with autograd: loss, mean Q, TD
target and the gradient, with terminal transitions, ties in the argmax and TD errors beyond
the Huber delta."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from rpf.learner import losses
from rpf.learner import network as net
from rpf.policy.spaces import N_ACTIONS, N_HEAD
from rpf.wire.batches import BatchError

K, B, GAMMA = 3, 16, 0.99


def inputs(seed: int, beta: float, delta: float = 10.0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    t = {name: torch.randn(K, B, N_HEAD, generator=g) * 5 for name in ("target_next", "online_next", "online")}
    t["prior_next"], t["prior_s"] = (torch.randn(K, B, N_ACTIONS, generator=g) for _ in range(2))
    # Ties: online + prior give actions 2 and 5 the same (largest) value, or every action the
    # same; the target values differ there, so a different tie-break changes y.
    t["online_next"][:, 0, 1 + 2] = t["online_next"][:, 0, 1 + 5] = 40.0
    t["prior_next"][:, 0, 2] = t["prior_next"][:, 0, 5]
    t["online_next"][:, 1, 1:] = 1.0
    t["prior_next"][:, 1] = 0.5
    if beta == 0.0:                 # ignored; the reference multiplies it by 0
        t["prior_next"], t["prior_s"] = t["prior_next"] * 0, t["prior_s"] * 0
    t["action"] = torch.randint(0, N_ACTIONS, (K, B), generator=g)
    t["reward"] = (torch.rand(K, B, generator=g) * 2 - 1) * 40          # many TD errors > delta
    t["terminated"] = torch.rand(K, B, generator=g) < 0.3
    t["terminated"][:, 2] = True
    # Transitions 3..5: terminal, reward within delta / 2 of Q(s, a): TD errors inside delta.
    q_sa = (net.dueling(t["online"]) + beta * t["prior_s"]).gather(-1, t["action"].unsqueeze(-1)).squeeze(-1)
    t["terminated"][:, 3:6] = True
    t["reward"][:, 3:6] = q_sa[:, 3:6] + (torch.rand(K, 3, generator=g) - 0.5) * delta
    return t


@pytest.mark.parametrize("beta,delta", [(3.0, 10.0), (0.0, 10.0), (50.0, 1.0)])
@pytest.mark.parametrize("seed", [0, 1])
def test_kernel_equals_the_torch_reference_and_its_autograd(beta, delta, seed):
    t = inputs(seed, beta, delta)
    online = t["online"].clone().requires_grad_(True)
    ref = losses.double_dqn_loss(t["target_next"], t["online_next"], online, t["prior_next"], t["prior_s"], beta,
                                 t["action"], t["reward"], t["terminated"], GAMMA, delta)
    ref.loss.sum().backward()
    got = losses.double_dqn_loss_and_grad(
        online_out=torch.cat((t["online_next"], t["online"]), dim=1), target_next=t["target_next"],
        prior_next=t["prior_next"], prior_s=t["prior_s"], beta=beta, action=t["action"], reward=t["reward"],
        terminated=t["terminated"], gamma=GAMMA, delta=delta)
    torch.testing.assert_close(torch.from_numpy(got.td_target), ref.td_target, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(torch.from_numpy(got.loss), ref.loss.detach(), atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(torch.from_numpy(got.q_mean), ref.q_mean, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(got.grad_online, online.grad, atol=1e-6, rtol=1e-5)
    term = t["terminated"].numpy()
    np.testing.assert_array_equal(got.td_target[term], t["reward"].numpy()[term])
    q_sa = (net.dueling(t["online"]) + beta * t["prior_s"]).gather(-1, t["action"].unsqueeze(-1)).squeeze(-1)
    err = (q_sa - ref.td_target).abs()
    assert (err > delta).any() and (err < delta).any()            # both sides of the Huber loss


def test_a_tie_goes_to_the_first_action():
    """torch.argmax's rule: with online + prior tied at actions 2 and 5, the target of 2 counts."""
    t = inputs(0, 3.0)
    t["terminated"][:] = False
    got = losses.double_dqn_loss_and_grad(
        online_out=torch.cat((t["online_next"], t["online"]), dim=1), target_next=t["target_next"],
        prior_next=t["prior_next"], prior_s=t["prior_s"], beta=3.0, action=t["action"], reward=t["reward"],
        terminated=t["terminated"], gamma=GAMMA, delta=10.0)
    q_target = net.dueling(t["target_next"][:, 0]) + 3.0 * t["prior_next"][:, 0]
    np.testing.assert_allclose(got.td_target[:, 0], (t["reward"][:, 0] + GAMMA * q_target[:, 2]).numpy(), rtol=1e-5)


def test_an_action_out_of_range_is_refused():
    t = inputs(0, 3.0)
    t["action"][1, 3] = N_ACTIONS
    with pytest.raises(BatchError, match="action"):
        losses.double_dqn_loss_and_grad(
            online_out=torch.cat((t["online_next"], t["online"]), dim=1), target_next=t["target_next"],
            prior_next=t["prior_next"], prior_s=t["prior_s"], beta=3.0, action=t["action"], reward=t["reward"],
            terminated=t["terminated"], gamma=GAMMA, delta=10.0)


@pytest.mark.parametrize("seed", [0, 1])
def test_with_legal_actions_the_kernel_takes_its_argmax_among_them_as_the_reference(seed):
    """agent.legal_actions: a* over the actions legal in s' (random masks, every state with one at
    least); the best action overall made illegal in some states, so the mask must change y."""
    t = inputs(seed, 3.0)
    g = np.random.default_rng(seed)
    legal = g.random((K, B, N_ACTIONS)) < 0.5
    legal[..., 0] |= ~legal.any(-1)
    best = (net.dueling(t["online_next"]) + 3.0 * t["prior_next"]).argmax(-1).numpy()
    legal[:, :B // 2] &= np.arange(N_ACTIONS) != best[:, :B // 2, None]
    legal[..., 9] |= ~legal.any(-1)
    online = t["online"].clone().requires_grad_(True)
    ref = losses.double_dqn_loss(t["target_next"], t["online_next"], online, t["prior_next"], t["prior_s"], 3.0,
                                 t["action"], t["reward"], t["terminated"], GAMMA, 10.0, torch.from_numpy(legal))
    ref.loss.sum().backward()
    got = losses.double_dqn_loss_and_grad(
        online_out=torch.cat((t["online_next"], t["online"]), dim=1), target_next=t["target_next"],
        prior_next=t["prior_next"], prior_s=t["prior_s"], beta=3.0, action=t["action"], reward=t["reward"],
        terminated=t["terminated"], gamma=GAMMA, delta=10.0, legal_next=np.ascontiguousarray(legal))
    torch.testing.assert_close(torch.from_numpy(got.td_target), ref.td_target, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(got.grad_online, online.grad, atol=1e-6, rtol=1e-5)
    unmasked = losses.double_dqn_loss_and_grad(
        online_out=torch.cat((t["online_next"], t["online"]), dim=1), target_next=t["target_next"],
        prior_next=t["prior_next"], prior_s=t["prior_s"], beta=3.0, action=t["action"], reward=t["reward"],
        terminated=t["terminated"], gamma=GAMMA, delta=10.0)
    live = ~t["terminated"].numpy()[:, :B // 2]
    assert (got.td_target[:, :B // 2] != unmasked.td_target[:, :B // 2])[live].all()
