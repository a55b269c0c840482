# Unit tests of rules.yml: each alert fires on a series that should trigger it, and stays
# silent on one beside it that should not. Run: promtool test rules deploy/prometheus/rules_test.yml
rule_files:
  - rules.yml
evaluation_interval: 15s
tests:
  - name: a process that stops answering
    interval: 15s
    input_series:
      - series: 'up{job="apex",role="learner",run="r"}'
        values: '1 1 0x10'
      - series: 'up{job="apex",role="replay",run="r"}'
        values: '1x12'
    alert_rule_test:
      - eval_time: 75s
        alertname: ApexProcessDown
        exp_alerts: []
      - eval_time: 105s
        alertname: ApexProcessDown
        exp_alerts:
          - exp_labels: {severity: page, job: apex, role: learner, run: r}
            exp_annotations:
              summary: "learner of run r does not answer its /metrics"

  - name: an actor's link down at the replay
    interval: 15s
    input_series:
      - series: 'apex_actor_link_up{job="apex",role="replay",run="r",actor="3"}'
        values: '1 1 0x10'
      - series: 'apex_actor_link_up{job="apex",role="replay",run="r",actor="4"}'
        values: '1x12'
      # The actor's own view of a link it still has is not the replay's.
      - series: 'apex_actor_link_up{job="apex",role="actor-0",run="r"}'
        values: '0x12'
    alert_rule_test:
      - eval_time: 75s
        alertname: ApexActorLinkDown
        exp_alerts: []
      - eval_time: 105s
        alertname: ApexActorLinkDown
        exp_alerts:
          - exp_labels: {severity: page, job: apex, role: replay, run: r, actor: "3"}
            exp_annotations:
              summary: "actor 3 of run r: no heartbeat at the replay for a minute"

  - name: an actor acting with old weights
    interval: 15s
    input_series:
      - series: 'apex_actor_weight_lag{job="apex",role="replay",run="r",actor="1"}'
        values: '100x20'
      - series: 'apex_actor_weight_lag{job="apex",role="replay",run="r",actor="2"}'
        values: '100 100 6000x20'
    alert_rule_test:
      - eval_time: 120s
        alertname: ApexActorWeightLag
        exp_alerts: []
      - eval_time: 165s
        alertname: ApexActorWeightLag
        exp_alerts:
          - exp_labels: {severity: warning, job: apex, role: replay, run: r, actor: "2"}
            exp_annotations:
              summary: "actor 2 of run r acts with weights 6000 grad steps old"

  - name: the replay refusing batches
    interval: 15s
    input_series:
      - series: 'apex_replay_rejected_total{job="apex",role="replay",run="r",service="transitions",reason="other_spec"}'
        values: '0+1x40'
      # Refused once long ago, nothing since.
      - series: 'apex_replay_rejected_total{job="apex",role="replay",run="r",service="transitions",reason="not_finite"}'
        values: '3x40'
      # Control messages are not batches.
      - series: 'apex_replay_rejected_total{job="apex",role="replay",run="r",service="control",reason="garbage"}'
        values: '0+1x40'
    alert_rule_test:
      - eval_time: 4m
        alertname: ApexReplayRefusingBatches
        exp_alerts: []
      - eval_time: 7m
        alertname: ApexReplayRefusingBatches
        exp_alerts:
          - exp_labels: {severity: warning, run: r, reason: other_spec}
            exp_annotations:
              summary: "the replay of run r refuses transition batches (other_spec)"

  - name: a learner waiting for batches
    interval: 15s
    input_series:
      # 12 s of every 15 s waiting, and 3 s.
      - series: 'apex_learner_sample_wait_seconds_total{job="apex",role="learner",run="starved"}'
        values: '0+12x60'
      - series: 'apex_learner_sample_wait_seconds_total{job="apex",role="learner",run="fed"}'
        values: '0+3x60'
    alert_rule_test:
      - eval_time: 3m
        alertname: ApexLearnerStarved
        exp_alerts: []
      - eval_time: 8m
        alertname: ApexLearnerStarved
        exp_alerts:
          - exp_labels: {severity: warning, run: starved}
            exp_annotations:
              summary: "the learner of run starved waits for batches most of the time: the actors or the replay are behind"

  - name: a restarted learner
    interval: 15s
    input_series:
      - series: 'apex_learner_grad_steps_total{job="apex",role="learner",run="r"}'
        values: '0+100x10 0+100x10'
      - series: 'apex_replay_batches_received_total{job="apex",role="replay",run="r"}'
        values: '0+10x21'
      - series: 'apex_actor_env_steps_total{job="apex",role="actor-0",run="r"}'
        values: '0+640x21'
    alert_rule_test:
      - eval_time: 150s
        alertname: ApexProcessRestarted
        exp_alerts: []
      - eval_time: 4m
        alertname: ApexProcessRestarted
        exp_alerts:
          - exp_labels: {severity: warning, job: apex, role: learner, run: r}
            exp_annotations:
              summary: "learner of run r restarted in the last 15 minutes"

  - name: segments written behind
    interval: 15s
    input_series:
      - series: 'apex_replay_persist_queue_seconds{job="apex",role="replay",run="slow"}'
        values: '0 0 3x10'
      - series: 'apex_replay_persist_queue_seconds{job="apex",role="replay",run="ok"}'
        values: '0.1x12'
    alert_rule_test:
      - eval_time: 75s
        alertname: ApexPersistenceBehind
        exp_alerts: []
      - eval_time: 105s
        alertname: ApexPersistenceBehind
        exp_alerts:
          - exp_labels: {severity: warning, job: apex, role: replay, run: slow}
            exp_annotations:
              summary: "the replay of run slow writes its segments 3 s behind"

  - name: transitions kept in memory only
    interval: 15s
    input_series:
      - series: 'apex_replay_not_persisted_total{job="apex",role="replay",run="lossy"}'
        values: '0 0 0 0 500x10'
      - series: 'apex_replay_segment_write_failures_total{job="apex",role="replay",run="lossy"}'
        values: '0x14'
      - series: 'apex_replay_not_persisted_total{job="apex",role="replay",run="fine"}'
        values: '0x14'
      - series: 'apex_replay_segment_write_failures_total{job="apex",role="replay",run="fine"}'
        values: '0x14'
    alert_rule_test:
      - eval_time: 30s
        alertname: ApexTransitionsNotPersisted
        exp_alerts: []
      - eval_time: 90s
        alertname: ApexTransitionsNotPersisted
        exp_alerts:
          - exp_labels: {severity: page, job: apex, role: replay, run: lossy}
            exp_annotations:
              summary: "the replay of run lossy keeps transitions in memory only: the disk failed or fell behind"
