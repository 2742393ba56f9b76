"""A Python client for the Muscle Lab console server (`muscle-lab`).

Talks to the REST API under ``/api/v1`` and the live WebSocket as any client does, with an API
token (``muscle-lab token create``). Quantities keep the API's units: degrees, psi, seconds.

    from muscle_lab import Client
    lab = Client()                      # MUSCLE_LAB_URL, MUSCLE_LAB_TOKEN
    run = lab.simulate({"muscle": "rub-125", "controller": {"kind": "pi"},
                        "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 3})
    print(run["metrics"]["overshoot_pct"])
"""

from __future__ import annotations

import builtins
import json
import os
import time
from typing import Any, AsyncIterator, Iterable

import httpx

__all__ = ["Client", "MuscleLabError", "ConnectionError", "DEFAULT_URL", "SAMPLE_FORMATS"]

Json = dict[str, Any]

DEFAULT_URL = "http://127.0.0.1:8080"
"""The server a :class:`Client` tries when given no ``url`` and ``MUSCLE_LAB_URL`` is unset."""

SAMPLE_FORMATS = ("lists", "numpy", "pandas", "polars")
"""What :meth:`Client.samples` accepts as ``as_``."""


class MuscleLabError(Exception):
    """A refusal from the server: its HTTP status and problem document (``detail``, ``field``)."""

    def __init__(self, status: int, problem: Json):
        self.status = status
        self.problem = problem
        self.field = problem.get("field")
        super().__init__(f"HTTP {status}: {problem.get('detail') or problem.get('title') or problem}")


class ConnectionError(builtins.ConnectionError, httpx.ConnectError):
    """The server could not be reached at all (nothing listening, unknown host, no route, or the
    connection timed out). The message names the URL tried and where it came from; ``url`` holds it.

    It is the builtin :class:`ConnectionError` (an :class:`OSError`) and, as before, an
    ``httpx.ConnectError`` (``httpx.ConnectTimeout`` for a timeout), so either ``except`` catches it.
    """

    def __init__(self, message: str, url: str, request: httpx.Request | None = None):
        builtins.ConnectionError.__init__(self, message)
        self.url = url
        self._request = request

    def __str__(self) -> str:
        return str(self.args[0])


class _ConnectTimeout(ConnectionError, httpx.ConnectTimeout):
    """A :class:`ConnectionError` for a connection that timed out (still an ``httpx.ConnectTimeout``)."""


