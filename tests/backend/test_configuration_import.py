"""A configuration import is a save: the name checked, the document stored as validated."""

from __future__ import annotations

import pytest

from backend_app_fixtures import ADMIN_PASSWORD, app_without_worker


@pytest.fixture(scope="module")
def backend(tmp_path_factory):
    with app_without_worker(tmp_path_factory.mktemp("configuration-import") / "data") as client:
        response = client.post("/api/auth/login", json={"username": "admin", "password": ADMIN_PASSWORD})
        client.cookies.clear()
        yield client, {"Authorization": f"Bearer {response.json()['token']}"}


def test_an_import_stores_the_document_the_validation_completed(backend):
    client, headers = backend
    partial = {"heartbeat_timeout_s": 3.0}
    saved = client.post("/api/configurations", headers=headers, json={"name": "saved", "document": partial})
    imported = client.post("/api/configurations/import", headers=headers,
                           json={"name": "imported", "document": partial, "version": 7})
    assert saved.status_code == imported.status_code == 201, imported.text
    assert imported.json()["document"] == saved.json()["document"] != partial
    stored = client.get("/api/configurations/imported", headers=headers).json()
    assert stored["version"] == 1 and stored["document"] == saved.json()["document"]
    assert stored["document"]["heartbeat_timeout_s"] == 3.0 and "ramp_hold" in stored["document"]


@pytest.mark.parametrize("name", ["", " leading", "trailing ", "new\nline", "tab\tbed", "bell\x07",
                                  "zero\u200bwidth", "x" * 101])
def test_an_import_checks_the_name_as_a_save_does(backend, name):
    client, headers = backend
    document = {"heartbeat_timeout_s": 3.0}
    imported = client.post("/api/configurations/import", headers=headers, json={"name": name, "document": document})
    saved = client.post("/api/configurations", headers=headers, json={"name": name, "document": document})
    assert imported.status_code == saved.status_code == 422, imported.text
    assert name not in [c["name"] for c in client.get("/api/configurations", headers=headers).json()]


@pytest.mark.parametrize("name", ["pier/axial", ".", ".."])
def test_a_name_its_own_address_could_not_reach_is_refused(backend, name):
    """Every configuration must be reachable at /api/configurations/{name}: a '/' (encoded or
    not, the router sees it as a separator) or a dot segment would make it unreachable."""
    client, headers = backend
    document = {"heartbeat_timeout_s": 3.0}
    for path in ("/api/configurations", "/api/configurations/import"):
        response = client.post(path, headers=headers, json={"name": name, "document": document})
        assert response.status_code == 422 and "configuration name" in response.json()["detail"], response.text
    assert name not in [c["name"] for c in client.get("/api/configurations", headers=headers).json()]


def test_a_name_with_other_punctuation_is_reachable(backend):
    client, headers = backend
    name = "RC pier #2 (axial 200 kN), 2026-12-24"
    assert client.post("/api/configurations", headers=headers,
                       json={"name": name, "document": {"heartbeat_timeout_s": 3.0}}).status_code == 201
    quoted = name.replace("#", "%23")
    assert client.get(f"/api/configurations/{quoted}", headers=headers).json()["name"] == name
