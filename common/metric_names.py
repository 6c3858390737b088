"""Every Prometheus metric the system exports, per role: name, type, help, labels, source.

Why one table and no prometheus_client here: the names are an interface (deploy/rules.yml,
the compose stack's Prometheus, dashboards, docs/metrics.md) and must stay stable,
so they are listed in one place that tests read; common/metrics.py turns a table plus a
role's `read()` dict into exposition at scrape time, so nothing runs per step or per update
unless a role observes a histogram.

`value` is a key of the role's read() dict or a function of it (which also holds `now`:
wall-clock seconds, `started`: when the process's metrics began).  What it gives: a number (one
sample), None (no sample yet), a list (sample i gets the last label = i), a dict (keys are
label values, tuples for two labels) or, for a histogram, a common.metrics.BulkHistogram.
Labels given to `ProcessMetrics.add(const_labels=...)` come first and are fixed per process.
Every label has a bounded set of values: actor id, member k < K, a reason or side from a
fixed list, a child of rpf-train, a policy rule.
"""
from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

COUNTER, GAUGE, HISTOGRAM = "counter", "gauge", "histogram"

# 1-2-5 per decade from 1e-3 to 1e2 (log-spaced).  The share of chosen actions at or above the
# threshold is not read off a bucket: the threshold is the model's (policy/threshold.py), so the
# actors count it themselves (rpf_actor_chosen_action_cv_above_safe_total).
CV_BUCKETS = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0)
RETURN_BUCKETS = (-100, -50, -20, -10, 0, 10, 20, 30, 40, 50, 60, 70, 80, 90, 95, 100)
LENGTH_BUCKETS = (1, 2, 5, 10, 20, 30, 40, 50, 60, 70, 80, 90, 99, 100)     # 100: time-out (SPEC §2)
UPDATE_BUCKETS = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.02, 0.05, 0.1, 0.25, 1.0)
NEAR_REASONS = ("time_gap", "emergency_brake")      # HighwayEnv's info["near_collision"] values


@dataclass(frozen=True)
class Metric:
    name: str
    kind: str
    help: str
    value: str | Callable[[dict], Any]
    labels: tuple[str, ...] = ()
    buckets: tuple[float, ...] = ()


def _age(path_key: str) -> Callable[[dict], float]:
    """Seconds since the file named by s[path_key] was written; since the process started when
    there is none yet (that much work would be lost now)."""
    def age(s: dict) -> float:
        try:
            return s["now"] - os.stat(s[path_key]).st_mtime
        except (FileNotFoundError, TypeError):
            return s["now"] - s["started"]
    return age


def _threshold(s: dict) -> dict[str, float] | None:
    """{source: value} of the c_v_safe in use (s["c_v_safe"], s["c_v_safe_source"]), None before one."""
    value, source = s.get("c_v_safe"), s.get("c_v_safe_source")
    return None if value is None or not source else {source: value}


def _named(key: str) -> Callable[[dict], dict[str, float] | None]:
    """{s[key]: 1.0}: an info gauge whose label names what is in use; None while unnamed."""
    return lambda s: {str(s[key]): 1.0} if s.get(key) else None


def _since(time_key: str) -> Callable[[dict], float]:
    return lambda s: s["now"] - (s.get(time_key) or s["started"])


