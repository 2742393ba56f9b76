"""The client's documentation against the real server: the Python examples of the client's README
and of the root README run as written, and what they say of the metrics and the pre-flight check
holds."""

import pathlib
import re
import time

import pytest

from muscle_lab import MuscleLabError

HERE = pathlib.Path(__file__).resolve().parent
CLIENT = HERE.parent
ROOT = HERE.parents[2]
STEP = {"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 3}


def python_blocks(markdown: pathlib.Path) -> list[str]:
    """The ```python blocks of a Markdown file, in order."""
    return re.findall(r"^```python\n(.*?)^```$", markdown.read_text(), flags=re.S | re.M)


def run_blocks(blocks, lab, server, monkeypatch, tmp_path) -> dict:
    """Runs the blocks one after another in one namespace, as a reader would paste them, with the
    environment the README tells them to set (and in a scratch folder, for the downloads), once the
    sim rig's queue runs nothing (a direct launch is refused while it does: what an earlier test
    left queued must not fail these)."""
    deadline = time.monotonic() + 120
    while lab.queue("sim")["state"] == "running" and time.monotonic() < deadline:
        time.sleep(0.5)
    url, token = server
    monkeypatch.setenv("MUSCLE_LAB_URL", url)
    monkeypatch.setenv("MUSCLE_LAB_TOKEN", token or "")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__readme__"}
    for block in blocks:
        exec(compile(block, "README", "exec"), namespace)
    return namespace


def encoder_count_deg() -> float:
    """One encoder count in degrees, from rt-core's own constant."""
    source = (ROOT / "rt-core" / "src" / "muscle.rs").read_text()
    counts = float(re.search(r"pub const ENCODER_COUNTS_PER_REV: f64 = ([0-9_.]+);", source).group(1).replace("_", ""))
    return 360 / counts


def test_the_client_readme_examples_run_and_its_metrics_section_holds(lab, server, monkeypatch, tmp_path):
    pd = pytest.importorskip("pandas")
    readme = CLIENT / "README.md"
    text = readme.read_text()
    for needed in ("MUSCLE_LAB_URL", "MUSCLE_LAB_TOKEN", "pip install", "muscle_lab.ConnectionError"):
        assert needed in text, needed
    blocks = python_blocks(readme)
    assert len(blocks) >= 6, blocks
    ns = run_blocks(blocks, lab, server, monkeypatch, tmp_path)
    assert ns["run"]["status"] == "completed" and ns["run"]["rig"] == "sim", ns["run"]
    assert isinstance(ns["frame"], pd.DataFrame) and len(ns["frame"]) == ns["run"]["sample_count"], ns["run"]
    assert ns["first"]["type"] == "samples" and ns["first"]["t_s"], ns["first"]
    assert ns["check"]["verdict"] in ("ok", "caution", "unsafe"), ns["check"]
    assert isinstance(ns["table"], pd.DataFrame) and len(ns["table"]) == len(ns["batch"]["runs"]) == 6
    assert (tmp_path / "run.csv").stat().st_size > 0 and (tmp_path / "run.mcap").read_bytes()[:5] == b"\x89MCAP"

    # Settling: the README says an unsettled run has none (None, NaN in a DataFrame).
    assert re.search(r"[Ss]ettling time is `None` \(NaN in a DataFrame\) when a run never settles", text)
    oscillating = lab.simulate({**STEP, "controller": {"kind": "pi_ff"}})
    assert oscillating["metrics"].get("sustained_oscillation") and oscillating["metrics"].get("settling_time_s") is None, \
        oscillating["metrics"]
    # Overshoot: one encoder count of a 5° step, figured from rt-core's encoder, is the README's 0.72 %.
    count = encoder_count_deg()
    step_pct = count / 5 * 100
    assert f"{count:g}°" in text and f"**{step_pct:.2f} %**" in text and f"{step_pct:.2f}" == "0.72", (count, step_pct)
    # ... and the server's overshoots of a 5° step are whole counts: 0 or n · 0.72 − 100.
    batch = lab.sweep(STEP, {"controller.kp": [30, 45, 60, 75, 90], "controller.ki": [600, 1000]})
    overshoots = [r["metrics"]["overshoot_pct"] for r in batch["runs"]]
    assert len(set(overshoots)) > 1, overshoots
    for overshoot in overshoots:
        counts = (overshoot + 100) / step_pct
        assert overshoot == 0 or abs(counts - round(counts)) < 1e-6, (overshoot, counts)
    listed = re.search(r"overshoot is 0 or one of ([0-9., %]+)", text).group(1)
    assert [float(v) for v in re.findall(r"[0-9.]+(?= %)", listed)] == [
        round((n * count / 5 - 1) * 100, 2) for n in range(139, 139 + 4)], listed


def root_readme_client_block() -> str:
    """The root README's example of the Python client (the Python section's first ```python block)."""
    blocks = [b for b in python_blocks(ROOT / "README.md") if "from muscle_lab import Client" in b]
    assert len(blocks) == 1, blocks
    return blocks[0]


def test_the_root_readme_client_example_runs_and_its_lag_is_a_plant_override(lab, server, monkeypatch, tmp_path):
    pytest.importorskip("pandas")
    ns = run_blocks([root_readme_client_block()], lab, server, monkeypatch, tmp_path)
    assert ns["run"]["status"] == "completed" and len(ns["frame"]) == ns["run"]["sample_count"], ns["run"]
    # The example's pre-flight check assumes the valve lag it names: in `plant`, what POST /analysis
    # takes (its `model` is a launch's and a gain change's word for what to assume of a rig).
    check = ns["check"]
    description = ns["description"]
    lag = description["plant"]["pressure_lag_s"]
    without = lab.analysis({k: v for k, v in description.items() if k != "plant"})
    assert check["phase_margin_deg"] < without["phase_margin_deg"], (check["phase_margin_deg"], without["phase_margin_deg"])
    # `model`, a launch's word for the lag (the API tour's curl), is no override of POST /analysis:
    # refused, or (as today) passed over, the check then assuming the preset's lag.
    try:
        as_model = lab.analysis({**{k: v for k, v in description.items() if k != "plant"}, "model": {"pressure_lag_s": lag}})
    except MuscleLabError as refused:
        assert refused.status == 422, refused
    else:
        assert as_model["phase_margin_deg"] == without["phase_margin_deg"], (as_model, without)

