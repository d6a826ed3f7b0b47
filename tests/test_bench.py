"""Smoke tests of `avtd-dist bench …` at tiny sizes: each case runs and prints its ratio (no timing asserts)."""

from __future__ import annotations

import re

import pytest
import torch

from avtd_dist import bench, products
from avtd_dist.bench.flops import update_flops
from avtd_dist.cli import main

TINY = ["--reps", "1", "--iters", "2", "--batch", "8", "--hidden", "8", "8", "--threads", "1"]
RATIO = re.compile(r"\d+\.\d+x")


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    code = main(["bench", *argv])
    out = capsys.readouterr()
    return code, out.out + out.err


def test_update_prints_critic_and_full_ratios_vs_sb3(capsys: pytest.CaptureFixture[str]) -> None:
    code, out = run(capsys, "update", *TINY, "--eager")
    assert code == 0, out
    rows = [line for line in out.splitlines() if line.startswith(("| critic", "| full"))]
    assert len(rows) == 2 and all(len(RATIO.findall(r)) == 2 for r in rows), out


@pytest.mark.slow
def test_update_compiles_and_prints_the_compile_time(capsys: pytest.CaptureFixture[str]) -> None:
    code, out = run(capsys, "update", *TINY)
    assert code == 0, out
    m = re.search(r"first-update compile time: critic (\d+\.\d+) s, actor (\d+\.\d+) s \(total (\d+\.\d+) s, "
                  r"forward graphs\); first update (\d+\.\d+) s, backward graphs included", out)
    assert m and float(m.group(1)) > 0 and float(m.group(2)) > 0, out
    assert float(m.group(4)) >= float(m.group(3)), out
    assert "fell back" not in out, out
    rows = [line for line in out.splitlines() if line.startswith(("| critic", "| full"))]
    assert len(rows) == 2 and all(len(RATIO.findall(r)) == 2 for r in rows), out


def test_fused_prints_fused_separate_and_sb3_rows(capsys: pytest.CaptureFixture[str]) -> None:
    code, out = run(capsys, "fused", *TINY, "--eager", "--agents", "ln+wd0.01", "droq0.01", "sn")
    assert code == 0, out
    assert "| fused group" in out and "| 3 separate agents" in out and "| sb3 (one agent)" in out
    assert re.search(r"fused vs separate: \d+\.\d+x", out), out
    assert "torch.bmm" not in out and "oneDNN" not in out, out  # No product is wide enough for oneDNN here.


@pytest.mark.skipif(not products.onednn_allowed(), reason="no oneDNN here (an x86 torch with it)")
def test_fused_and_update_time_the_other_products_library_beside_the_default(
        capsys: pytest.CaptureFixture[str]) -> None:
    wide = ["--reps", "1", "--iters", "2", "--batch", "64", "--hidden", "64", "64", "--threads", "1", "--eager"]
    other = "torch.bmm" if products.onednn_preferred() else "oneDNN"  # The default's is the other one.
    code, out = run(capsys, "fused", *wide, "--agents", "ln", "droq0.01")
    assert code == 0, out
    assert re.search(rf"\| fused group, {other} products \| [\d.]+ \| [\d.]+ \| \d+\.\d+x \|", out), out
    assert re.search(r"oneDNN vs torch.bmm wide products \(the fused group\): \d+\.\d+x", out), out
    code, out = run(capsys, "update", *wide)
    assert code == 0, out
    assert re.search(rf"full update with {other} products: [\d.]+ ms, \d+\.\d+x sb3; oneDNN vs torch.bmm wide "
                     r"products: \d+\.\d+x", out), out


def test_the_onednn_ratio_is_torch_bmms_time_over_onednns_whichever_is_the_default() -> None:
    from avtd_dist.bench.common import onednn_ratio

    times = {"own": 2.0, "other": 3.0}
    assert onednn_ratio(times, "own", "other", "torch") == 1.5  # The default ran oneDNN's products.
    assert onednn_ratio(times, "own", "other", "onednn") == 2.0 / 3.0  # The default ran torch.bmm.