M = Metric
REPLAY = (
    M("rpf_replay_size_transitions", GAUGE, "Transitions stored now.", "size"),
    M("rpf_replay_capacity_transitions", GAUGE, "Ring buffer capacity.", "capacity"),
    M("rpf_replay_inserted_transitions_total", COUNTER, "Transitions ever inserted (restored ones included).",
      "inserts"),
    M("rpf_replay_sampled_batches_total", COUNTER, "[K, B] batches drawn (the rate limiter's samples).", "samples"),
    M("rpf_replay_member_size_transitions", GAUGE, "Transitions in member k's set (its mask bit is on).",
      "member_sizes", ("member",)),
    M("rpf_replay_rate_limiter_wait_seconds_total", COUNTER,
      "Time the rate limiter held back the inserter (side=insert) or the sampler (side=sample).",
      lambda s: {"insert": s["insert_wait_s"], "sample": s["sample_wait_s"]}, ("side",)),
    M("rpf_replay_rejected_messages_total", COUNTER, "Insert messages refused as invalid, by decode reason.",
      lambda s: dict(sorted(s["rejected"].items())), ("reason",)),
    M("rpf_replay_rejected_credit_messages_total", COUNTER, "Sample credits refused as invalid, by decode reason.",
      lambda s: dict(sorted(s["rejected_credits"].items())),
      ("reason",)),
    M("rpf_replay_rejected_control_messages_total", COUNTER, "Control messages refused as invalid, by decode "
      "reason.", lambda s: dict(sorted(s["rejected_control"].items())),
      ("reason",)),
    M("rpf_replay_overload_messages_total", COUNTER, "Insert messages dropped because too many were queued "
      "(their writers resend them).", "overload"),
    M("rpf_replay_duplicate_messages_total", COUNTER, "Resent insert messages that had already arrived.",
      "duplicates"),
    M("rpf_replay_out_of_order_messages_total", COUNTER, "Insert messages ahead of the next expected sequence "
      "number (answered with a resend request).", "gaps"),
    M("rpf_replay_batch_messages_total", COUNTER, "Messages that sent sampled batches to learners (a run of "
      "shared-memory slots is one).", "batch_messages"),
    M("rpf_replay_stored_messages_total", COUNTER, "Insert messages stored and acknowledged.", "messages_stored"),
    M("rpf_replay_pending_messages", GAUGE, "Received insert messages waiting for the rate limiter.", "pending"),
    M("rpf_replay_learning_started", GAUGE, "1 once replay holds replay.learning_starts transitions.",
      lambda s: int(bool(s["learning_started"]))),
    M("rpf_replay_writers", GAUGE, "Writers (actors) the service knows.", "writers"),
    M("rpf_replay_learners", GAUGE, "Learners with a sample stream.", lambda s: len(s["learners"])),
    M("rpf_replay_stored_bytes", GAUGE, "Bytes of the transitions held now (size x bytes per transition).",
      lambda s: s["size"] * s["bytes_per_transition"]),
    M("rpf_replay_allocated_bytes", GAUGE, "Bytes the buffer allocates (capacity x bytes per transition).",
      lambda s: s["capacity"] * s["bytes_per_transition"]),
    M("rpf_replay_snapshot_age_seconds", GAUGE, "Seconds since the snapshot on disk was written (since the "
      "process started when there is none).", _age("snapshot_path")),
    M("rpf_replay_snapshots_total", COUNTER, "Snapshots written.", "snapshots"),
    M("rpf_replay_snapshot_failures_total", COUNTER, "Snapshots that could not be written (disk full, "
      "read-only); the previous one and the log since it are kept.", "snapshot_failures"),
    M("rpf_replay_snapshot_size_bytes", GAUGE, "Size of the newest snapshot written.", "snapshot_bytes"),
    M("rpf_replay_snapshot_duration_seconds", GAUGE, "Time the newest snapshot took to write.", "snapshot_s"),
)

