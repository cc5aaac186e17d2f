"""Summarise tools/ablation.sh's evaluations into the markdown table of docs/RESULTS.md.

    .venv/bin/python tools/ablation_table.py out/ablation
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

VARIANTS = [
    ("thesis", "thesis features (per-axis Unity Euler deltas)"),
    ("plain", "rotvec features"),
    ("heading", "rotvec, heading frame"),
    ("perturb", "rotvec, perturbed recordings"),
    ("dagger", "rotvec, perturbed + DAgger (2 rounds)"),
    ("unroll_nogap", "rotvec, perturbed + unroll fine-tuning, no gap penalty"),
    ("unroll", "rotvec, perturbed + unroll fine-tuning with the gap penalty"),
]

#: Bundles that learned the latency themselves (in-flight command inputs): evaluated at 2 steps
#: of latency only, where they get no predictor.
INFLIGHT_VARIANTS = [
    ("inflight_nogap", "rotvec, perturbed + in-flight command inputs, unrolls at latency 2, no gap penalty"),
    ("inflight", "rotvec, perturbed + in-flight command inputs, unrolls at latency 2, gap penalty 4"),
]


def rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.startswith("{")]


def count_broken(runs: list[dict], who: str = "network") -> int:
    return sum(r[who]["broken"] for r in runs)


def broken(runs: list[dict], who: str = "network") -> str:
    return f"{count_broken(runs, who)} / {len(runs)}"


def median_ratio(runs: list[dict]) -> float:
    """Median network / compensated mean position error (runs without a ratio left out)."""
    return float(np.median([r["ratio_network_to_compensated"]["pos_err_mean_m"] for r in runs if r["ratio_network_to_compensated"]["pos_err_mean_m"] is not None]))


def recovery(runs: list[dict], who: str) -> tuple[str, int]:
    """(longest recovery s, unrecovered hits) of controller ``who`` over the runs."""
    rec = [r[who]["recovery_max_s"] for r in runs if r[who]["recovery_max_s"] is not None]
    return (f"{max(rec):.2f}" if rec else "–"), sum(r[who]["unrecovered_hits"] for r in runs)


def main(folder: str) -> None:
    out = Path(folder)
    print("| training | latency 0: broken | median pos err mm | largest gap cm | latency 2: broken (no predictor) | broken (predictor) | median ratio to compensated | dome: broken network / switching (of 10) | longest recovery s network / switching | unrecovered hits network / switching |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    ref = None
    for key, label in VARIANTS:
        files = {k: out / f"eval_{key}_{k}.jsonl" for k in ("latency0", "latency2", "latency2_nopredict", "dome")}
        if not all(f.is_file() for f in files.values()):
            print(f"| {label} | (not run) |||||||||")
            continue
        l0, l2, l2n, dome = (rows(files[k]) for k in ("latency0", "latency2", "latency2_nopredict", "dome"))
        ref = ref or (l0, l2, dome)
        pos = np.median([r["network"]["pos_err_mean_m"] for r in l0]) * 1e3
        gap = max(r["network"]["gap_max_m"] for r in l0) * 100
        (rn, un), (rs, us) = recovery(dome, "network"), recovery(dome, "switching")
        print(f"| {label} | {broken(l0)} | {pos:.2f} | {gap:.1f} | {broken(l2n)} | {broken(l2)} | {median_ratio(l2):.3f} | "
              f"{count_broken(dome)} / {count_broken(dome, 'switching')} | {rn} / {rs} | {un} / {us} |")  # fmt: skip
    for key, label in INFLIGHT_VARIANTS:
        path = out / f"eval_{key}_latency2.jsonl"
        if path.is_file():
            runs = rows(path)
            gap = max(r["network"]["gap_max_m"] for r in runs) * 100
            print(f"| {label} | | | | {broken(runs)} (largest gap {gap:.1f} cm) | | {median_ratio(runs):.3f} | | | |")
    if ref:
        l0, l2, dome = ref
        rc, uc = recovery(dome, "compensated")
        hits = sum(r["compensated"]["hits"] for r in dome)
        pos = np.median([r["compensated"]["pos_err_mean_m"] for r in l0]) * 1e3
        gap = max(r["compensated"]["gap_max_m"] for r in l0) * 100
        print(f"| *reference: compensated analytic* | {broken(l0, 'compensated')} | {pos:.2f} | {gap:.1f} | | {broken(l2, 'compensated')} | 1 | "
              f"{count_broken(dome, 'compensated')} | {rc} | {uc} (of {hits} hits) |")  # fmt: skip
    stiff0 = out / "eval_perturb_dome_stiffness0.jsonl"
    if stiff0.is_file():
        runs = rows(stiff0)
        print(f"\nDome with servo stiffness 0 (the thesis's explicit forces), perturbed model: broken network {broken(runs)}, "
              f"switching {broken(runs, 'switching')}, compensated {broken(runs, 'compensated')}; largest gap "
              f"{max(r['network']['gap_max_m'] for r in runs) * 100:.1f} / {max(r['compensated']['gap_max_m'] for r in runs) * 100:.1f} cm (network / compensated).")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "out/ablation")
