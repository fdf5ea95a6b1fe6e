"""The accuracy-against-cost report of a study: each configuration's error on each metric
against its reference (mean over seeds, with a 95 % confidence interval), its cost, the Pareto
front of error against wall time, the cheapest settings within 1, 5 and 10 %, and why each other
setting is worse (unstable, slow, inaccurate). Writes ``report.md``, ``summary.json`` and PNG
plots (matplotlib, optional: without it the report says so and still writes the tables).
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

from .cases import REFERENCE, SWEEP
from .distribute import SPEC_FILE, load_records

TOLERANCES = (0.01, 0.05, 0.10)
NOT_COMPARED = ("particles_mean",)
ENERGY_BALANCE = "energy_balance"
"""Not a difference from the reference: the run's own energy-balance residual (a fraction)."""

# two-sided 95 % quantiles of Student's t for 1 ... 30 degrees of freedom (standard tables)
_T95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def t95(df: float) -> float:
    """Two-sided 95 % Student-t quantile (interpolated in the table; 1.96 beyond 30)."""
    if not df >= 1.0:
        return math.nan
    if df >= 30.0:
        return 1.96 + (_T95[-1] - 1.96) * 30.0 / df
    return float(np.interp(df, np.arange(1, 31), _T95))


def relative_difference(values, reference) -> tuple[float, float]:
    """(mean(values) - mean(reference)) / |mean(reference)| and the half-width of its 95 %
    confidence interval.

    ``values`` and ``reference`` are lists (independent samples: Welch's interval) or dicts
    {seed: value}. Dicts with two or more seeds in common are compared seed by seed (paired:
    the runs of one seed share their factory's random numbers, which removes the seed-to-seed
    spread of what was fed from the comparison); otherwise as independent samples. NaN half-width
    with fewer than two samples on a side.
    """
    if isinstance(values, dict) and isinstance(reference, dict):
        common = sorted(s for s in values if s in reference and _finite(values[s]) and _finite(reference[s]))
        if len(common) >= 2:
            d = np.asarray([values[s] - reference[s] for s in common], dtype=np.float64)
            mb = float(np.mean([reference[s] for s in common]))
            if mb == 0.0:
                return (0.0 if not d.any() else math.inf), math.nan
            half = t95(len(common) - 1) * float(d.std(ddof=1)) / math.sqrt(len(common))
            return float(d.mean()) / abs(mb), half / abs(mb)
        values, reference = list(values.values()), list(reference.values())
    a = np.asarray([v for v in values if _finite(v)], dtype=np.float64)
    b = np.asarray([v for v in reference if _finite(v)], dtype=np.float64)
    if a.size == 0 or b.size == 0:
        return math.nan, math.nan
    ma, mb = float(a.mean()), float(b.mean())
    if mb == 0.0:
        return (0.0 if ma == 0.0 else math.inf), math.nan
    error = (ma - mb) / abs(mb)
    if a.size < 2 or b.size < 2:
        return error, math.nan
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    se = math.sqrt(va + vb)
    if se == 0.0:
        return error, 0.0
    df = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1))
    return error, t95(max(df, 1.0)) * se / abs(mb)


def _finite(value) -> bool:
    return value is not None and isinstance(value, (int, float)) and math.isfinite(value)


def pareto_front(costs, errors) -> list[int]:
    """Indices of the points that no other point beats on both cost and error (ties kept once,
    the cheaper first), in order of cost."""
    points = [(c, e, i) for i, (c, e) in enumerate(zip(costs, errors)) if math.isfinite(c) and math.isfinite(e)]
    points.sort()
    front, best = [], math.inf
    for cost, error, index in points:
        if error < best:
            front.append(index)
            best = error
    return front


def _settings_key(settings: dict) -> str:
    return json.dumps(sorted(settings.items()))