LEARNER = (
    M("rpf_learner_updates_total", COUNTER, "K-member updates done (continues on --resume).", "updates"),
    M("rpf_learner_transitions_total", COUNTER, "Transitions inserted into replay, as replay last reported.",
      "transitions"),
    M("rpf_learner_target_transitions", GAUGE, "learner.total_transitions: where the run ends.",
      "total_transitions"),
    M("rpf_learner_td_loss", GAUGE, "Mean Huber TD loss of member k's minibatch (sampled every "
      "learner.broadcast_every updates).", "member_loss", ("member",)),
    M("rpf_learner_q_mean", GAUGE, "Mean Q_k(s, a) of member k's minibatch (same sampling).",
      "member_q_mean", ("member",)),
    M("rpf_learner_update_duration_seconds", HISTOGRAM, "Time of one K-member update (agent.update).",
      "update_seconds", buckets=UPDATE_BUCKETS),
    M("rpf_learner_batch_wait_seconds_total", COUNTER, "Time spent waiting for a batch once learning runs.",
      "batch_wait_s"),
    M("rpf_learner_weight_version", GAUGE, "Version of the newest broadcast weights (= updates then).",
      "weight_version"),
    M("rpf_learner_weight_broadcasts_total", COUNTER, "Weight broadcasts sent.", "broadcasts"),
    M("rpf_learner_sampled_data_staleness_updates", GAUGE, "Learner version minus the mean acting version of "
      "a sampled batch (same sampling as the loss).", "batch_staleness"),
    M("rpf_learner_checkpoint_age_seconds", GAUGE, "Seconds since the newest checkpoint was written or resumed "
      "from (since the process started when there is none).", _since("last_checkpoint_time")),
    M("rpf_learner_checkpoints_total", COUNTER, "Checkpoints written (continues on --resume).", "checkpoints"),
    M("rpf_learner_checkpoint_failures_total", COUNTER, "Checkpoints that could not be written (disk full, "
      "read-only); the newest good one stays.", "checkpoint_failures"),
    M("rpf_learner_last_checkpoint_transitions", GAUGE, "Transitions at the newest checkpoint.",
      "last_checkpoint"),
    M("rpf_learner_episodes_total", COUNTER, "Episode statistics received from actors.", "episodes"),
    M("rpf_learner_c_v_safe", GAUGE, "The run's c_v_safe the learner broadcasts with the weights (source "
      "override, calibrated or paper).", _threshold, ("source",)),
    M("rpf_learner_prior_given_updates_total", COUNTER, "Updates whose batch carried the prior outputs "
      "(RPF: actors send them with each transition).", "prior_given_updates"),
    M("rpf_learner_prior_computed_updates_total", COUNTER, "Updates that computed the prior outputs "
      "themselves (RPF batches without them).", "prior_computed_updates"),
)

_BY_MEMBER = ("actor", "member")
ACTOR = (
    M("rpf_actor_episodes_total", COUNTER, "Training episodes, by the member k acted on (DQN: 0).",
      "episodes", _BY_MEMBER),
    M("rpf_actor_collisions_total", COUNTER, "Episodes ended by a collision.", "collisions", _BY_MEMBER),
    M("rpf_actor_off_road_total", COUNTER, "Episodes ended by leaving the road.", "off_road", _BY_MEMBER),
    M("rpf_actor_failed_episodes_total", COUNTER, "Episodes ended by a collision or leaving the road (both "
      "can happen in one step; this counts the episode once).", "failed", _BY_MEMBER),
    M("rpf_actor_near_collisions_total", COUNTER, "Steps with a near collision of this reason.", "near",
      (*_BY_MEMBER, "reason")),
    M("rpf_actor_lane_changes_total", COUNTER, "Lane changes started.", "lane_changes", _BY_MEMBER),
    M("rpf_actor_episode_return", HISTOGRAM, "Return of a training episode (no _sum: returns can be negative).",
      "returns", ("actor",),
      RETURN_BUCKETS),
    M("rpf_actor_episode_length_steps", HISTOGRAM, "Steps of a training episode (100: time-out).", "lengths",
      ("actor",), LENGTH_BUCKETS),
    M("rpf_actor_chosen_action_cv", HISTOGRAM, "c_v of the chosen action, per step (RPF only).", "cv",
      ("actor",), CV_BUCKETS),
    M("rpf_actor_chosen_action_cv_nonfinite_total", COUNTER, "Steps whose c_v was infinite (ensemble mean of "
      "exactly 0), left out of the histogram.", "cv_nonfinite", ("actor",)),
    M("rpf_actor_chosen_action_cv_above_safe_total", COUNTER, "Steps whose c_v of the chosen action was at or "
      "above the run's c_v_safe (rpf_actor_c_v_safe; non-finite ones included).", "cv_above_safe", ("actor",)),
    M("rpf_actor_c_v_safe", GAUGE, "The c_v_safe the actor counts against (the learner broadcasts the run's: "
      "source override, calibrated or paper).", _threshold, ("actor", "source")),
    M("rpf_actor_safe_rule_info", GAUGE, "The safe rule the actor's c_v counts are read against: "
      "kind/detector/fallback (policy/rules.rule_label); value 1.", _named("safe_rule"), ("actor", "rule")),
    M("rpf_actor_env_steps_total", COUNTER, "Environment steps.", "env_steps", ("actor",)),
    M("rpf_actor_env_steps_per_second", GAUGE, "Environment steps per second over the last ~10 s of episodes.",
      "recent_steps_per_s", ("actor",)),
    M("rpf_actor_weight_version", GAUGE, "Version of the weights acted with (-1: none yet).", "weight_version",
      ("actor",)),
    M("rpf_actor_weights_age_seconds", GAUGE, "Seconds since the weights acted with arrived (the learner "
      "broadcasts every learner.broadcast_every updates and each second).", "weights_age_s", ("actor",)),
    M("rpf_actor_weights_received_total", COUNTER, "Weight messages applied.", "weights_received", ("actor",)),
    M("rpf_actor_weights_rejected_total", COUNTER, "Weight messages refused as invalid.", "weights_rejected",
      ("actor",)),
    M("rpf_actor_weights_held_total", COUNTER, "Assembled ensembles not acted on: the learner shards' parts "
      "were more than actor.max_shard_lag updates apart (learner shards only).", "weights_held", ("actor",)),
    M("rpf_actor_sent_transitions_total", COUNTER, "Transitions handed to replay.", "sent", ("actor",)),
    M("rpf_actor_replay_blocked_seconds_total", COUNTER, "Time replay held this actor back (backpressure).",
      "writer_blocked_s", ("actor",)),
    M("rpf_actor_replay_resends_total", COUNTER, "Insert messages resent to replay.", "writer_resends",
      ("actor",)),
)