class Client:
    """One server. ``url`` and ``token`` default to ``MUSCLE_LAB_URL`` and ``MUSCLE_LAB_TOKEN``."""

    def __init__(self, url: str | None = None, token: str | None = None, timeout_s: float = 60.0):
        if url:
            self.url_source = "the url argument"
        elif os.environ.get("MUSCLE_LAB_URL"):
            self.url_source = "MUSCLE_LAB_URL"
        else:
            self.url_source = "the default"
        self.url = (url or os.environ.get("MUSCLE_LAB_URL") or DEFAULT_URL).rstrip("/")
        self.token = token if token is not None else os.environ.get("MUSCLE_LAB_TOKEN")
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        self.http = httpx.Client(base_url=f"{self.url}/api/v1", headers=headers, timeout=timeout_s)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ plumbing

    def _unreachable(self, error: Exception) -> ConnectionError:
        """The short :class:`ConnectionError` for a failure to connect: the URL tried, where it came
        from, and why (raised ``from None``: httpcore's and the socket's frames stay in ``__context__``)."""
        where = {
            "the default": " (the default: set MUSCLE_LAB_URL to the server's address, or pass url=)",
            "MUSCLE_LAB_URL": " (from MUSCLE_LAB_URL)",
        }.get(self.url_source, "")
        cls = _ConnectTimeout if isinstance(error, (httpx.TimeoutException, TimeoutError)) else ConnectionError
        request = getattr(error, "_request", None)
        reason = str(error) or type(error).__name__
        return cls(f"cannot reach the Muscle Lab server at {self.url}{where}: {reason}", self.url, request)

    def request(self, method: str, path: str, body: Any = None, **params: Any) -> Any:
        """``method path`` with a JSON body; the JSON answer, or :class:`MuscleLabError` (a refusal)
        or :class:`ConnectionError` (no server at :attr:`url`)."""
        query = {k: v for k, v in params.items() if v is not None}
        try:
            response = self.http.request(method, path, json=body, params=query)
        except (httpx.ConnectError, httpx.ConnectTimeout) as error:
            raise self._unreachable(error) from None
        if response.status_code >= 400:
            try:
                problem = response.json()
            except ValueError:
                problem = {"detail": response.text}
            raise MuscleLabError(response.status_code, problem)
        return response.json() if response.content else None

    def get(self, path: str, **params: Any) -> Any:
        return self.request("GET", path, **params)

    def post(self, path: str, body: Any = None) -> Any:
        return self.request("POST", path, body if body is not None else {})

    # ------------------------------------------------------------------ rigs and presets

    def presets(self) -> list[Json]:
        """The report's muscles, their parameters and gain tables."""
        return self.get("/presets")["presets"]

    def rigs(self) -> list[Json]:
        return self.get("/rigs")["rigs"]

    def rig(self, name: str) -> Json:
        return self.get(f"/rigs/{name}")

    def estop(self, rig: str) -> Json:
        """Both muscles to their safe pressure on the next tick; latched until :meth:`clear_trip`."""
        return self.post(f"/rigs/{rig}/estop")

    def stop(self, rig: str) -> Json:
        return self.post(f"/rigs/{rig}/stop")

    def clear_trip(self, rig: str) -> Json:
        return self.post(f"/rigs/{rig}/clear-trip")

    # ------------------------------------------------------------------ runs

    def run(self, run_id: int) -> Json:
        """A run with its status, metrics and events."""
        return self.get(f"/runs/{run_id}")

    def runs(self, **filters: Any) -> list[Json]:
        """Archived runs, newest first (``muscle=``, ``status=``, ``tag=``, ``batch=``, ``limit=`` …)."""
        return self.get("/runs", **filters)["runs"]

    def wait_for_run(self, run_id: int, timeout_s: float = 600.0, poll_s: float = 0.2) -> Json:
        """Waits until the run is neither queued nor running, and returns it."""
        deadline = time.monotonic() + timeout_s
        while True:
            run = self.run(run_id)
            if run["status"] not in ("queued", "running"):
                return run
            if time.monotonic() > deadline:
                raise TimeoutError(f"run {run_id} still {run['status']} after {timeout_s} s")
            time.sleep(poll_s)

    def simulate(self, description: Json, wait: bool = True) -> Json:
        """Simulates ``description`` (rt-core's experiment description) on the server."""
        created = self.post("/experiments", {**description, "mode": "simulate"})
        return self.wait_for_run(created["run_id"]) if wait else created

    def launch(self, rig: str, description: Json, wait: bool = True, acknowledge: Iterable[str] = ()) -> Json:
        """Runs ``description`` on ``rig`` in real time (taking the rig's lease); waits for its end."""
        body = {**description, "mode": "realtime", "rig": rig}
        if acknowledge:
            body["acknowledge"] = list(acknowledge)
        created = self.post("/experiments", body)
        return self.wait_for_run(created["run_id"]) if wait else created

    def analysis(self, description: Json) -> Json:
        """The pre-flight check: margins, the dry run's prediction, and the verdict with its reasons."""
        return self.post("/analysis", description)

    def samples(self, run_id: int, max_points: int | None = None, as_: str | None = "lists") -> Any:
        """A run's samples in columns (``t_s``, ``theta_deg``, ``p1_psi`` …): as ``"lists"`` (a dict
        of lists), ``"numpy"`` arrays, a ``"pandas"`` DataFrame or a ``"polars"`` DataFrame (the
        ``numpy``, ``pandas`` and ``polars`` extras); ``None`` is ``"lists"``, as it always was. Any
        other ``as_`` is a :class:`ValueError`."""
        if as_ is None:
            as_ = "lists"
        if as_ not in SAMPLE_FORMATS:
            raise ValueError(f"as_={as_!r} is not a sample format: use one of {', '.join(map(repr, SAMPLE_FORMATS))}")
        columns = self.get(f"/runs/{run_id}/samples", max_points=max_points)
        series = {k: v for k, v in columns.items() if isinstance(v, list)}
        if as_ == "numpy":
            np = _optional("numpy", "numpy")
            return {k: np.asarray(v, dtype=float) for k, v in series.items()}
        if as_ == "pandas":
            pd = _optional("pandas", "pandas")
            return pd.DataFrame(series)
        if as_ == "polars":
            pl = _optional("polars", "polars")
            return pl.DataFrame(series, strict=False)
        return series

    def download_csv(self, run_id: int, path: str) -> str:
        return self._download(f"/runs/{run_id}/samples", path, format="csv")

    def download_mcap(self, run_id: int, path: str) -> str:
        return self._download(f"/runs/{run_id}/mcap", path)

    def _download(self, route: str, path: str, **params: Any) -> str:
        try:
            response = self.http.send(self.http.build_request("GET", route, params=params), stream=True)
        except (httpx.ConnectError, httpx.ConnectTimeout) as error:
            raise self._unreachable(error) from None
        try:
            if response.status_code >= 400:
                response.read()
                raise MuscleLabError(response.status_code, response.json())
            with open(path, "wb") as out:
                for chunk in response.iter_bytes():
                    out.write(chunk)
        finally:
            response.close()
        return path

    # ------------------------------------------------------------------ batches, queues, sweeps

    def batch(self, batch_id: int) -> Json:
        return self.get(f"/batches/{batch_id}")

    def sweep(self, base: Json, grid: dict[str, list[float]], rig: str | None = None, wait: bool = True,
              timeout_s: float = 3600.0, **queue_options: Any) -> Json:
        """A gain sweep: simulated on every core, or (with ``rig``) queued there in real time.
        Waits for the batch to complete and returns its status with every run's metrics."""
        body: Json = {"base": base, "grid": grid}
        if rig is not None:
            body.update({"mode": "realtime", "rig": rig, **queue_options})
        created = self.post("/batches", body)
        if not wait:
            return created
        return self.wait_for_batch(created["batch_id"], rig=rig, timeout_s=timeout_s)

    def wait_for_batch(self, batch_id: int, rig: str | None = None, timeout_s: float = 3600.0) -> Json:
        """Waits until the batch has completed and returns its status with every run's metrics.
        Raises ``MuscleLabError`` (409) if it ends incomplete (its queue item was removed or failed)
        or, for a realtime batch on ``rig``, if that rig's queue pauses."""
        deadline = time.monotonic() + timeout_s
        while True:
            batch = self.batch(batch_id)
            if batch["status"] == "completed":
                return batch
            if batch["status"] == "incomplete":
                raise MuscleLabError(409, {"detail": f"batch {batch_id} is incomplete: its queue item was removed or "
                                                     "failed before all its runs", "batch": batch})
            if rig is not None and self.queue(rig)["state"] == "paused":
                raise MuscleLabError(409, {"detail": f"rig {rig}'s queue paused: {self.queue(rig)['paused_reason']}"})
            if time.monotonic() > deadline:
                raise TimeoutError(f"batch {batch_id} not done after {timeout_s} s")
            time.sleep(0.5)

    def queue(self, rig: str) -> Json:
        """The rig's queue: ``state``, ``paused_reason``, ``items`` and ``estimated_s``."""
        return self.get(f"/rigs/{rig}/queue")

    def enqueue(self, rig: str, experiment: Json | None = None, sweep: Json | None = None, **options: Any) -> Json:
        """Queues one realtime experiment or a sweep (``repeat``, ``rest_s``, ``tag``)."""
        body: Json = {k: v for k, v in {"experiment": experiment, "sweep": sweep, **options}.items() if v is not None}
        return self.post(f"/rigs/{rig}/queue", body)

    def remove(self, rig: str, item_id: int) -> Json:
        """Removes a queued item (a running one is stopped with :meth:`abort`)."""
        return self.request("DELETE", f"/rigs/{rig}/queue/{item_id}")

    def pause(self, rig: str) -> Json:
        return self.post(f"/rigs/{rig}/queue/pause")

    def resume(self, rig: str) -> Json:
        return self.post(f"/rigs/{rig}/queue/resume")

    def abort(self, rig: str) -> Json:
        return self.post(f"/rigs/{rig}/queue/abort")

    # ------------------------------------------------------------------ live

    async def live(self, rig: str, fps: float = 30) -> AsyncIterator[Json]:
        """The rig's live frames (``samples``, ``status``, ``event``, ``gap``) as they come."""
        import websockets

        url = self.url.replace("http", "ws", 1) + f"/api/v1/rigs/{rig}/live?fps={fps}"
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        try:
            connection = await websockets.connect(url, additional_headers=headers)
        except (OSError, TimeoutError) as error:
            raise self._unreachable(error) from None
        async with connection as socket:
            async for message in socket:
                yield json.loads(message)


def _optional(module: str, extra: str) -> Any:
    """Imports an optional dependency, or says which extra installs it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as missing:
        if missing.name != module:
            raise
        raise ModuleNotFoundError(f"{module} is not installed: pip install 'muscle-lab-client[{extra}]'",
                                  name=module) from None
