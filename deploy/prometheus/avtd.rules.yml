# Recording and alerting rules for avtd-dist (metric names: docs/metrics.md, avtd_dist/telemetry.py).
# Check:   promtool check rules deploy/prometheus/avtd.rules.yml
# Test:    promtool test rules deploy/prometheus/tests/avtd.rules.test.yml
#
# The serial runner exports once per evaluation (every `eval_every` env steps). The Ray service
# refreshes the operator metrics (learner updates, rate-limiter waits, env steps, weight-sync lag,
# restarts) every 2 s and the greedy agent on every score push, but the evaluation numbers
# (validation/train TD errors, returns, replay sizes) only once per evaluation. The windows below
# (15–30 min) are long enough for a serial paper-gym run.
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
        # No target of the job is up. On Kubernetes every pod of the Ray cluster is scraped
        # (deploy/kuberay/podmonitor.yaml) and only the one the SelectorActor runs on answers, so one
        # down target alone means nothing.
        expr: max by (job, namespace, ray_cluster) (up{job=~"avtd.*"}) == 0
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "no avtd-dist metrics endpoint of job {{ $labels.job }} is up"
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
        # No env step in 30 minutes, so nothing entered the replay buffer (every step inserts a
        # transition): the env worker is down or blocked. Keyed off the env-step counter, which the Ray
        # service refreshes every 2 s; avtd_replay_transitions changes only at evaluations (every
        # 10k steps for paper-dmc) and would look flat between them.
        expr: |
          increase(avtd_env_steps_total[30m]) == 0
          and
          avtd_env_steps_total > 0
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
