"""How well a learned policy's Q-values predict what it earns.

Runs each policy greedily over a table's sequences (its own IoU setting, accounting,
extrapolation and observation, from its metadata; Xavier profile unless told otherwise)
and prints, over its decisions, the mean Q-value of the chosen detector beside the mean
discounted return that followed (gamma 0.99, the agent's default; ``--discount frame``
for policies trained with it). A ratio well above 1 means the values are overestimated.

    .venv/bin/python examples/synthetic/q_check.py --table build/demo-table.npz \\
        --sequences test- build/synthetic-runs/policies/policy-4models-coco.onnx ...
"""

from __future__ import annotations

import argparse

import numpy as np

from edge_buffet.core.latency import load_profile
from edge_buffet.data.table import PredictionTable
from edge_buffet.lab.env import BuffetEnv
from edge_buffet.stream.policies import OnnxPolicy


def check(
    table: PredictionTable, profile: str, prefix: str, path: str, gamma: float, per_frame: bool
) -> tuple[int, float, float]:
    """(decisions, mean Q of the chosen action, mean discounted return that followed)."""
    policy = OnnxPolicy(path)
    seqs = [s.name for s in table.sequences if s.name.startswith(prefix)]
    env = BuffetEnv(
        table,
        load_profile(profile),
        sequences=seqs,
        detectors=policy.actions,
        setting=policy.meta.text("setting", ""),
        accounting=policy.meta.text("accounting", "paper"),
        extrapolation=policy.meta.text("extrapolation", "hold"),
        observation=policy.observation,
    )
    qs: list[float] = []
    returns: list[float] = []
    for _ in seqs:
        obs, _ = env.reset()
        done, rewards, spans = False, [], []
        while not done:
            q = policy.q_values(obs)
            a = int(q.argmax())
            qs.append(float(q[a]))
            obs, r, done, _, info = env.step(a)
            rewards.append(float(r))
            spans.append(int(info["frames"]) if per_frame else 1)
        g, tail = 0.0, []
        for r, span in zip(reversed(rewards), reversed(spans), strict=True):
            g = r + gamma**span * g
            tail.append(g)
        returns += tail[::-1]
    return len(qs), float(np.mean(qs)), float(np.mean(returns))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--table", required=True)
    ap.add_argument("--profile", default="jetson-agx-xavier")
    ap.add_argument("--sequences", default="test-", help="sequence name prefix")
    ap.add_argument("--gamma", type=float, default=0.99)
    ap.add_argument("--discount", choices=["decision", "frame"], default="decision")
    ap.add_argument("policies", nargs="+")
    args = ap.parse_args()
    table = PredictionTable.load(args.table)
    print("| policy | decisions | mean Q (chosen) | mean return | ratio |")
    print("|---|---|---|---|---|")
    for path in args.policies:
        n, q, g = check(
            table, args.profile, args.sequences, path, args.gamma, args.discount == "frame"
        )
        print(f"| {path.rsplit('/', 1)[-1]} | {n} | {q:.2f} | {g:.2f} | {q / g:.2f} |")


if __name__ == "__main__":
    main()