class Configuration:
    """The runs of one setting (every seed), with their mean cost and metrics."""

    def __init__(self, settings: dict, role: str):
        self.settings = settings
        self.role = role
        self.records: list[dict] = []

    @property
    def ok(self) -> list[dict]:
        return [r for r in self.records if r["status"] == "ok"]

    @property
    def stable(self) -> bool:
        return bool(self.records) and len(self.ok) == len(self.records)

    def values(self, metric: str) -> dict[int, float]:
        """{seed: value} over the runs that finished."""
        return {r["case"]["seed"]: r["metrics"].get(metric, math.nan) for r in self.ok}

    @property
    def wall(self) -> float:
        """Mean wall time of the steps [s] over the seeds that finished."""
        walls = [r["step_wall_s"] for r in self.ok]
        return float(np.mean(walls)) if walls else math.nan

    @property
    def particle_steps_per_s(self) -> float:
        rates = [r["particle_steps_per_s"] for r in self.ok]
        return float(np.mean(rates)) if rates else math.nan

    @property
    def steps_per_contact(self) -> float:
        values = [r.get("steps_per_contact", math.nan) for r in self.records]
        return float(np.min(values)) if values else math.nan

    @property
    def residual(self) -> float:
        values = [r.get("energy_residual_percent", math.nan) for r in self.ok]
        return float(np.max(values)) if values else math.nan


def build_report(out: str) -> dict:
    """Compare every sweep configuration in ``out`` with its reference; returns the summary."""
    spec_path = os.path.join(out, SPEC_FILE)
    if not os.path.isfile(spec_path):
        raise ValueError(f"{out} holds no study ({SPEC_FILE} missing): run the sweep first")
    with open(spec_path) as f:
        spec = json.load(f)
    records = load_records(out)
    if not records:
        raise ValueError(f"no finished runs in {out}")
    axes, reference = spec["axes"], spec["reference"]
    fixed = spec.get("fixed", {})
    configs: dict[str, Configuration] = {}
    for record in records:
        params = {k: v for k, v in record["case"]["parameters"].items() if k not in fixed}
        role = record["case"].get("role", SWEEP)
        key = (role, _settings_key(params))
        configs.setdefault(key, Configuration(params, role)).records.append(record)
    sweep = [c for (role, _), c in configs.items() if role == SWEEP]
    order = {name: {json.dumps(v): k for k, v in enumerate(values)} for name, values in axes.items()}
    sweep.sort(key=lambda c: [order[n].get(json.dumps(c.settings.get(n)), 0) for n in axes])
    metrics = sorted({m for r in records for m in r.get("metrics", {}) if m not in NOT_COMPARED}) + [ENERGY_BALANCE]
    rows = []
    for config in sweep:
        ref_settings = {**config.settings, **reference}
        ref = configs.get((REFERENCE, _settings_key(ref_settings)))
        errors = {}
        for metric in metrics:
            if ref is None or not ref.ok or not config.ok:
                errors[metric] = (math.nan, math.nan)
            else:
                errors[metric] = relative_difference(config.values(metric), ref.values(metric))
        # the energy balance is judged on its own: the worst residual of the seeds, as a fraction
        errors[ENERGY_BALANCE] = ((config.residual / 100.0, 0.0) if config.ok and math.isfinite(config.residual)
                                  else (math.nan, math.nan))
        rows.append({
            "group": _label({k: v for k, v in config.settings.items() if k not in reference}) or "all",
            "settings": config.settings, "stable": config.stable, "runs": len(config.records),
            "finished": len(config.ok), "wall_s": config.wall, "particle_steps_per_s": config.particle_steps_per_s,
            "reference_wall_s": ref.wall if ref is not None else math.nan,
            "energy_residual_percent": config.residual, "errors": errors,
            "steps_per_contact": config.steps_per_contact,
            "messages": sorted({r["message"].split(". ")[0] for r in config.records if r["status"] != "ok"}),
            "devices": sorted({r.get("device", "?") for r in config.records}),
        })
    references = [c for (role, _), c in configs.items() if role == REFERENCE]
    noise = {}
    for ref in references:
        label = _label({k: v for k, v in ref.settings.items() if k not in reference}) or "all"
        noise[label] = {}
        for metric in metrics:
            values = np.asarray([v for v in ref.values(metric).values() if _finite(v)])
            noise[label][metric] = math.nan if metric == ENERGY_BALANCE else (float(values.std(ddof=1) / math.sqrt(values.size) / abs(values.mean()))
                                    if values.size >= 2 and values.mean() != 0 else math.nan)
    summary = {"spec": spec, "metrics": metrics, "rows": rows, "reference_noise": noise,
               "references": [{"settings": r.settings, "wall_s": r.wall, "finished": len(r.ok), "runs": len(r.records),
                               "particle_steps_per_s": r.particle_steps_per_s, "energy_residual_percent": r.residual}
                              for r in references]}
    _classify(summary)
    return summary


