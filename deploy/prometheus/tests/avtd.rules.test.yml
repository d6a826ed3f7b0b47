# Unit tests of the alert rules: promtool test rules deploy/prometheus/tests/avtd.rules.test.yml
rule_files:
  - ../avtd.rules.yml
evaluation_interval: 1m

tests:
  # One learner (wd0.01) stops after 20 min while ln keeps updating.
  - interval: 1m
    input_series:
      - series: 'avtd_learner_updates_total{job="avtd", instance="run:9464", agent="ln"}'
        values: '0+10x60'
      - series: 'avtd_learner_updates_total{job="avtd", instance="run:9464", agent="wd0.01"}'
        values: '0+10x20 200x40'
    alert_rule_test:
      - eval_time: 15m
        alertname: AvtdLearnerStalled
        exp_alerts: []
      - eval_time: 50m
        alertname: AvtdLearnerStalled
        exp_alerts:
          - exp_labels:
              severity: critical
              job: avtd
              instance: run:9464
              agent: wd0.01
            exp_annotations:
              summary: "learner of agent wd0.01 stopped updating"
              description: "No critic update of agent wd0.01 in 15 min while other learners progress."
      - eval_time: 50m
        alertname: AvtdLearnersStalled
        exp_alerts: []

  # Every learner stops after 20 min; during the warm-up (all zero) nothing fires.
  - interval: 1m
    input_series:
      - series: 'avtd_learner_updates_total{job="avtd", instance="run:9464", agent="ln"}'
        values: '0x30 0+10x20 200x40'
      - series: 'avtd_learner_updates_total{job="avtd", instance="run:9464", agent="wd0.01"}'
        values: '0x30 0+10x20 200x40'
    alert_rule_test:
      - eval_time: 28m
        alertname: AvtdLearnersStalled
        exp_alerts: []
      - eval_time: 80m
        alertname: AvtdLearnersStalled
        exp_alerts:
          - exp_labels:
              severity: critical
              job: avtd
              instance: run:9464
            exp_annotations:
              summary: "no learner of run:9464 has updated in 15 min"
      - eval_time: 80m
        alertname: AvtdLearnerStalled
        exp_alerts: []

  # The greedy agent (ln) has a rising validation TD error; wd0.01's is flat but it is not selected.
  # ln's error rises until 80 min and then stays at 21, so the value the alert reports at 90 min
  # does not depend on how the recording rule's evaluation lines up with the samples.
  - interval: 1m
    input_series:
      - series: 'avtd_validation_td_error{job="avtd", instance="run:9464", agent="ln"}'
        values: '1+0.25x80 21x40'
      - series: 'avtd_validation_td_error{job="avtd", instance="run:9464", agent="wd0.01"}'
        values: '5x120'
      - series: 'avtd_greedy_agent{job="avtd", instance="run:9464", agent="ln"}'
        values: '1x120'
      - series: 'avtd_greedy_agent{job="avtd", instance="run:9464", agent="wd0.01"}'
        values: '0x120'
    alert_rule_test:
      - eval_time: 40m
        alertname: AvtdGreedyValidationTDRising
        exp_alerts: []
      - eval_time: 90m
        alertname: AvtdGreedyValidationTDRising
        exp_alerts:
          - exp_labels:
              severity: warning
              job: avtd
              instance: run:9464
            exp_annotations:
              summary: "validation TD error of the greedy agent on run:9464 keeps rising"
              description: "Now 21; compare the agents on the 'Validation TD error' panel."
    promql_expr_test:
      - expr: avtd:greedy_validation_td_error
        eval_time: 20m
        exp_samples:
          - labels: 'avtd:greedy_validation_td_error{job="avtd", instance="run:9464"}'
            value: 6

  # Selection switches to the flat agent: the greedy agent's TD no longer rises, nothing fires.
  - interval: 1m
    input_series:
      - series: 'avtd_validation_td_error{job="avtd", instance="run:9464", agent="ln"}'
        values: '1+0.25x120'
      - series: 'avtd_validation_td_error{job="avtd", instance="run:9464", agent="wd0.01"}'
        values: '0.5x120'
      - series: 'avtd_greedy_agent{job="avtd", instance="run:9464", agent="ln"}'
        values: '0x120'
      - series: 'avtd_greedy_agent{job="avtd", instance="run:9464", agent="wd0.01"}'
        values: '1x120'
    alert_rule_test:
      - eval_time: 90m
        alertname: AvtdGreedyValidationTDRising
        exp_alerts: []

  # The env worker steps for 30 min, then takes no step: nothing enters the replay buffer.
  - interval: 1m
    input_series:
      - series: 'avtd_env_steps_total{job="avtd", instance="run:9464"}'
        values: '0+100x30 3000x60'
    alert_rule_test:
      - eval_time: 40m
        alertname: AvtdReplayNotGrowing
        exp_alerts: []
      - eval_time: 70m
        alertname: AvtdReplayNotGrowing
        exp_alerts:
          - exp_labels:
              severity: critical
              job: avtd
              instance: run:9464
            exp_annotations:
              summary: "replay buffer of run:9464 is not growing"

  # The Ray service between evaluations: env steps advance every scrape, the replay gauge only at an
  # evaluation (here once in 90 min). Nothing fires.
  - interval: 1m
    input_series:
      - series: 'avtd_env_steps_total{job="avtd", instance="run:9464"}'
        values: '0+100x90'
      - series: 'avtd_replay_transitions{job="avtd", instance="run:9464", split="train"}'
        values: '1000x45 5500x45'
    alert_rule_test:
      - eval_time: 40m
        alertname: AvtdReplayNotGrowing
        exp_alerts: []
      - eval_time: 85m
        alertname: AvtdReplayNotGrowing
        exp_alerts: []

  # On Kubernetes every pod is scraped and only the selector's answers: no alert while one target is up.
  - interval: 1m
    input_series:
      - series: 'up{job="avtd", namespace="default", ray_cluster="c1", instance="10.0.0.1:9464"}'
        values: '1x30'
      - series: 'up{job="avtd", namespace="default", ray_cluster="c1", instance="10.0.0.2:9464"}'
        values: '0x30'
    alert_rule_test:
      - eval_time: 15m
        alertname: AvtdExporterDown
        exp_alerts: []

  # Restarts, NaN rejections, a throttled env worker and a down endpoint.
  - interval: 1m
    input_series:
      - series: 'avtd_actor_restarts_total{job="avtd", instance="run:9464", component="learner", agent="ln"}'
        values: '0x10 1x20'
      - series: 'avtd_nan_rejections_total{job="avtd", instance="run:9464"}'
        values: '0x30'
      - series: 'avtd_rate_limiter_wait_seconds_total{job="avtd", instance="run:9464", component="env_worker"}'
        values: '0+57x40'
      - series: 'up{job="avtd", instance="run:9464"}'
        values: '1x10 0x20'
    alert_rule_test:
      - eval_time: 15m
        alertname: AvtdActorRestarted
        exp_alerts:
          - exp_labels:
              severity: warning
              job: avtd
              instance: run:9464
              component: learner
              agent: ln
            exp_annotations:
              summary: "learner ln restarted"
      - eval_time: 15m
        alertname: AvtdNaNTransitions
        exp_alerts: []
      - eval_time: 30m
        alertname: AvtdEnvWorkerThrottled
        exp_alerts:
          - exp_labels:
              severity: info
              job: avtd
              instance: run:9464
              component: env_worker
            exp_annotations:
              summary: "env worker of run:9464 is throttled by the rate limiter"
      - eval_time: 15m
        alertname: AvtdExporterDown
        exp_alerts:
          - exp_labels:
              severity: warning
              job: avtd
            exp_annotations:
              summary: "no avtd-dist metrics endpoint of job avtd is up"
              description: "The run has ended, crashed, or its SelectorActor was not placed where Prometheus looks."
