"""The actor–learner service on Ray (DESIGN.md §4): the serial runner's components inside actors.

The logic lives in plain classes (`rate_limiter`, `resend`, `blocks`, `replay_store`, `learner_core`,
`env_core`, `scoreboard`, `evaluator`) that tests drive without Ray; the `*_actor` modules and
`env_worker` are thin Ray adapters around them, wired together by `driver.run_service`.
"""