def test_precision_times_both_precisions_and_measures_drift_against_an_exact_control(
        capsys: pytest.CaptureFixture[str], bf16_matmuls: bool) -> None:
    code, out = run(capsys, "precision", *TINY, "--hidden", "64", "64", "--agents", "ln", "droq0.01",
                    "--drift-updates", "5")
    assert code == 0, out
    rows = [line for line in out.splitlines() if line.startswith(("| highest", "| medium")) and RATIO.search(line)]
    assert len(rows) == 2 and all(len(RATIO.findall(r)) == 2 for r in rows), out
    assert re.search(r"fused medium vs fused highest: \d+\.\d+x", out), out
    sci = r"(\d\.\d\de[-+]\d\d)"
    control = re.search(rf"\| float32 control \| {sci} \| {sci} \|", out)
    low = re.search(rf"\| medium \| {sci} \| {sci} \|", out)
    assert control and low, out
    # Two float32 copies with the same seeds and batches are the same network; the bfloat16 one is not.
    assert float(control[1]) == float(control[2]) == 0.0
    # Without bfloat16 kernels `medium` may still route a shape to another float32 kernel: a rounding's
    # drift (7e-7 on an AVX-512 BF16 host), far below bfloat16's.
    assert (float(low[1]) > 1e-4) == bf16_matmuls and float(low[1]) < 0.5, out
    assert torch.get_float32_matmul_precision() == "highest"  # Switched around each call, then restored.


def test_the_matmul_precision_option_reaches_the_run_and_its_header(capsys: pytest.CaptureFixture[str]) -> None:
    code, out = run(capsys, "update", *TINY, "--eager", "--matmul-precision", "medium")
    assert code == 0 and "matmul precision medium" in out.splitlines()[0], out
    assert torch.get_float32_matmul_precision() == "medium"  # Set for the process: both sides ran under it.
    with pytest.raises(SystemExit) as exit_:
        run(capsys, "update", *TINY, "--matmul-precision", "low")
    assert exit_.value.code == 2 and "--matmul-precision: invalid choice: 'low'" in capsys.readouterr().err


def test_flops_reports_a_utilization_and_the_matmul_floor_for_both_updates(capsys: pytest.CaptureFixture[str]) -> None:
    code, out = run(capsys, "flops", *TINY, "--eager")
    assert code == 0, out
    rows = [line for line in out.splitlines() if line.startswith(("| critic update", "| full update"))]
    assert len(rows) == 2 and all(len(re.findall(r"\| (\d+)%", r)) == 2 for r in rows), out
    rate = float(re.search(r"matmul rate .*: (\d+\.\d) GFLOP/s", out).group(1))  # type: ignore[union-attr]
    assert rate > 0, out


@pytest.mark.parametrize("agents", [["none"], ["ln+wd0.01", "droq0.01", "fn"]])
@pytest.mark.parametrize("actor", [False, True])
@pytest.mark.parametrize("hidden, batch", [([16, 12], 8), ([64, 64], 64)])  # The second runs oneDNN's products.
def test_the_products_an_update_dispatches_are_the_analytic_flop_count(agents: list[str], actor: bool,
                                                                        hidden: list[int], batch: int) -> None:
    from avtd_dist.bench.flops import matmul_flops, record_matmuls
    from avtd_dist.bench.workloads import AVTDWorkload

    work = AVTDWorkload(agents, 5, 2, hidden, batch, matmul="onednn")  # oneDNN where it can run here.
    work.step(True)()
    calls = record_matmuls(work.step(actor))
    assert any(name == "member_mm" for name, _, _ in calls) == (hidden[0] >= 64 and products.onednn_allowed())
    # Autograd's actor step forms the critics' whole first-layer input gradient, the observation's
    # columns too, where the analytic count takes the action's alone.
    obs_part = 2.0 * (2 * len(agents)) * batch * 5 * hidden[0] if actor else 0.0
    assert calls and matmul_flops(calls) == update_flops(5, 2, hidden, batch, actor, agents=len(agents)) + obs_part


