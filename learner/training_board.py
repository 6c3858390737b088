"""The learner's TensorBoard curves: training, against the run's transitions.

Why the learner writes them: it holds every training figure already (its counters, the members'
losses and Q means, and the actors' episode statistics, which reach it as EpisodeStatsMsg), so
no process is added.  It writes one point per `tensorboard.every` transitions from the status it
builds each second anyway; the event writer's own thread does the disk writes, so the update
loop never waits (bench/bench_system.py runs a run with and without).
"""
from __future__ import annotations

import logging
from typing import Any

from rpf.common.config import RunConfig, save_config_text
from rpf.common.run_dir import RunDir
from rpf.common.tensorboard_log import RunBoard
from rpf.policy import epsilon

log = logging.getLogger(__name__)

# tag -> key of the learner's status (LearnerWorker.status)
SCALARS = {
    "train/updates_per_s": "updates_per_s",
    "train/transitions_per_s": "transitions_per_s",
    "train/env_steps_per_s": "env_steps_per_s",
    "train/td_loss": "loss",
    "train/q_mean": "q_mean",
    "train/episode_return": "recent_return",
    "train/episode_length": "recent_length",
    "train/collision_share": "recent_collision_only_share",
    "train/off_road_share": "recent_off_road_share",
    "train/lane_changes_per_episode": "recent_lane_changes",
    "train/cv_chosen_median": "recent_cv_median",
    "train/cv_chosen_p99": "recent_cv_p99",
    "train/cv_above_c_v_safe_share": "recent_cv_above_safe",
    "train/c_v_safe": "c_v_safe",
    "train/replay_size": "replay_size",
    "train/sampled_data_staleness_updates": "batch_staleness",
    "train/batch_wait_share": "wait_share",
}


# a learner shard other than 0 (wire/shards.py): its own speed, under train/shard_<i>/
SHARD_SCALARS = ("updates_per_s", "batch_wait_share")


class TrainingBoard:
    """Points every cfg.tensorboard.every transitions into RUN_DIR/tb.  A resumed learner starts
    its file at the transitions it resumed from, which drops the earlier process's points past
    its checkpoint (common/tensorboard_log.py): the curve goes on without a jump or a repeat.
    Learner shards: shard 0 writes the run's curves and its members'; shard i > 0 (its own file)
    its members' (by their index in the ensemble) and its speed under train/shard_<i>/."""

    def __init__(self, cfg: RunConfig, run_dir: RunDir, start_transitions: int, resumed: bool):
        self.cfg, self.every = cfg, cfg.tensorboard.every
        self.shard, self.member0 = cfg.learner.shard, cfg.learner.shard * cfg.agent.k // cfg.learner.shards
        self.board = RunBoard(run_dir.tb_dir, "learner" if self.shard == 0 else f"learner-{self.shard}",
                              purge_step=start_transitions if resumed else None)
        self.next_step = (start_transitions // self.every + 1) * self.every if resumed else 0
        self.last_step = start_transitions if resumed else -1
        if not resumed and self.shard == 0:
            self.board.text("config", "```toml\n" + save_config_text(cfg) + "\n```", step=0)

    def scalars_of(self, status: dict[str, Any]) -> dict[str, float | None]:
        if self.shard == 0:
            out = {tag: status.get(key) for tag, key in SCALARS.items()}
        else:
            out = {f"train/shard_{self.shard}/{name}": status.get(SCALARS[f"train/{name}"]) for name in SHARD_SCALARS}
        for key, name in (("member_loss", "td_loss"), ("member_q_mean", "q_mean")):
            for k, v in enumerate(status.get(key) or []):
                out[f"train/{name}/member_{self.member0 + k}"] = v
        if self.cfg.agent.algo == "dqn" and self.shard == 0:
            out["train/epsilon"] = epsilon(int(status["transitions"]), self.cfg.agent)
        return out

    def maybe_write(self, status: dict[str, Any]) -> bool:
        """A point at the run's transitions if they reached the next step; True if written."""
        transitions = int(status["transitions"])
        if transitions < self.next_step:
            return False
        self.board.scalars(transitions, self.scalars_of(status))
        self.next_step = (transitions // self.every + 1) * self.every
        self.last_step = transitions
        return True

    def close(self, status: dict[str, Any] | None = None) -> None:
        """The last point (the run's end, or where it stopped), then the file."""
        if status is not None and int(status["transitions"]) > self.last_step:
            self.board.scalars(int(status["transitions"]), self.scalars_of(status))
        self.board.close()
