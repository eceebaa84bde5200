"""How a robustness sweep is shown: its text table, its figures (distributions, and the map of
where each network loses to the LQR over the parameter space) and ``sweep.html`` embedding them.
Each function takes a ``cosim.sweep.SweepResult`` (or its summary); matplotlib is loaded inside
the plotting functions (Figure API on an Agg canvas, no pyplot).
"""

from __future__ import annotations

import io
import math
import os
from pathlib import Path

import numpy as np

from cosim.artifacts import atomic_path, write_atomic
from cosim.metrics import band_label

__all__ = ["format_sweep", "plot_sweep", "plot_sweep_map", "sweep_png", "sweep_map_png",
           "write_sweep_report"]


def _colors(result) -> dict[str, str]:
    # the LQR keeps C1 whatever the number of networks
    return {**{lb: f"C{i + (i > 0)}" for i, lb in enumerate(result.networks)}, "lqr": "C1"}


def _png(fig, dpi: int) -> bytes:
    buffer = io.BytesIO()
    # zlib level 1: a tenth of the map's time less than the default 6, and no larger here
    # (10 000 dots compress badly at any level)
    fig.savefig(buffer, dpi=dpi, format="png", pil_kwargs={"compress_level": 1})
    return buffer.getvalue()


def plot_sweep(result, path: str | os.PathLike) -> Path:
    """``sweep_png`` written atomically to ``path``."""
    return write_atomic(path, sweep_png(result))


def plot_sweep_map(result, path: str | os.PathLike, band: float | None = None) -> Path:
    """``sweep_map_png`` written atomically to ``path``."""
    return write_atomic(path, sweep_map_png(result, band))


def sweep_png(result) -> bytes:
    """Histograms and CDFs of the settling times of each network and the LQR, the overshoot
    histogram and each network's settling against the LQR's: PNG bytes (matplotlib Agg)."""
    from matplotlib.figure import Figure

    labels, colors = tuple(result.metrics), _colors(result)
    # fixed margins rather than a layout engine: "tight" measured every tick label again and
    # took a third of the figure's time on a 10 000-variation sweep
    fig = Figure(figsize=(10, 7))
    axes = fig.subplots(2, 2, gridspec_kw=dict(left=0.075, right=0.985, bottom=0.075, top=0.93,
                                               wspace=0.22, hspace=0.28))
    band = result.bands[0]
    finite_all = np.concatenate([s[np.isfinite(s)] for s in
                                 (result.settling(lb, band) for lb in labels)] or [np.zeros(0)])
    bins = np.linspace(0.0, finite_all.max() if finite_all.size else 1.0, 41)
    # overshoot is relative to |y0|: a variation starting next to zero can have an enormous one,
    # so the axis stops at the 99th percentile
    o_all = 100.0 * np.concatenate([result.values(lb, "overshoot") for lb in labels])
    o_all = o_all[np.isfinite(o_all)]
    o_top = float(np.quantile(o_all, 0.99)) if o_all.size and np.quantile(o_all, 0.99) > 0 else 1.0
    for label in labels:
        s = result.settling(label, band)
        s = s[~np.isnan(s)]
        unsettled = np.mean(~np.isfinite(s)) if s.size else 0.0
        # "stepfilled": one patch per histogram, not one per bar
        axes[0, 0].hist(s[np.isfinite(s)], bins=bins, alpha=0.55, color=colors[label],
                        histtype="stepfilled", label=f"{label} ({100 * unsettled:.1f} % unsettled)")
        for b, style in zip(result.bands, ("-", "--", ":")):
            sb = np.sort(result.settling(label, b))
            sb = sb[~np.isnan(sb)]
            if sb.size:
                cdf = np.arange(1, sb.size + 1) / sb.size
                keep = np.isfinite(sb)
                axes[0, 1].step(sb[keep], cdf[keep], where="post", ls=style, color=colors[label],
                                label=f"{label}, {band_label(b)}")
        o = 100.0 * result.values(label, "overshoot")
        o = o[np.isfinite(o)]
        beyond = int(np.sum(o > o_top))
        axes[1, 0].hist(np.minimum(o, o_top), bins=40, range=(0.0, o_top), alpha=0.55,
                        color=colors[label], histtype="stepfilled",
                        label=f"{label} ({beyond} beyond, in the last bin)" if beyond else label)
    axes[0, 0].set_xlabel(f"settling time {band_label(band)} (s)")
    axes[0, 0].set_ylabel("variations")
    axes[0, 0].legend()
    axes[0, 1].set_xlabel("settling time (s)")
    axes[0, 1].set_ylabel("share settled")
    axes[0, 1].set_ylim(0.0, 1.02)
    axes[0, 1].legend(fontsize="small")
    axes[1, 0].set_xlabel("overshoot (% of the initial deviation)")
    axes[1, 0].set_ylabel("variations")
    axes[1, 0].legend()
    sl, top = result.settling("lqr", band), 0.0
    for label in result.networks:
        sn = result.settling(label, band)
        ok = np.isfinite(sn) & np.isfinite(sl)
        axes[1, 1].scatter(sl[ok], sn[ok], s=4, alpha=0.5, color=colors[label], label=label)
        top = max(top, float(max(sl[ok].max(), sn[ok].max()))) if ok.any() else top
    if top > 0:
        axes[1, 1].plot([0, top], [0, top], "k", lw=0.7)
    axes[1, 1].set_xlabel(f"LQR settling {band_label(band)} (s)")
    axes[1, 1].set_ylabel(f"network settling {band_label(band)} (s)")
    axes[1, 1].legend(fontsize="small")
    fig.suptitle(f"{result.x0.shape[0]} variations of {', '.join(result.parameter_names) or 'the initial state'}")
    return _png(fig, dpi=100)