_BY_POLICY = ("policy",)
EVAL = (
    M("rpf_eval_collision_free_ratio", GAUGE, "Share of the test episodes with neither a collision nor leaving "
      "the road, last evaluation.", "collision_free_share", _BY_POLICY),
    M("rpf_eval_normalised_return", GAUGE, "Mean test return / the SUMO driver's on the same episodes.",
      "normalised_return", _BY_POLICY),
    M("rpf_eval_chosen_action_cv_mean", GAUGE, "Mean c_v of the chosen actions over all test steps.",
      "cv_mean", _BY_POLICY),
    M("rpf_eval_chosen_action_cv_p1", GAUGE, "1st percentile of that c_v.", "cv_p1", _BY_POLICY),
    M("rpf_eval_chosen_action_cv_p99", GAUGE, "99th percentile of that c_v.", "cv_p99", _BY_POLICY),
    M("rpf_eval_fallback_ratio", GAUGE, "Share of test steps where the safe policy fell back to the safe action "
      "(0 for greedy).", "fallback_share", _BY_POLICY),
    M("rpf_eval_transitions", GAUGE, "Training transitions of the checkpoint evaluated last.", "transitions",
      _BY_POLICY),
    M("rpf_eval_c_v_safe", GAUGE, "The c_v_safe of the last evaluation (the safe rule's threshold; source "
      "override, calibrated or paper).", "c_v_safe", ("policy", "source")),
    M("rpf_eval_overestimation_ratio", GAUGE, "Predicted value of the start states / their Monte-Carlo return, "
      "last greedy evaluation (evaluation/value_calibration.py; 1: calibrated).", "overestimation_ratio", _BY_POLICY),
    M("rpf_eval_q_above_bound_share", GAUGE, "Share of the members' Q of the chosen test actions above "
      "1/(1-gamma), the largest possible return.", "q_above_bound_share", _BY_POLICY),
    M("rpf_eval_safe_rule_info", GAUGE, "The rule of the safe policy's evaluations: kind/detector/fallback "
      "(policy/rules.rule_label); value 1.", _named("safe_rule"), ("rule",)),
    M("rpf_eval_c_v_safe_calibrated", GAUGE, "The last greedy evaluation's calibration: 2 x its mean c_v of the "
      "chosen action, to 2 significant digits (policy/threshold.py).", "c_v_safe_calibrated"),
    M("rpf_eval_duration_seconds", GAUGE, "Wall time of the last evaluation.", "wall_s", _BY_POLICY),
    M("rpf_eval_evaluations_total", COUNTER, "Checkpoint evaluations done by this process.", "evaluations",
      _BY_POLICY),
)

SUPERVISOR = (
    M("rpf_supervisor_restarts_total", COUNTER, "Restarts of a child of rpf-train after it died.", "restarts",
      ("child",)),
    M("rpf_supervisor_child_up", GAUGE, "1 while the child runs.", "up", ("child",)),
)

ROLES = {"replay": REPLAY, "learner": LEARNER, "actor": ACTOR, "eval": EVAL, "train": SUPERVISOR}
