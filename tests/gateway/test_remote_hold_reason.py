"""A remote session's hold names it in the worker's ``cancel`` (``by``: "remote session <id>",
``reason``: the gateway's), in the form the worker validates: a client's session id or reason
with control characters or too long still holds the box, with those characters replaced."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from backend.services import remote_control
from backend.services.remote_control import RemoteControl
from control_worker.worker.params import Cancel


class _Bridge:
    def __init__(self):
        self.calls: list[tuple[str, dict]] = []

    def call(self, method: str, params: dict, while_waiting=None):
        self.calls.append((method, params))
        return {"phase": "idle"}


class _Session:
    def rollback(self):
        pass


@pytest.mark.parametrize(("session_id", "reason", "by", "said"), [
    ("coordinator", "client gone mid-step", "remote session coordinator", "client gone mid-step"),
    ("evil\x1b[2J", "idle\ntimeout", "remote session evil?[2J", "idle?timeout"),
    ("s" * 128, "r" * 300, "remote session " + "s" * 128, "r" * 256),
])
def test_a_remote_hold_names_its_session_in_a_cancel_the_worker_takes(monkeypatch, session_id, reason, by, said):
    monkeypatch.setattr(remote_control, "audit_remote", lambda *args, **kwargs: None)
    remote = RemoteControl(enabled=True, token="t")
    remote.holder = ("127.0.0.1:5000", session_id)
    state = SimpleNamespace(remote_control=remote, bridge=_Bridge())
    assert remote_control.hold_remote(state, _Session(), reason) == {"holding": True}
    [(method, params)] = state.bridge.calls
    assert method == "cancel" and params == {"by": by, "reason": said}
    assert Cancel.model_validate(params).describe() == f"cancelled by {by}: {said}"


def test_without_a_remote_holder_nothing_is_sent(monkeypatch):
    state = SimpleNamespace(remote_control=RemoteControl(enabled=True, token="t"), bridge=_Bridge())
    remote_control.hold_remote(state, _Session(), "idle timeout")
    assert state.bridge.calls == []
