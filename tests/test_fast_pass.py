"""The learner's fast path (fast_pass.MemberPass + the compiled kernels) against autograd on
network.forward_members: forward outputs and every weight gradient, with ties in the pool,
states with no vehicle and with all 25, and a member pass reused across batches."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from learner_helpers import random_obs, stacked
from rpf.learner import network as net
from rpf.learner.fast_pass import MemberPass
from rpf.policy import spaces
from rpf.policy.spaces import MASK, OBS_DIM, VEHICLES

K, B = 3, 7


def reference(flat: torch.Tensor, obs: torch.Tensor, g_o: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    flat = flat.detach().clone().requires_grad_(True)
    o = net.head_outputs(net.views(flat, K), obs)
    (o * g_o).sum().backward()
    return o.detach(), net.views(flat.grad, K)


def fast(flat: torch.Tensor, obs: torch.Tensor, g_o: torch.Tensor, mp: MemberPass | None = None):
    p = net.views(flat.detach(), K)
    mp = mp or MemberPass(K, obs.shape[1])
    o = mp.forward(p, obs).clone()
    grads = net.views(torch.full((spaces.flat_size(K),), np.nan), K)   # every entry must be written
    mp.backward(p, g_o, grads)
    return o, grads


def assert_same(o, g, o_ref, g_ref) -> None:
    torch.testing.assert_close(o, o_ref, atol=1e-5, rtol=1e-5)
    for name in spaces.LAYER_SHAPES:
        torch.testing.assert_close(g[name], g_ref[name], atol=1e-5, rtol=1e-5, msg=name)


@pytest.mark.parametrize("p_present", [0.6, 0.05, 1.0])
def test_forward_and_gradients_equal_autograd(p_present):
    flat, obs = stacked(K), random_obs((K, B), seed=7, p_present=p_present)
    g_o = torch.randn(K, B, spaces.N_HEAD, generator=torch.Generator().manual_seed(8))
    o_ref, g_ref = reference(flat, obs, g_o)
    o, g = fast(flat, obs, g_o)
    assert_same(o, g, o_ref, g_ref)


def test_ties_in_the_pool_split_the_gradient_like_autograd():
    """Duplicate vehicles tie in every channel; all-dead layer-1 rows tie at the bias."""
    flat, obs = stacked(K), random_obs((K, B), seed=11)
    obs[0, 2, VEHICLES.start + 4:VEHICLES.start + 8] = obs[0, 2, VEHICLES.start:VEHICLES.start + 4]
    obs[0, 2, MASK.start:MASK.start + 2] = 1.0
    obs[1, 3, VEHICLES] = -50.0                      # far outside: layer 1 all ReLU-dead -> ties
    g_o = torch.randn(K, B, spaces.N_HEAD, generator=torch.Generator().manual_seed(12))
    o_ref, g_ref = reference(flat, obs, g_o)
    o, g = fast(flat, obs, g_o)
    assert_same(o, g, o_ref, g_ref)


def test_a_reused_pass_forgets_the_previous_batch():
    """The buffers are reused: a batch with more vehicles, then one with fewer, must give the
    second batch's own answer (stale rows past its count must not leak in)."""
    flat = stacked(K)
    mp = MemberPass(K, B)
    g_o = torch.randn(K, B, spaces.N_HEAD, generator=torch.Generator().manual_seed(13))
    fast(flat, random_obs((K, B), seed=14, p_present=1.0), g_o, mp)
    sparse = random_obs((K, B), seed=15, p_present=0.1)
    o, g = fast(flat, sparse, g_o, mp)
    o_ref, g_ref = reference(flat, sparse, g_o)
    assert_same(o, g, o_ref, g_ref)


def test_backward_from_a_later_state_trains_only_on_those_states():
    """The learner runs online on [s' | s] in one pass and back-propagates from s only."""
    flat, obs = stacked(K), random_obs((K, B), seed=18)
    g_o = torch.randn(K, B, spaces.N_HEAD, generator=torch.Generator().manual_seed(19))
    o_ref, g_ref = reference(flat, obs, g_o)
    p = net.views(flat.detach(), K)
    mp = MemberPass(K, 2 * B)
    o = mp.forward(p, torch.cat((random_obs((K, B), seed=20, p_present=1.0), obs), dim=1))
    grads = net.views(torch.full((spaces.flat_size(K),), np.nan), K)
    mp.backward(p, g_o, grads, first=B)
    assert_same(o[:, B:], grads, o_ref, g_ref)
    with pytest.raises(ValueError, match="g_o shape"):
        mp.backward(p, g_o, grads)


def test_bad_input_is_named():
    mp = MemberPass(K, B)
    p = net.views(stacked(K).detach(), K)
    with pytest.raises(ValueError, match="does not fit"):
        mp.forward(p, torch.zeros(K, B + 1, OBS_DIM))
    with pytest.raises(ValueError, match="float32"):
        mp.forward(p, torch.zeros(K, B, OBS_DIM, dtype=torch.float64))
    with pytest.raises(RuntimeError, match="before forward"):
        MemberPass(K, B).backward(p, torch.zeros(K, B, spaces.N_HEAD), p)


def test_the_pool_adds_layer_2s_bias_after_the_max_exactly():
    """kernels.pool adds b2 after the max (so layer 2 is a bmm, not a baddbmm): equal BIT FOR
    BIT to the max of h2 + b2 per row (rounding is monotonic), ReLU'd, on every state."""
    flat, obs = stacked(K), random_obs((K, B), seed=21)
    p = net.views(flat.detach(), K)
    p["b2"].copy_(torch.randn(K, 1, spaces.HIDDEN_VEHICLE, generator=torch.Generator().manual_seed(22)))
    mp = MemberPass(K, B)
    mp.forward(p, obs)
    x, _h1, h2 = mp._saved                                             # noqa: SLF001
    b2 = p["b2"].numpy()
    for k in range(K):
        for b in range(B):
            rows = h2[k, mp.starts[k, b]:mp.starts[k, b + 1]]
            want = np.maximum((rows + b2[k, 0]).max(0), 0) if len(rows) else np.zeros(spaces.HIDDEN_VEHICLE)
            assert np.array_equal(mp.z[k, b, :spaces.HIDDEN_VEHICLE].numpy(), want.astype(np.float32)), (k, b)
    assert (mp.starts[:, 1:] > mp.starts[:, :-1]).any() and (mp.starts[:, 1:] == mp.starts[:, :-1]).any()
