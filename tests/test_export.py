"""Exported policies load without avtd-dist (torch alone, or onnxruntime) and act as the trained agent."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from avtd_dist import AVTD
from avtd_dist.cli import main

LOAD = r"""
import json, sys
sys.modules["avtd_dist"] = None  # Any import of avtd-dist fails: the file must stand alone.
import numpy as np
path, fmt, obs, noise = sys.argv[1], sys.argv[2], np.load(sys.argv[3]), np.load(sys.argv[4])
if fmt == "torchscript":
    import torch
    m = torch.jit.load(path)
    d, s = m(torch.from_numpy(obs), torch.from_numpy(noise))
    out = [d.tolist(), s.tolist(), m.act(torch.from_numpy(obs)).tolist()]
else:
    import onnxruntime
    d, s = onnxruntime.InferenceSession(path).run(None, {"obs": obs, "noise": noise})
    out = [d.tolist(), s.tolist(), d.tolist()]
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[AVTD, Path]:  # noqa: ANN001
    run = tmp_path_factory.mktemp("export") / "run"
    model = AVTD("demo", run_dir=run, steps=300, warmup=100, eval_every=300, eval_episodes=1,
                 agents=("ln", "wd0.01"), sac={"hidden_dims": (32, 32), "batch_size": 32}, torch_threads=1,
                 avtd={"heldout_every": 1, "validate_every": 50})
    model.learn()
    return model, run


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_an_exported_policy_acts_as_the_agent_without_avtd_dist(trained, tmp_path, fmt, capsys):
    model, run = trained
    out = tmp_path / f"ln.{fmt}"
    assert main(["export", str(run), "--agent", "ln", "--format", fmt, "--out", str(out)]) == 0
    files = json.loads(capsys.readouterr().out)["files"]
    assert files == [str(out), str(out) + ".json"]
    spec = json.loads(Path(files[1]).read_text())
    assert spec["agent"] == "ln" and spec["obs_dim"] == 3 and spec["act_dim"] == 1 and spec["format"] == fmt
    assert spec["env"] == "Pendulum-v1" and spec["env_action_low"] == [-2.0] and spec["env_action_high"] == [2.0]

    rng = np.random.default_rng(0)
    obs, noise = rng.normal(size=(6, 3)).astype(np.float32), rng.normal(size=(6, 1)).astype(np.float32)
    np.save(tmp_path / "obs.npy", obs)
    np.save(tmp_path / "noise.npy", noise)
    done = subprocess.run([sys.executable, "-c", LOAD, str(out), fmt, str(tmp_path / "obs.npy"),
                           str(tmp_path / "noise.npy")], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    det, sto, act = (np.array(x) for x in json.loads(done.stdout.strip().splitlines()[-1]))
    np.testing.assert_allclose(det, model.predict(obs, agent="ln"), atol=1e-5)
    np.testing.assert_allclose(act, det, atol=1e-6)
    learner, m = model._policy.slots[0]  # noqa: SLF001 - the reference: the group's own actor.
    with torch.no_grad():
        mean, log_std = learner.group.actor.forward_member(m, torch.from_numpy(obs))
        expected = torch.tanh(mean + log_std.exp() * torch.from_numpy(noise)).numpy()
    np.testing.assert_allclose(sto, expected, atol=1e-5)
    assert not np.allclose(sto, det)  # The stochastic head does use the noise.


def test_export_names_a_bad_agent(trained, capsys):
    _, run = trained
    assert main(["export", str(run), "--agent", "nobody"]) == 2
    assert capsys.readouterr().err.startswith("avtd-dist: error: agent: unknown agent 'nobody'")


def test_the_default_is_the_selected_agent(trained, capsys):
    model, run = trained
    assert main(["export", str(run)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["agent"] == (model.greedy_agent or "ln")
    assert json.loads(Path(info["files"][1]).read_text())["selected"] == (model.greedy_agent is not None)


@pytest.mark.parametrize("form", ["clip", "tanh"])
def test_the_exported_actor_bounds_the_log_std_as_the_agent_does(form, tmp_path):
    """Each log-std form (sac.log_std) is written into the file: a scripted export, loaded back by
    torch alone, gives the stochastic action of the actor it came from."""
    from avtd_dist.export import export_actor
    from avtd_dist.networks import TanhGaussianActor

    actor = TanhGaussianActor(2, 3, 2, (16, 16), log_std=form)
    g = torch.Generator().manual_seed(3)
    for m in range(2):
        actor.init_member(m, g)
    with torch.no_grad():  # Log-std head outputs spread over both bounds, where the forms differ most.
        actor.head.bias[1, 0, 2:] = torch.tensor([-1.5, 0.7])
    files = export_actor(actor, 1, tmp_path / "p.pt", "torchscript", {"agent": "a"})
    assert json.loads(files[1].read_text())["log_std"] == form
    loaded = torch.jit.load(str(files[0]))
    obs, noise = torch.randn(5, 3, generator=g), torch.randn(5, 2, generator=g)
    with torch.no_grad():
        mean, log_std = actor.forward_member(1, obs)
        det, sto = loaded(obs, noise)
    torch.testing.assert_close(det, torch.tanh(mean), atol=1e-6, rtol=0)
    torch.testing.assert_close(sto, torch.tanh(mean + log_std.exp() * noise), atol=1e-6, rtol=0)
