"""Every place a change of the network touches (policy/__init__.py lists them) computes the same
network: the list is complete, and each forward gives the same Q on the same weights and states.

Why: the SPEC §3 network is written several times on purpose (numpy for acting, torch for the
reference, a compiled fast path for the update, a plain nn.Module for the CleanRL comparison).
A change made in one and missed in another must fail here, not show up as a slow drift in
training.
"""
from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import rpf.policy
from rpf.learner import network as net
from rpf.learner.fast_pass import MemberPass
from rpf.policy import ActingNetwork, acting_state, spaces

REPO = Path(__file__).resolve().parents[1]
K, B = 3, 16
LAYOUT_NAMES = ("LAYER_SHAPES", "HIDDEN_VEHICLE", "HIDDEN", "N_HEAD", "PARAMS_PER_MEMBER")
# Modules that read the layout but compute no Q: they move weights or check shapes by LAYER_SHAPES,
# so a change of the network reaches them without an edit.
SHAPE_READERS = {"policy/acting_checkpoint.py": "checks a checkpoint's layer shapes",
                 "learner/checkpoint.py": "stores and checks the layer shapes",
                 "learner/agent.py": "checks the target outputs' [K, B, N_HEAD]",
                 "wire/shards.py": "splits and joins weights name by name"}


def listed_places() -> list[str]:
    doc = rpf.policy.__doc__
    block = doc[doc.index("Every place a change of the network touches"):]
    return re.findall(r"^\s{4}(\S+\.py)\s", block, re.M)


def test_the_list_names_existing_files_and_every_module_that_reads_the_layout():
    places = listed_places()
    assert len(places) >= 6 and all((REPO / p).is_file() for p in places), places
    readers = set()
    for path in REPO.rglob("*.py"):
        rel = path.relative_to(REPO).as_posix()
        if rel.startswith((".venv/", "tests/", "build/")) or rel == "policy/__init__.py":
            continue
        text = path.read_text()
        if any(re.search(rf"\b{n}\b", text) for n in LAYOUT_NAMES):
            readers.add(rel)
    missing = sorted(readers - set(places) - set(SHAPE_READERS))
    assert not missing, f"these modules read the network's layout but policy/__init__.py does not list them: {missing}"
    assert set(SHAPE_READERS) <= readers, "a shape reader no longer reads the layout: drop it from SHAPE_READERS"


def test_no_module_hard_codes_the_observation_slices():
    """The layout's slices are read from policy/spaces.py (VEHICLES, MASK, EGO), never written out."""
    pattern = re.compile(r"\[[^\]]*\b(3:103|103:128|103:)\s*[\],]")
    bad = [f"{p.relative_to(REPO)}:{i}" for p in REPO.rglob("*.py") if ".venv" not in p.parts
           for i, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert not bad, bad


def _states(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, spaces.OBS_DIM)).astype(np.float32)
    obs[:, spaces.MASK] = rng.random((n, spaces.N_SLOTS)) < 0.5
    obs[:, spaces.VEHICLES] *= np.repeat(obs[:, spaces.MASK], spaces.N_VEHICLE_FEATURES, axis=1)
    obs[0, spaces.MASK], obs[0, spaces.VEHICLES] = 0.0, 0.0       # a state with no vehicle
    return obs


def _bench_learner():
    if str(REPO / "bench") not in sys.path:          # as when the bench runs: its helper modules are siblings
        sys.path.insert(0, str(REPO / "bench"))
    spec = importlib.util.spec_from_file_location("bench_learner_under_test", REPO / "bench" / "bench_learner.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("beta", [0.0, 50.0])
def test_every_forward_gives_the_same_q(beta):
    gen = torch.Generator().manual_seed(11)
    online, prior = net.init_flat(K, gen), net.init_flat(K, gen) if beta else None
    obs = _states(B, seed=12)
    t = torch.from_numpy(obs)

    acting = ActingNetwork(acting_state(online.numpy(), None if prior is None else prior.numpy(), K, beta))
    q_acting = np.stack([acting.q_values(o) for o in obs], axis=1)            # [K, B, 10]

    def torch_q(flat: torch.Tensor) -> torch.Tensor:
        return net.forward_members(net.views(flat, K), t.expand(K, -1, -1))

    def fast_q(flat: torch.Tensor) -> torch.Tensor:
        return net.dueling(MemberPass(K, B).forward(net.views(flat, K), t.expand(K, -1, -1).contiguous()).clone())

    q_torch, q_fast = torch_q(online), fast_q(online)
    if prior is not None:
        q_torch, q_fast = q_torch + beta * torch_q(prior), q_fast + beta * fast_q(prior)
    np.testing.assert_allclose(q_acting, q_torch.numpy(), atol=1e-4, rtol=1e-5)
    np.testing.assert_allclose(q_fast.numpy(), q_torch.numpy(), atol=1e-4, rtol=1e-5)

    # the CleanRL-style single network of bench/bench_learner.py, given member 0's weights
    single = _bench_learner().SingleQNet()
    w = {n: v[0] for n, v in net.views(online, K).items()}
    layers = [single.veh[0], single.veh[2], single.mlp[0], single.mlp[2], single.mlp[4]]
    with torch.no_grad():
        for i, layer in enumerate(layers, 1):
            layer.weight.copy_(w[f"w{i}"].T)
            layer.bias.copy_(w[f"b{i}"].reshape(-1))
        q_single = single(t)
    np.testing.assert_allclose(q_single.numpy(), torch_q(online)[0].numpy(), atol=1e-4, rtol=1e-5)
