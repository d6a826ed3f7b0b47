"""The actor–learner service on Ray (docs/architecture.md): the serial runner's components inside actors.

The logic lives in plain classes that tests drive without Ray: the state (`replay_store`, `blocks`,
`learner_core`, `env_core`, `scoreboard`, `evaluator.EvaluatorCore`), the arithmetic (`rate_limiter`,
`resend`, `timeline`) and each component's protocol (`env_loop`, `learner_loop`, `selector_loop`,
`replay_actor.ReplayServer`, `evaluator.gather_snapshots`), which talk through `peers`. The `*_actor`
modules and `env_worker` are thin Ray actors over them, wired together by `driver.run_service`.
"""
