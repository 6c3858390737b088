"""The stacked K-member network against K independent nn.Module networks, and the fast path."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from learner_helpers import random_obs, stacked
from rpf.learner import network as net
from rpf.learner.fast_pass import MemberPass
from rpf.policy import spaces
from rpf.policy.spaces import EGO, MASK, N_SLOTS, OBS_DIM, VEHICLES

K, B = 3, 7


class ReferenceQNet(torch.nn.Module):
    """One member written plainly with nn.Linear, as the SPEC describes it."""

    def __init__(self):
        super().__init__()
        self.l1, self.l2 = torch.nn.Linear(4, 32), torch.nn.Linear(32, 32)
        self.l3, self.l4 = torch.nn.Linear(35, 64), torch.nn.Linear(64, 64)
        self.v, self.a = torch.nn.Linear(64, 1), torch.nn.Linear(64, 10)

    def load_member(self, p: dict[str, torch.Tensor], k: int) -> ReferenceQNet:
        with torch.no_grad():
            for lin, i in ((self.l1, 1), (self.l2, 2), (self.l3, 3), (self.l4, 4)):
                lin.weight.copy_(p[f"w{i}"][k].T)
                lin.bias.copy_(p[f"b{i}"][k, 0])
            self.v.weight.copy_(p["w5"][k, :, :1].T)
            self.v.bias.copy_(p["b5"][k, 0, :1])
            self.a.weight.copy_(p["w5"][k, :, 1:].T)
            self.a.bias.copy_(p["b5"][k, 0, 1:])
        return self

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        veh = obs[:, VEHICLES].reshape(-1, N_SLOTS, 4)
        present = obs[:, MASK] > 0.5
        h = torch.relu(self.l2(torch.relu(self.l1(veh))))
        h = torch.where(present.unsqueeze(-1), h, torch.tensor(-math.inf)).amax(dim=1)
        h = torch.where(present.any(dim=1, keepdim=True), h, torch.zeros(()))   # no vehicle -> zeros
        h = torch.relu(self.l4(torch.relu(self.l3(torch.cat((h, obs[:, EGO]), dim=1)))))
        adv = self.a(h)
        return self.v(h) + adv - adv.mean(dim=1, keepdim=True)


def test_stacked_equals_independent_modules_forward_and_gradients():
    flat = stacked(K)
    p = net.views(flat, K)
    obs = random_obs((K, B), seed=1)
    q = net.forward_members(p, obs)
    weights = torch.randn(K, B, 10, generator=torch.Generator().manual_seed(2))
    (q * weights).sum().backward()
    for k in range(K):
        ref = ReferenceQNet().load_member(p, k)
        q_ref = ref(obs[k])
        torch.testing.assert_close(q[k], q_ref, atol=1e-5, rtol=1e-5)
        (q_ref * weights[k]).sum().backward()
        g = net.views(flat.grad, K)
        for i, lin in ((1, ref.l1), (2, ref.l2), (3, ref.l3), (4, ref.l4)):
            torch.testing.assert_close(g[f"w{i}"][k], lin.weight.grad.T, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(g[f"b{i}"][k, 0], lin.bias.grad, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(g["w5"][k], torch.cat((ref.v.weight.grad, ref.a.weight.grad)).T,
                                   atol=1e-5, rtol=1e-5)


def test_shared_form_runs_every_member_on_the_same_states():
    p = net.views(stacked(K).detach(), K)
    obs = random_obs((B,), seed=3)
    q = net.forward_shared(p, obs)
    assert q.shape == (B, K, 10)
    for k in range(K):
        torch.testing.assert_close(q[:, k], ReferenceQNet().load_member(p, k)(obs), atol=1e-5, rtol=1e-5)


def test_dueling_mean_is_per_state_not_per_batch():
    p = net.views(stacked(K).detach(), K)
    obs = random_obs((B,), seed=4)
    together = net.forward_shared(p, obs)
    alone = torch.cat([net.forward_shared(p, obs[i:i + 1]) for i in range(B)])
    torch.testing.assert_close(together, alone, atol=1e-6, rtol=1e-6)
    o = net.head_outputs(p, obs.unsqueeze(0).expand(K, -1, -1))
    adv = o[..., 1:]
    torch.testing.assert_close(net.dueling(o), o[..., :1] + adv - adv.mean(-1, keepdim=True))


def test_absent_slots_cannot_change_the_output():
    p = net.views(stacked(K).detach(), K)
    obs = random_obs((K, B), seed=5)
    other = obs.clone()
    absent = (other[..., MASK] == 0).repeat_interleave(4, dim=-1)
    noise = torch.rand(other[..., VEHICLES].shape, generator=torch.Generator().manual_seed(6)) * 2 - 1
    other[..., VEHICLES] = torch.where(absent, noise, other[..., VEHICLES])
    assert not torch.equal(obs, other)
    assert torch.equal(net.forward_members(p, obs), net.forward_members(p, other))
    fast = MemberPass(K, B)
    assert torch.equal(fast.forward(p, obs).clone(), fast.forward(p, other).clone())


# Keras's Glorot std sqrt(2 / (fan_in + fan_out)) of each weight, as numbers: a Conv1D counts its
# receptive field in both fans (layer 1: kernel 4, 1 channel, 32 filters -> 4 and 128; layer 2: kernel 1)
KERAS_STD = {"w1": math.sqrt(2 / 132), "w2": math.sqrt(2 / 64), "w3": math.sqrt(2 / 99), "w4": math.sqrt(2 / 128),
             "w5": math.sqrt(2 / 75)}


def test_init_is_the_authors_keras_glorot_and_independent_per_member():
    assert KERAS_STD["w1"] == pytest.approx(0.12309, abs=1e-5)          # not sqrt(2/36) = 0.236 (dense fans)
    k = 10
    p = net.views(net.init_flat(k, torch.Generator().manual_seed(0)), k)
    for name in spaces.LAYER_SHAPES:
        v = p[name]
        if name.startswith("b"):
            assert torch.count_nonzero(v) == 0                  # biases zero
            continue
        std = KERAS_STD[name]
        assert net.glorot_std(name) == pytest.approx(std, rel=1e-12)
        assert abs(v.std().item() - std) < 0.05 * std           # the draw has that std
        if name == "w5":                                        # the output layer: Glorot-uniform
            limit = math.sqrt(3) * std
            assert v.abs().max() <= limit and v.abs().max() > 0.95 * limit
        else:                                                   # Keras's truncated normal: within 2 of its sigmas
            assert v.abs().max() <= 2 * std / 0.87962566103423978
        assert not torch.equal(v[0], v[1])                      # members differ


def test_the_torch_init_is_nn_linears_default():
    k = 10
    p = net.views(net.init_flat(k, torch.Generator().manual_seed(0), "torch"), k)
    for name in spaces.LAYER_SHAPES:
        bound = 1 / math.sqrt(spaces.LAYER_SHAPES["w" + name[1:]][0])
        assert p[name].abs().max() <= bound and p[name].abs().max() > 0.9 * bound
        assert abs(p[name].std().item() - bound / math.sqrt(3)) < 0.1 * bound
    with pytest.raises(ValueError, match="agent.init"):
        net.init_flat(k, torch.Generator(), "xavier")


def test_glorot_priors_spread_wider_than_pytorch_default():
    """SPEC §5: the init sets the prior's scale, and so what c_v means.  On random observations the
    members' spread is ~1.4x PyTorch's default (with layer 1's dense fans, before issue 25: ~2.3x)."""
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (2000, OBS_DIM)).astype(np.float32)
    obs[:, MASK] = rng.random((2000, N_SLOTS)) < 0.5
    t, k, gen = torch.from_numpy(obs), 10, torch.Generator().manual_seed(1)

    def spread(flat):
        return net.forward_shared(net.views(flat, k), t).std(dim=1).mean().item()

    def linear_default():
        parts = []
        for name, shape in spaces.LAYER_SHAPES.items():
            bound = 1 / math.sqrt(spaces.LAYER_SHAPES["w" + name[1:]][0])
            parts.append(((torch.rand((k, *shape), generator=gen) * 2 - 1) * bound).reshape(-1))
        return torch.cat(parts)

    ratio = np.mean([spread(net.init_flat(k, gen)) for _ in range(4)]) / np.mean([spread(linear_default())
                                                                                 for _ in range(4)])
    assert 1.2 < ratio < 1.7
    torch_ratio = np.mean([spread(net.init_flat(k, gen, "torch")) for _ in range(4)]) / \
        np.mean([spread(linear_default()) for _ in range(4)])
    assert 0.85 < torch_ratio < 1.15                            # agent.init = "torch" is that default


def test_bad_shapes_are_named():
    p = net.views(stacked(K).detach(), K)
    with pytest.raises(ValueError, match="does not fit a K=3"):
        net.forward_members(p, torch.zeros(K + 1, B, OBS_DIM))
    with pytest.raises(ValueError, match="expected"):
        net.views(torch.zeros(5), K)
    with pytest.raises(ValueError, match="must be"):
        net.forward_shared(p, torch.zeros(OBS_DIM))


def test_free_ports_come_from_the_workers_range_and_do_not_repeat(monkeypatch):
    """make test's two workers draw ports from ranges of their own (tests/conftest.py)."""
    from rpf.wire import transport

    monkeypatch.setenv(transport.PORT_RANGE_ENV, "21500-21510")
    monkeypatch.setattr(transport, "_next_port", {})
    ports = [transport.free_tcp_port() for _ in range(6)]
    assert len(set(ports)) == 6 and all(21500 <= p < 21510 for p in ports)
    monkeypatch.setenv(transport.PORT_RANGE_ENV, "80-70")
    with pytest.raises(ValueError, match="RPF_PORT_RANGE"):
        transport.free_tcp_port()
