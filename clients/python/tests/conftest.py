"""The real server for the client's tests: MUSCLE_LAB_URL and MUSCLE_LAB_TOKEN when given, else the
workspace's own `muscle-lab` (built by `cargo build -p muscle-lab`) on an ephemeral port with a
fresh data folder and an admin token from its command line."""

import json
import os
import pathlib
import subprocess
import tempfile

import pytest

from muscle_lab import Client

ROOT = pathlib.Path(__file__).resolve().parents[3]


@pytest.fixture(scope="session")
def server():
    if os.environ.get("MUSCLE_LAB_URL"):
        yield os.environ["MUSCLE_LAB_URL"], os.environ.get("MUSCLE_LAB_TOKEN")
        return
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    binary = target / "debug" / "muscle-lab"
    assert binary.exists(), f"build the server first: cargo build -p muscle-lab ({binary})"
    data = tempfile.mkdtemp(prefix="muscle-lab-py-")
    made = subprocess.run([binary, "--data-dir", data, "token", "create", "--name", "pytest", "--role", "admin"],
                          capture_output=True, text=True, check=True)
    token = json.loads(made.stdout)["token"]
    process = subprocess.Popen([binary, "--bind", "127.0.0.1:0", "--data-dir", data],
                               stdout=subprocess.PIPE, text=True, env={**os.environ, "RUST_LOG": "warn"})
    listening = json.loads(process.stdout.readline())["listening"]
    try:
        yield f"http://{listening}", token
    finally:
        process.kill()
        process.wait()


@pytest.fixture(scope="session")
def lab(server):
    url, token = server
    client = Client(url, token)
    deadline = 200
    while deadline and not (client.rig("sim")["connected"] and (client.rig("sim").get("loop") or {}).get("ticks")):
        import time

        time.sleep(0.1)
        deadline -= 1
    yield client
    client.close()
