"""A bounded, seeded fuzz of the whole HTTP and websocket API.

Every route of the OpenAPI document gets requests built from its own schema and
then spoiled: wrong types, NaN and Infinity (as raw JSON text, which Python's
``json`` writes), integers beyond 2^63, naive datetimes, long strings, unknown
fields, missing fields, oversized bodies. Both websockets get frames of the same
kinds. The app runs under a real uvicorn with its worker and plant.

What must hold, for every request and frame:

- no 5xx answer and no websocket closed with 1011 (an error inside the server);
- no hang: every request answers within ``TIMEOUT_S``;
- the worker link never drops: the bridge keeps the same connection throughout
  (a sampling thread watches it), and the worker still answers at the end.

The generator is seeded (``SEED``), so a failure reproduces; the failing
requests are printed with the reason.
"""

from __future__ import annotations

import json
import random
import threading
import time
from urllib.parse import quote

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from api_fixtures import running_app, wait_until
from backend.api.commands import COMMANDS

SEED = 20261216
REQUESTS_PER_ROUTE = 70
WS_SESSIONS = 150
TIMEOUT_S = 15.0
# Routes whose side effects would end the fuzzer's own sessions: they get only anonymous
# or bogus credentials (their refusals are fuzzed, not their success).
SESSION_ENDING = {("POST", "/api/auth/logout")}
PROTECTED_USERS = {"admin"}          # never PATCHed: the fuzzer's own account

NAN_TEXTS = ("NaN", "Infinity", "-Infinity", "1e999", "-1e999")
WEIRD_STRINGS = ("", " ", "-1", "0", "99999999999999999999999999", "-99999999999999999999",
                 "9223372036854775808", "1.5", "nan", "inf", "-inf", "true", "null",
                 "2026-01-01T00:00:00", "2026-13-45T99:99:99Z", "../../etc/passwd", "%00", "\x00",
                 "💥" * 50, "x" * 5000, "<script>alert(1)</script>", "' OR 1=1 --", "admin")
WEIRD_VALUES = (None, True, False, 0, -1, 1, 2 ** 63, 2 ** 64 + 7, -(2 ** 63) - 1, 10 ** 40, 1e308,
                -1e308, 0.5, "", "x", "x" * 70_000, [], {}, [1, 2, 3], [[0.0] * 6] * 6, {"a": 1},
                list(range(200_000)), "2026-01-01T00:00:00")


def _resolve(spec: dict, schema: dict) -> dict:
    while "$ref" in schema:
        name = schema["$ref"].rsplit("/", 1)[-1]
        schema = spec["components"]["schemas"][name]
    return schema


class Generator:
    """Values from a JSON schema, right or spoiled, from one seeded random stream."""

    def __init__(self, spec: dict, rng: random.Random):
        self.spec, self.rng = spec, rng

    def weird(self):
        return self.rng.choice(WEIRD_VALUES)

    def value(self, schema: dict, depth: int = 0):
        rng = self.rng
        schema = _resolve(self.spec, schema or {})
        if depth > 4 or rng.random() < 0.15:
            return self.weird()
        for key in ("anyOf", "oneOf", "allOf"):
            if key in schema:
                return self.value(rng.choice(schema[key]), depth + 1)
        if "enum" in schema:
            return rng.choice(schema["enum"]) if rng.random() < 0.8 else self.weird()
        if "const" in schema:
            return schema["const"]
        kind = schema.get("type")
        if kind == "object" or "properties" in schema:
            return self.obj(schema, depth)
        if kind == "array":
            items = schema.get("items") or schema.get("prefixItems", [{}])
            count = rng.choice((0, 1, 3, 6, 6, 6, 7, 50))
            if isinstance(items, list):
                return [self.value(i, depth + 1) for i in items]
            return [self.value(items, depth + 1) for _ in range(count)]
        if kind == "integer":
            return rng.choice((0, 1, -1, 7, 2 ** 31, 2 ** 63, 2 ** 63 - 1, -(2 ** 63), 10 ** 30))
        if kind == "number":
            return rng.choice((0.0, 0.001, -0.001, 1.0, 4448.0, 1e9, -1e9, 1e-300, 1e308))
        if kind == "boolean":
            return rng.random() < 0.5
        if kind == "string":
            if schema.get("format") == "date-time":
                return rng.choice(("2026-01-01T00:00:00Z", "2026-01-01T00:00:00", "yesterday"))
            return rng.choice(WEIRD_STRINGS)
        return self.weird()

    def obj(self, schema: dict, depth: int) -> dict:
        rng = self.rng
        properties = schema.get("properties", {})
        out = {}
        for name, sub in properties.items():
            if name in schema.get("required", ()) or rng.random() < 0.6:
                if rng.random() < 0.9:
                    out[name] = self.value(sub, depth + 1)
        if rng.random() < 0.2:
            out[rng.choice(("unknown", "__proto__", "x" * 300, "id"))] = self.weird()
        if properties and rng.random() < 0.1 and out:
            out.pop(rng.choice(sorted(out)))
        return out

    def string(self, schema: dict | None = None) -> str:
        schema = _resolve(self.spec, schema or {})
        if "enum" in schema and self.rng.random() < 0.6:
            return str(self.rng.choice(schema["enum"]))
        return self.rng.choice(WEIRD_STRINGS)


