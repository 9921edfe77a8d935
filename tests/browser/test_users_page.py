"""The admin's Users page in Chromium: create a user, change the role, disable and
enable, set a new password, each confirmed first; the server's refusal (the last
admin) shown beside the table."""

from __future__ import annotations

import secrets

import httpx
import pytest
from playwright.sync_api import expect

pytestmark = pytest.mark.browser
NAME = f"page-user-{secrets.token_hex(3)}"       # a server shared by a repeated run may have the last one


def _account(server, username: str) -> dict:
    with server.client("admin") as admin:
        return next(u for u in admin.get("/api/users").json() if u["username"] == username)


def _confirm(page, title: str) -> None:
    dialog = page.locator("dialog.confirm")
    expect(dialog).to_contain_text(title)
    dialog.locator(".confirm-ok").click()
    expect(dialog).to_have_count(0)


def test_an_admin_creates_promotes_disables_and_resets_a_user(page_as, server):
    page = page_as("admin", "#/users")
    expect(page.locator("#users-table")).to_contain_text("admin")
    page.fill("#user-new-name", NAME)
    page.fill("#user-new-password", "page-password-1")
    page.select_option("#user-new-role", "viewer")
    page.click("#user-create")
    row = page.locator(f'#users-table tr[data-user="{NAME}"]')
    expect(row).to_contain_text("never")
    assert _account(server, NAME)["role"] == "viewer"

    # a role change asks first; Cancel puts the select back
    row.locator("select.user-role").select_option("operator")
    page.locator("dialog.confirm .confirm-cancel").click()
    expect(row.locator("select.user-role")).to_have_value("viewer")
    row.locator("select.user-role").select_option("operator")
    _confirm(page, f"Make {NAME} an operator?")
    expect(page.locator(".toast").last).to_contain_text("is now operator")
    assert _account(server, NAME)["role"] == "operator"

    # a new password ends the user's sessions
    token = httpx.post(f"{server.url}/api/auth/login", json={"username": NAME, "password": "page-password-1"},
                       timeout=15).json()["token"]
    page.locator(f'#users-table tr[data-user="{NAME}"] .user-reset').click()
    page.fill("#user-reset-password", "page-password-2")
    page.click("#user-reset-set")
    _confirm(page, f"Set a new password for {NAME}?")
    expect(page.locator(".toast").last).to_contain_text("their sessions ended")
    assert httpx.get(f"{server.url}/api/auth/me", headers={"Authorization": f"Bearer {token}"},
                     timeout=15).status_code == 401

    page.locator(f'#users-table tr[data-user="{NAME}"] .user-toggle').click()
    _confirm(page, f"Disable {NAME}?")
    expect(page.locator(f'#users-table tr[data-user="{NAME}"] .user-state')).to_have_text("disabled")
    assert _account(server, NAME)["disabled"] is True
    page.locator(f'#users-table tr[data-user="{NAME}"] .user-toggle').click()
    _confirm(page, f"Enable {NAME}?")
    expect(page.locator(f'#users-table tr[data-user="{NAME}"] .user-state')).to_have_text("enabled")

    # the last admin stays: the server's refusal is shown, the row unchanged
    page.locator('#users-table tr[data-user="admin"] .user-toggle').click()
    _confirm(page, "Disable admin?")
    expect(page.locator("#users-error")).to_contain_text("last enabled admin")
    expect(page.locator('#users-table tr[data-user="admin"] .user-state')).to_have_text("enabled")
