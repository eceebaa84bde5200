"""The run report: one self-contained HTML file, and the network-vs-LQR summary table.

The report is built from the stage manifests of a run folder (see ``cosim.pipeline``), so it needs
nothing but the folder. A manifest's ``summary`` may hold, by convention:

- ``figures``: ``[{"file": "fidelity_linear.png", "caption": "..."}]``, PNG files of the stage,
  embedded as base64 so that the page reads offline;
- ``tables``: ``[{"title": "...", "columns": [...], "rows": [[...], ...]}]``;
- ``artifacts``: ``{"controller ONNX": "controller.onnx"}``, the files a user looks for;
- ``warnings``: ``["..."]``, what the user must not miss (a structure search that missed its
  target): a banner at the top of the page;
- ``comparison``: ``{"network": metrics, "LQR": metrics}`` with metrics as
  ``cosim.metrics.compute_metrics`` returns them (the validate stage): the headline table.
"""

from __future__ import annotations

import base64
import html
import math
import os
from pathlib import Path

from cosim.artifacts import write_atomic
from cosim.stages import read_manifest

__all__ = ["write_report", "format_comparison", "comparison_rows"]

# The section of each stage of the cosim chain, in chain order (cosim.pipeline.STAGE_NAMES, which
# runs this module's report as its last stage: the pipeline imports the report, not the reverse).
_TITLES = {"record": "Excitation recording (dataset)", "imitator": "Imitator of the plant",
           "controller": "Controller and LQR baseline",
           "aggregate": "Closed-loop data aggregation (imitator and controller refitted)",
           "certify": "Stability certificate (Lyapunov function V = x' P x)", "export": "Export",
           "validate": "Closed-loop validation on the FMU", "report": "Report"}

_CSS = """
body { font-family: system-ui, sans-serif; max-width: 70rem; margin: 2rem auto; padding: 0 1rem;
       color: #222; }
h1 { font-size: 1.6rem; } h2 { font-size: 1.25rem; border-bottom: 1px solid #ccc; margin-top: 2rem; }
table { border-collapse: collapse; margin: 0.8rem 0; }
th, td { border: 1px solid #ccc; padding: 0.25rem 0.6rem; text-align: right; }
th:first-child, td:first-child { text-align: left; }
th { background: #f2f2f2; }
figure { margin: 1rem 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.9rem; color: #555; }
code { font-size: 0.85rem; word-break: break-all; }
.muted { color: #777; font-size: 0.9rem; }
.banner { background: #fff3cd; border: 1px solid #e0b000; padding: 0.5rem 0.8rem; margin: 0.5rem 0; }
"""


def _fmt(value, digits: int = 3) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isinf(value):
            return "never" if value > 0 else "-inf"
        if math.isnan(value):
            return "n/a"
        return f"{value:.{digits}g}"
    return str(value)


def comparison_rows(comparison: dict) -> tuple[list[str], list[list]]:
    """Columns and rows of the network-vs-LQR table from ``{label: compute_metrics(...)}``.

    Settling times in s, overshoot in % of the initial deviation, IAE in units of y times s,
    limiter time in s per limiter.
    """
    if not comparison:
        return [], []
    first = next(iter(comparison.values()))
    bands = list(first.get("settling_time", {}))
    limiters = list(first.get("limiter_time", {}))
    columns = (["controller"] + [f"settling {b} (s)" for b in bands]
               + ["overshoot (%)", "IAE", "max |u|"] + [f"at {n} (s)" for n in limiters])
    rows = []
    for label, m in comparison.items():
        # Strict-JSON writers store an infinite settling time (never settled) as null.
        settling = [math.inf if m["settling_time"][b] is None else m["settling_time"][b]
                    for b in bands]
        overshoot = math.nan if m["overshoot"] is None else 100.0 * m["overshoot"]
        rows.append([label] + settling + [overshoot, m["iae"], m.get("max_abs_u", math.nan)]
                    + [m["limiter_time"][n] for n in limiters])
    return columns, rows


def format_comparison(summary: dict) -> str:
    """The headline table as text (what ``cosim run`` prints); empty when there is nothing to show.

    ``summary`` is the validate stage's summary (its ``comparison`` entry is used).
    """
    columns, rows = comparison_rows(summary.get("comparison", {}))
    if not rows:
        return ""
    cells = [columns] + [[_fmt(v) for v in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(columns))]

    def line(r: list[str]) -> str:
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))

    title = summary.get("comparison_title", "closed loop on the FMU")
    return "\n".join([title, line(cells[0]), "  ".join("-" * w for w in widths)]
                     + [line(r) for r in cells[1:]])


