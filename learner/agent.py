"""The learner's core: K online networks, their target networks and fixed priors, one Adam, the update.

Reads like CleanRL's dqn.py, for K members at once: `update_tensors` is target pass, online
pass, prior, loss and gradient, backward, Adam step, target sync.  Per member k, on its own
minibatch (the executable definition: learner/losses.py's double_dqn_loss):

    a*   = argmax_a [f_k(s', a) + beta * p_k(s', a)]                    (online + prior choose)
    y    = r + gamma * (1 - terminated) * [f_k^-(s', a*) + beta * p_k(s', a*)]  (target + prior evaluate)
    loss = sum_k mean_b Huber_delta(f_k(s, a) + beta * p_k(s, a) - y)

Summing over members (not averaging) gives every member exactly its own single-network
gradient.  The DQN baseline is the same code with K=1 and beta=0 (AgentConfig.k / .beta).

Speed (see bench/bench_learner.py): no autograd.  Two fast_pass.MemberPass run over the
stacked weights' views, target on s' and online on [s' | s], the vehicle branch on the
present vehicles only; the loss above and its gradient are one compiled kernel
(losses.double_dqn_loss_and_grad); then the hand-written backward of the online pass's s
half (tested against autograd) into a flat .grad that one compiled Adam loop steps
(learner/adam_step.py, over torch.optim.Adam's state).  The prior's outputs come with the
batch (SampledBatch.prior: the actors computed them to act, wire/batches.py); a batch
without them gets a third pass, the prior on [s' | s].

Each step: its fast code / its executable reference / the test that holds them equal (tests/):
- target pass on s':        fast_pass.MemberPass.forward (target_helper.py may run it ahead)
                            / network.head_outputs / test_fast_pass::test_forward_and_gradients_equal_autograd,
        test_target_helper::test_helper_outputs_equal_the_learners_own_pass_and_updates_stay_identical
- online pass on [s' | s]:  fast_pass.MemberPass.forward / network.head_outputs
                            / test_fast_pass::test_forward_and_gradients_equal_autograd
- prior on s and s':        SampledBatch.prior (the actors' policy/acting_network.ActingNetwork), else a prior pass
                            / network.forward_members
                            / test_acting::test_acting_network_equals_the_torch_network_with_prior
- target, loss, dL/dQ:      losses.double_dqn_loss_and_grad (numba) / losses.double_dqn_loss with autograd
                            / test_losses::test_kernel_equals_the_torch_reference_and_its_autograd
- backward, online pass:    fast_pass.MemberPass.backward / autograd through network.head_outputs
                            / test_fast_pass::test_forward_and_gradients_equal_autograd
- Adam step:                adam_step.adam_step (compiled) / torch.optim.Adam.step
                            / test_adam_step::test_many_steps_agree_with_torch_adam_and_state_keeps_its_format
- the whole update:         EnsembleAgent.update / reference.reference_step (all of the above in plain torch)
                            / test_agent::test_update_gradient_and_step_equal_autograd_and_adam
- the network:              network.py (K stacked members) / one nn.Linear network per member
                            / test_network::test_stacked_equals_independent_modules_forward_and_gradients

Process-wide settings (torch threads, glibc's allocator, flush-denormal, loading the
kernels) are not made here: the process entry calls process.init_learner_process(cfg)
once, before building an agent.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from rpf.common.config import ALGOS, AgentConfig
from rpf.learner import adam_step, losses
from rpf.learner import network as net
from rpf.learner.device_update import DeviceUpdate
from rpf.learner.fast_pass import MemberPass, Weights
from rpf.policy import acting_state, spaces
from rpf.policy.legal_actions import legal
from rpf.wire.batches import BatchError, SampledBatch
from rpf.wire.shards import Shard, select_members


@dataclass
class UpdateStats:
    """What one update reports: per-member loss and mean Q(s, a) (numpy [K]), and counters."""
    loss: np.ndarray       # [K] mean Huber loss of each member's minibatch
    q_mean: np.ndarray     # [K] mean Q_k(s, a) over the minibatch
    td_target: np.ndarray  # [K, B] y = r + gamma * (1 - terminated) * Q_k^-(s', a*)
    updates: int           # updates done so far, this one included
    target_synced: bool    # True when this update copied online -> target


class EnsembleAgent:
    """Online, target and prior stacked networks for cfg.k members, and the Double-DQN update."""

    def __init__(self, cfg: AgentConfig, seed: int = 0, n_lanes: int = 3, shard: Shard | None = None,
                 device: str = "cpu", torch_path: bool = False):
        """`seed`: the initialisation's torch seed (common/config.agent_seed of the run seed).
        `n_lanes`: the road's (env.n_lanes), for the legal actions of s' (agent.legal_actions).
        `shard`: a learner shard's members only (wire/shards.py), drawn as the whole ensemble's
        init and sliced, so that every member starts as it would unsharded.
        `device` (learner.device): "cpu" runs the fast path below; any other device the torch
        path of learner/device_update.py on it (`torch_path`: that path on the CPU, for tests and
        benches).  The initial weights are drawn on the CPU either way, so they are the same."""
        if cfg.algo not in ALGOS:
            raise ValueError(f"agent.algo must be one of {ALGOS}, got {cfg.algo!r}")
        self.cfg = cfg
        self.shard = shard if shard is not None else Shard(0, 1, cfg.k)
        if self.shard.k_total != cfg.k:
            raise ValueError(f"{self.shard} does not fit agent.k = {cfg.k}")
        self.k = k = self.shard.k
        self.beta = float(cfg.beta)
        self.legal_lanes = n_lanes if cfg.legal_actions else None   # policy/legal_actions.py
        self.has_prior = self.beta != 0.0
        gen = torch.Generator().manual_seed(int(seed))
        self.device = torch.device(device)
        online = self._own(net.init_flat(cfg.k, gen, cfg.init))
        # The prior has its own init (drawn after the online one) and is never trained:
        # a plain tensor, not a Parameter, not in the optimiser.
        prior = self._own(net.init_flat(cfg.k, gen, cfg.init)) if self.has_prior else None
        self.updates = 0
        self.target_version = 0      # changes whenever the target weights do (learner/target_helper.py)
        self.prior_given = self.prior_computed = 0     # updates whose prior outputs came with the batch / not
        self.target_given = self.target_computed = 0   # updates whose target outputs were given / computed here
        if self.device.type != "cpu" or torch_path:
            self.online = torch.nn.Parameter(online.to(self.device))
            self.target = self.online.detach().clone()
            self.prior = None if prior is None else prior.to(self.device)
            self.optimizer = torch.optim.Adam([self.online], lr=cfg.lr, fused=True)
            self._device_update = DeviceUpdate(self)
            return
        self._device_update = None
        self.online = torch.nn.Parameter(online)
        self.target = self.online.detach().clone()
        self.prior = prior
        # Views stay valid: Adam steps the online weights in place, and a target sync or a
        # checkpoint load copies into the target (and the prior) in place.
        # (fast_pass.Weights: their torch, numpy and transposed views, made once.)
        self._online_views = Weights(net.views(self.online.detach(), k))
        self._target_views = Weights(net.views(self.target, k))
        self._prior_views = Weights(net.views(self.prior, k)) if self.has_prior else None
        self.online.grad = torch.zeros_like(self.online)
        self._grads = Weights(net.views(self.online.grad, k))
        self.optimizer = torch.optim.Adam([self.online], lr=cfg.lr, fused=True)
        self._compiled_adam = adam_step.supports(self.optimizer)    # the reference: optimizer.step()
        # One MemberPass per network and state block of the update (learner/fast_pass.py),
        # made on first use per batch size: their buffers are reused every update.
        self._passes: dict[int, dict[str, MemberPass]] = {}
        self._both: dict[int, torch.Tensor] = {}       # [K, 2B, 128] = [s' | s], per batch size

    def _own(self, flat: torch.Tensor) -> torch.Tensor:
        """This shard's members of a whole ensemble's flat tensor (all of it, unsharded)."""
        sh = self.shard
        return flat if not sh.sharded else select_members(flat, sh.k_total, sh.lo, sh.hi).contiguous()

    # --- views on the three networks (name -> [K, ...]) -------------------------------
    def online_params(self) -> dict[str, torch.Tensor]:
        return net.views(self.online.detach(), self.k)

    def target_params(self) -> dict[str, torch.Tensor]:
        return net.views(self.target, self.k)

    def prior_params(self) -> dict[str, torch.Tensor] | None:
        return net.views(self.prior, self.k) if self.has_prior else None

    def sync_target(self) -> None:
        """Target <- online (every cfg.target_update_period updates)."""
        self.target.copy_(self.online.detach())
        self.target_version += 1

    # --- the update -----------------------------------------------------------------
    def update(self, batch: SampledBatch, target_outputs: torch.Tensor | None = None,
               legal_next: np.ndarray | None = None) -> UpdateStats:
        """One gradient step of every member on its own minibatch batch[k] ([K, B, ...] arrays,
        values as SampledBatch.validate() admits them; only shapes and dtypes are checked here).
        `target_outputs`: the target's head outputs on batch.next_obs [K, B, 11] with the current
        target weights (learner/target_helper.py), saves the target pass; `legal_next` [K, B, 10]
        bool, the actions legal in batch.next_obs (the helper's too), saves their lookup."""
        if batch.k != self.k:
            raise BatchError(f"batch has K={batch.k} member minibatches, agent has K={self.k}")
        b = batch.batch_size
        for name, want, tail in (("obs", np.float32, (spaces.OBS_DIM,)), ("next_obs", np.float32, (spaces.OBS_DIM,)),
                                 ("action", np.int64, ()), ("reward", np.float32, ()), ("terminated", np.bool_, ())):
            arr = getattr(batch, name)
            if arr.dtype != want or arr.shape != (self.k, b, *tail):
                raise BatchError(f"field {name!r}: {arr.dtype} {arr.shape}, expected {np.dtype(want)} "
                                 f"{(self.k, b, *tail)}")
        prior = None
        if self.has_prior and batch.prior is not None:
            p = batch.prior
            if p.dtype != np.float32 or p.shape != (self.k, b, 2, spaces.N_ACTIONS):
                raise BatchError(f"field 'prior': {p.dtype} {p.shape}, "
                                 f"expected float32 {(self.k, b, 2, spaces.N_ACTIONS)}")
            if self._device_update is None:
                prior = (torch.from_numpy(np.ascontiguousarray(p[:, :, 0])),  # numpy's copy: ~5x cheaper here
                         torch.from_numpy(np.ascontiguousarray(p[:, :, 1])))
        if self._device_update is not None:          # the torch path copies the batch to its device itself
            return self._device_update_step(batch)
        if legal_next is not None and (self.legal_lanes is None or legal_next.dtype != np.bool_
                                       or legal_next.shape != (self.k, b, spaces.N_ACTIONS)):
            raise BatchError(f"legal actions of s': {legal_next.dtype} {legal_next.shape}, expected bool "
                             f"{(self.k, b, spaces.N_ACTIONS)} and agent.legal_actions on")
        if target_outputs is not None and (target_outputs.dtype != torch.float32
                                           or tuple(target_outputs.shape) != (self.k, b, spaces.N_HEAD)):
            raise BatchError(f"target outputs: {target_outputs.dtype} {tuple(target_outputs.shape)}, "
                             f"expected float32 {(self.k, b, spaces.N_HEAD)}")
        return self.update_tensors(torch.from_numpy(batch.obs), torch.from_numpy(batch.action),
                                   torch.from_numpy(batch.reward), torch.from_numpy(batch.next_obs),
                                   torch.from_numpy(batch.terminated), prior_outputs=prior,
                                   target_outputs=target_outputs, legal_next=legal_next)

    def _device_update_step(self, batch: SampledBatch) -> UpdateStats:
        """`update` on the torch path (learner/device_update.py)."""
        if self.has_prior:
            if batch.prior is not None:
                self.prior_given += 1
            else:
                self.prior_computed += 1
        self.target_computed += 1
        loss, q_mean, td_target = self._device_update.step(batch.obs, batch.action, batch.reward, batch.next_obs,
                                                           batch.terminated, batch.prior if self.has_prior else None)
        return self._stepped(loss, q_mean, td_target)

    def _stepped(self, loss: np.ndarray, q_mean: np.ndarray, td_target: np.ndarray) -> UpdateStats:
        """After a gradient step: count it, and target <- online every cfg.target_update_period updates."""
        self.updates += 1
        synced = self.updates % self.cfg.target_update_period == 0
        if synced:
            self.sync_target()
        return UpdateStats(loss=loss, q_mean=q_mean, td_target=td_target, updates=self.updates, target_synced=synced)

    def _passes_for(self, b: int) -> dict[str, MemberPass]:
        passes = self._passes.get(b)
        if passes is None:
            passes = self._passes[b] = {"target": MemberPass(self.k, b), "online": MemberPass(self.k, 2 * b)}
            if self.has_prior:
                passes["prior"] = MemberPass(self.k, 2 * b)
            self._both[b] = torch.empty(self.k, 2 * b, spaces.OBS_DIM)
        return passes

    def _prior_q(self, b: int, both: torch.Tensor,
                 given: tuple[torch.Tensor, torch.Tensor] | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The fixed prior's Q (p(s), p(s')) [K, B, 10], contiguous: `given` (from the cache),
        computed on `both` = [s' | s], or zeros for the DQN baseline (beta = 0)."""
        if not self.has_prior:
            zeros = torch.zeros(self.k, b, spaces.N_ACTIONS)
            return zeros, zeros
        if given is not None:
            self.prior_given += 1
            p_s, p_next = given
            return p_s.contiguous(), p_next.contiguous()
        self.prior_computed += 1
        p_next, p_s = net.dueling(self._passes[b]["prior"].forward(self._prior_views, both)).split(b, dim=1)
        return p_s.contiguous(), p_next.contiguous()

    @torch.no_grad()
    def update_tensors(self, obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor,
                       next_obs: torch.Tensor, terminated: torch.Tensor,
                       prior_outputs: tuple[torch.Tensor, torch.Tensor] | None = None,
                       target_outputs: torch.Tensor | None = None,
                       legal_next: np.ndarray | None = None) -> UpdateStats:
        """`update` on tensors.  `prior_outputs` = (p(s), p(s')) [K, B, 10], this agent's prior
        on the batch (sent with it), saves computing them; None computes them here.  Likewise
        `target_outputs`, the target's head outputs on s' [K, B, 11]."""
        b = action.shape[1]
        cfg, passes = self.cfg, self._passes_for(b)
        # Target network on s' (given when a helper process ran it ahead).
        if target_outputs is not None:
            self.target_given += 1
            target_next = target_outputs
        else:
            self.target_computed += 1
            target_next = passes["target"].forward(self._target_views, next_obs)
        # Online network on [s' | s] in one pass: s' picks a*, the gradient flows through s.
        both = torch.cat((next_obs, obs), dim=1, out=self._both[b])
        online_out = passes["online"].forward(self._online_views, both)
        # The fixed prior's Q_k on s and s'.
        prior_s, prior_next = self._prior_q(b, both, prior_outputs)
        # Double-DQN target, Huber loss per member, and dLoss/d(online head output on s).
        # (agent.legal_actions: a* among the actions legal in s', policy/legal_actions.py)
        if legal_next is None and self.legal_lanes is not None:
            legal_next = legal(next_obs.numpy(), self.legal_lanes)
        res = losses.double_dqn_loss_and_grad(
            online_out=online_out, target_next=target_next, prior_next=prior_next, prior_s=prior_s,
            beta=self.beta, action=action, reward=reward, terminated=terminated,
            gamma=cfg.gamma, delta=cfg.huber_delta, legal_next=legal_next)
        # Backward through the online pass's s half into the flat .grad.
        passes["online"].backward(self._online_views, res.grad_online, self._grads, first=b)
        # One Adam step over every member (compiled, on torch.optim.Adam's own state).
        if self._compiled_adam:
            adam_step.adam_step(self.optimizer)
        else:
            self.optimizer.step()
        # Target <- online every cfg.target_update_period updates.
        return self._stepped(res.loss, res.q_mean, res.td_target)

    # --- acting weights --------------------------------------------------------------
    def acting_state(self) -> dict[str, np.ndarray]:
        """Online + prior weights for actors: {"online.w1": [K,4,32], ..., "prior.w1": ...},
        float32 C-contiguous copies, plus "beta" (a 0-d array)."""
        return acting_state(self.online.detach().cpu().numpy(),       # a GPU's: the host copy
                            self.prior.detach().cpu().numpy() if self.has_prior else None, self.k, self.beta)

    # --- resuming (file handling and validation: learner/checkpoint.py) ----------------
    def state_dict(self) -> dict:
        """Everything the next update depends on, as tensors and plain values."""
        return {"algo": self.cfg.algo, "k": self.k, "beta": self.beta, "legal_lanes": self.legal_lanes,
                "members": [self.shard.lo, self.shard.hi], "k_total": self.shard.k_total,
                "layer_shapes": {n: list(s) for n, s in spaces.LAYER_SHAPES.items()},
                "online": _host(self.online.detach()), "target": _host(self.target),
                "prior": None if self.prior is None else _host(self.prior),
                "optimizer": _host(self.optimizer.state_dict()), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        """Inverse of state_dict(); the caller (checkpoint.load_checkpoint) has validated it."""
        self.online.data.copy_(state["online"])
        self.target.copy_(state["target"])
        self.target_version += 1
        if self.prior is not None:
            self.prior.copy_(state["prior"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])


def _host(x):
    """A host copy of a tensor, or of every tensor in a (nested) dict or list: checkpoints hold
    CPU tensors, whatever device the learner trained on."""
    if isinstance(x, torch.Tensor):
        return x.to("cpu", copy=True)
    if isinstance(x, dict):
        return {key: _host(v) for key, v in x.items()}
    if isinstance(x, list | tuple):
        return type(x)(_host(v) for v in x)
    return x
