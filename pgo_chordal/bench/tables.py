"""The benchmark's summary tables: per-iteration times, time to solution, scaling slopes; markdown and CSV."""

from __future__ import annotations

import csv
import json
import math
import statistics
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pgo_chordal.bench.config import SYNTHETIC_SIZES


# --------------------------------------------------------------------------- tables
@dataclass
class Measurement:
    dataset: str
    mode: str
    solver: str
    init: str
    result: dict | None
    error: str | None = None

def _ms(seconds: float | None) -> float | None:
    return None if seconds is None else 1e3 * seconds


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or not (b > 0):
        return None
    return a / b


def summarise(measurements: list[Measurement], tolerance: float) -> dict:
    """Per-iteration, split and time-to-solution rows (plain dicts, the CSV/Markdown source)."""
    periter, tts, checks = [], [], []
    datasets = list(dict.fromkeys(m.dataset for m in measurements))
    for dataset in datasets:
        rows = {}
        for m in (m for m in measurements if m.dataset == dataset and m.mode == "periter"):
            row = {"dataset": dataset, "solver": m.solver, "error": m.error}
            if m.result is not None:
                per_repeat = [statistics.median(r) for r in m.result["repeats"] if r]
                row.update({
                    "ms_per_iteration": _ms(statistics.median(per_repeat)),
                    "ms_min": _ms(min(per_repeat)), "ms_max": _ms(max(per_repeat)),
                    "repeats": len(per_repeat), "iterations": len(m.result["repeats"][0]),
                    "final_chi2": m.result.get("final_chi2"),
                    "peak_rss_mib": m.result["peak_rss_mib"],
                    "solver_rss_mib": m.result["peak_rss_mib"] - m.result["rss_before_mib"],
                })
                for key, value in m.result.get("split", {}).items():
                    row[f"{key}_ms"] = _ms(value)
                if "fill" in m.result:
                    row.update({"vertices": m.result["vertices"], "edges": m.result["edges"],
                                "fill_ratio": m.result["fill"].get("ratio"), "nnz_l": m.result["fill"].get("nnz_l"),
                                "factor_mflop": m.result["fill"].get("factor_mflop")})
            rows[m.solver] = row
        for row in rows.values():
            for ref in ("gtsam-gn", "g2o-gn"):
                base = rows.get(ref, {})
                row[f"x_{ref}"] = _ratio(row.get("ms_per_iteration"), base.get("ms_per_iteration"))
                row[f"mem_x_{ref}"] = _ratio(row.get("solver_rss_mib"), base.get("solver_rss_mib"))
            periter.append(row)
        runs = [m for m in measurements if m.dataset == dataset and m.mode == "tts" and m.result is not None]
        chi2s = [h[1] for m in runs for h in m.result["history"] if h[2] == "standard" and np.isfinite(h[1])]
        best = min(chi2s) if chi2s else None
        dataset_rows = {}
        for m in (m for m in measurements if m.dataset == dataset and m.mode == "tts"):
            row = dataset_rows.setdefault((m.solver, m.init), {
                "dataset": dataset, "solver": m.solver, "init": m.init, "error": None, "best_chi2": best,
                "repeats": 0, "_tts": [], "_tts_without_init": []})
            row["repeats"] += 1
            if m.result is None:
                row["error"] = m.error
                continue
            solved = [h for h in m.result["history"] if best is not None and h[1] <= best * (1 + tolerance)]
            init_s = m.result.get("init_seconds") or 0.0
            row["_tts"].append(solved[0][0] if solved else math.inf)
            row["_tts_without_init"].append(solved[0][0] - init_s if solved else math.inf)
            row.update({"iterations_to_solution": (m.result["history"].index(solved[0]) + 1) if solved else None,
                        "iterations_run": len(m.result["history"]),
                        "final_chi2": m.result.get("final_chi2"), "init_s": m.result.get("init_seconds"),
                        "wall_s": m.result["history"][-1][0] if m.result["history"] else None})
            if "conversion_check" in m.result:
                c = m.result["conversion_check"]
                checks.append({"dataset": dataset, "gtsam_error": c["gtsam_error"], "half_chi2": c["half_chi2"],
                               "relative_difference": c["gtsam_error"] / c["half_chi2"] - 1.0})
        for row in dataset_rows.values():
            # median over the repeats; a repeat that never got within the tolerance counts as infinitely slow
            times, without_init = row.pop("_tts"), row.pop("_tts_without_init")
            finite = [x for x in times if math.isfinite(x)]
            median = statistics.median(times) if times else math.inf
            row["tts_s"] = median if math.isfinite(median) else None
            row["tts_min_s"], row["tts_max_s"] = (min(finite), max(finite)) if finite else (None, None)
            median_without = statistics.median(without_init) if without_init else math.inf
            row["tts_without_init_s"] = median_without if math.isfinite(median_without) else None
        tts += tts_ratios(list(dataset_rows.values()))
    return {"periter": periter, "tts": tts, "conversion": checks, "scaling": scaling_rows(periter),
            "tolerance": tolerance}


