"""The HTML report and the summary table, on a fake run folder."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import pytest

from cosim.errors import CosimError
from cosim.report import format_comparison, write_report

# A 1x1 PNG: the report must embed figure bytes exactly as written.
PNG = base64.b64decode(
    "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mNk+M9QDwADhgGAWjR9awAAAABJRU5ErkJggg==")


def metrics(settle2: float, settle5: float, overshoot: float) -> dict:
    return {"settling_time": {"2%": settle2, "5%": settle5}, "settled": {"2%": True, "5%": True},
            "overshoot": overshoot, "iae": 12.5, "itae": 9.0, "peak": 11.0, "max_abs_u": 10.0,
            "limiter_time": {"cradle": 0.42, "relief": 0.8},
            "limiter_hit": {"cradle": True, "relief": True}}


def fake_stage(run_dir: Path, name: str, summary: dict, files: dict[str, bytes]) -> None:
    d = run_dir / name
    d.mkdir(parents=True)
    for rel, data in files.items():
        (d / rel).write_bytes(data)
    manifest = {"stage": name, "scenario": "fake", "scenario_hash": "abc123", "seed": 7,
                "inputs_hash": "f" * 64, "wall_s": 1.5, "finished": "2025-01-01T00:00:00+00:00",
                "resumed": False, "versions": {"python": "3.11"},
                "artifacts": {rel: {"sha256": "", "bytes": len(data)} for rel, data in files.items()},
                "summary": summary}
    (d / "manifest.json").write_text(json.dumps(manifest))


@pytest.fixture
def run_dir(tmp_path) -> Path:
    run = tmp_path / "fake"
    fake_stage(run, "record", {
        "figures": [{"file": "coverage.png", "caption": "coverage of the state space"}],
        "tables": [{"title": "category balance", "columns": ["category", "runs"],
                    "rows": [["none", 10], ["cradle", 10], ["relief", 9], ["all", 10]]}],
        "artifacts": {"dataset": "recording.npz", "coverage plot": "coverage.png"},
    }, {"coverage.png": PNG, "recording.npz": b"data"})
    fake_stage(run, "imitator", {
        "figures": [{"file": "fidelity_linear.png", "caption": "Fig. 6: linear zone"},
                    {"file": "fidelity_limiters.png", "caption": "Fig. 7: limiters reached"}],
        "artifacts": {"imitator ONNX": "imitator.onnx"},
    }, {"fidelity_linear.png": PNG, "fidelity_limiters.png": PNG, "imitator.onnx": b"onnx"})
    fake_stage(run, "validate", {
        "comparison": {"network": metrics(1.2, 1.1, 0.1), "LQR": metrics(1.58, 1.47, 1.38)},
        "figures": [{"file": "closed_loop.png", "caption": "Fig. 11: network vs LQR"}],
    }, {"closed_loop.png": PNG})
    return run


def test_report_is_self_contained_and_names_every_artifact(run_dir):
    out = write_report(run_dir)
    assert out == (run_dir / "report" / "report.html").resolve()
    page = out.read_text()
    # Every figure is embedded: four images, each the exact PNG bytes, and no external resource.
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    assert len(images) == 4 and all(base64.b64decode(i) == PNG for i in images)
    assert not re.search(r'(src|href)="(https?:)?//', page)
    for caption in ("Fig. 6", "Fig. 7", "Fig. 11", "coverage of the state space"):
        assert caption in page
    # The artifacts table links each file relative to the page and names it within the run
    # folder; no absolute path, so that the same run elsewhere gives the same page.
    for rel in ("record/recording.npz", "imitator/imitator.onnx"):
        assert f'href="../{rel}"' in page
        assert f"<code>{rel}</code>" in page
    assert str(run_dir.resolve()) not in page
    assert "<td>relief</td><td>9</td>" in page


def test_report_headline_table_compares_network_and_lqr(run_dir):
    page = write_report(run_dir).read_text()
    assert "<th>settling 2% (s)</th>" in page
    # Overshoot shown in percent of the initial deviation: 1.38 -> 138.
    assert re.search(r"<td>LQR</td><td>1.58</td><td>1.47</td><td>138</td>", page)


def test_format_comparison_prints_one_row_per_controller():
    text = format_comparison({"comparison": {"network": metrics(1.2, None, 0.1),
                                             "LQR": metrics(1.58, 1.47, 1.38)}})
    lines = text.splitlines()
    assert lines[1].split()[:3] == ["controller", "settling", "2%"]
    assert lines[3].split()[:4] == ["network", "1.2", "never", "10"]
    assert lines[4].split()[:4] == ["LQR", "1.58", "1.47", "138"]
    assert format_comparison({}) == ""


def test_report_of_an_empty_folder_is_an_error(tmp_path):
    with pytest.raises(CosimError, match="nothing to report"):
        write_report(tmp_path)
    with pytest.raises(CosimError, match="run folder not found"):
        write_report(tmp_path / "absent")


def test_report_sections_follow_the_pipeline_stages():
    """The report orders the sections by its own titles (it never imports the pipeline, which runs
    it); they must be the pipeline's stages, in order."""
    import dataclasses

    from cosim import report
    from cosim.pipeline import STAGE_NAMES, default_stages
    from cosim.scenario import load_scenario

    scenario = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "saturation_link.toml")
    on = dataclasses.replace(scenario, aggregation=dataclasses.replace(scenario.aggregation,
                                                                       enabled=True))
    # every stage there can be (the aggregate stage when enabled), in chain order
    assert tuple(report._TITLES) == tuple(st.name for st in default_stages(on))
    assert tuple(st.name for st in default_stages(scenario)) == STAGE_NAMES
