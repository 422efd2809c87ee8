"""Table II (Markdown + CSV), Figs. 2a, 2b, 3, 4 and the Section V-D comparison (PNG) from sweep results.

Conventions of every number written here:

* chi2 is always the **standard** chi2 (for chordal runs the paper's chordal reprojected chi2);
* "final chi2" means and standard deviations are over the runs that did not fail fatally, the
  standard deviation given as a percentage of the mean, as in the paper; ``[n|c]`` counts the
  non-fatal runs ``n`` (the paper's bracket: "converged to a local or global optimum") and,
  among them, the runs ``c`` that reached the optimum within +1% (:data:`.runs.CONVERGED_RTOL`);
* "optimum" is the run started from the ground truth (mean over realisations of its final chi2
  and of its ATE against the ground truth, positions in m, rotations in rad);
* chi2 curves average the non-fatal trials iteration by iteration; a run that stopped early
  (converged) keeps its last value.

:data:`PAPER_TABLE_II` holds the paper's Table II numbers, written next to ours.
"""

from __future__ import annotations

import csv
import json
import os
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import replace
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from pgo_chordal.experiments.runs import CONVERGED_RTOL, RunSpec, outcome
from pgo_chordal.experiments.variants import VARIANTS

__all__ = ["PAPER_TABLE_II", "FIGURES", "write_report"]

INIT_LABELS = {"ground-truth": "ground truth", "odometry": "odom", "spanning-tree": "span", "chordal": "c-init"}
ERROR_LABELS = {"chordal": "chordal (ours)", "standard": "standard"}

FIGURES = {
    "fig2a": "fig2a_chi2_vs_iteration.png",
    "fig2b": "fig2b_successful_runs.png",
    "fig3": "fig3_time_per_iteration.png",
    "fig4": "fig4_chi2_vs_epsilon.png",
    "fig_vd": "fig_vd_parametrisations.png",
}

# (initial chi2, chordal final mean, chordal std %, chordal count, standard final mean, standard std %, count);
# None = "-" in the paper (every run fatal).
PAPER_TABLE_II: dict[str, dict] = {
    "gar": {"odometry": (4.38e10, 7.75e5, 198.7, 10, None, None, 0),
            "spanning-tree": (1.68e7, 1.75e6, 279.4, 10, None, None, 0),
            "chordal": (2.44e6, 8.66e5, 81.1, 10, 8.05e4, 1.7, 2),
            "optimum": (4.58e4, 3.43e4, 7.395, 7.679, 0.585, 0.607)},
    "grid": {"odometry": (4.64e11, 2.42e9, 112.4, 10, 4.05e9, 52.8, 10),
             "spanning-tree": (2.67e11, 1.01e6, 3.2, 10, 3.20e10, 60.0, 10),
             "chordal": (4.06e9, 1.01e6, 3.2, 10, 9.66e5, 3.0, 10),
             "optimum": (1.01e6, 9.66e5, 1.666, 1.668, 0.032, 0.025)},
    "s-man": {"odometry": (2.35e10, 7.38e5, 32.0, 10, None, None, 0),
              "spanning-tree": (5.77e7, 4.31e5, 0.5, 10, 3.86e5, 1.5, 6),
              "chordal": (1.10e6, 4.31e5, 0.5, 10, 3.85e5, 0.3, 10),
              "optimum": (4.31e5, 3.85e5, 0.960, 0.816, 0.227, 0.171)},
    "sph-b": {"odometry": (3.82e11, 1.47e5, 1.4, 10, 5.98e9, 150.7, 10),
              "spanning-tree": (4.60e11, 1.47e5, 1.4, 10, 5.00e9, 53.8, 10),
              "chordal": (1.20e9, 1.06e8, 14.7, 10, 7.22e9, 245.2, 10),
              "optimum": (1.47e5, 1.23e5, 1.208, 1.223, 0.071, 0.048)},
    "tor-b": {"odometry": (2.01e9, 1.02e8, 187.2, 10, 4.95e11, 137.8, 3),
              "spanning-tree": (1.54e10, 1.57e6, 298.7, 10, 2.52e12, 173.0, 8),
              "chordal": (6.48e7, 1.19e4, 8.6, 10, 8.75e3, 2.9, 10),
              "optimum": (1.19e4, 8.75e3, 1.116, 0.967, 0.229, 0.166)},
    "sph-a": {"odometry": (3.79e10, 5.07e6, 163.5, 10, 1.67e9, 79.0, 10),
              "spanning-tree": (1.43e10, 2.18e6, 267.0, 10, 3.35e6, 186.0, 10),
              "chordal": (4.64e7, 2.37e5, 2.3, 10, 1.58e5, 2.1, 10),
              "optimum": (2.37e5, 1.58e5, 1.380, 1.357, 0.109, 0.062)},
    "tor-a": {"odometry": (1.74e11, 1.07e9, 20.0, 10, None, None, 0),
              "spanning-tree": (5.20e10, 3.96e7, 61.0, 10, None, None, 0),
              "chordal": (1.95e9, 3.99e4, 1.5, 10, 3.96e4, 1.6, 9),
              "optimum": (3.99e4, 3.96e4, 1.143, 1.143, 0.037, 0.034)},
}
"""The paper's Table II (noise 3B, 10 trials, 100 GN iterations). ``optimum``: (chi2 ours, chi2 standard,
ATE pos ours, ATE pos standard, ATE rot ours, ATE rot standard)."""