def _table(columns: list[str], rows: list[list]) -> str:
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in columns)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in row) + "</tr>"
                   for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _figure(path: Path, caption: str) -> str:
    if not path.is_file():
        return f'<p class="muted">missing figure: <code>{html.escape(str(path))}</code></p>'
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return (f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _read_manifests(run_dir: Path) -> dict[str, dict]:
    """Manifests of the finished stages, in chain order, then any other folder that has one."""
    names = list(_TITLES) + sorted(p.name for p in run_dir.iterdir()
                                   if p.is_dir() and p.name not in _TITLES)
    manifests = {name: read_manifest(run_dir / name) for name in names}
    return {name: m for name, m in manifests.items() if m is not None}


def write_report(run_dir: str | Path, out_path: str | Path | None = None, *,
                 title: str | None = None) -> Path:
    """Write the HTML report of the run folder ``run_dir``; return its path.

    Default ``out_path``: ``<run_dir>/report/report.html``. The page embeds every figure (base64),
    so it reads offline, and links each artifact by its path relative to the page.
    """
    from cosim.errors import CosimError

    run_dir = Path(run_dir).resolve()
    if not run_dir.is_dir():
        raise CosimError(f"run folder not found: {run_dir}")
    out_path = Path(out_path) if out_path is not None else run_dir / "report" / "report.html"
    out_path = out_path.resolve()
    manifests = _read_manifests(run_dir)
    if not manifests:
        raise CosimError(f"no finished stage in {run_dir} (no */manifest.json): nothing to report")
    first = next(iter(manifests.values()))
    name = first.get("scenario") or run_dir.name
    parts = [f"<h1>{html.escape(title or f'cosim run: {name}')}</h1>",
             f'<p class="muted">scenario hash <code>{html.escape(str(first.get("scenario_hash", "")))}'
             f"</code>, seed {html.escape(str(first.get('seed')))}</p>"]
    for stage, manifest in manifests.items():
        for text in manifest.get("summary", {}).get("warnings", []):
            parts.append(f'<div class="banner"><b>warning ({html.escape(stage)}):</b> '
                         f"{html.escape(str(text))}</div>")

    validate = manifests.get("validate", {}).get("summary", {})
    columns, rows = comparison_rows(validate.get("comparison", {}))
    if rows:
        parts.append(f"<h2>{html.escape(validate.get('comparison_title', 'Closed loop on the FMU'))}</h2>")
        parts.append(_table(columns, rows))

    for stage, manifest in manifests.items():
        summary = manifest.get("summary", {})
        stage_dir = run_dir / stage
        section = []
        for table in summary.get("tables", []):
            section.append(f"<h3>{html.escape(table.get('title', ''))}</h3>")
            section.append(_table(table["columns"], table["rows"]))
        for fig in summary.get("figures", []):
            section.append(_figure(stage_dir / fig["file"], fig.get("caption", fig["file"])))
        if section:
            title = summary.get("section_title") or _TITLES.get(stage, stage)
            parts.append(f"<h2>{html.escape(title)}</h2>")
            parts.extend(section)

    parts.append("<h2>Where the artifacts are</h2>")
    rows = []
    for stage, manifest in manifests.items():
        for label, rel in manifest.get("summary", {}).get("artifacts", {}).items():
            rows.append((stage, label, run_dir / stage / rel))
    if rows:
        parts.append("<table><thead><tr><th>stage</th><th>artifact</th><th>file</th></tr></thead><tbody>")
        for stage, label, path in rows:
            rel = os.path.relpath(path, out_path.parent)
            parts.append(f"<tr><td>{html.escape(stage)}</td><td>{html.escape(label)}</td>"
                         f'<td style="text-align:left"><a href="{html.escape(rel)}"><code>'
                         f"{html.escape(path.relative_to(run_dir).as_posix())}</code></a></td></tr>")
        parts.append("</tbody></table>")

    parts.append("<h2>Stages</h2>")
    # No wall times or dates here (the manifests keep them): the same run gives the same page.
    stage_rows = [[stage, "yes" if m.get("resumed") else "no", len(m.get("artifacts", {})),
                   str(m.get("inputs_hash", ""))[:12], str(m.get("outputs_hash", ""))[:12]]
                  for stage, m in manifests.items()]
    parts.append(_table(["stage", "resumed", "files", "inputs hash", "outputs hash"], stage_rows))
    versions = first.get("versions", {})
    if versions:
        parts.append('<p class="muted">versions: ' + html.escape(
            ", ".join(f"{k} {v}" for k, v in sorted(versions.items()))) + "</p>")

    page = ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(name)}</title><style>{_CSS}</style></head><body>"
            + "\n".join(parts) + "</body></html>\n")
    write_atomic(out_path, page)
    return out_path