def _label(settings: dict) -> str:
    short = {"rayleigh_fraction": "dt", "feed_rate": "feed", "grid_cell": "grid", "contact_model": ""}
    parts = []
    for key, value in settings.items():
        name = short.get(key, key)
        if key == "rayleigh_fraction":
            parts.append(f"dt {100 * value:g}%")
        elif key == "contact_model":
            parts.append({"hertz_mindlin": "Hertz", "linear": "linear"}.get(value, str(value)))
        else:
            parts.append(f"{name} {value:g}" if isinstance(value, (int, float)) else f"{name} {value}")
    return ", ".join(parts)


def _resolved(rows: list[dict], members: list[int], metrics: list[str], tol: float) -> list[str]:
    """Metrics whose median confidence half-width over ``members`` is within ``tol``: the seeds
    resolve an error of ``tol`` on them. (Noisier metrics are reported, but decide nothing.)"""
    out = []
    for metric in metrics:
        halves = [rows[k]["errors"][metric][1] for k in members if rows[k]["stable"]]
        halves = [h for h in halves if math.isfinite(h)]
        if halves and float(np.median(halves)) <= tol:
            out.append(metric)
    return out


def _worst(row: dict, metrics: list[str]) -> tuple[float, str | None]:
    finite = {m: abs(row["errors"][m][0]) for m in metrics if math.isfinite(row["errors"][m][0])}
    if not finite:
        return math.nan, None
    metric = max(finite, key=finite.get)
    return finite[metric], metric


def _classify(summary: dict):
    """Per group (the axes the reference keeps, e.g. each feed rate): the metrics the seeds
    resolve, the Pareto fronts, the cheapest settings within each tolerance, and why each other
    setting is worse."""
    rows, metrics = summary["rows"], summary["metrics"]
    groups: dict[str, list[int]] = {}
    for k, row in enumerate(rows):
        groups.setdefault(row["group"], []).append(k)
    summary["groups"] = {}
    loosest = TOLERANCES[-1]
    for label, members in groups.items():
        resolved = {f"{100 * tol:g}%": _resolved(rows, members, metrics, tol) for tol in TOLERANCES}
        deciding = resolved[f"{100 * loosest:g}%"]
        for k in members:
            rows[k]["worst_error"], rows[k]["worst_metric"] = _worst(rows[k], deciding)
        usable = [k for k in members if rows[k]["stable"]]
        costs = [rows[k]["wall_s"] for k in usable]
        front = [usable[j] for j in pareto_front(costs, [rows[k]["worst_error"] for k in usable])]
        fronts = {m: [usable[j] for j in pareto_front(costs, [abs(rows[k]["errors"][m][0]) for k in usable])]
                  for m in metrics}
        cheapest = {}
        for tol in TOLERANCES:
            name = f"{100 * tol:g}%"
            entry = {"overall": _cheapest(rows, usable, lambda r: r["worst_error"], tol)}
            for metric in metrics:
                entry[metric] = _cheapest(rows, usable, lambda r, m=metric: abs(r["errors"][m][0]), tol)
            cheapest[name] = entry
        summary["groups"][label] = {"rows": members, "resolved": resolved, "deciding": deciding, "pareto_overall": front,
                                    "pareto": fronts, "cheapest": cheapest}
        for k in members:
            row = rows[k]
            if not row["stable"]:
                failed = row["runs"] - row["finished"]
                row["verdict"] = f"unstable in {failed} of {row['runs']} runs" + (
                    f": {row['messages'][0][:160]}" if row["messages"] else "")
            elif not math.isfinite(row["worst_error"]):
                row["verdict"] = "no resolved metric to compare with the reference"
            elif row["worst_error"] > loosest:
                row["verdict"] = f"inaccurate: {row['worst_metric']} is off by {100 * row['worst_error']:.1f} %" + (
                    " (on the Pareto front only for being cheap)" if k in front else "")
            elif k in front:
                row["verdict"] = "on the Pareto front (no setting is both cheaper and more accurate)"
            else:
                better = [j for j in usable if j != k and rows[j]["wall_s"] <= row["wall_s"]
                          and rows[j]["worst_error"] <= row["worst_error"]]
                j = min(better, key=lambda j: rows[j]["wall_s"]) if better else None
                row["verdict"] = ("dominated" if j is None else
                                  f"slow: {_label(_choice(rows[j]['settings'], summary['spec']))} is as accurate "
                                  f"({100 * rows[j]['worst_error']:.1f} %) in {rows[j]['wall_s'] / row['wall_s']:.2f}x the time")


