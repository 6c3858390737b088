"""The decision an agent makes, written once: the room every actor, evaluator and the learner's
broadcast share.  numpy only: it imports neither torch nor Zenoh (tests/test_rooms.py).

    spaces          the observation and action layout, the network's layer shapes
    acting_network  the acting network: every member's Q of one state (ActingNetwork, acting_state)
    legal_actions   which actions are exactly the same in a state (agent.legal_actions)
    uncertainty     the ensemble's statistics on Q: mean, std, c_v; the continuous confidence
    threshold       c_v_safe: which value applies (resolve) and a model's calibration
    rules           the action rules and the one `choose_action`, whose Decision carries the greedy
                    action and the legal set
    acting_checkpoint  the acting ensemble of a checkpoint file (read without building a learner)
    detectors       uncertainty detectors side by side (c_v, std, ..., input range): scores, fit, budget

Every place a change of the network touches (layers, widths, activations, the dueling head, the
pool), each checked against the others by tests/test_network_places.py:
    policy/spaces.py          LAYER_SHAPES and the widths: the layout every other place reads
    policy/acting_network.py         ActingNetwork: the numpy forward actors act with
    learner/network.py        the torch forward (forward_members, head_outputs) and the init
    learner/fast_pass.py      the update's forward and hand-made backward
    learner/kernels.py        the compiled vehicle branch (layer 1, the pool) and the loss kernels
    learner/losses.py         the loss's gradient with respect to the head's outputs
    learner/target_helper.py  the target pass's shared outputs [K, B, N_HEAD]
    bench/bench_learner.py    SingleQNet, the CleanRL-style network the update is compared with
"""
from rpf.policy.acting_network import (
    ActingNetwork,
    WeightsError,
    acting_state,
    expected_shapes,
    named_arrays,
    validate_acting_state,
)
from rpf.policy.rules import ACTION_RULES, Decision, check_rule_fits, choose_action, epsilon
from rpf.policy.uncertainty import confidence, ensemble_stats

__all__ = ["ACTION_RULES", "ActingNetwork", "Decision", "WeightsError", "acting_state", "check_rule_fits",
           "choose_action", "confidence", "ensemble_stats", "epsilon", "expected_shapes", "named_arrays",
           "validate_acting_state"]
