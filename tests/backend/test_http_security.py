"""The origin check and the security headers (backend/api/security.py), on a small app."""

from __future__ import annotations

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from backend.api.security import HttpSecurityMiddleware

OWN = "http://testserver"          # TestClient's Host is "testserver"
TRUSTED = "http://lab-pc:3000"


@pytest.fixture
def client():
    app = FastAPI()
    changes = []

    @app.post("/api/change")
    def change() -> dict:
        changes.append(1)
        return {"changed": len(changes)}

    @app.get("/api/read")
    def read() -> dict:
        return {"changes": len(changes)}

    @app.post("/api/auth/login")
    def login() -> dict:
        return {"token": "t"}

    app.add_middleware(HttpSecurityMiddleware, allowed_origins=[TRUSTED])
    with TestClient(app) as test_client:
        test_client.changes = changes
        yield test_client


@pytest.mark.parametrize("headers", [
    {"Origin": "http://testserver:8081"},             # another port of the same host: same site
    {"Origin": "http://evil.example"},
    {"Origin": "null"},
    {"Sec-Fetch-Site": "cross-site"},
    {"Sec-Fetch-Site": "same-site"},
    {"Origin": "https://testserver"},                  # another scheme is another origin
])
def test_a_foreign_page_cannot_change_anything(client, headers):
    response = client.post("/api/change", headers=headers)
    assert response.status_code == 403, headers
    assert "may not change anything" in response.json()["detail"] or "not allowed" in response.json()["detail"]
    assert client.changes == []                        # refused before the route ran
    assert response.headers["x-content-type-options"] == "nosniff"


@pytest.mark.parametrize("method", ["put", "patch", "delete"])
def test_every_state_changing_method_is_checked(client, method):
    assert client.request(method.upper(), "/api/change", headers={"Origin": "http://evil.example"}).status_code == 403


@pytest.mark.parametrize("headers", [
    {},                                                # curl, a script with a Bearer token
    {"Origin": OWN},
    {"Origin": OWN, "Sec-Fetch-Site": "same-origin"},
    {"Sec-Fetch-Site": "same-origin"},
    {"Sec-Fetch-Site": "none"},                         # typed in the address bar
    {"Origin": TRUSTED, "Sec-Fetch-Site": "cross-site"},  # an origin the settings trust
])
def test_own_trusted_and_non_browser_requests_pass(client, headers):
    assert client.post("/api/change", headers=headers).status_code == 200, headers


def test_reads_are_not_checked(client):
    assert client.get("/api/read", headers={"Origin": "http://evil.example"}).status_code == 200


def test_security_headers_on_every_response(client):
    for response in (client.get("/api/read"), client.get("/no/such/path"), client.post("/api/auth/login")):
        assert response.headers["x-content-type-options"] == "nosniff"
        assert response.headers["x-frame-options"] == "DENY"
        assert response.headers["content-security-policy"] == "frame-ancestors 'none'"
        assert response.headers["referrer-policy"] == "no-referrer"
    assert client.post("/api/auth/login").headers["cache-control"] == "no-store"
    assert "cache-control" not in client.get("/api/read").headers


def test_the_backend_checks_origins_and_sets_the_headers(tmp_path):
    from backend_app_fixtures import ADMIN_PASSWORD, app_without_worker

    credentials = {"username": "admin", "password": ADMIN_PASSWORD}
    with app_without_worker(tmp_path / "data") as backend:
        foreign = backend.post("/api/auth/login", json=credentials, headers={"Origin": "http://127.0.0.1:9999"})
        assert foreign.status_code == 403 and "lbcb_session" not in foreign.cookies
        login = backend.post("/api/auth/login", json=credentials, headers={"Origin": "http://testserver"})
        assert login.status_code == 200
        assert login.headers["cache-control"] == "no-store"
        health = backend.get("/api/health")
        for response in (login, health, foreign):
            assert response.headers["x-frame-options"] == "DENY"
            assert response.headers["x-content-type-options"] == "nosniff"
            assert response.headers["referrer-policy"] == "no-referrer"