# --------------------------------------------------------------------------- grouping
def _spec(record: dict) -> RunSpec:
    return RunSpec(**record["spec"])


def attach_outcomes(records: Iterable[dict], all_results: dict[str, dict]) -> list[dict]:
    """Copies of ``records`` with ``outcome`` set against their ground-truth run (looked up in ``all_results``)."""
    out = []
    for record in records:
        baseline = all_results.get(replace(_spec(record), init="ground-truth").key)
        out.append({**record, "outcome": outcome(record, baseline)})
    return out


def _group(records: Iterable[dict], *fields: str) -> dict[tuple, list[dict]]:
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for record in records:
        groups[tuple(record["spec"][f] for f in fields)].append(record)
    return groups


def _final_stats(records: list[dict]) -> dict:
    finals = np.array([r["final_chi2"] for r in records if not r["fatal"]], dtype=float)
    mean = float(np.mean(finals)) if finals.size else None
    std_pct = float(np.std(finals) / mean * 100.0) if finals.size and mean else None
    return {"mean": mean, "std_pct": std_pct, "non_fatal": int(finals.size),
            "converged": sum(r["outcome"] == "converged" for r in records),
            "fatal": sum(r["fatal"] for r in records), "runs": len(records)}


def _mean(values: Iterable[float | None]) -> float | None:
    finite = [v for v in values if v is not None]
    return float(np.mean(finite)) if finite else None


# --------------------------------------------------------------------------- Table II
def table_rows(records: list[dict]) -> list[dict]:
    """One row per (noise, dataset, initial guess) of the ``table`` block (records with outcomes)."""
    rows = []
    by_cell = _group(records, "noise", "dataset", "init", "error")
    noises = list(dict.fromkeys(r["spec"]["noise"] for r in records))
    dataset_names = list(dict.fromkeys(r["spec"]["dataset"] for r in records))
    inits = [i for i in dict.fromkeys(r["spec"]["init"] for r in records) if i != "ground-truth"]
    for noise in noises:
        for dataset in dataset_names:
            optimum = {e: by_cell.get((noise, dataset, "ground-truth", e), []) for e in ("chordal", "standard")}
            for init in inits:
                row = {"noise": noise, "dataset": dataset, "init": init}
                cells = {e: by_cell.get((noise, dataset, init, e), []) for e in ("chordal", "standard")}
                row["initial_chi2"] = _mean(r["initial_chi2"] for e in cells for r in cells[e])
                for error in ("chordal", "standard"):
                    stats = _final_stats(cells[error])
                    for k, v in stats.items():
                        row[f"{error}_final_{k}"] = v
                    opt = optimum[error]
                    row[f"{error}_optimum_chi2"] = _mean(r["final_chi2"] for r in opt if not r["fatal"])
                    row[f"{error}_optimum_ate_pos_m"] = _mean(r["ate_position_m"] for r in opt if not r["fatal"])
                    row[f"{error}_optimum_ate_rot_rad"] = _mean(r["ate_rotation_rad"] for r in opt if not r["fatal"])
                    row[f"{error}_trials"] = len(cells[error])
                rows.append(row)
    return rows


