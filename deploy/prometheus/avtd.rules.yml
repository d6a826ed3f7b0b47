# Recording and alerting rules for avtd-dist (metric names: DESIGN.md §5, avtd_dist/telemetry.py).
# Check:   promtool check rules deploy/prometheus/avtd.rules.yml
# Test:    promtool test rules deploy/prometheus/tests/avtd.rules.test.yml
#
# The serial runner exports once per evaluation (every `eval_every` env steps); the Ray service
# exports continuously. The windows below (15–30 min) are long enough for a serial paper-gym run.
groups:
  - name: avtd.recording
    rules:
      # The validation TD error of whichever agent selection follows now (paper, Algorithm 1):
      # the one number that says whether the acting agent is overfitting.
      - record: avtd:greedy_validation_td_error
        expr: |
          max without (agent) (
            avtd_validation_td_error and on (job, instance, agent) (avtd_greedy_agent == 1)
          )
      - record: avtd:learner_updates:rate5m
        expr: rate(avtd_learner_updates_total[5m])
      # Seconds waited per second: 1 means the component did nothing but wait.
      - record: avtd:rate_limiter_wait:ratio_rate5m
        expr: rate(avtd_rate_limiter_wait_seconds_total[5m])

  - name: avtd.alerts
    rules:
      - alert: AvtdExporterDown
        expr: up{job=~"avtd.*"} == 0
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "avtd-dist metrics endpoint {{ $labels.instance }} is down"
          description: "The run has ended, crashed, or its SelectorActor was not placed where Prometheus looks."

      - alert: AvtdLearnerStalled
        # One learner has done no update in 15 minutes while another learner of the same run has:
        # a dead or blocked LearnerActor (its agent is no longer selectable once its report is stale).
        expr: |
          increase(avtd_learner_updates_total[15m]) == 0
          and on (job, instance)
          max by (job, instance) (increase(avtd_learner_updates_total[15m])) > 0
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "learner of agent {{ $labels.agent }} stopped updating"
          description: "No critic update of agent {{ $labels.agent }} in 15 min while other learners progress."

      - alert: AvtdLearnersStalled
        # No learner progresses although training had begun (past the warm-up): the replay, the env
        # worker or the rate limiter is stuck.
        expr: |
          max by (job, instance) (increase(avtd_learner_updates_total[15m])) == 0
          and on (job, instance)
          max by (job, instance) (avtd_learner_updates_total) > 0
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "no learner of {{ $labels.instance }} has updated in 15 min"

      - alert: AvtdGreedyValidationTDRising
        # The selected agent's validation TD error has risen steadily for 30 min and by more than 10%:
        # the overfitting AVTD is meant to avoid (paper, Section 4); every agent is getting worse,
        # or selection is stuck on a stale agent.
        expr: |
          avtd:greedy_validation_td_error > 1.1 * (avtd:greedy_validation_td_error offset 30m)
          and
          deriv(avtd:greedy_validation_td_error[30m]) > 0
        for: 30m
        labels:
          severity: warning
        annotations:
          summary: "validation TD error of the greedy agent on {{ $labels.instance }} keeps rising"
          description: "Now {{ $value | humanize }}; compare the agents on the 'Validation TD error' panel."

      - alert: AvtdReplayNotGrowing
        # The training buffer received nothing in 30 minutes: the env worker is down or blocked.
        expr: |
          changes(avtd_replay_transitions{split="train"}[30m]) == 0
          and
          avtd_replay_transitions{split="train"} > 0
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "replay buffer of {{ $labels.instance }} is not growing"

      - alert: AvtdEnvWorkerThrottled
        # The env worker waits on the learners more than 90% of the time: learners are the
        # bottleneck (give them CPUs/GPUs, or raise service.tolerance if exact lockstep is not needed).
        expr: avtd:rate_limiter_wait:ratio_rate5m{component="env_worker"} > 0.9
        for: 15m
        labels:
          severity: info
        annotations:
          summary: "env worker of {{ $labels.instance }} is throttled by the rate limiter"

      - alert: AvtdActorRestarted
        expr: increase(avtd_actor_restarts_total[15m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.component }} {{ $labels.agent }} restarted"

      - alert: AvtdNaNTransitions
        expr: increase(avtd_nan_rejections_total[15m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "environment of {{ $labels.instance }} produced NaN/inf transitions (rejected)"
