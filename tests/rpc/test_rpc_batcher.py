"""The Act batching queue: concurrent requests share forward passes; each caller gets its own answer."""

from __future__ import annotations

import threading
import time

import numpy as np

from avtd_dist.rpc.batcher import ActBatcher


def test_concurrent_calls_are_batched_and_answered_in_order():
    sizes: list[int] = []

    def forward(agent: int, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        sizes.append(len(obs))
        time.sleep(0.01)  # A slow pass lets the queue fill behind it.
        return obs[:, :1] * 10 + agent + (0.5 if deterministic else 0.0)

    batcher = ActBatcher(forward, max_batch=8, max_wait_s=0.05)
    out: dict[int, np.ndarray] = {}
    barrier = threading.Barrier(20)

    def call(i: int) -> None:
        with batcher.caller():
            barrier.wait()
            out[i] = batcher(np.full(3, i, np.float32), agent=i % 2, deterministic=i % 3 == 0, timeout=10)

    threads = [threading.Thread(target=call, args=(i,)) for i in range(20)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    batcher.close()
    for i in range(20):
        assert out[i].tolist() == [i * 10 + i % 2 + (0.5 if i % 3 == 0 else 0.0)]
    assert batcher.requests == 20 and sum(sizes) == 20
    assert batcher.batches < 20 and max(sizes) > 1 and max(sizes) <= 8


def test_a_lone_caller_does_not_wait_for_company():
    batcher = ActBatcher(lambda a, obs, d: obs, max_batch=64, max_wait_s=2.0)
    with batcher.caller():
        t0 = time.perf_counter()
        batcher(np.zeros(3, np.float32), 0, True, timeout=10)
    assert time.perf_counter() - t0 < 1.0
    batcher.close()


def test_a_failing_forward_reaches_its_caller_and_the_queue_goes_on():
    def forward(agent: int, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        if agent == 1:
            raise RuntimeError("boom")
        return obs

    batcher = ActBatcher(forward)
    assert isinstance(batcher.submit(np.zeros(2, np.float32), 1, False).exception(timeout=5), RuntimeError)
    assert batcher(np.ones(2, np.float32), 0, True, timeout=5).tolist() == [1.0, 1.0]
    batcher.close()
