"""The learner processes' malloc tuning: set once on glibc, and left to the user's own glibc variables."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

CODE = "from avtd_dist.allocator import keep_freed_memory as k; print(k(), k())"


def run(env: dict[str, str]) -> str:
    return subprocess.run([sys.executable, "-c", CODE], env=env, capture_output=True, text=True,
                          check=True, timeout=60).stdout.strip()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc tuning")
def test_set_once_on_glibc_and_not_over_the_users_variables() -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    assert run(env) == "True True"
    assert run({**env, "MALLOC_TRIM_THRESHOLD_": "1048576"}) == "False False"
