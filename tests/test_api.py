"""The Python API: configure, learn (records, callbacks, TensorBoard as from the CLI), predict, save/load."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from avtd_dist import AVTD, configure
from avtd_dist.config import ConfigError

ROOT = Path(__file__).resolve().parent.parent
SMALL = dict(steps=400, warmup=100, eval_every=200, eval_episodes=1, agents=("ln", "wd0.01"),
             sac={"hidden_dims": (32, 32), "batch_size": 32}, avtd={"heldout_every": 1, "validate_every": 50},
             torch_threads=1)


def test_configure_replaces_fields_and_names_bad_ones():
    config = configure("demo", steps=1234, sac={"batch_size": 64})
    assert config.steps == 1234 and config.sac.batch_size == 64 and config.env == "Pendulum-v1"
    with pytest.raises(ConfigError, match="^stepz: no such field"):
        configure("demo", stepz=1)
    with pytest.raises(ConfigError, match="^sac.batch: no such field"):
        configure("demo", sac={"batch": 1})
    with pytest.raises(ConfigError, match="^utd:"):
        configure("demo", utd=0)
    with pytest.raises(ConfigError, match="^env:"):
        AVTD("demo", env="NoSuchEnv-v0")  # The environment is checked before anything runs.


def test_learn_predict_save_load(tmp_path):
    seen: list[dict] = []
    model = AVTD("demo", run_dir=tmp_path / "run", **SMALL)
    result = model.learn(callback=seen.append)
    assert [r["env_steps"] for r in result.records] == [200, 400] == [r["env_steps"] for r in seen]
    assert result.greedy_agent in model.agents and result.greedy_agent == model.greedy_agent
    assert result.eval_return == result.records[-1]["eval_return"]
    assert list((tmp_path / "run").glob("events.out.tfevents.*")), "TensorBoard events as from the CLI"
    with pytest.raises(RuntimeError, match="ran already"):
        model.learn()

    obs = np.array([1.0, 0.0, 0.5], np.float32)
    a = model.predict(obs)
    assert a.shape == (1,) and np.all(np.abs(a) <= 1)
    assert model.predict(np.stack([obs] * 4), agent="ln").shape == (4, 1)
    assert not np.allclose(model.predict(obs, agent="ln"), model.predict(obs, agent="wd0.01"))
    with pytest.raises(ValueError, match="unknown agent 'x'"):
        model.predict(obs, agent="x")
    with pytest.raises(ValueError, match="obs must have shape"):
        model.predict(np.zeros(5))

    path = model.save(tmp_path / "policy.pt")
    torch.load(path, weights_only=True)  # Tensors, numbers and strings only.
    loaded = AVTD.load(path)
    assert loaded.greedy_agent == model.greedy_agent
    for name in model.agents:
        np.testing.assert_allclose(loaded.predict(obs, agent=name), model.predict(obs, agent=name), atol=1e-6)
    from_dir = AVTD.load(tmp_path / "run")  # The run directory's last checkpoint.
    np.testing.assert_allclose(from_dir.predict(obs), model.predict(obs), atol=1e-6)


def test_load_refuses_a_file_that_is_no_policy(tmp_path):
    torch.save({"format": "something else"}, tmp_path / "x.pt")
    with pytest.raises(ValueError, match="not an avtd-dist policy file"):
        AVTD.load(tmp_path / "x.pt")


@pytest.mark.slow
def test_the_readme_python_example_runs(tmp_path):
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "README has a Python example"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", blocks[0]], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert list((tmp_path / "runs").glob("*/metrics.jsonl")) and list((tmp_path / "runs").glob("*/policy.pt"))


@pytest.mark.slow
def test_the_python_api_example_runs(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "python_api.py"), "--steps", "900", "--run-dir",
                          str(tmp_path / "run")], capture_output=True, text=True, timeout=900,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert out.returncode == 0, out.stderr[-3000:]
    assert "saved and loaded" in out.stdout and (tmp_path / "run" / "policy.pt").exists()
    assert out.stdout.count("step ") == 3  # One line per evaluation, from the callback.


def test_eval_video_records_the_selected_agents_episodes(tmp_path):
    model = AVTD("demo", run_dir=tmp_path / "run", eval_video=1, **{**SMALL, "steps": 200, "eval_every": 200})
    model.learn()
    videos = sorted((tmp_path / "run" / "videos").rglob("*.mp4"))
    agent = model.greedy_agent or "ln"
    assert [v.relative_to(tmp_path / "run" / "videos").as_posix() for v in videos] == [
        f"step200/{agent}-episode-0.mp4"]
    assert videos[0].stat().st_size > 1000
    with pytest.raises(ConfigError, match="^eval_video: must be ≥ 0"):
        configure("demo", eval_video=-1)


def read_wandb_history(path: Path) -> list[dict]:
    """The history rows of an offline W&B run file (a LevelDB-style log of protobuf Records)."""
    import json
    import struct

    from wandb.proto import wandb_internal_pb2

    data, block = path.read_bytes(), 32768
    assert data[:4] == b":W&B"
    pos, pending, rows = 7, b"", []
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # Too little room for a header: the block is padded.
            pos += block - pos % block
            continue
        length, kind = struct.unpack("<HB", data[pos + 4:pos + 7])
        chunk, pos = data[pos + 7:pos + 7 + length], pos + 7 + length
        if kind == 0 and length == 0:
            continue
        pending += chunk
        if kind in (1, 4):  # FULL or LAST: a whole record.
            record = wandb_internal_pb2.Record()
            record.ParseFromString(pending)
            pending = b""
            if record.WhichOneof("record_type") == "history":
                rows.append({i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in record.history.item})
    return rows


def test_wandb_offline_gets_every_record(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    model = AVTD("demo", run_dir=tmp_path / "run", wandb_project="avtd-test", **SMALL)
    result = model.learn()
    runs = list((tmp_path / "run" / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(runs) == 1
    rows = read_wandb_history(runs[0])
    assert [r["_step"] for r in rows] == [r["env_steps"] for r in result.records] == [200, 400]
    for row, record in zip(rows, result.records):
        for agent in model.agents:
            value = record["agents"][agent]["valid_td"]
            assert value is None or row[f"valid_td/{agent}"] == pytest.approx(value)
        assert row["avtd/greedy_agent_name"] == str(record["greedy_agent"])
