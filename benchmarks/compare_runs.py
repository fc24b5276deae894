"""Two sets of benchmark JSON files side by side: the same benchmark under two environments
(pinned versions, builds) that cannot share one process, run alternately round after round.

Each figure of the headline list is reported as the old and new values per round and the median
of the per-round ratios ``new / old`` (round i of one set against round i of the other, so a
host's slow spell that spans one round cancels as it does in the side-by-side comparisons of
``run.py``). Every numeric leaf of the JSON is compared in the output JSON; the Markdown table
holds the headline figures.

Usage::

    # alternate the two environments, e.g. two pins of TorchRL (docs/benchmarks.md):
    for r in 1 2; do
        old/.venv/bin/python benchmarks/run.py --quick --json old_$r.json
        new/.venv/bin/python benchmarks/run.py --quick --json new_$r.json
    done
    python benchmarks/compare_runs.py --old old_1.json old_2.json --new new_1.json new_2.json \\
        --json pins.json --md pins.md
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path
from typing import Any

#: The figures of the Markdown table: the ratios with targets and the times behind them.
HEADLINE = (
    "backbone.mamba_over_transformer",
    "backbone.mamba_ms",
    "backbone.transformer_ms",
    "inference.chunk_ms_b1",
    "inference.chunk_ms_b16",
    "inference.naive_over_cached",
    "inference.flow_step_over_network",
    "inference.tensordict_over_network",
    "inference.from_any_ms_per_step",
    "train.paper.samples_per_s",
    "train.cpu.samples_per_s",
    "env.single.frames_per_s",
    "env.parallel2.frames_per_s",
    "eval.num_envs4.total_ms",
    "eval.num_envs4.torchrl_ms",
    "eval.num_envs4.policy_ms",
    "eval.render_interval.speedup",
    "eval.policy_batch.chunk_ms_b16",
    "shared.fused.idle_fixed.steps_per_s",
    "shared.fused.adaptive_loaded_over_idle",
)


def numeric_leaves(tree: Any, prefix: str = "") -> dict[str, float]:
    """``{"a.b.c": value}`` of every int / float leaf (bools excluded) of a JSON tree.

    Examples:
        >>> numeric_leaves({"train": {"cpu": {"samples_per_s": 120.0}, "quick": True}})
        {'train.cpu.samples_per_s': 120.0}
    """
    if isinstance(tree, dict):
        out: dict[str, float] = {}
        for key, value in tree.items():
            out.update(numeric_leaves(value, f"{prefix}{key}."))
        return out
    if isinstance(tree, (int, float)) and not isinstance(tree, bool):
        return {prefix[:-1]: float(tree)}
    return {}


def compare(old: list[dict], new: list[dict]) -> dict[str, dict[str, Any]]:
    """Per figure present in every file: the values per round and the median per-round ratio.

    Raises:
        ValueError: the two sets have different numbers of rounds.
    """
    if len(old) != len(new) or not old:
        raise ValueError(f"need the same number of rounds on both sides, got {len(old)} old "
                         f"and {len(new)} new files")
    leaves_old = [numeric_leaves(d) for d in old]
    leaves_new = [numeric_leaves(d) for d in new]
    shared = set.intersection(*(set(x) for x in leaves_old + leaves_new))
    out: dict[str, dict[str, Any]] = {}
    for key in sorted(shared):
        o = [x[key] for x in leaves_old]
        n = [x[key] for x in leaves_new]
        ratios = [b / a for a, b in zip(o, n) if a != 0]
        out[key] = {"old": o, "new": n,
                    "ratio_new_over_old": statistics.median(ratios) if ratios else None}
    return out


def _rounds(values: list[float]) -> str:
    return " / ".join(f"{v:.3g}" for v in values)


def markdown(table: dict[str, dict[str, Any]], keys=HEADLINE) -> str:
    """The headline figures as a Markdown table (old and new per round, median ratio)."""
    lines = ["| figure | old (per round) | new (per round) | new / old (median per round) |",
             "|---|---|---|---|"]
    for key in keys:
        if key not in table:
            continue
        row = table[key]
        ratio = row["ratio_new_over_old"]
        lines.append(f"| `{key}` | {_rounds(row['old'])} | {_rounds(row['new'])} | "
                     f"{'-' if ratio is None else f'x{ratio:.2f}'} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--old", nargs="+", type=Path, required=True)
    parser.add_argument("--new", nargs="+", type=Path, required=True)
    parser.add_argument("--json", type=Path, help="every shared figure, per round and as a ratio")
    parser.add_argument("--md", type=Path, help="the headline table")
    parser.add_argument("--labels", nargs=2, default=("old", "new"), metavar=("OLD", "NEW"),
                        help="what differs between the sets (e.g. the pinned versions)")
    parser.add_argument("--section", help="the files are one section's JSON (bench_<section>.py"
                        " --json): its figures are named <section>.<figure>")
    args = parser.parse_args()

    def load(path: Path) -> dict:
        data = json.loads(path.read_text())
        return {args.section: data, "machine": data.get("machine")} if args.section else data

    old = [load(p) for p in args.old]
    new = [load(p) for p in args.new]
    table = compare(old, new)
    text = markdown(table)
    if args.json:
        args.json.write_text(json.dumps({
            "labels": {"old": args.labels[0], "new": args.labels[1]},
            "old_files": [str(p) for p in args.old], "new_files": [str(p) for p in args.new],
            "machines": {"old": [d.get("machine") for d in old],
                         "new": [d.get("machine") for d in new]},
            "commits": {"old": [d.get("commit") for d in old],
                        "new": [d.get("commit") for d in new]},
            "figures": table}, indent=1))
    if args.md:
        args.md.write_text(text)
    print(text, end="")


if __name__ == "__main__":
    main()