def _cheapest(rows, usable, error_of, tol):
    within = [k for k in usable if math.isfinite(error_of(rows[k])) and error_of(rows[k]) <= tol]
    return min(within, key=lambda k: rows[k]["wall_s"]) if within else None


def _fmt_error(error: float, half: float) -> str:
    if not math.isfinite(error):
        return "n/a"
    text = f"{100 * error:+.1f}"
    if math.isfinite(half):
        text += f" ± {100 * half:.1f}"
    return text


METRIC_TITLES = {
    "pp_normal_force_mean": "p-p normal force, mean", "pp_normal_force_p95": "p-p normal force, 95th pct",
    "pp_tangential_force_mean": "p-p tangential force, mean", "pp_tangential_force_p95": "p-p tangential force, 95th pct",
    "pg_normal_force_mean": "p-geometry normal force, mean", "pg_normal_force_p95": "p-geometry normal force, 95th pct",
    "pg_tangential_force_mean": "p-geometry tangential force, mean",
    "pg_tangential_force_p95": "p-geometry tangential force, 95th pct",
    "kinetic_energy": "kinetic energy", "potential_energy": "potential energy", "peak_overlap": "peak overlap / R",
    ENERGY_BALANCE: "energy-balance residual",
}


def _short(metric: str) -> str:
    return METRIC_TITLES.get(metric, metric)