def sweep_map_png(result, band: float | None = None) -> bytes:
    """Where each network loses: one row per network, one panel per pair of varied parameters
    (or the ratio against the one parameter), every variation a dot coloured by its settling
    ratio network / LQR in ``band`` (default the first; log scale centred on 1: blue where the
    network is faster, red where slower), the network's unsettled runs as black crosses and its
    worst variations of the summary (``losses``) circled: PNG bytes (matplotlib Agg)."""
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure

    band = result.bands[0] if band is None else band
    names, p = result.parameter_names, result.parameters
    pairs = [(i, j) for i in range(len(names)) for j in range(i + 1, len(names))] or [(0, None)]
    rows = result.networks
    # fixed margins and a column of colour bars rather than the constrained layout, which
    # measured every tick label again and took half of the figure's time
    width, height = 3.2 * len(pairs) + 1.5, 3.0 * len(rows)
    fig = Figure(figsize=(width, height))
    grid = fig.add_gridspec(len(rows), len(pairs) + 1, width_ratios=[1.0] * len(pairs) + [0.06],
                            left=0.6 / width, right=1.0 - 0.95 / width, bottom=0.5 / height,
                            top=1.0 - 0.3 / height, wspace=0.32, hspace=0.45)
    axes = np.array([[fig.add_subplot(grid[r, c]) for c in range(len(pairs))]
                     for r in range(len(rows))])
    norm = LogNorm(vmin=0.5, vmax=2.0)
    size = float(np.clip(3000.0 / max(len(p), 1), 3.0, 12.0))  # dots visible, not a blot
    for r, label in enumerate(rows):
        ratio = result.ratio(label, band)
        finite = np.isfinite(ratio) & (ratio > 0)
        unsettled = np.isinf(ratio)
        worst = [w["row"] for w in result.summary.get("losses", {}).get(label, {})
                 .get(band_label(band), {}).get("worst", [])] if result.summary else []
        for c, (i, j) in enumerate(pairs):
            ax = axes[r, c]
            yv = p[:, j] if j is not None else np.where(finite, ratio, np.nan)
            sc = ax.scatter(p[finite, i], yv[finite],
                            c=np.clip(ratio[finite], norm.vmin, norm.vmax), cmap="RdBu_r",
                            norm=norm, s=size, linewidths=0)
            if j is not None:
                ax.scatter(p[unsettled, i], p[unsettled, j], marker="x", color="k", s=14,
                           label="network unsettled")
                ax.scatter(p[worst, i], p[worst, j], facecolors="none", edgecolors="k", s=40,
                           label=f"{len(worst)} worst")
                ax.set_ylabel(names[j])
            else:
                ax.axhline(1.0, color="k", lw=0.7)
                ax.set_ylabel("settling ratio network / LQR")
            ax.set_xlabel(names[i])
            if c == 0:
                share = np.mean(ratio[~np.isnan(ratio)] > 1.0) if np.any(~np.isnan(ratio)) else 0
                ax.set_title(f"{label}: slower in {100 * share:.1f} %", fontsize="small", loc="left")
                if j is not None:
                    ax.legend(fontsize="x-small", loc="upper right")
        bar = fig.colorbar(sc, cax=fig.add_subplot(grid[r, len(pairs)]),
                           label=f"settling ratio {band_label(band)} (network / LQR)")
        bar.set_ticks([0.5, 0.7, 1.0, 1.4, 2.0], labels=["<= 0.5", "0.7", "1", "1.4", ">= 2"])
        bar.minorticks_off()
    return _png(fig, dpi=90)


