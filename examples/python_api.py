"""AVTD from Python, as in a notebook: train, read the records, act, save, load, hook each evaluation.

    python examples/python_api.py [--steps N] [--backend serial|ray]
"""

from __future__ import annotations

import argparse

import numpy as np

from avtd_dist import AVTD


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=3_000)
    p.add_argument("--backend", default="serial", choices=("serial", "ray"))
    p.add_argument("--run-dir", default=None)
    args = p.parse_args()

    # The demo preset (Pendulum-v1) with three of the paper's regularizers; any config field is a keyword,
    # nested ones as mappings.
    model = AVTD("demo", run_dir=args.run_dir, steps=args.steps, agents=("ln", "wd0.01", "droq0.01"),
                 backend=args.backend, avtd={"heldout_every": 2}, eval_every=args.steps // 3)

    def on_evaluation(record: dict) -> None:  # Called with each metrics.jsonl record as it is logged.
        valid = {name: round(a["valid_td"], 3) if a["valid_td"] is not None else None
                 for name, a in record["agents"].items()}
        print(f"step {record['env_steps']}: return {record['eval_return']:.1f}, "
              f"selected {record['greedy_agent']}, validation TD {valid}")

    result = model.learn(callback=on_evaluation)
    print(f"run directory {result.run_dir}; selected at the end: {result.greedy_agent}")

    obs = np.zeros(3, np.float32)  # Pendulum's observation: cos θ, sin θ, θ̇.
    print("selected agent's action:", model.predict(obs))
    print("every agent's:", {name: model.predict(obs, agent=name) for name in model.agents})

    path = model.save(result.run_dir / "policy.pt")  # Networks and config; torch.load(weights_only=True) reads it.
    again = AVTD.load(path)
    assert np.allclose(again.predict(obs), model.predict(obs))
    print(f"saved and loaded {path}")


if __name__ == "__main__":
    main()