def scaling_rows(periter: list[dict]) -> list[dict]:
    """Log-log slopes of ms/iteration over the synthetic graphs, per solver (needs two sizes)."""
    scaling = []
    synthetic = [r for r in periter if r["dataset"] in SYNTHETIC_SIZES and r.get("ms_per_iteration")]
    for solver in ("ours-chordal-gn", "ours-standard-gn", "g2o-gn", "gtsam-gn"):
        pts = sorted((SYNTHETIC_SIZES[r["dataset"]], r["ms_per_iteration"], r["dataset"]) for r in synthetic
                     if r["solver"] == solver)
        if len(pts) < 2:
            continue
        ours = {r["dataset"]: r for r in synthetic if r["solver"] == "ours-chordal-gn"}
        work = [ours.get(p[2], {}).get("edges", 0) * (ours.get(p[2], {}).get("fill_ratio") or 0) for p in pts]
        edges = [ours.get(p[2], {}).get("edges", 0) for p in pts]
        row = {"solver": solver, "from": pts[0][2], "to": pts[-1][2]}
        row["slope_vs_edges"] = _slope(edges, [p[1] for p in pts])
        row["slope_vs_edges_x_fill"] = _slope(work, [p[1] for p in pts])
        row["slope_vs_factor_flops"] = _slope([ours.get(p[2], {}).get("factor_mflop") or 0 for p in pts],
                                              [p[1] for p in pts])
        # what the slope vs edges x fill would be if everything at the large end but the factorisation
        # took no time: a lower bound that no speed-up of the per-edge work can get under
        largest = next((r for r in synthetic if r["solver"] == solver and r["dataset"] == pts[-1][2]), {})
        factorisation = largest.get("factorize_ms", largest.get("linear_solver_ms"))
        row["slope_bound_factorisation_only"] = (
            _slope([work[0], work[-1]], [pts[0][1], factorisation]) if factorisation else None)
        scaling.append(row)
    return scaling


def tts_ratios(rows: list[dict]) -> list[dict]:
    """Adds the time-to-solution ratios to one dataset's rows (keyed by solver and initial estimate)."""
    by_key = {(r["solver"], r["init"]): r for r in rows}
    for row in rows:
        lm_same_init = by_key.get(("gtsam-lm", row["init"]), {})
        row["x_gtsam-lm_same_init"] = _ratio(row.get("tts_s"), lm_same_init.get("tts_s"))
        if row["init"] != "file" and not row["solver"].startswith("gtsam"):
            # the same comparison from the moment the estimate exists: the initialisation left out of both
            row["x_gtsam-lm_same_init_without_init"] = _ratio(row.get("tts_without_init_s"),
                                                              lm_same_init.get("tts_without_init_s"))
        row["x_g2o-gn"] = _ratio(row.get("tts_s"), by_key.get(("g2o-gn", "file"), {}).get("tts_s"))
    return rows