def write_sweep_report(result, path: str | os.PathLike, figures) -> Path:
    """``sweep.html``: the summary table (``format_sweep``) and the ``figures`` ((PNG path,
    caption) each), embedded, so the page reads offline; written atomically."""
    import base64
    import html

    parts = [f"<h1>Sweep: {result.x0.shape[0]} variations of "
             f"{html.escape(', '.join(result.parameter_names) or 'the initial state')}</h1>",
             f"<pre>{html.escape(format_sweep(result.summary))}</pre>"]
    for fig_path, caption in figures:
        data = base64.b64encode(Path(fig_path).read_bytes()).decode("ascii")
        parts.append(f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,'
                     f'{data}"><figcaption>{html.escape(caption)}</figcaption></figure>')
    text = ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>cosim sweep</title></head>"
            "<body>" + "\n".join(parts) + "</body></html>\n")
    path = Path(path)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
    return path


def _contrast(part: dict) -> float:
    """How much the share slower differs between the parts of one parameter's interval."""
    shares = [v for v in part["share_slower"] if not math.isnan(v)]
    return max(shares) - min(shares) if shares else -1.0


def format_sweep(summary: dict) -> str:
    """The summary of a sweep as a text table: settling per band (median, 95th percentile, worst
    settled, share unsettled) of each network and the LQR, the share where each network is
    faster, and where it loses (per band the part of a parameter's interval where it is slower
    most often, and its worst variation)."""
    def fmt(v: float) -> str:
        return "inf" if v == math.inf else ("-" if v is None or math.isnan(v) else f"{v:.3g}")

    networks = summary.get("networks", ["network"])
    width = max(8, *(len(n) + 1 for n in networks))
    lines = [f"{summary['n_variations']} variations, {summary['failed_tasks']} failed tasks, "
             f"{summary['failed_runs']} failed runs",
             f"{'':{width}}{'band':>5} {'median':>8} {'p95':>8} {'worst':>8} {'unsettled':>10}"]
    for label in (*networks, "lqr"):
        for band, d in summary[label].items():
            if "share_unsettled" in d:
                lines.append(f"{label:{width}}{band:>5} {fmt(d['median']):>8} {fmt(d['p95']):>8} "
                             f"{fmt(d['worst_settled']):>8} {100 * d['share_unsettled']:>9.1f}%")
    comparisons = summary.get("comparisons", {networks[0]: summary["comparison"]})
    for label, bands in comparisons.items():
        for band, c in bands.items():
            lines.append(f"{label} settles faster than the LQR ({band}): "
                         f"{100 * c['share_network_faster']:.1f} % of {c['n']}")
    for label, bands in summary.get("losses", {}).items():
        for band, loss in bands.items():
            if not loss["by_parameter"] or not loss["worst"]:
                continue
            # the parameter along which the share slower changes most names the failure mode
            name, part = max(loss["by_parameter"].items(), key=lambda kv: _contrast(kv[1]))
            w = loss["worst"][0]
            if w["ratio"] <= 1.0:
                lines.append(f"{label} is slower than the LQR ({band}) nowhere; closest ratio "
                             f"{fmt(w['ratio'])}")
                continue
            where = (f"at {name} in [{part['worst_part'][0]:.4g}, {part['worst_part'][1]:.4g}]: "
                     f"slower in {100 * part['worst_share_slower']:.1f} % there"
                     if _contrast(part) > 0 else "evenly over the parameters")
            lines.append(f"{label} loses most ({band}) {where}; worst ratio {fmt(w['ratio'])} at "
                         + ", ".join(f"{k}={v:.4g}" for k, v in w["parameters"].items()))
    return "\n".join(lines)