def _sci(x: float | None) -> str:
    return "-" if x is None else f"{x:.2E}"


def _final_cell(mean, std_pct, count, converged=None) -> str:
    bracket = f"[{count}]" if converged is None else f"[{count}\\|{converged}]"
    if mean is None:
        return f"- {bracket}"
    return f"{mean:.2E} ± {std_pct:.1f}% {bracket}"


def _optimum_lines(chi2, ate_pos, ate_rot) -> list[str]:
    def f(x, fmt):
        return "-" if x is None else format(x, fmt)
    return [f"χ² = {_sci(chi2)}", f"ATE pos = {f(ate_pos, '.3f')} m", f"ATE rot = {f(ate_rot, '.3f')} rad"]


def table_markdown(rows: list[dict]) -> str:
    """Table II in the paper's layout, ours, one table per noise."""
    out = []
    for noise in dict.fromkeys(r["noise"] for r in rows):
        out.append(f"**Noise {noise}** — final χ² mean ± std [non-fatal\\|converged within "
                   f"+{CONVERGED_RTOL:.0%} of the optimum], over {rows[0]['chordal_trials']} trials\n")
        out.append("| dataset | guess | initial χ² | final χ² [ours, chordal] | final χ² [standard] "
                   "| optimum [ours, chordal] | optimum [standard] |")
        out.append("|---|---|---|---|---|---|---|")
        for dataset in dict.fromkeys(r["dataset"] for r in rows if r["noise"] == noise):
            block = [r for r in rows if r["noise"] == noise and r["dataset"] == dataset]
            opt_c = _optimum_lines(block[0]["chordal_optimum_chi2"], block[0]["chordal_optimum_ate_pos_m"],
                                   block[0]["chordal_optimum_ate_rot_rad"])
            opt_s = _optimum_lines(block[0]["standard_optimum_chi2"], block[0]["standard_optimum_ate_pos_m"],
                                   block[0]["standard_optimum_ate_rot_rad"])
            for k, r in enumerate(block):
                c = _final_cell(r["chordal_final_mean"], r["chordal_final_std_pct"], r["chordal_final_non_fatal"],
                                r["chordal_final_converged"])
                s = _final_cell(r["standard_final_mean"], r["standard_final_std_pct"],
                                r["standard_final_non_fatal"], r["standard_final_converged"])
                oc = opt_c[k] if k < len(opt_c) else ""
                os_ = opt_s[k] if k < len(opt_s) else ""
                out.append(f"| {dataset if k == 0 else ''} | {INIT_LABELS[r['init']]} | {_sci(r['initial_chi2'])} "
                           f"| {c} | {s} | {oc} | {os_} |")
        out.append("")
    return "\n".join(out)