def write_report(out: str, *, title: str | None = None, plots: bool = True) -> str:
    """Write ``report.md``, ``summary.json`` and (with matplotlib) ``plots/*.png``; return the
    path of the report."""
    summary = build_report(out)
    rows, metrics, spec = summary["rows"], summary["metrics"], summary["spec"]
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1, default=float)
    images = _plots(out, summary) if plots else []
    names = list(spec["axes"])
    devices = sorted({d for r in rows for d in r["devices"]})
    lines = [f"# {title or 'Accuracy against cost'}", ""]
    lines += [f"Scene `{os.path.basename(spec['scene'])}`; {len(rows)} configurations x {len(spec['seeds'])} seeds "
              f"({', '.join(map(str, spec['seeds']))}); {spec['duration']:g} s simulated per run, statistics over "
              f"{spec['window'][0]:g}–{spec['window'][1]:g} s, sampled every {spec['sample_interval']:g} s. "
              f"Device: {', '.join(devices)}.", ""]
    ref_text = ", ".join(f"{k} = {v}" for k, v in spec["reference"].items())
    lines += [f"Reference: {ref_text}, one for each value of the other axes (a *group*). An error is (mean over "
              f"seeds − reference mean) / |reference mean|; after ± the half-width of its 95 % confidence interval "
              f"(paired by seed: a run and its reference share the factory's random numbers; Student t). A metric "
              f"*decides* when the seeds resolve it to 10 % (median half-width in the group within 10 %); noisier "
              f"metrics are listed but decide nothing. The worst error is the largest |error| over the deciding "
              f"metrics; 'within 1 %' is then a point estimate for those deciding metrics whose interval is wider "
              f"than 1 % (listed). Cost: wall time of the steps of one run (mean over seeds). Steps per "
              f"contact: the duration of an impact at the scene's expected impact speed over dt (the engine warns "
              f"below 10).", ""]
    if spec.get("fixed"):
        lines += ["Fixed scene parameters: " + ", ".join(f"{k} = {v}" for k, v in spec["fixed"].items()) + ".", ""]
    lines += ["## Cheapest settings within a tolerance", ""]
    lines += ["| group | tolerance | cheapest within it on every deciding metric | wall s | speed-up vs reference | "
              "deciding metrics the seeds do not resolve at this tolerance |", "|---|---|---|---:|---:|---|"]
    for label, group in summary["groups"].items():
        for tol, entry in group["cheapest"].items():
            k = entry["overall"]
            noisy = [_short(m) for m in group["deciding"] if m not in group["resolved"][tol]]
            noisy_text = ", ".join(noisy) if noisy else "none"
            if k is None:
                lines.append(f"| {label} | {tol} | none | | | {noisy_text} |")
            else:
                r = rows[k]
                lines.append(f"| {label} | {tol} | {_label(_choice(r['settings'], spec))} | {r['wall_s']:.2f} | "
                             f"{r['reference_wall_s'] / r['wall_s']:.1f}x | {noisy_text} |")
    lines += ["", "Per metric, the cheapest setting within 1 % / 5 % / 10 % (whatever the noise):", ""]
    lines += ["| metric | " + " | ".join(f"{g}: {t}" for g in summary["groups"] for t in ("1 %", "5 %", "10 %")) + " |",
              "|---|" + "---|" * (3 * len(summary["groups"]))]
    for metric in metrics:
        cells = []
        for group in summary["groups"].values():
            for tol in group["cheapest"]:
                k = group["cheapest"][tol][metric]
                cells.append("none" if k is None else _label(_choice(rows[k]["settings"], spec)))
        lines.append(f"| {_short(metric)} | " + " | ".join(cells) + " |")
    lines += ["", "## Every configuration", ""]
    head = ("| " + " | ".join(names) + " | steps per contact | wall s | p-steps/s | worst error % | "
            "energy residual % | verdict |")
    lines += [head, "|" + "---|" * len(names) + "---:|---:|---:|---:|---:|---|"]
    for r in rows:
        worst = "n/a" if not math.isfinite(r["worst_error"]) else f"{100 * r['worst_error']:.1f} ({_short(r['worst_metric'])})"
        lines.append("| " + " | ".join(str(r["settings"].get(n)) for n in names)
                     + f" | {r['steps_per_contact']:.1f} | {r['wall_s']:.2f} | {r['particle_steps_per_s']:.3g} | {worst} | "
                     f"{r['energy_residual_percent']:.2f} | {r['verdict']} |")
    lines += ["", "## Errors per metric [%]", ""]
    lines += ["| setting | " + " | ".join(_short(m) for m in metrics) + " |", "|---|" + "---:|" * len(metrics)]
    for r in rows:
        lines.append(f"| {_label(r['settings'])} | " + " | ".join(_fmt_error(*r["errors"][m]) for m in metrics) + " |")
    lines += ["", "## References", "", "Seed-to-seed noise: the standard error of the reference mean over the seeds, "
              "as a fraction of it [%].", ""]
    lines += ["| reference | runs | wall s | p-steps/s | energy residual % | " + " | ".join(
        _short(m) for m in metrics) + " |", "|---|---:|---:|---:|---:|" + "---:|" * len(metrics)]
    for ref in summary["references"]:
        label = _label({k: v for k, v in ref["settings"].items() if k not in spec["reference"]}) or "all"
        noise = summary["reference_noise"].get(label, {})
        lines.append(f"| {label} | {ref['finished']}/{ref['runs']} | {ref['wall_s']:.2f} | "
                     f"{ref['particle_steps_per_s']:.3g} | {ref['energy_residual_percent']:.2f} | "
                     + " | ".join("n/a" if not math.isfinite(noise.get(m, math.nan)) else f"{100 * noise[m]:.1f}"
                                  for m in metrics) + " |")
    if images:
        lines += ["", "## Plots", "", "|error| against wall time, one panel per group; the line joins the Pareto front.", ""]
        lines += [f"![{os.path.basename(p)}](plots/{os.path.basename(p)})" for p in images]
    elif plots:
        lines += ["", "(No plots: matplotlib is not installed; `pip install matplotlib`.)"]
    path = os.path.join(out, "report.md")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return path