def test_analytic_flops_count_every_matmul_of_the_update() -> None:
    # One hidden layer of 4, obs 2, act 1, batch 1, one critic: hand-count of multiply-adds.
    c = 3 * 4 + 4 * 1  # Critic forward: (obs+act)→4→1.
    a = 2 * 4 + 4 * 2  # Actor forward: obs→4→2·|A|.
    critic_step = a + c + (c + c + (c - 3 * 4))  # Target pass, online forward, backward.
    # Actor fwd, critic fwd + input grads (to the action alone at the first layer), actor backward.
    actor_step = a + 2 * c - 2 * 4 + a + (a - 2 * 4)
    assert update_flops(2, 1, [4], 1, False, critics=1) == 2 * critic_step
    assert update_flops(2, 1, [4], 1, True, critics=1) == 2 * (critic_step + actor_step)
    assert update_flops(2, 1, [4], 3, True, agents=5, critics=1) == 15 * update_flops(2, 1, [4], 1, True, critics=1)


def test_gpu_says_no_cuda_and_exits_zero_on_a_cpu_machine(capsys: pytest.CaptureFixture[str]) -> None:
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA; the case then really benchmarks")
    code, out = run(capsys, "gpu")
    assert code == 0 and "no CUDA" in out


def test_the_gpu_check_script_refuses_a_machine_without_cuda(tmp_path) -> None:  # noqa: ANN001
    """deploy/gpu-check.sh stops before any part runs where there is no CUDA device, and says why."""
    import subprocess
    import sys
    from pathlib import Path

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA; the script then runs the checks")
    script = Path(__file__).resolve().parents[1] / "deploy" / "gpu-check.sh"
    done = subprocess.run(["bash", str(script), str(tmp_path / "out")], capture_output=True, text=True,
                          env={"PATH": "/usr/bin:/bin", "PYTHON": sys.executable}, timeout=120)
    assert done.returncode == 2, done
    assert f"no CUDA device here (torch {torch.__version__})" in done.stderr
    assert not (tmp_path / "out").exists()


def test_the_gpu_check_script_runs_every_part_and_fails_if_one_fails(tmp_path) -> None:  # noqa: ANN001
    """The script's plumbing, with an interpreter standing in for a CUDA machine's (none runs here):
    every part runs from the checkout with its output kept, and one failing part fails the whole."""
    import subprocess
    from pathlib import Path

    log = tmp_path / "calls"
    fake = tmp_path / "python"
    fake.write_text(f"""#!/bin/bash
echo "$PWD|$PYTHONPATH|${{*//$'\\n'/ }}" >> {log}
case "$*" in
  -c*) echo "gpu-check: cuda-stand-in";;
  *pytest*) echo "15 passed"; exit "${{FAIL_TESTS:-0}}";;
  *) echo "bench ran";;
esac
""")
    fake.chmod(0o755)
    repo = Path(__file__).resolve().parents[1]
    script = repo / "deploy" / "gpu-check.sh"
    for fail, expected in (("0", 0), ("1", 1)):
        log.write_text("")
        done = subprocess.run(["bash", str(script), "out"], capture_output=True, text=True, cwd=tmp_path,
                              env={"PATH": "/usr/bin:/bin", "PYTHON": "./python", "FAIL_TESTS": fail}, timeout=60)
        assert done.returncode == expected, done
        calls = log.read_text().splitlines()
        assert len(calls) == 4 and all(c.startswith(f"{repo}|{repo}|") for c in calls), calls
        assert "-m pytest" in calls[1] and "-k cuda tests/test_agent.py tests/test_fused.py" in calls[1]
        assert calls[2].endswith("-m avtd_dist.cli bench gpu --compile")
        assert calls[3].endswith("-m avtd_dist.cli bench gpu --matmul-precision high")
        out = tmp_path / "out"  # Relative to the caller's directory, not the checkout's.
        assert (out / "tests.txt").read_text() == "15 passed\n"
        assert (out / "bench.txt").read_text() == (out / "bench-tf32.txt").read_text() == "bench ran\n"


def test_e2e_rounds_split_the_timed_steps() -> None:
    from avtd_dist.bench.e2e import chunks

    assert chunks(200, 5) == [40] * 5 and chunks(7, 3) == [3, 2, 2] and chunks(2, 5) == [1, 1]