def paper_table_markdown(dataset_names: Iterable[str] | None = None) -> str:
    """The paper's Table II in the same layout."""
    out = ["| dataset | guess | initial χ² | final χ² [ours, chordal] | final χ² [standard] "
           "| optimum [ours, chordal] | optimum [standard] |", "|---|---|---|---|---|---|---|"]
    for dataset in dataset_names or PAPER_TABLE_II:
        if dataset not in PAPER_TABLE_II:
            continue
        paper = PAPER_TABLE_II[dataset]
        oc, os_, pc, ps, rc, rs = paper["optimum"]
        opt_c = _optimum_lines(oc, pc, rc)
        opt_s = _optimum_lines(os_, ps, rs)
        for k, init in enumerate(("odometry", "spanning-tree", "chordal")):
            initial, cm, cp, cn, sm, sp, sn = paper[init]
            out.append(f"| {dataset if k == 0 else ''} | {INIT_LABELS[init]} | {_sci(initial)} "
                       f"| {_final_cell(cm, cp, cn)} | {_final_cell(sm, sp, sn)} | {opt_c[k]} | {opt_s[k]} |")
    return "\n".join(out) + "\n"


def write_table_csv(rows: list[dict], path: Path) -> None:
    """Our Table II as CSV, with the paper's numbers in ``paper_*`` columns where it has them."""
    fields = list(rows[0]) if rows else []
    paper_fields = ["paper_initial_chi2", "paper_chordal_final_mean", "paper_chordal_final_std_pct",
                    "paper_chordal_count", "paper_standard_final_mean", "paper_standard_final_std_pct",
                    "paper_standard_count", "paper_chordal_optimum_chi2", "paper_standard_optimum_chi2"]
    with open(path, "w", newline="", encoding="utf-8") as stream:
        writer = csv.DictWriter(stream, fieldnames=fields + paper_fields)
        writer.writeheader()
        for row in rows:
            paper = PAPER_TABLE_II.get(row["dataset"]) if row["noise"] == "3B" else None
            extra = dict.fromkeys(paper_fields)
            if paper:
                extra.update(zip(paper_fields[:7], paper[row["init"]], strict=True))
                extra["paper_chordal_optimum_chi2"], extra["paper_standard_optimum_chi2"] = paper["optimum"][:2]
            writer.writerow({**row, **extra})


# --------------------------------------------------------------------------- figures
_DPI = 100
_INIT_COLORS = {"ground-truth": "black", "odometry": "tab:red", "spanning-tree": "tab:blue", "chordal": "tab:green"}
_ERROR_STYLES = {"chordal": "-", "standard": "--"}
_VARIANT_COLORS = dict(zip(VARIANTS, ("tab:green", "tab:olive", "tab:red", "tab:orange", "tab:purple", "tab:brown"),
                           strict=True))


def _figure(size_px=(1200, 700)) -> Figure:
    figure = Figure(figsize=(size_px[0] / _DPI, size_px[1] / _DPI), dpi=_DPI)
    FigureCanvasAgg(figure)
    return figure


def _save(figure: Figure, path: Path) -> None:
    figure.savefig(os.fspath(path), format="png", dpi=_DPI)


def _mean_curve(records: list[dict]) -> np.ndarray | None:
    """Iteration-wise mean of the chi2 curves of the non-fatal records (each padded with its last value)."""
    curves = [np.array(r["chi2"], dtype=float) for r in records if not r["fatal"]]
    if not curves:
        return None
    length = max(c.size for c in curves)
    padded = np.stack([np.concatenate([c, np.full(length - c.size, c[-1])]) for c in curves])
    return padded.mean(axis=0)


def figure_2a(records: list[dict], path: Path) -> None:
    """chi2 vs iteration for one dataset: every initial guess x error function, ground truth as baseline."""
    figure = _figure()
    axes = figure.subplots()
    spec = records[0]["spec"]
    for (init, error), group in _group(records, "init", "error").items():
        curve = _mean_curve(group)
        fatal = sum(r["fatal"] for r in group)
        if curve is None:
            axes.plot([], [], _ERROR_STYLES.get(error, ":"), color=_INIT_COLORS[init],
                      label=f"{INIT_LABELS[init]}, {error}: all {len(group)} fatal")
            continue
        axes.semilogy(np.arange(curve.size), curve, _ERROR_STYLES.get(error, ":"), color=_INIT_COLORS[init],
                      linewidth=1.6 if init != "ground-truth" else 2.4,
                      label=f"{INIT_LABELS[init]}, {error} ({len(group) - fatal}/{len(group)} non-fatal)")
    axes.set(title=f"Fig. 2a — χ² (standard / chordal reprojected) vs iteration, {spec['dataset']}, noise "
                   f"{spec['noise']}, mean of non-fatal trials", xlabel="GN iteration", ylabel="χ²")
    axes.grid(True, which="both", linewidth=0.4, alpha=0.5)
    axes.legend(fontsize=8, ncol=2)
    _save(figure, path)