def _choice(settings: dict, spec: dict) -> dict:
    """The settings a user chooses (the axes the reference replaces), without the group's."""
    return {k: v for k, v in settings.items() if k in spec["reference"]} or settings


def _plots(out: str, summary: dict) -> list[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    rows, metrics, spec = summary["rows"], summary["metrics"], summary["spec"]
    folder = os.path.join(out, "plots")
    os.makedirs(folder, exist_ok=True)
    names = list(spec["axes"])
    colour_axis = "rayleigh_fraction" if "rayleigh_fraction" in names else names[0]
    marker_axis = "contact_model" if "contact_model" in names else (names[-1] if len(names) > 1 else None)
    colour_values = spec["axes"][colour_axis]
    marker_values = spec["axes"][marker_axis] if marker_axis else [None]
    markers = "os^Dv<>P*X"
    cmap = plt.get_cmap("viridis")
    groups = summary["groups"]
    panels = [("overall", "worst error over the deciding metrics", "pareto_overall", lambda r: r["worst_error"])]
    panels += [(m, _short(m), m, lambda r, m=m: abs(r["errors"][m][0])) for m in metrics]
    floor = 1e-3  # errors below 0.1 % are drawn at 0.1 %
    paths = []
    for name, title, front_key, error_of in panels:
        fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups) + 1.2, 4.0), sharey=True, squeeze=False)
        for ax, (label, group) in zip(axes[0], groups.items()):
            for k in group["rows"]:
                r = rows[k]
                if not r["stable"] or not math.isfinite(error_of(r)):
                    continue
                c = colour_values.index(r["settings"][colour_axis]) / max(1, len(colour_values) - 1)
                mk = markers[marker_values.index(r["settings"].get(marker_axis)) % len(markers)] if marker_axis else "o"
                ax.scatter(r["wall_s"], 100 * max(error_of(r), floor), color=cmap(c), marker=mk, s=28,
                           edgecolors="k", linewidths=0.3)
            front = group["pareto_overall"] if front_key == "pareto_overall" else group["pareto"][front_key]
            if front:
                ax.step([rows[k]["wall_s"] for k in front], [100 * max(error_of(rows[k]), floor) for k in front],
                        where="post", color="k", lw=1.0, label="Pareto front")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("wall time of the steps per run [s]")
            ax.set_title(f"{label}", fontsize=9)
            ax.grid(True, which="both", alpha=0.3)
        axes[0][0].set_ylabel("|error| against the reference [%]")
        for value in colour_values:
            axes[0][-1].scatter([], [], color=cmap(colour_values.index(value) / max(1, len(colour_values) - 1)),
                                marker="o", label=f"{colour_axis} {value}")
        if marker_axis:
            for k, value in enumerate(marker_values):
                axes[0][-1].scatter([], [], color="grey", marker=markers[k % len(markers)], label=f"{value}")
        axes[0][-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
        fig.suptitle(title, fontsize=10)
        fig.tight_layout()
        path = os.path.join(folder, f"{name}.png")
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths
