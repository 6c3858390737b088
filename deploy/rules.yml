# Recording and alert rules for an rpf-train run (metric names: common/metric_names.py,
# docs/metrics.md).  Unit tests: deploy/rules_test.yml (promtool test rules).
# Recorded series are named rpf:<metric>:<operation> (the whole run, summed over processes).
groups:
  - name: rpf-recording
    rules:
      # Share of training episodes ended by a collision or by leaving the road.
      - record: rpf:actor_failed_episodes:ratio_rate15m
        expr: sum(rate(rpf_actor_failed_episodes_total[15m])) / sum(rate(rpf_actor_episodes_total[15m]))
      - record: rpf:actor_env_steps:rate1m
        expr: sum by (actor) (rate(rpf_actor_env_steps_total[1m]))
      - record: rpf:learner_updates:rate1m
        expr: sum(rate(rpf_learner_updates_total[1m]))
      - record: rpf:replay_inserted_transitions:rate1m
        expr: sum(rate(rpf_replay_inserted_transitions_total[1m]))
      # Share of the learner's time spent waiting for batches (the rest is updating).
      - record: rpf:learner_batch_wait:ratio_rate5m
        expr: |
          sum(rate(rpf_learner_batch_wait_seconds_total[5m]))
          / (sum(rate(rpf_learner_batch_wait_seconds_total[5m])) + sum(rate(rpf_learner_update_duration_seconds_sum[5m])))
      # c_v of the actions the training actors chose: median, 99th percentile, and the share at or
      # above the run's c_v_safe (the model's calibrated threshold the actors count against:
      # rpf_actor_c_v_safe says which): actions the safe policy would not have trusted.
      - record: rpf:actor_chosen_action_cv:p50_rate5m
        expr: histogram_quantile(0.5, sum by (le) (rate(rpf_actor_chosen_action_cv_bucket[5m])))
      - record: rpf:actor_chosen_action_cv:p99_rate5m
        expr: histogram_quantile(0.99, sum by (le) (rate(rpf_actor_chosen_action_cv_bucket[5m])))
      - record: rpf:actor_chosen_action_cv_above_safe:ratio_rate5m
        expr: |
          sum(rate(rpf_actor_chosen_action_cv_above_safe_total[5m]))
          / (sum(rate(rpf_actor_chosen_action_cv_count[5m])) + sum(rate(rpf_actor_chosen_action_cv_nonfinite_total[5m])))

  - name: rpf-alerts
    rules:
      - alert: RPFTrainingCollisionShareRising
        expr: |
          rpf:actor_failed_episodes:ratio_rate15m > 0.05
          and rpf:actor_failed_episodes:ratio_rate15m > 1.5 * (rpf:actor_failed_episodes:ratio_rate15m offset 1h)
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "Training episodes crash more often than an hour ago"
          description: "{{ $value | humanizePercentage }} of training episodes end in a collision or off the road, over 1.5 times the share an hour ago."

      - alert: RPFTestCollisionShareRising
        expr: rpf_eval_collision_free_ratio < max_over_time(rpf_eval_collision_free_ratio[6h]) - 0.05
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Fewer collision-free test episodes than earlier in the run"
          description: "The {{ $labels.policy }} policy's newest evaluation is collision-free in {{ $value | humanizePercentage }} of the test episodes, over 5 points below its best of the last 6 h."

      - alert: RPFTestCvNotFalling
        expr: |
          rpf_eval_chosen_action_cv_mean >= (rpf_eval_chosen_action_cv_mean offset 1h)
          and rpf_eval_transitions > (rpf_eval_transitions offset 1h)
        for: 1h
        labels:
          severity: info
        annotations:
          summary: "c_v on the test episodes has not fallen for an hour of training"
          description: "Mean c_v of the {{ $labels.policy }} policy's chosen test actions is {{ $value }}, not below its value an hour earlier although training went on. Early in a run the ensemble is not learning the training distribution; late in a long run c_v levels off and this is expected."

      - alert: RPFLearnerStalled
        expr: |
          sum(increase(rpf_learner_updates_total[5m])) == 0
          and on() max(rpf_replay_learning_started) == 1
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "The learner made no update for 10 minutes although replay holds enough data"
          description: "Check logs/learner.log and the rate limiter (rpf_replay_rate_limiter_wait_seconds_total): are actors still inserting?"

      - alert: RPFReplayRejectingMessages
        expr: sum by (reason) (increase(rpf_replay_rejected_messages_total[5m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "Replay refuses insert messages ({{ $labels.reason }})"
          description: "Replay dropped invalid insert messages in the last 5 minutes (reason {{ $labels.reason }}); logs/replay.log names the field. A writer of another version or a bug in an actor sends them."

      - alert: RPFChildRestartLoop
        expr: increase(rpf_supervisor_restarts_total[15m]) > 2
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.child }} keeps dying and being restarted"
          description: "rpf-train restarted {{ $labels.child }} more than twice in 15 minutes; see logs/{{ $labels.child }}.log."

      - alert: RPFTargetDown
        expr: up{job=~"rpf-.*"} == 0
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }} at {{ $labels.instance }} does not answer scrapes"
          description: "No /metrics from {{ $labels.instance }} for 2 minutes: the process is gone, or its port (metrics.base_port layout) differs from the scrape config."
