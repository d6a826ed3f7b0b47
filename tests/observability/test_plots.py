"""`avtd-dist plot` and the TensorBoard sink: labelled figures, PNGs of a real run, events equal to metrics.jsonl."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from observability_support import AGENTS, LiveRun

from avtd_dist.cli import main
from avtd_dist.config import ConfigError
from avtd_dist.plots import figure_eval_return, figure_selection, figure_valid_td, plot_run

CONFIG = {"env": "Pendulum-v1", "agents": ["ln", "wd0.01"], "eval_episodes": 5}


def records() -> list[dict]:
    """Three evaluations: no held-out data at the first (null validation TD), then the greedy agent switches."""
    out = []
    for i, (greedy, tds) in enumerate([(None, (None, None)), ("ln", (0.5, 2.0)), ("wd0.01", (4.0, 1.0))]):
        out.append({"env_steps": 1000 * (i + 1), "greedy_agent": greedy, "eval_return": -1000.0 + 300 * i,
                    "agents": {a: {"valid_td": td, "eval_return": None, "selected_frac": 0.5}
                               for a, td in zip(CONFIG["agents"], tds, strict=True)}})
    return out


def legend_texts(ax) -> list[str]:  # noqa: ANN001
    return [t.get_text() for t in ax.get_legend().get_texts()]


def test_figures_are_labelled() -> None:
    ax = figure_valid_td(CONFIG, records()).axes[0]
    assert ax.get_yscale() == "log"
    assert ax.get_xlabel() == "environment steps" and "validation TD" in ax.get_ylabel()
    assert legend_texts(ax) == CONFIG["agents"]
    ys = ax.get_lines()[0].get_ydata()
    assert np.isnan(ys[0]) and list(ys[1:]) == [0.5, 4.0]  # null is a gap, not a zero.
    ax = figure_eval_return(CONFIG, records()).axes[0]
    assert "eval return" in ax.get_ylabel() and legend_texts(ax) == ["AVTD (selected agent)"]
    top, bottom = figure_selection(CONFIG, records()).axes
    assert legend_texts(top) == CONFIG["agents"]
    assert [t.get_text() for t in bottom.get_yticklabels()] == CONFIG["agents"]
    assert bottom.get_xlabel() == "environment steps"


def test_plot_refuses_what_is_not_a_run(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not a run directory"):
        plot_run(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps(CONFIG))
    with pytest.raises(ConfigError, match="no evaluation yet"):
        plot_run(tmp_path)
    with contextlib.redirect_stderr(io.StringIO()) as err:
        assert main(["plot", str(tmp_path)]) == 2
    assert "no evaluation yet" in err.getvalue()


@pytest.mark.slow
def test_plot_command_writes_pngs_of_a_real_run(live_run: LiveRun) -> None:
    done = subprocess.run([sys.executable, "-m", "avtd_dist.cli", "plot", str(live_run.run_dir)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    paths = [Path(p) for p in json.loads(done.stdout)["plots"]]
    assert [p.name for p in paths] == ["eval_return.png", "valid_td.png", "selection.png"]
    from matplotlib.image import imread

    for path in paths:
        assert path.parent == live_run.run_dir / "plots"
        image = imread(path)
        assert image.shape[0] >= 400 and image.shape[1] >= 800
        assert len(np.unique(image.reshape(-1, image.shape[-1]), axis=0)) > 50, f"{path} looks blank"


@pytest.mark.slow
def test_tensorboard_events_equal_metrics_jsonl(live_run: LiveRun) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(live_run.run_dir))
    events.Reload()
    for agent in AGENTS:
        logged = [(r["env_steps"], r["agents"][agent]["valid_td"]) for r in live_run.records
                  if r["agents"][agent]["valid_td"] is not None]
        assert logged
        scalars = [(e.step, e.value) for e in events.Scalars(f"valid_td/{agent}")]
        assert [s for s, _ in scalars] == [s for s, _ in logged]
        np.testing.assert_allclose([v for _, v in scalars], [v for _, v in logged], rtol=1e-6)  # float32 in TB.
    avtd = [(e.step, e.value) for e in events.Scalars("avtd/eval_return")]
    assert [s for s, _ in avtd] == [r["env_steps"] for r in live_run.records]


def test_tensorboard_resume_replaces_the_redone_steps(tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from avtd_dist.plots import TensorBoardSink

    first = TensorBoardSink(tmp_path)
    for step, value in [(100, 1.0), (200, 2.0), (300, 3.0)]:  # The run stops after 300; checkpoint at 200.
        first({"env_steps": step, "eval_return": value, "agents": {"ln": {"valid_td": value, "eval_return": None}}})
    first.close()
    resumed = TensorBoardSink(tmp_path, purge_step=201)
    resumed({"env_steps": 300, "eval_return": 30.0, "agents": {"ln": {"valid_td": 30.0}}})
    resumed.close()
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    assert [(e.step, e.value) for e in events.Scalars("valid_td/ln")] == [(100, 1.0), (200, 2.0), (300, 30.0)]
    assert "eval_return/ln" not in events.Tags()["scalars"]  # null: not written, not a zero.


def test_tensorboard_charts_the_agents_together_with_rates_greedy_config_and_hparams(tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from avtd_dist.config import preset
    from avtd_dist.plots import TensorBoardSink

    config = preset("demo")
    sink = TensorBoardSink(tmp_path, config=config)
    for step, wall, greedy in [(1000, 10.0, None), (2000, 30.0, "wd0.01")]:
        sink({"env_steps": step, "wall_time_s": wall, "greedy_agent": greedy, "eval_return": -200.0,
              "agents": {a: {"valid_td": 1.0, "critic_loss": 0.5, "alpha": 0.1, "entropy": 0.3, "updates": step}
                         for a in config.agents}})
    sink.close()
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    scalars = set(events.Tags()["scalars"])
    assert {f"{m}/{a}" for m in ("valid_td", "critic_loss", "alpha", "entropy") for a in config.agents} <= scalars
    assert [(e.step, e.value) for e in events.Scalars("run/env_steps_per_s")] == [(2000, 50.0)]
    assert [(e.step, e.value) for e in events.Scalars("run/updates_per_s")] == [(2000, 150.0)]  # 3 agents × 1000.
    assert [(e.step, e.value) for e in events.Scalars("avtd/greedy_agent")] == [(2000, 1.0)]  # Its index.
    tensors = set(events.Tags()["tensors"])
    assert {"custom_scalars__config__", "config/text_summary", "avtd/greedy_agent/text_summary"} <= tensors
    assert "_hparams_/experiment" in events.PluginTagToContent("hparams")
