"""The Python client against the real server: every helper a batch script uses, the example, and
a client generated from the server's OpenAPI document by openapi-python-client."""

import asyncio
import builtins
import os
import pathlib
import re
import socket
import subprocess
import sys

import httpx
import pytest

import muscle_lab
from muscle_lab import Client, MuscleLabError

HERE = pathlib.Path(__file__).resolve().parent
STEP = {"muscle": "rub-125", "controller": {"kind": "pi"}, "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 2}


def test_presets_and_a_simulated_step(lab):
    names = [p["id"] for p in lab.presets()]
    assert {"rub-125", "am-02", "am-04"} <= set(names), names
    run = lab.simulate(STEP)
    assert run["status"] == "completed", run
    assert 0 < run["metrics"]["overshoot_pct"] < 100, run["metrics"]
    samples = lab.samples(run["id"], max_points=200)
    assert len(samples["t_s"]) == len(samples["theta_deg"]) <= 200
    assert abs(samples["theta_deg"][-1] - 5) < 1


def test_samples_as_arrays_and_a_dataframe(lab):
    numpy = pytest.importorskip("numpy")
    run = lab.simulate(STEP)
    arrays = lab.samples(run["id"], as_="numpy")
    assert isinstance(arrays["theta_deg"], numpy.ndarray) and arrays["theta_deg"].shape == (2000,)
    pandas = pytest.importorskip("pandas")
    frame = lab.samples(run["id"], as_="pandas")
    assert isinstance(frame, pandas.DataFrame) and len(frame) == 2000


def test_downloads_csv_and_mcap(lab, tmp_path):
    run = lab.simulate(STEP)
    csv = pathlib.Path(lab.download_csv(run["id"], str(tmp_path / "run.csv"))).read_text().splitlines()
    assert csv[0].startswith("t_s,") and len(csv) == 2001
    mcap = pathlib.Path(lab.download_mcap(run["id"], str(tmp_path / "run.mcap"))).read_bytes()
    assert mcap[:5] == b"\x89MCAP", mcap[:8]


def test_the_verdict_and_refusals_say_what_was_wrong(lab):
    check = lab.analysis({**STEP, "controller": {"kind": "pi_ff"}})
    assert check["verdict"] in ("ok", "caution", "unsafe") and "reasons" in check
    with pytest.raises(MuscleLabError) as refused:
        lab.simulate({**STEP, "duration_s": -1})
    assert refused.value.status == 422 and refused.value.field == "duration_s"


def test_realtime_runs_from_the_queue_and_a_realtime_sweep(lab):
    step = {k: v for k, v in STEP.items() if k != "muscle"}
    item = lab.enqueue("sim", experiment=step, repeat=2, tag="py")
    assert item["experiments"] == 2
    batch = lab.sweep(step, {"reference.amplitude_deg": [5, 6]}, rig="sim", timeout_s=120)
    assert batch["status"] == "completed" and batch["done"] == 2, batch
    queue = lab.queue("sim")
    done = next(i for i in queue["items"] if i["item_id"] == item["item_id"])
    assert done["status"] == "done" and len(done["run_ids"]) == 2, done
    assert [lab.run(r)["tags"] for r in done["run_ids"]] == [["py"], ["py"]]


def test_waiting_on_a_realtime_batch_whose_item_is_removed_says_so(lab):
    step = {k: v for k, v in STEP.items() if k != "muscle"}
    lab.pause("sim")
    try:
        created = lab.sweep(step, {"duration_s": [2, 3]}, rig="sim", wait=False)
        lab.remove("sim", created["queue_item"])
        with pytest.raises(MuscleLabError) as refused:
            lab.wait_for_batch(created["batch_id"], timeout_s=30)
        assert refused.value.status == 409 and "incomplete" in str(refused.value), refused.value
        assert refused.value.problem["batch"]["status"] == "incomplete"
    finally:
        lab.resume("sim")


def test_live_frames_arrive(lab):
    async def first_samples():
        async for frame in lab.live("sim"):
            if frame.get("type") == "samples":
                return frame

    frame = asyncio.run(asyncio.wait_for(first_samples(), 10))
    assert frame["t_s"] and len(frame["t_s"]) == len(frame["theta_deg"])


def test_the_example_sweep_prints_its_table(server):
    url, token = server
    out = subprocess.run([sys.executable, str(HERE.parent / "examples" / "sweep.py"), "--url", url, "--token", token,
                          "--kp", "40", "80"], capture_output=True, text=True, check=True).stdout
    lines = out.strip().splitlines()
    assert lines[0].split() == ["Kp", "overshoot", "%", "settling", "s"], out
    assert [float(line.split()[0]) for line in lines[1:]] == [40.0, 80.0], out


def test_the_example_sweep_says_never_settled_not_nan(lab, server):
    url, token = server
    sweep = subprocess.run([sys.executable, str(HERE.parent / "examples" / "sweep.py"), "--kp", "60", "400"],
                           capture_output=True, text=True, env={**os.environ, "MUSCLE_LAB_URL": url,
                                                                "MUSCLE_LAB_TOKEN": token or ""})
    assert sweep.returncode == 0, sweep.stderr
    rows = sweep.stdout.strip().splitlines()
    assert rows[0].split() == ["Kp", "overshoot", "%", "settling", "s"], sweep.stdout
    assert "nan" not in sweep.stdout.lower(), sweep.stdout
    settled, unsettled = rows[1:]
    assert float(settled.split()[0]) == 60 and float(settled.split()[2]) > 0, sweep.stdout
    assert float(unsettled.split()[0]) == 400 and re.search(r"never settled|not settled|oscillates", unsettled), sweep.stdout
    assert "0.72 %" in sweep.stderr and "encoder count" in sweep.stderr, sweep.stderr


def test_a_generated_client_works(server, tmp_path):
    """openapi-python-client generates a client from the server's own document, and a call succeeds."""
    url, token = server
    document = tmp_path / "openapi.json"
    document.write_bytes(Client(url, token).http.get("/openapi.json").content)
    generated = subprocess.run(["openapi-python-client", "generate", "--path", str(document), "--meta", "none",
                                "--output-path", str(tmp_path / "mlgen")], capture_output=True, text=True)
    assert generated.returncode == 0, generated.stdout + generated.stderr
    sys.path.insert(0, str(tmp_path))
    from mlgen.api.rigs import list_rigs
    from mlgen.client import AuthenticatedClient

    client = AuthenticatedClient(base_url=url, token=token)  # the document's paths start with /api/v1
    response = list_rigs.sync_detailed(client=client)
    assert response.status_code == 200, response.content
    assert "sim" in [rig["name"] for rig in __import__("json").loads(response.content)["rigs"]]


def closed_port_url():
    """A URL nothing listens on: a port the kernel just handed out and that was closed again."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    return f"http://127.0.0.1:{port}"


def test_an_unreachable_server_is_one_short_error_naming_the_url(monkeypatch):
    url = closed_port_url()
    with pytest.raises(muscle_lab.ConnectionError) as failed:
        Client(url).presets()
    error = failed.value
    assert url in str(error) and error.url == url, error
    assert isinstance(error, builtins.ConnectionError) and isinstance(error, httpx.ConnectError)  # old excepts still catch it
    assert error.__cause__ is None and error.__suppress_context__, "no chained traceback"
    with pytest.raises(muscle_lab.ConnectionError, match=re.escape(url)):
        Client(url).download_csv(1, os.devnull)
    # The URL came from the default: the message says so and names the variable that sets it.
    monkeypatch.delenv("MUSCLE_LAB_URL", raising=False)
    monkeypatch.setattr(muscle_lab, "DEFAULT_URL", url)
    with pytest.raises(muscle_lab.ConnectionError) as failed:
        Client().rigs()
    assert url in str(failed.value) and "MUSCLE_LAB_URL" in str(failed.value) and "default" in str(failed.value)
    # A script run with a wrong MUSCLE_LAB_URL: a few lines on stderr, ending with the URL and the variable.
    script = subprocess.run([sys.executable, "-c", "from muscle_lab import Client; Client().presets()"],
                            capture_output=True, text=True, env={**os.environ, "MUSCLE_LAB_URL": url})
    lines = script.stderr.strip().splitlines()
    assert script.returncode == 1 and lines[-1].startswith("muscle_lab.ConnectionError: "), script.stderr
    assert url in lines[-1] and "MUSCLE_LAB_URL" in lines[-1], lines[-1]
    assert len(lines) <= 12 and "direct cause" not in script.stderr and "During handling" not in script.stderr, script.stderr


def test_samples_refuse_a_format_they_do_not_know(lab):
    run = lab.simulate(STEP)
    with pytest.raises(ValueError) as refused:
        lab.samples(run["id"], as_="polar")
    assert "'polar'" in str(refused.value), refused.value
    for accepted in ("lists", "numpy", "pandas", "polars"):
        assert repr(accepted) in str(refused.value), refused.value
    assert isinstance(lab.samples(run["id"], max_points=10, as_="lists")["t_s"], list)


def test_samples_as_a_polars_frame(lab):
    polars = pytest.importorskip("polars")
    run = lab.simulate(STEP)
    frame = lab.samples(run["id"], as_="polars")
    assert isinstance(frame, polars.DataFrame) and frame.height == 2000, frame
    assert {"t_s", "theta_deg", "p1_psi", "p2_psi"} <= set(frame.columns), frame.columns
    assert frame["theta_deg"].dtype == polars.Float64 and abs(frame["theta_deg"][-1] - 5) < 1