def figure_2b(records: list[dict], path: Path) -> None:
    """Successful (non-fatal) runs per dataset, initial guess and error; darker: reached the optimum."""
    by_noise = _group(records, "noise")
    figure = _figure((1400, 450 * len(by_noise)))
    axes_list = np.atleast_1d(figure.subplots(len(by_noise), 1, squeeze=False)[:, 0])
    for axes, ((noise,), group) in zip(axes_list, by_noise.items(), strict=True):
        names = list(dict.fromkeys(r["spec"]["dataset"] for r in group))
        combos = [(i, e) for i in ("odometry", "spanning-tree", "chordal") for e in ("chordal", "standard")]
        cells = _group(group, "dataset", "init", "error")
        width = 0.8 / len(combos)
        x = np.arange(len(names))
        for k, (init, error) in enumerate(combos):
            runs = [cells.get((d, init, error), []) for d in names]
            ok = [sum(not r["fatal"] for r in rs) for rs in runs]
            conv = [sum(r["outcome"] == "converged" for r in rs) for rs in runs]
            pos = x - 0.4 + (k + 0.5) * width
            hatch = None if error == "chordal" else "//"
            axes.bar(pos, ok, width, color=_INIT_COLORS[init], alpha=0.35, hatch=hatch, edgecolor="grey",
                     label=f"{INIT_LABELS[init]}, {error}: non-fatal")
            axes.bar(pos, conv, width * 0.5, color=_INIT_COLORS[init], alpha=0.95)
        trials = max((len(v) for v in cells.values()), default=0)
        axes.set_xticks(x, names)
        axes.set(ylabel="runs", ylim=(0, trials + 0.5),
                 title=f"Fig. 2b — successful runs, noise {noise} (wide light bar: non-fatal; narrow dark bar: "
                       f"converged to the optimum within +{CONVERGED_RTOL:.0%})")
        axes.legend(fontsize=7, ncol=3, loc="lower right")
    figure.tight_layout()
    _save(figure, path)


def figure_3(records: list[dict], path: Path) -> dict:
    """Mean +- std time per iteration per dataset (ground-truth start), both errors. Returns the numbers."""
    numbers: dict[str, dict[str, tuple[float, float, int]]] = defaultdict(dict)
    for (dataset, error), group in _group([r for r in records if r["spec"]["init"] == "ground-truth"],
                                          "dataset", "error").items():
        seconds = np.concatenate([np.asarray(r["seconds"], dtype=float) for r in group]) if group else np.zeros(0)
        if seconds.size:
            numbers[dataset][error] = (float(seconds.mean()), float(seconds.std()), int(seconds.size))
    figure = _figure((1200, 550))
    axes = figure.subplots()
    names = list(numbers)
    x = np.arange(len(names))
    for k, error in enumerate(("chordal", "standard")):
        mean = [numbers[d].get(error, (np.nan,))[0] for d in names]
        std = [numbers[d].get(error, (np.nan, np.nan))[1] for d in names]
        axes.bar(x - 0.2 + 0.4 * k, mean, 0.4, yerr=std, capsize=4, label=ERROR_LABELS[error],
                 color="tab:green" if error == "chordal" else "tab:red", alpha=0.8)
    axes.set_xticks(x, names)
    axes.set(ylabel="seconds per GN iteration",
             title="Fig. 3 — time per iteration (mean ± std over all iterations of the ground-truth-start runs)")
    axes.grid(True, axis="y", linewidth=0.4, alpha=0.5)
    axes.legend()
    _save(figure, path)
    return numbers


