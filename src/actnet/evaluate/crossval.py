"""Cross-validation by clip of a training recipe, in closed loop.

The dataset's clip groups (a clip with its mirrored copy) are dealt into ``K`` folds. For each
fold the recipe (``actnet train`` with the config, then optionally ``actnet unroll`` on the
training clips) makes a bundle that never saw the fold's clips, and each of those clips, plain
and mirrored, is played by :func:`~actnet.evaluate.harness.evaluate_run` at every latency
asked for and under the collider dome: the network next to the analytic and the
latency-compensated analytic controllers on the same run. A run is *broken* when a joint gap
passes the break threshold (:mod:`actnet.sim.metrics`); the ratio is the network's mean
position error over the compensated reference's (undefined at latency 0 without the dome,
where the reference is exact).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..io import atomic_path


@dataclass(frozen=True)
class CrossvalOptions:
    """Settings of one cross-validation.

    Attributes:
        folds: number of folds ``K`` (at least 2).
        seed: shuffles the clip groups before they are dealt into folds; also the dome's seed.
        latencies: observation latencies to evaluate, control steps.
        dome: also evaluate under the collider dome (at latency 0).
        seconds: play at most this many seconds of each held-out clip (``None``: whole).
        unroll: fine-tune each fold's bundle on unrolls of its training clips (``None``: no).
        threads: PyTorch CPU threads for training.
        gap_corrections: the network controller is evaluated with each of these joint-gap
            corrections (:mod:`actnet.control.chain`; 0: none), side by side on every run.
    """

    folds: int = 4
    seed: int = 0
    latencies: tuple[int, ...] = (0, 1, 2, 3)
    dome: bool = True
    seconds: float | None = None
    unroll: object | None = None  # actnet.nn.unroll.UnrollOptions (imported lazily: torch)
    threads: int = 1
    gap_corrections: tuple[float, ...] = (0.0, 1.0)

    def __post_init__(self) -> None:
        if not self.gap_corrections or not all(0.0 <= g <= 1.0 for g in self.gap_corrections):
            raise ValueError(f"gap corrections must be amounts from 0 to 1, got {self.gap_corrections}")
        object.__setattr__(self, "gap_corrections", tuple(dict.fromkeys(float(g) for g in self.gap_corrections)))


@dataclass
class FoldResult:
    """One fold: its held-out clip groups, its bundle and one row per evaluated run."""

    fold: int
    held_out: list[str]
    bundle: str
    rows: list[dict] = field(default_factory=list)


def conditions(options: CrossvalOptions) -> list[tuple[str, int, bool]]:
    """``(name, latency steps, dome)`` of every evaluated condition."""
    out = [(f"latency {n}", n, False) for n in options.latencies]
    return out + ([("dome", 0, True)] if options.dome else [])


def clip_sources(dataset) -> dict[str, list[str]]:
    """Clip group -> what loads its clips again: the file each run was recorded from, else its
    name (a built-in clip). One group may hold several (``dance.bvh`` and the built-in
    ``dance`` share a name, so they share a fold)."""
    from ..data.splits import group_key

    out: dict[str, list[str]] = {}
    for run in dataset.runs:
        group = group_key(run["clip"])
        source = run.get("source") or group
        if source not in out.setdefault(group, []):
            out[group].append(source)
    return out


def run_fold(config, dataset_path: Path, out_dir: Path, fold: int, held_out: list[str], options: CrossvalOptions, log: Callable[[str], None]) -> FoldResult:
    """Train (and fine-tune) the fold's bundle without ``held_out`` and evaluate it on them."""
    from ..data.splits import held_out_split
    from ..data.store import load_dataset
    from ..motion.library import load_clip, prepare
    from ..nn.bundle import load_bundle
    from ..nn.experiment import train

    dataset = load_dataset(dataset_path)
    sources = clip_sources(dataset)
    folder = out_dir / f"fold{fold}"
    config = dataclasses.replace(config, threads=options.threads)
    log(f"fold {fold}: training without {', '.join(held_out)}")
    bundle = train(config, dataset_path, folder / "train", splits=held_out_split(dataset, held_out, options.seed)).bundle
    dt = load_bundle(bundle).dt
    if options.unroll is not None:
        from ..nn.unroll import finetune

        kept = [s for g, found in sources.items() if g not in held_out for s in found]
        clips = [prepare(load_clip(s), dt=dt) for s in kept]
        bundle, _ = finetune(bundle, [r for c in clips for r in (c, c.mirror())], folder / "unroll", options.unroll)
    result = FoldResult(fold, list(held_out), str(bundle))
    for group in held_out:
        for source in sources[group]:
            clip = prepare(load_clip(source), dt=dt, seconds=options.seconds)
            for run in (clip, clip.mirror()):
                result.rows += evaluate_conditions(run, bundle, options, fold, source)
        log(f"fold {fold}: evaluated {group}")
    return result


