"""Exported policies: one agent's actor as a standalone TorchScript or ONNX file, loadable without avtd-dist.

The exported graph takes `obs` [B, obs_dim] and `noise` [B, act_dim] (standard normal; zeros for the
deterministic action) and returns `deterministic` = tanh(μ(obs)) and `stochastic` =
tanh(μ(obs) + σ(obs)·noise), both in [-1, 1]. A TorchScript file also has `act(obs)` (the
deterministic action). `<file>.json` beside it gives the observation and action specs: dims, the
environment's action bounds (an action a in [-1, 1] is low + (a + 1)(high − low)/2 in the
environment's units), the agent, and the inputs and outputs.

    torch.jit.load("policy.pt").act(obs)
    onnxruntime.InferenceSession("policy.onnx").run(None, {"obs": obs, "noise": np.zeros(...)})
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from avtd_dist.networks import LOG_STD_MAX, LOG_STD_MIN, TanhGaussianActor

FORMATS = ("torchscript", "onnx")


class StandaloneActor(nn.Module):
    """Member `m` of a TanhGaussianActor as plain Linear layers (what the exported file holds)."""

    def __init__(self, actor: TanhGaussianActor, m: int) -> None:
        super().__init__()
        self.hidden = nn.ModuleList([self._linear(layer.weight[m], layer.bias[m]) for layer in actor.hidden])
        self.head = self._linear(actor.head.weight[m], actor.head.bias[m])
        self.act_dim = actor.act_dim
        self.log_std_min, self.log_std_max = LOG_STD_MIN, LOG_STD_MAX  # Attributes: TorchScript sees no globals.
        self.squash_log_std = actor.log_std_form == "tanh"

    @staticmethod
    def _linear(weight: torch.Tensor, bias: torch.Tensor) -> nn.Linear:
        """EnsembleLinear computes x @ W + b with W [in, out]; nn.Linear holds Wᵀ."""
        layer = nn.Linear(weight.shape[0], weight.shape[1])
        with torch.no_grad():
            layer.weight.copy_(weight.detach().t())
            layer.bias.copy_(bias.detach().reshape(-1))
        return layer

    def forward(self, obs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = obs
        for layer in self.hidden:
            x = F.relu(layer(x))
        mean, log_std = self.head(x).chunk(2, dim=-1)
        if self.squash_log_std:  # networks.bound_log_std, written out: the file must not need avtd-dist.
            log_std = self.log_std_min + (self.log_std_max - self.log_std_min) * 0.5 * (1.0 + torch.tanh(log_std))
        else:
            log_std = log_std.clamp(self.log_std_min, self.log_std_max)
        return torch.tanh(mean), torch.tanh(mean + log_std.exp() * noise)

    @torch.jit.export
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action."""
        noise = torch.zeros(obs.shape[0], self.act_dim, dtype=obs.dtype, device=obs.device)
        return self.forward(obs, noise)[0]


def export_actor(actor: TanhGaussianActor, m: int, path: Path, fmt: str, spec: Mapping[str, Any]) -> list[Path]:
    """Writes member m of `actor` to `path` in format `fmt`, and its spec to `path` + ".json"; both paths."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}; got {fmt!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    module = StandaloneActor(actor, m).eval()
    obs_dim = actor.hidden[0].weight.shape[1] if len(actor.hidden) else actor.head.weight.shape[1]
    example = (torch.zeros(2, obs_dim), torch.zeros(2, actor.act_dim))
    if fmt == "torchscript":
        torch.jit.script(module).save(str(path))
    else:
        try:
            import onnxscript  # noqa: F401  (torch.onnx's exporter needs it)
        except ImportError:
            raise ImportError("ONNX export needs the [export] extra: pip install 'avtd-dist[export]'") from None
        batch = torch.export.Dim("batch")
        torch.onnx.export(module, example, str(path), input_names=["obs", "noise"],
                          output_names=["deterministic", "stochastic"],
                          dynamic_shapes={"obs": {0: batch}, "noise": {0: batch}}, dynamo=True, verbose=False)
    meta = {**spec, "format": fmt, "obs_dim": obs_dim, "act_dim": actor.act_dim, "log_std": actor.log_std_form,
            "inputs": {"obs": [None, obs_dim], "noise": [None, actor.act_dim]},
            "outputs": {"deterministic": [None, actor.act_dim], "stochastic": [None, actor.act_dim]},
            "action_range": [-1.0, 1.0]}
    side = path.with_name(path.name + ".json")
    side.write_text(json.dumps(meta, indent=2) + "\n")
    return [path, side]