def figure_4(records: list[dict], path: Path) -> dict:
    """Chordal reprojected chi2 vs iteration for every epsilon, one panel per noise; returns finals by (noise, eps)."""
    by_noise = _group(records, "noise")
    figure = _figure((1400, 550))
    axes_list = figure.subplots(1, len(by_noise), squeeze=False)[0]
    finals: dict[str, dict] = {}
    for axes, ((noise,), group) in zip(axes_list, by_noise.items(), strict=True):
        finals[noise] = {}
        chordal = sorted((r for r in group if r["spec"]["error"] == "chordal"), key=lambda r: r["epsilon"])
        colors = [f"C{k}" for k in range(len(chordal))]
        for color, record in zip(colors, chordal, strict=True):
            status = "fatal" if record["fatal"] else f"{record['final_chi2']:.4g}"
            axes.semilogy(record["chi2"], color=color, label=f"chordal, ε = {record['epsilon']:g} (final {status})")
            finals[noise][record["epsilon"]] = None if record["fatal"] else record["final_chi2"]
        for record in (r for r in group if r["spec"]["error"] == "standard"):
            axes.semilogy(record["chi2"], "k--", label=f"standard (final {record['final_chi2']:.4g})")
            finals[noise]["standard"] = record["final_chi2"]
        shape = "near-spherical Ω" if noise.endswith("A") else "non-spherical Ω"
        axes.set(title=f"Fig. 4 — {group[0]['spec']['dataset']}, noise {noise} ({shape}), ground-truth start",
                 xlabel="GN iteration", ylabel="χ² (chordal reprojected)")
        axes.grid(True, which="both", linewidth=0.4, alpha=0.5)
        axes.legend(fontsize=8)
    figure.tight_layout()
    _save(figure, path)
    return finals


def figure_vd(records: list[dict], path: Path) -> list[dict]:
    """Section V-D: mean chi2 curves of every error-function variant, one panel per initial guess."""
    by_init = _group(records, "init")
    figure = _figure((1500, 900))
    axes_grid = figure.subplots(2, 2, squeeze=False).ravel()
    summary = []
    for axes, ((init,), group) in zip(axes_grid, by_init.items(), strict=False):
        for (error,), runs in _group(group, "error").items():
            stats = _final_stats(runs)
            summary.append({"init": init, "error": error, **stats})
            curve = _mean_curve(runs)
            label = f"{error}: {stats['non_fatal']}/{stats['runs']} non-fatal, {stats['converged']} converged"
            if curve is None:
                axes.plot([], [], color=_VARIANT_COLORS[error], label=label)
            else:
                style = "-" if error.startswith("chordal") else "--"
                axes.semilogy(curve, style, color=_VARIANT_COLORS[error], label=label)
        spec = group[0]["spec"]
        axes.set(title=f"{INIT_LABELS[init]} — {spec['dataset']}, noise {spec['noise']}", xlabel="GN iteration",
                 ylabel="χ² (standard)")
        axes.grid(True, which="both", linewidth=0.4, alpha=0.5)
        axes.legend(fontsize=7)
    figure.suptitle("Section V-D — error vector / increment parametrisations (mean of non-fatal trials)")
    figure.tight_layout()
    _save(figure, path)
    return summary


