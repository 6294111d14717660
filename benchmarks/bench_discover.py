"""Confusion matrix of `ndsweep discover` on synthetic campaigns (not part of the tests).

For every effect of the library and for none, campaigns at two noise levels and several
seeds (the hidden magnitude drawn from the effect's realistic range), run blind: how often
the workflow names the hidden effect, says `ambiguous`, or names another one; and the gaps.
Writes results/discover_confusion.json.

    .venv/bin/python -m benchmarks.bench_discover [--seeds N] [--noise 0.03,0.06]
"""

from __future__ import annotations

import argparse
import collections
import json
import tempfile
import time
from pathlib import Path

import ndsweep
from ndsweep.calibration.synthetic import synthetic_campaign
from ndsweep.model.effects import EFFECTS

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--noise", default="0.03,0.06")
    args = ap.parse_args()
    cart = ndsweep.load_cart(ROOT / "studies" / "paper_cart.toml")
    noises = [float(x) for x in args.noise.split(",")]
    cases = ["none", *EFFECTS]
    runs = []
    t0 = time.perf_counter()
    for sd in noises:
        for hidden in cases:
            for seed in range(args.seeds):
                s = 1000 * (1 + cases.index(hidden)) + 10 * seed + int(100 * sd)
                df, truth = synthetic_campaign(cart, None if hidden == "none" else hidden, s, sd)
                with tempfile.TemporaryDirectory() as tmp:
                    path = Path(tmp) / "campaign.csv"
                    df.to_csv(path, index=False)
                    rep = ndsweep.discover(path, cart).to_dict()
                runs.append(
                    dict(
                        hidden=hidden,
                        truth=truth,
                        sd=sd,
                        seed=s,
                        named=rep["named_effect"],
                        leading=rep["leading"],
                        gap_before=rep["gap_before"],
                        gap_after=rep["gap_after"],
                    )
                )
                print(
                    f"sd {sd:.2f} {hidden:22s} -> {rep['named_effect']:22s} gap "
                    f"{rep['gap_before']:6.2f} -> {rep['gap_after']:5.2f}",
                    flush=True,
                )
    matrix = {h: collections.Counter(r["named"] for r in runs if r["hidden"] == h) for h in cases}
    rate = {h: matrix[h][h] / sum(matrix[h].values()) for h in cases}
    ok_gap = [
        r["gap_after"] <= 1.5 and r["gap_after"] <= r["gap_before"] / 3
        for r in runs
        if r["named"] == r["hidden"] and r["hidden"] != "none"
    ]
    result = dict(
        noise_sd_Nm=noises,
        seeds=args.seeds,
        rows_per_campaign=12,
        confusion={h: dict(m) for h, m in matrix.items()},
        correct_rate=rate,
        gap_criteria_met=sum(ok_gap) / max(1, len(ok_gap)),
        seconds=time.perf_counter() - t0,
        runs=runs,
    )
    out = ROOT / "results" / "discover_confusion.json"
    out.write_text(json.dumps(result, indent=2))
    print(
        "\n| hidden | "
        + " | ".join(["named: " + c for c in cases] + ["ambiguous", "correct"])
        + " |"
    )
    print("|---" * (len(cases) + 3) + "|")
    for h in cases:
        cells = [str(matrix[h].get(c, 0)) for c in cases] + [str(matrix[h].get("ambiguous", 0))]
        print(f"| {h} | " + " | ".join(cells) + f" | {rate[h]:.0%} |")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