@pytest.mark.slow
def test_e2e_prints_a_wall_time_ratio(capsys: pytest.CaptureFixture[str]) -> None:
    code, out = run(capsys, "e2e", "--env", "Pendulum-v1", "--warmup", "60", "--steps", "2", "--utd", "1",
                    "--sb3-runs", "1", "--threads", "1")
    assert code == 0, out
    ratio = r"wall-time ratio avtd / sb3: \d+\.\d+ \(per round: median \d+\.\d+, \d+\.\d+-\d+\.\d+\)"
    assert re.search(ratio, out), out
    assert "scaled to 5" in out and "interleaved in 2 rounds" in out  # Two steps: one per round.
    done, sb3 = map(int, re.search(r"critic updates in the timed steps: avtd (\d+) .*, sb3 (\d+)", out).groups())
    # The timed steps are past the warm-up, and training ones: every agent does --utd updates per step
    # on both sides (`--utd` sets AVTD's UTD too, not SB3's alone).
    assert done == sb3 == 2 * 1 * 5
    assert re.search(r"per critic update \(avtd s/update / sb3 s/update\): \d+\.\d+", out), out


@pytest.mark.slow
def test_parity_prints_both_implementations_with_standard_errors(capsys: pytest.CaptureFixture[str]) -> None:
    code, out = run(capsys, "parity", "--env", "Pendulum-v1", "--steps", "260", "--warmup", "200", "--seeds", "2",
                    "--eval-every", "130", "--episodes", "1", "--jobs", "2")
    assert code == 0, out
    rows = [line for line in out.splitlines() if line.startswith(("| avtd", "| sb3"))]
    assert len(rows) == 2, out
    assert all(re.search(r"-?\d+ ± \d+", r) for r in rows), out


def test_bad_input_is_a_one_line_error_with_exit_code_2(capsys: pytest.CaptureFixture[str]) -> None:
    code, out = run(capsys, "nope")
    assert code == 2 and "unknown case 'nope'" in out and "update" in out
    code, out = run(capsys, "update", "--reps", "0")
    assert code == 2 and "--reps" in out
    code, out = run(capsys, "fused", "--agents", "lnx")
    assert code == 2 and "lnx" in out
    code, out = run(capsys, "parity", "--env", "Hoper-v5")
    assert code == 2 and "Hopper-v5" in out  # The closest valid id is named.


def test_a_case_whose_module_is_not_built_yet_says_so(capsys: pytest.CaptureFixture[str],
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(bench.CASES, "later", ("avtd_dist.bench.not_written_yet", "a future case"))
    code, out = run(capsys, "later")
    assert code == 2 and "avtd_dist.bench.not_written_yet" in out and "not available" in out


def test_bench_without_a_case_lists_every_case(capsys: pytest.CaptureFixture[str]) -> None:
    code, out = run(capsys)
    assert code == 2
    for case in ("update", "fused", "flops", "e2e", "parity", "gpu", "scale", "act"):
        assert f"  {case}" in out


def test_the_sb3_peer_leaves_nothing_in_the_temp_dir(tmp_path, monkeypatch: pytest.MonkeyPatch,  # noqa: ANN001
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """SB3's default logger makes a SB3-<time> directory per model; the benches' SB3 writes none."""
    import tempfile

    import gymnasium as gym

    from avtd_dist.bench.common import sb3_sac
    from avtd_dist.bench.workloads import SB3Workload

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    model = sb3_sac(gym.make("Pendulum-v1"), 0, (8,), 8, learning_starts=10)
    model.learn(total_timesteps=20)  # Past learning_starts: train() records into the logger.
    assert model.num_timesteps == 20 and model._n_updates > 0
    SB3Workload(3, 1, (8,), 8).full()

    def sb3_dirs() -> list[str]:
        return [p.name for p in tmp_path.iterdir() if p.name.startswith("SB3-")]

    assert sb3_dirs() == []
    loud = sb3_sac(gym.make("Pendulum-v1", max_episode_steps=5), 0, (8,), 8, learning_starts=10, verbose=1)
    loud.learn(total_timesteps=20, log_interval=1)
    assert sb3_dirs() == []
    assert "n_updates" in capsys.readouterr().out  # verbose still logs to stdout.