# --------------------------------------------------------------------------- the report
def write_report(result_blocks: dict[str, list[dict]], all_results: dict[str, dict], report_dir: str | os.PathLike,
                 command: str = "", notes: dict | None = None) -> dict:
    """Write ``experiment-table2.{md,csv}``, ``experiment-summary.json`` and ``figures/*.png`` under ``report_dir``.

    ``result_blocks`` are the sweep's results by block (:func:`.grid.result_blocks`). Blocks
    without results are skipped (and their figure is not written). Returns the summary.
    """
    out = Path(report_dir)
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    blocks = {name: attach_outcomes(records, all_results) for name, records in result_blocks.items()}
    summary: dict = {"command": command, "converged_rtol": CONVERGED_RTOL, "notes": notes or {}, "figures": {}}
    protocol = blocks.get("table", []) + [r for r in blocks.get("fig2", [])
                                          if r["key"] not in {t["key"] for t in blocks.get("table", [])}]
    if blocks.get("table"):
        rows = table_rows(blocks["table"])
        markdown = table_markdown(rows)
        (out / "experiment-table2.md").write_text(
            "# Table II (ours)\n\n" + markdown + "\n# Table II (paper, noise 3B)\n\n"
            + paper_table_markdown(), encoding="utf-8")
        write_table_csv(rows, out / "experiment-table2.csv")
        summary["table"] = rows
        summary["figures"]["fig3"] = FIGURES["fig3"]
        summary["time_per_iteration"] = figure_3(blocks["table"], figures / FIGURES["fig3"])
    if protocol:
        figure_2b(protocol, figures / FIGURES["fig2b"])
        summary["figures"]["fig2b"] = FIGURES["fig2b"]
        summary["outcomes"] = _outcome_counts(protocol)
    if blocks.get("fig2"):
        figure_2a(blocks["fig2"], figures / FIGURES["fig2a"])
        summary["figures"]["fig2a"] = FIGURES["fig2a"]
        summary["fig2"] = _curve_summary(blocks["fig2"])
    if blocks.get("fig4"):
        summary["fig4"] = {n: {str(k): v for k, v in d.items()}
                           for n, d in figure_4(blocks["fig4"], figures / FIGURES["fig4"]).items()}
        summary["figures"]["fig4"] = FIGURES["fig4"]
    if blocks.get("variants"):
        summary["variants"] = figure_vd(blocks["variants"], figures / FIGURES["fig_vd"])
        summary["figures"]["fig_vd"] = FIGURES["fig_vd"]
    (out / "experiment-summary.json").write_text(json.dumps(summary, indent=1, default=float), encoding="utf-8")
    (out / "experiment-claims.md").write_text(claims_markdown(summary), encoding="utf-8")
    return summary


def _ratio(a: float | None, b: float | None) -> str:
    return "-" if a is None or b is None or b == 0 else f"{a / b:.3f}"


def _timing_cell(value) -> str:
    return "-" if value is None else f"{value[0]:.4f} ± {value[1]:.4f} ({value[2]})"


