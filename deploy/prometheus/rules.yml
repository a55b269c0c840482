# Recording and alerting rules for apex runs, scraped as deploy/prometheus.yml does (labels
# job="apex", role="replay|learner|actor-<i>", run="<run-dir name>"). Load them with
#   rule_files: ["/etc/prometheus/apex/rules.yml"]
# in prometheus.yml. Checked by `promtool check rules` and unit-tested by
# `promtool test rules deploy/prometheus/rules_test.yml` (scripts/test runs both).
#
# The replay sees every actor, local or on another host (its series carry actor="<id>"); an
# actor's own /metrics is scraped only where its host's run directory is, so the alerts about
# actors read the replay's view.
groups:
  - name: apex-records
    rules:
      # Transitions the replay took per second, from every actor of a run.
      - record: apex:replay_transitions:rate1m
        expr: sum by (run) (rate(apex_replay_transitions_received_total[1m]))
      - record: apex:grad_steps:rate1m
        expr: sum by (run) (rate(apex_learner_grad_steps_total[1m]))
      # Seconds the learner waited for a batch per second of training: 1 = always waiting.
      - record: apex:learner_sample_wait:ratio1m
        expr: sum by (run) (rate(apex_learner_sample_wait_seconds_total[1m]))
      # Sampled transitions per transition taken: the replay ratio the rate limiter holds.
      - record: apex:samples_per_insert
        expr: max by (run) (apex_replay_samples_per_insert)
      - record: apex:actors_up
        expr: sum by (run) (apex_actor_link_up{role="replay"})

  - name: apex-alerts
    rules:
      - alert: ApexProcessDown
        expr: up{job="apex"} == 0
        for: 1m
        labels:
          severity: page
        annotations:
          summary: "{{ $labels.role }} of run {{ $labels.run }} does not answer its /metrics"

      - alert: ApexActorLinkDown
        expr: apex_actor_link_up{role="replay"} == 0
        for: 1m
        labels:
          severity: page
        annotations:
          summary: "actor {{ $labels.actor }} of run {{ $labels.run }}: no heartbeat at the replay for a minute"

      # Learner grad steps since the weights the actor acts with; the learner publishes every
      # few hundred, so thousands mean the actor has stopped picking them up.
      - alert: ApexActorWeightLag
        expr: apex_actor_weight_lag{role="replay"} > 5000
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "actor {{ $labels.actor }} of run {{ $labels.run }} acts with weights {{ $value }} grad steps old"

      - alert: ApexReplayRefusingBatches
        expr: sum by (run, reason) (rate(apex_replay_rejected_total{service="transitions"}[5m])) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "the replay of run {{ $labels.run }} refuses transition batches ({{ $labels.reason }})"

      - alert: ApexLearnerStarved
        expr: apex:learner_sample_wait:ratio1m > 0.5
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "the learner of run {{ $labels.run }} waits for batches most of the time: the actors or the replay are behind"

      # A counter that starts again from zero is a process that started again.
      - alert: ApexProcessRestarted
        expr: >-
          resets(apex_learner_grad_steps_total[15m]) > 0
          or resets(apex_replay_batches_received_total[15m]) > 0
          or resets(apex_actor_env_steps_total[15m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.role }} of run {{ $labels.run }} restarted in the last 15 minutes"

      - alert: ApexPersistenceBehind
        expr: apex_replay_persist_queue_seconds > 1
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "the replay of run {{ $labels.run }} writes its segments {{ $value }} s behind"

      - alert: ApexTransitionsNotPersisted
        expr: >-
          increase(apex_replay_not_persisted_total[5m]) > 0
          or increase(apex_replay_segment_write_failures_total[5m]) > 0
        labels:
          severity: page
        annotations:
          summary: "the replay of run {{ $labels.run }} keeps transitions in memory only: the disk failed or fell behind"