def evaluate_conditions(clip, bundle: str | Path, options: CrossvalOptions, fold: int, source: str = "") -> list[dict]:
    """One row per condition (and gap correction) for one run (a prepared clip, plain or
    mirrored, loaded from ``source``)."""
    from ..sim.dome import DomeOptions
    from .harness import evaluate_run, ratio, variant_name

    rows = []
    first, *more = options.gap_corrections
    for name, latency, dome in conditions(options):
        if latency >= clip.num_frames:
            continue
        ev = evaluate_run(clip, bundle, latency, DomeOptions(seed=options.seed) if dome else None, gap_correction=first, variants=tuple(more))
        ref, plain = ev.outcomes["compensated"].summary, ev.outcomes["analytic"].summary
        for g in options.gap_corrections:
            net = ev.outcomes["network" if g == first else variant_name(g)].summary
            rows.append({
                "fold": fold, "clip": clip.label, "source": source, "condition": name, "latency_steps": latency, "dome": dome, "gap_correction": g,
                "network_broken": net["broken"], "network_first_break_s": net["first_break_s"], "network_diverged": net["diverged"],
                "compensated_broken": ref["broken"], "analytic_broken": plain["broken"],
                "network_pos_err_mm": _mm(net["pos_err_mean_m"]), "compensated_pos_err_mm": _mm(ref["pos_err_mean_m"]),
                "network_gap_max_mm": _mm(net["gap_max_m"]), "compensated_gap_max_mm": _mm(ref["gap_max_m"]),
                "ratio": ratio(net["pos_err_mean_m"], ref["pos_err_mean_m"]),
            })  # fmt: skip
    return rows



def _mm(metres: float | None) -> float | None:
    return None if metres is None else round(1000.0 * metres, 4)


def summarize(rows: list[dict], by_fold: bool = True) -> list[dict]:
    """Per condition and gap correction (and per fold, then ``"all"``): runs, broken runs of
    the network and of the references, the median and largest position-error ratio."""
    names = list(dict.fromkeys((r["condition"], r["gap_correction"]) for r in rows))  # in evaluation order
    keys = [(f, *c) for f in dict.fromkeys(r["fold"] for r in rows) for c in names] if by_fold else []
    keys += [("all", *c) for c in names]
    out = []
    for fold, condition, gap in keys:
        sel = [r for r in rows if (r["condition"], r["gap_correction"]) == (condition, gap) and (fold == "all" or r["fold"] == fold)]
        ratios = [r["ratio"] for r in sel if r["ratio"] is not None]
        out.append({
            "fold": fold, "condition": condition, "gap_correction": gap, "runs": len(sel),
            "network_broken": sum(r["network_broken"] for r in sel), "compensated_broken": sum(r["compensated_broken"] for r in sel),
            "analytic_broken": sum(r["analytic_broken"] for r in sel),
            "median_ratio": float(np.median(ratios)) if ratios else None, "max_ratio": float(np.max(ratios)) if ratios else None,
            "network_pos_err_mm_median": float(np.median([r["network_pos_err_mm"] for r in sel])),
            "network_gap_max_mm": max((r["network_gap_max_mm"] for r in sel if r["network_gap_max_mm"] is not None), default=None),
            "broken_runs": [f"{r['clip']} at {r['network_first_break_s']} s" for r in sel if r["network_broken"]],
        })  # fmt: skip
    return out


def _quiet(message: str) -> None:
    """The log of a fold run in another process (its progress is reported when it ends)."""


def _in_processes(config, dataset_path: Path, out_dir: Path, folds: list[list[str]], options: CrossvalOptions, workers: int, log) -> list[FoldResult]:
    """The folds, ``workers`` at a time, each in its own process (spawned: no state shared)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(run_fold, config, dataset_path, out_dir, k, held, options, _quiet): k for k, held in enumerate(folds)}
        results = []
        for future in as_completed(futures):
            results.append(future.result())
            log(f"fold {futures[future]}: done")
    return sorted(results, key=lambda r: r.fold)


def run_crossval(
    config, dataset_path: str | Path, out_dir: str | Path, options: CrossvalOptions = CrossvalOptions(), log: Callable[[str], None] = lambda m: None,
    workers: int = 1,
) -> dict:
    """Every fold of the cross-validation (``workers`` folds at a time, in processes); writes
    ``crossval.json`` (options, folds, rows, summary) into ``out_dir`` and returns its contents."""
    from ..data.splits import clip_folds
    from ..data.store import load_dataset

    dataset_path, out_dir = Path(dataset_path), Path(out_dir)
    folds = clip_folds(load_dataset(dataset_path), options.folds, options.seed)
    if workers <= 1:
        results = [run_fold(config, dataset_path, out_dir, k, held, options, log) for k, held in enumerate(folds)]
    else:
        results = _in_processes(config, dataset_path, out_dir, folds, options, workers, log)
    rows = [r for f in results for r in f.rows]
    report = {
        "format": "actnet-crossval", "version": 1, "dataset": str(dataset_path), "config": config.to_dict(),
        "options": {**asdict(options), "unroll": None if options.unroll is None else asdict(options.unroll)},
        "folds": [{"fold": f.fold, "held_out": f.held_out, "bundle": f.bundle} for f in results],
        "rows": rows, "summary": summarize(rows),
    }  # fmt: skip
    with atomic_path(out_dir / "crossval.json") as tmp:
        tmp.write_text(json.dumps(report, indent=1))
    return report