def _slope(x: list[float], y: list[float]) -> float | None:
    if min(x, default=0) <= 0 or min(y, default=0) <= 0:
        return None
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def _fmt(value, spec: str = ".1f") -> str:
    if value is None:
        return "—"
    if isinstance(value, float) and not np.isfinite(value):
        return "—"
    return format(value, spec)


def render_markdown(header: dict, tables: dict) -> str:
    machine = header["machine"]
    lines = [
        "# pgo-chordal bench", "",
        f"Command: `{header['command']}` (started {header['started']})"
        + (f"; {header['rerendered']}" if header.get("rerendered") else "") + ".", "",
        f"Machine: nproc={machine['nproc']}; " + "; ".join(machine["lscpu"]) + f"; Python {machine['python']}; "
        f"load average at start {', '.join(f'{x:.2f}' for x in machine['load_average'])}.",
        "Versions: " + ", ".join(f"{k} {v}" for k, v in machine["versions"].items())
        + f"; our per-edge kernels: {machine.get('kernels', 'numpy')} (pgo_chordal/core/accel).",
        f"BLAS: `{json.dumps(header['blas'])}`.", "",
        "The machine is shared and noisy: compare the ratios within this run, not absolute times.", "",
        "## ms per GN iteration (median over repeats [min–max]); ratios to GTSAM GN and g2o GN", "",
        "| dataset | solver | ms/it [min–max] | × GTSAM GN | × g2o GN | lin+asm | factorise | solve | rest "
        "| peak RSS MiB (solver) | × mem GTSAM | × mem g2o | final chi2 |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in tables["periter"]:
        if r.get("ms_per_iteration") is None:
            lines.append(f"| {r['dataset']} | {r['solver']} | failed: {r.get('error')} |" + " |" * 10)
            continue
        lin = r.get("linearize_ms")
        lines.append(
            f"| {r['dataset']} | {r['solver']} | {_fmt(r['ms_per_iteration'])} [{_fmt(r['ms_min'])}–"
            f"{_fmt(r['ms_max'])}] | {_fmt(r.get('x_gtsam-gn'), '.2f')} | {_fmt(r.get('x_g2o-gn'), '.2f')} | "
            f"{_fmt(lin)} | {_fmt(r.get('factorize_ms', r.get('linear_solver_ms')))} | {_fmt(r.get('solve_ms'))} | "
            f"{_fmt(r.get('rest_ms'))} | {_fmt(r['peak_rss_mib'], '.0f')} ({_fmt(r['solver_rss_mib'], '.0f')}) | "
            f"{_fmt(r.get('mem_x_gtsam-gn'), '.2f')} | {_fmt(r.get('mem_x_g2o-gn'), '.2f')} | "
            f"{_fmt(r.get('final_chi2'), '.6e')} |")
    lines += ["", "Ours: lin+asm = residual Jacobians, J^T Omega J and the scatter into H; factorise = numeric "
              "factorisation of the default backend (MKL PARDISO; iteration 0 also does the symbolic one); "
              "rest = retraction and the chi2 evaluations. g2o: lin+asm = residuals + linearise + quadratic "
              "form (its batch statistics), factorise column = its whole linear solve. Memory: peak RSS of the "
              "worker process, in brackets its growth after loading the graph; the ratios use the growth.", ""]
    shares = [r for r in tables["periter"] if r["solver"].startswith("ours") and r.get("linearize_ms")]
    if shares:
        lines += ["Linearise+assemble share of our iteration: " + ", ".join(
            f"{r['dataset']} {r['solver'].removeprefix('ours-')} {100 * r['linearize_ms'] / r['ms_per_iteration']:.0f}%"
            for r in shares) + ".", ""]
    fills = [r for r in tables["periter"] if r["solver"] == "ours-chordal-gn" and r.get("fill_ratio")]
    if fills:
        lines += ["Graphs: " + ", ".join(
            f"{r['dataset']} {r['vertices']} vertices / {r['edges']} edges, fill nnz(L)/nnz(tril H) = "
            f"{r['fill_ratio']:.2f}" + (f", {r['factor_mflop']} Mflop a factorisation" if r.get("factor_mflop") else "")
            for r in fills) + ".", "",
            "The flops are PARDISO's own count for its ordering of H (the slope against them says how our "
            "iteration grows with the factorisation's work, which edges x fill does not measure).", ""]
    if tables["scaling"]:
        lines += ["## Scaling on the synthetic graphs (log-log slope of ms/iteration)", "",
                  "| solver | from | to | slope vs edges | slope vs edges × fill | slope vs factorisation flops | "
                  "bound: factorisation alone at the large end |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for r in tables["scaling"]:
            lines.append(f"| {r['solver']} | {r['from']} | {r['to']} | {_fmt(r['slope_vs_edges'], '.2f')} | "
                         f"{_fmt(r['slope_vs_edges_x_fill'], '.2f')} | {_fmt(r.get('slope_vs_factor_flops'), '.2f')} | "
                         f"{_fmt(r.get('slope_bound_factorisation_only'), '.2f')} |")
        lines += ["", "The bound is the slope vs edges × fill between the whole iteration at the small end and the "
                  "factorisation alone at the large end: the slope if everything else at the large end took no "
                  "time (g2o: its whole linear solve).", ""]
    if tables["tts"]:
        lines += [f"## Time to solution (standard chi2 within {100 * tables['tolerance']:g}% of the best any solver "
                  "reached)", "",
                  "| dataset | solver | initial estimate | TTS s median [min–max] | × GTSAM LM (same init) | "
                  "× GTSAM LM after the init | × g2o GN | iterations to solution / run | init s | final chi2 | "
                  "best chi2 |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for r in tables["tts"]:
            if r.get("error"):
                lines.append(f"| {r['dataset']} | {r['solver']} | {r['init']} | failed: {r['error']} |" + " |" * 7)
                continue
            spread = (f" [{_fmt(r.get('tts_min_s'), '.3f')}–{_fmt(r.get('tts_max_s'), '.3f')}]"
                      if r.get("repeats", 1) > 1 and r.get("tts_min_s") is not None else "")
            lines.append(
                f"| {r['dataset']} | {r['solver']} | {r['init']} | {_fmt(r.get('tts_s'), '.3f')}{spread} | "
                f"{_fmt(r.get('x_gtsam-lm_same_init'), '.2f')} | "
                f"{_fmt(r.get('x_gtsam-lm_same_init_without_init'), '.2f')} | {_fmt(r.get('x_g2o-gn'), '.2f')} | "
                f"{_fmt(r.get('iterations_to_solution'), 'd')} / {_fmt(r.get('iterations_run'), 'd')} | "
                f"{_fmt(r.get('init_s'), '.3f')} | {_fmt(r.get('final_chi2'), '.6e')} | "
                f"{_fmt(r['best_chi2'], '.6e')} |")
        lines += ["", "— in the TTS column: never within the tolerance in the iterations run (the median counts such a "
                  "repeat as infinitely slow). Runs from the chordal initialisation (ours and GTSAM LM) include "
                  "the initialisation's time ('init s', computed in each worker); the column 'after the init' "
                  "leaves it out of both. Repeats go round-robin over the solvers, each in a fresh process.", ""]
    if tables["conversion"]:
        lines += ["## GTSAM information conversion check (error at our standard optimum vs 0.5 chi2)", "",
                  "| dataset | GTSAM error | 0.5 chi2 (ours) | relative difference |", "| --- | --- | --- | --- |"]
        for r in tables["conversion"]:
            lines.append(f"| {r['dataset']} | {r['gtsam_error']:.6e} | {r['half_chi2']:.6e} | "
                         f"{r['relative_difference']:.2e} |")
        lines.append("")
    return "\n".join(lines)


def write_csv(path: Path, tables: dict) -> None:
    rows = [{"table": "per_iteration", **r} for r in tables["periter"]]
    rows += [{"table": "time_to_solution", **r} for r in tables["tts"]]
    rows += [{"table": "conversion_check", **r} for r in tables["conversion"]]
    rows += [{"table": "scaling", **r} for r in tables["scaling"]]
    fields = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