def _spoil(body_text: str, rng: random.Random) -> str:
    """Put a bare NaN/Infinity (invalid JSON that Python accepts) or break the text."""
    choice = rng.random()
    if choice < 0.4 and ":" in body_text:
        head, _, tail = body_text.partition(":")
        return f"{head}: {rng.choice(NAN_TEXTS)}, \"_\":{tail}" if tail.strip() not in ("", "}") \
            else f"{head}: {rng.choice(NAN_TEXTS)}}}"
    if choice < 0.7:
        return body_text[: max(0, len(body_text) // 2)]
    return rng.choice(("[]", "null", "\"text\"", "{", "\x00\x01", "{}" * 1000, "1" * 5000))


def _requests(spec: dict, gen: Generator, rng: random.Random):
    """(method, url, json_or_None, raw_or_None, who) tuples over every route."""
    for path, item in spec["paths"].items():
        for method, operation in item.items():
            method = method.upper()
            if method not in ("GET", "POST", "PUT", "PATCH", "DELETE"):
                continue
            params = operation.get("parameters", [])
            body_schema = (operation.get("requestBody", {}).get("content", {})
                           .get("application/json", {}).get("schema"))
            for _ in range(REQUESTS_PER_ROUTE):
                url = path
                for p in params:
                    if p["in"] == "path":
                        value = gen.string(p.get("schema"))
                        if p["name"] == "method" and rng.random() < 0.7:
                            value = rng.choice(sorted(COMMANDS))      # the worker's own refusals too
                        if p["name"] == "username" and value in PROTECTED_USERS:
                            value = "viewer1"
                        url = url.replace("{" + p["name"] + "}", quote(value, safe="") or "%20")
                query = {p["name"]: gen.string(p.get("schema")) for p in params
                         if p["in"] == "query" and rng.random() < 0.7}
                body = raw = None
                if body_schema is not None or rng.random() < 0.2:
                    body = gen.value(body_schema or {"type": "object"})
                    roll = rng.random()
                    if roll < 0.15:
                        raw = _spoil(json.dumps(body), rng)
                    elif roll < 0.18:
                        raw = "{\"pad\": \"" + "x" * rng.choice((70_000, 2_100_000)) + "\"}"
                if (method, path) in SESSION_ENDING:
                    who = rng.choice((None, "bogus"))
                else:
                    who = rng.choices(("admin", "operator1", "viewer1", None, "bogus"), (6, 2, 2, 1, 1))[0]
                yield method, url, query, body, raw, who


class LinkWatch(threading.Thread):
    """Samples the bridge's connection; any change or loss is a drop."""

    def __init__(self, bridge):
        super().__init__(daemon=True, name="fuzz-link-watch")
        self.bridge, self.first = bridge, bridge.client
        self.drops: list[str] = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.wait(0.02):
            client = self.bridge.client
            if client is not self.first or client is None or not client.connected:
                self.drops.append(time.strftime("%H:%M:%S"))
                self.first = client


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with running_app(tmp_path_factory.mktemp("api-fuzz") / "data", live=True) as api:
        yield api


def _headers(api, who, raw: bool) -> dict:
    headers = {"content-type": "application/json"} if raw else {}
    if who == "bogus":
        headers["Authorization"] = "Bearer not-a-token-" + "x" * 40
    elif who is not None:
        headers["Authorization"] = f"Bearer {api.tokens[who]}"
    return headers


def test_http_fuzz_no_500_no_hang_link_kept(api):
    rng = random.Random(SEED)
    spec = api.http.get("/openapi.json").json()
    gen = Generator(spec, rng)
    watch = LinkWatch(api.app.state.bridge)
    watch.start()
    failures, count, statuses = [], 0, {}
    with httpx.Client(base_url=api.server.base_url, timeout=TIMEOUT_S) as http:
        for method, url, query, body, raw, who in _requests(spec, gen, rng):
            count += 1
            kwargs = {"params": query, "headers": _headers(api, who, raw is not None)}
            if raw is not None:
                kwargs["content"] = raw.encode("utf-8", "surrogatepass")
            elif body is not None:
                kwargs["json"] = body
            try:
                response = http.request(method, url, **kwargs)
            except httpx.HTTPError as exc:
                failures.append(f"{method} {url}: {type(exc).__name__} {exc}")
                continue
            finally:
                http.cookies.clear()
            statuses[response.status_code] = statuses.get(response.status_code, 0) + 1
            if response.status_code >= 500:
                failures.append(f"{method} {url} {str(query)[:200]} {str(body)[:200]} {str(raw)[:100]} "
                                f"as {who}: {response.status_code} {response.text[:300]}")
    watch.stop.set()
    watch.join()
    print(f"{count} requests; statuses {dict(sorted(statuses.items()))}")
    assert count >= 2000
    assert not failures, f"{len(failures)} of {count} failed:\n" + "\n".join(failures[:40])
    assert not watch.drops, f"the worker link dropped at {watch.drops}"
    assert api.status()["pid"] > 0


def _ws_frames(gen: Generator, rng: random.Random, kind: str):
    for _ in range(rng.choice((1, 2, 4))):
        roll = rng.random()
        if roll < 0.08:
            yield "x" * rng.choice((70_000, 300_000))
        elif roll < 0.2:
            yield _spoil(json.dumps(gen.weird()), rng)
        elif kind == "telemetry":
            yield json.dumps({"signals": rng.choice((None, ["time"], ["nope"], gen.weird(), ["stroke"] * 500)),
                              "rate_hz": rng.choice((1e-7, 0, -1, 20, 1e9, "x", None, 2 ** 64)),
                              "history_s": rng.choice((0, 10, 60, 61, 1e12, -5, None, "x"))})
        else:
            yield json.dumps({"jsonrpc": rng.choice(("2.0", "1.0", None)), "id": gen.weird(),
                              "method": rng.choice(("status", "nope", "step", "move", "jog", "playlist",
                                                    "function", None, 7, "x" * 5000)),
                              "params": gen.value({"type": "object", "properties": {
                                  "target": {"type": "array", "items": {"type": "number"}},
                                  "pose": {"type": "array", "items": {"type": "number"}},
                                  "targets": {"type": "array", "items": {"type": "object"}},
                                  "actuator": {"type": "string"}, "delta_m": {"type": "number"}}})})


def test_websocket_fuzz_no_internal_error_no_hang_link_kept(api):
    rng = random.Random(SEED + 1)
    gen = Generator({"components": {"schemas": {}}}, rng)
    watch = LinkWatch(api.app.state.bridge)
    watch.start()
    failures, frames = [], 0
    for session in range(WS_SESSIONS):
        kind = rng.choice(("telemetry", "commands"))
        headers = {"Authorization": f"Bearer {api.tokens[rng.choice(('admin', 'operator1', 'viewer1'))]}"}
        try:
            ws = connect(f"{api.server.ws_url}/ws/{kind}", additional_headers=headers, open_timeout=10,
                         close_timeout=5, ping_interval=None, max_size=4 * 2 ** 20)
        except Exception as exc:  # noqa: BLE001 - any failure to open is a finding
            failures.append(f"session {session} {kind}: open failed: {exc!r}")
            continue
        with ws:
            for frame in _ws_frames(gen, rng, kind):
                frames += 1
                try:
                    ws.send(frame)
                    ws.recv(timeout=TIMEOUT_S)
                except ConnectionClosed as exc:
                    code = exc.rcvd.code if exc.rcvd is not None else 1006
                    if code in (1011, 1006):
                        failures.append(f"session {session} {kind}: closed {code} after {frame[:200]!r}")
                    break
                except TimeoutError:
                    failures.append(f"session {session} {kind}: no answer in {TIMEOUT_S} s to {frame[:200]!r}")
                    break
    watch.stop.set()
    watch.join()
    print(f"{WS_SESSIONS} websocket sessions, {frames} frames")
    assert not failures, "\n".join(failures[:40])
    assert not watch.drops, f"the worker link dropped at {watch.drops}"
    wait_until(lambda: api.status()["pid"] > 0, 10.0, message="the worker to answer")
