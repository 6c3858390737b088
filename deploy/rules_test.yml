# promtool test rules deploy/rules_test.yml  (unit tests of deploy/rules.yml; tests/test_metrics.py runs it)
rule_files:
  - rules.yml
evaluation_interval: 1m

tests:
  # Recording rules: the share of failed episodes and of chosen actions above c_v_safe.
  - interval: 1m
    input_series:
      - series: 'rpf_actor_episodes_total{actor="0",member="3"}'
        values: '0+10x60'
      - series: 'rpf_actor_failed_episodes_total{actor="0",member="3"}'
        values: '0+2x60'
      - series: 'rpf_actor_chosen_action_cv_above_safe_total{actor="0"}'
        values: '0+300x60'
      - series: 'rpf_actor_chosen_action_cv_count{actor="0"}'
        values: '0+960x60'
      - series: 'rpf_actor_chosen_action_cv_nonfinite_total{actor="0"}'
        values: '0+40x60'
      - series: 'rpf_learner_batch_wait_seconds_total'
        values: '0+6x60'
      - series: 'rpf_learner_update_duration_seconds_sum'
        values: '0+54x60'
    promql_expr_test:
      - expr: rpf:actor_failed_episodes:ratio_rate15m
        eval_time: 30m
        exp_samples:
          - labels: 'rpf:actor_failed_episodes:ratio_rate15m'
            value: 0.2
      - expr: rpf:actor_chosen_action_cv_above_safe:ratio_rate5m
        eval_time: 30m
        exp_samples:
          - labels: 'rpf:actor_chosen_action_cv_above_safe:ratio_rate5m'
            value: 0.3
      - expr: rpf:learner_batch_wait:ratio_rate5m
        eval_time: 30m
        exp_samples:
          - labels: 'rpf:learner_batch_wait:ratio_rate5m'
            value: 0.1

  # Training crashes: 5% of episodes for 90 minutes, then 30%.
  - interval: 1m
    input_series:
      - series: 'rpf_actor_episodes_total{actor="0",member="0"}'
        values: '0+10x200'
      - series: 'rpf_actor_failed_episodes_total{actor="0",member="0"}'
        values: '0+0.5x90 48+3x110'
    alert_rule_test:
      - eval_time: 80m
        alertname: RPFTrainingCollisionShareRising
        exp_alerts: []
      - eval_time: 150m
        alertname: RPFTrainingCollisionShareRising
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              summary: "Training episodes crash more often than an hour ago"
              description: "30% of training episodes end in a collision or off the road, over 1.5 times the share an hour ago."

  # Training that improves (crashes fall from 50% to 10%) raises nothing.
  - interval: 1m
    input_series:
      - series: 'rpf_actor_episodes_total{actor="0",member="0"}'
        values: '0+10x200'
      - series: 'rpf_actor_failed_episodes_total{actor="0",member="0"}'
        values: '0+5x90 450+1x110'
    alert_rule_test:
      - eval_time: 180m
        alertname: RPFTrainingCollisionShareRising
        exp_alerts: []

  # Test episodes: collision-free 90%, then 80% from the 61st minute on.
  - interval: 1m
    input_series:
      - series: 'rpf_eval_collision_free_ratio{policy="greedy"}'
        values: '0.9x60 0.8x60'
    alert_rule_test:
      - eval_time: 50m
        alertname: RPFTestCollisionShareRising
        exp_alerts: []
      - eval_time: 100m
        alertname: RPFTestCollisionShareRising
        exp_alerts:
          - exp_labels:
              severity: warning
              policy: greedy
            exp_annotations:
              summary: "Fewer collision-free test episodes than earlier in the run"
              description: "The greedy policy's newest evaluation is collision-free in 80% of the test episodes, over 5 points below its best of the last 6 h."

  # Test c_v falls for an hour, then stays at 0.7 while training goes on.
  - interval: 1m
    input_series:
      - series: 'rpf_eval_chosen_action_cv_mean{policy="greedy"}'
        values: '1-0.005x60 0.7x150'
      - series: 'rpf_eval_transitions{policy="greedy"}'
        values: '0+1000x210'
    alert_rule_test:
      - eval_time: 100m
        alertname: RPFTestCvNotFalling
        exp_alerts: []
      - eval_time: 200m
        alertname: RPFTestCvNotFalling
        exp_alerts:
          - exp_labels:
              severity: info
              policy: greedy
            exp_annotations:
              summary: "c_v on the test episodes has not fallen for an hour of training"
              description: "Mean c_v of the greedy policy's chosen test actions is 0.7, not below its value an hour earlier although training went on. Early in a run the ensemble is not learning the training distribution; late in a long run c_v levels off and this is expected."

  # The learner stops updating at 30 minutes while replay has enough data.
  - interval: 1m
    input_series:
      - series: 'rpf_learner_updates_total'
        values: '0+100x30 3000x30'
      - series: 'rpf_replay_learning_started'
        values: '1x60'
    alert_rule_test:
      - eval_time: 20m
        alertname: RPFLearnerStalled
        exp_alerts: []
      - eval_time: 50m
        alertname: RPFLearnerStalled
        exp_alerts:
          - exp_labels:
              severity: critical
            exp_annotations:
              summary: "The learner made no update for 10 minutes although replay holds enough data"
              description: "Check logs/learner.log and the rate limiter (rpf_replay_rate_limiter_wait_seconds_total): are actors still inserting?"

  # No updates yet because learning has not started: not a stall.
  - interval: 1m
    input_series:
      - series: 'rpf_learner_updates_total'
        values: '0x60'
      - series: 'rpf_replay_learning_started'
        values: '0x60'
    alert_rule_test:
      - eval_time: 50m
        alertname: RPFLearnerStalled
        exp_alerts: []

  # Replay rejects one malformed message at 11 minutes.
  - interval: 1m
    input_series:
      - series: 'rpf_replay_rejected_messages_total{reason="shape"}'
        values: '0x10 1x30'
      - series: 'rpf_replay_rejected_messages_total{reason="oversize"}'
        values: '0x40'
    alert_rule_test:
      - eval_time: 13m
        alertname: RPFReplayRejectingMessages
        exp_alerts:
          - exp_labels:
              severity: warning
              reason: shape
            exp_annotations:
              summary: "Replay refuses insert messages (shape)"
              description: "Replay dropped invalid insert messages in the last 5 minutes (reason shape); logs/replay.log names the field. A writer of another version or a bug in an actor sends them."
      - eval_time: 30m
        alertname: RPFReplayRejectingMessages
        exp_alerts: []

  # actor-0 dies every minute; the learner was restarted once.
  - interval: 1m
    input_series:
      - series: 'rpf_supervisor_restarts_total{child="actor-0"}'
        values: '0+1x10'
      - series: 'rpf_supervisor_restarts_total{child="learner"}'
        values: '0x4 1x6'
    alert_rule_test:
      - eval_time: 8m
        alertname: RPFChildRestartLoop
        exp_alerts:
          - exp_labels:
              severity: critical
              child: actor-0
            exp_annotations:
              summary: "actor-0 keeps dying and being restarted"
              description: "rpf-train restarted actor-0 more than twice in 15 minutes; see logs/actor-0.log."

  # An actor's endpoint stops answering at 6 minutes; another job's down target is not ours.
  - interval: 1m
    input_series:
      - series: 'up{job="rpf-actor",instance="127.0.0.1:9410"}'
        values: '1x5 0x10'
      - series: 'up{job="node",instance="127.0.0.1:9100"}'
        values: '0x15'
    alert_rule_test:
      - eval_time: 7m
        alertname: RPFTargetDown
        exp_alerts: []
      - eval_time: 10m
        alertname: RPFTargetDown
        exp_alerts:
          - exp_labels:
              severity: warning
              job: rpf-actor
              instance: "127.0.0.1:9410"
            exp_annotations:
              summary: "rpf-actor at 127.0.0.1:9410 does not answer scrapes"
              description: "No /metrics from 127.0.0.1:9410 for 2 minutes: the process is gone, or its port (metrics.base_port layout) differs from the scrape config."
