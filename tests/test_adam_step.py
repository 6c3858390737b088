"""The compiled Adam step (learner/adam_step.py) against its reference, torch.optim.Adam.step."""
from __future__ import annotations

import copy

import pytest
import torch

from rpf.learner.adam_step import adam_step, supports


def _pair(n: int, lr: float = 5e-4):
    p0 = torch.randn(n, generator=torch.Generator().manual_seed(0))
    a, b = torch.nn.Parameter(p0.clone()), torch.nn.Parameter(p0.clone())
    return a, b, torch.optim.Adam([a], lr=lr), torch.optim.Adam([b], lr=lr, fused=True)


def test_many_steps_agree_with_torch_adam_and_state_keeps_its_format():
    ref_p, p, ref_opt, opt = _pair(5000)
    assert supports(opt)
    gen = torch.Generator().manual_seed(1)
    for i in range(200):
        g = torch.randn(5000, generator=gen) * 10.0 ** (i % 6 - 4)      # tiny to large gradients
        g[::7] = 0.0
        ref_p.grad, p.grad = g.clone(), g.clone()
        ref_opt.step()
        adam_step(opt)
    torch.testing.assert_close(p.detach(), ref_p.detach(), atol=1e-6, rtol=1e-6)
    ref_state, state = ref_opt.state_dict()["state"][0], opt.state_dict()["state"][0]
    assert set(state) == set(ref_state) and float(state["step"]) == 200.0
    torch.testing.assert_close(state["exp_avg"], ref_state["exp_avg"], atol=1e-9, rtol=1e-5)
    torch.testing.assert_close(state["exp_avg_sq"], ref_state["exp_avg_sq"], atol=1e-12, rtol=1e-5)


def test_continues_from_a_loaded_torch_state():
    ref_p, p, ref_opt, opt = _pair(300)
    for _ in range(5):
        ref_p.grad = torch.ones(300)
        ref_opt.step()
    p.data.copy_(ref_p.detach())
    opt.load_state_dict(copy.deepcopy(ref_opt.state_dict()))     # (a shallow copy would share the moments)
    ref_p.grad, p.grad = torch.full((300,), -0.5), torch.full((300,), -0.5)
    ref_opt.step()
    adam_step(opt)
    torch.testing.assert_close(p.detach(), ref_p.detach(), atol=1e-7, rtol=1e-6)


@pytest.mark.parametrize("kwargs", [{"amsgrad": True}, {"weight_decay": 0.1}, {"maximize": True}])
def test_variants_it_does_not_compute_are_not_supported(kwargs):
    p = torch.nn.Parameter(torch.zeros(4))
    assert not supports(torch.optim.Adam([p], lr=1e-3, **kwargs))
    assert not supports(torch.optim.Adam([p, torch.nn.Parameter(torch.zeros(2))], lr=1e-3))
    assert not supports(torch.optim.SGD([p], lr=1e-3))