def claims_markdown(summary: dict) -> str:
    """The numbers behind each of the paper's claims, as Markdown tables (from :func:`write_report`'s summary)."""
    out = []
    outcomes = summary.get("outcomes", [])
    if outcomes:
        out.append("## Outcomes per initial guess and error function (all protocol runs)\n")
        out.append("| noise | guess | error | converged | local minimum | fatal |")
        out.append("|---|---|---|---|---|---|")
        totals: dict[tuple, list[int]] = defaultdict(lambda: [0, 0, 0])
        for row in outcomes:
            cell = totals[(row["noise"], row["init"], row["error"])]
            cell[0] += row["converged"]
            cell[1] += row["local-minimum"]
            cell[2] += row["fatal"]
        for (noise, init, error), (c, lm, f) in sorted(totals.items()):
            out.append(f"| {noise} | {INIT_LABELS[init]} | {error} | {c} | {lm} | {f} |")
        out.append("")
        out.append("Per dataset (converged / local minimum / fatal):\n")
        out.append("| noise | dataset | guess | chordal | standard |")
        out.append("|---|---|---|---|---|")
        cells = {(r["noise"], r["dataset"], r["init"], r["error"]): r for r in outcomes}
        for noise, dataset, init in dict.fromkeys((r["noise"], r["dataset"], r["init"]) for r in outcomes):
            parts = []
            for error in ("chordal", "standard"):
                r = cells.get((noise, dataset, init, error))
                parts.append("-" if r is None else f"{r['converged']} / {r['local-minimum']} / {r['fatal']}")
            out.append(f"| {noise} | {dataset} | {INIT_LABELS[init]} | {parts[0]} | {parts[1]} |")
        out.append("")
    rows = summary.get("table", [])
    if rows:
        out.append("## The two optima (ground-truth start)\n")
        out.append("| noise | dataset | χ² chordal opt. | χ² standard opt. | ratio | ATE pos chordal / standard [m] "
                   "| ATE rot chordal / standard [rad] | paper ratio |")
        out.append("|---|---|---|---|---|---|---|---|")
        for row in {(r["noise"], r["dataset"]): r for r in rows}.values():
            paper = PAPER_TABLE_II.get(row["dataset"]) if row["noise"] == "3B" else None
            paper_ratio = _ratio(*paper["optimum"][:2]) if paper else "-"
            out.append(f"| {row['noise']} | {row['dataset']} | {_sci(row['chordal_optimum_chi2'])} "
                       f"| {_sci(row['standard_optimum_chi2'])} "
                       f"| {_ratio(row['chordal_optimum_chi2'], row['standard_optimum_chi2'])} "
                       f"| {row['chordal_optimum_ate_pos_m']:.3f} / {row['standard_optimum_ate_pos_m']:.3f} "
                       f"| {row['chordal_optimum_ate_rot_rad']:.3f} / {row['standard_optimum_ate_rot_rad']:.3f} "
                       f"| {paper_ratio} |")
        out.append("")
    timing = summary.get("time_per_iteration", {})
    if timing:
        out.append("## Time per iteration (ground-truth start), seconds\n")
        out.append("| dataset | chordal mean ± std (n) | standard mean ± std (n) | ratio chordal / standard |")
        out.append("|---|---|---|---|")
        for dataset, by_error in timing.items():
            c, s_ = by_error.get("chordal"), by_error.get("standard")
            out.append(f"| {dataset} | {_timing_cell(c)} | {_timing_cell(s_)} | {_ratio(c and c[0], s_ and s_[0])} |")
        out.append("")
    fig4 = summary.get("fig4", {})
    if fig4:
        out.append("## Fig. 4: final chordal reprojected χ² per ε (ground-truth start, one realisation)\n")
        out.append("| noise | " + " | ".join(k if k == "standard" else f"ε = {float(k):g}"
                                            for k in next(iter(fig4.values()))) + " |")
        out.append("|---|" + "---|" * len(next(iter(fig4.values()))))
        for noise, finals in fig4.items():
            out.append(f"| {noise} | " + " | ".join("fatal" if v is None else f"{v:.4g}" for v in finals.values())
                       + " |")
        out.append("")
    variants = summary.get("variants", [])
    if variants:
        out.append("## Section V-D: parametrisations (final χ² mean ± std [non-fatal|converged] of the trials)\n")
        out.append("| guess | " + " | ".join(VARIANTS) + " |")
        out.append("|---|" + "---|" * len(VARIANTS))
        cells = {(v["init"], v["error"]): v for v in variants}
        for init in dict.fromkeys(v["init"] for v in variants):
            parts = []
            for error in VARIANTS:
                v = cells.get((init, error))
                parts.append("-" if v is None else _final_cell(v["mean"], v["std_pct"], v["non_fatal"], v["converged"]))
            out.append(f"| {INIT_LABELS[init]} | " + " | ".join(parts) + " |")
        out.append("")
    return "\n".join(out)


def _outcome_counts(records: list[dict]) -> list[dict]:
    counts = []
    for (noise, dataset, init, error), group in _group(records, "noise", "dataset", "init", "error").items():
        tally = {o: sum(r["outcome"] == o for r in group) for o in ("converged", "local-minimum", "fatal")}
        counts.append({"noise": noise, "dataset": dataset, "init": init, "error": error, **tally})
    return counts


def _curve_summary(records: list[dict]) -> list[dict]:
    return [{"init": init, "error": error, **_final_stats(group)}
            for (init, error), group in _group(records, "init", "error").items()]
