"""Remote control is never left held by a session that did not open: an ``open`` the backend
could not decide before the gateway gave up is refused there with nothing recorded (and the
gateway abandons it), an ``open`` whose answer cannot be delivered is undone, and a close
releases its own session's hold alone. The real link, ``remote_control`` and a database;
a hybrid engine stand-in whose ``local_box_run`` is as slow as a test makes it."""

from __future__ import annotations

import json
import socket
import threading
import time
from types import SimpleNamespace

import pytest
from sqlalchemy import select

from backend.db.models import Event
from backend.db.session import make_engine, make_sessionmaker, upgrade_to_head
from backend.gateway.remote_box import BackendRemoteBox, NoAnswer, RemoteRefused
from backend.runtime.gateway_link import GatewayLink
from backend.services.remote_control import RemoteControl

TOKEN = "t0ken"
#: The gateway's wait for an answer in these tests, s (10 s in service).
SHORT_S = 0.5


def wait_until(predicate, timeout_s: float, message: str):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out after {timeout_s} s waiting for {message}"
        time.sleep(0.02)


class _SlowHybridEngine:
    """``local_box_run`` waits for ``release`` (as it waited for a hybrid run's start), then
    says no run drives the box; ``returned`` counts the calls that came back."""

    def __init__(self):
        self.release = threading.Event()
        self.release.set()
        self.entered = threading.Event()
        self.returned = 0

    def local_box_run(self):
        self.entered.set()
        assert self.release.wait(30)
        self.returned += 1
        return None


@pytest.fixture()
def backend(tmp_path):
    url = f"sqlite:///{tmp_path / 'open.sqlite3'}"
    upgrade_to_head(url)
    engine = make_engine(url)
    state = SimpleNamespace(remote_control=RemoteControl(enabled=True, token=TOKEN),
                            sessionmaker=make_sessionmaker(engine), hybrid_runs=_SlowHybridEngine())
    link = GatewayLink(state, TOKEN)
    link.start()
    state.link = link
    yield state
    state.hybrid_runs.release.set()
    link.stop()
    engine.dispose()


def _messages(state, kind: str) -> list[str]:
    with state.sessionmaker() as session:
        return [e.message for e in session.scalars(select(Event).where(Event.kind == kind).order_by(Event.id))]


def test_an_open_the_backend_decides_too_late_is_refused_and_leaves_no_holder(backend):
    hybrid = backend.hybrid_runs
    hybrid.release.clear()
    late = BackendRemoteBox(backend.link.path, TOKEN, link_timeout_s=SHORT_S)
    with pytest.raises(NoAnswer, match="did not answer"):
        late.open("127.0.0.1:5000", "late")
    hybrid.release.set()                             # the slow thing ends after the gateway gave up
    wait_until(lambda: hybrid.returned == 1, 30, message="the late open to be decided")
    late._abandoning.join(30)
    assert backend.remote_control.report()["holder"] is None
    assert _messages(backend, "remote-open") == []
    other = BackendRemoteBox(backend.link.path, TOKEN, link_timeout_s=SHORT_S)
    other.open("127.0.0.1:6000", "next")             # a second client is not locked out
    assert backend.remote_control.report()["holder"] == {"client": "127.0.0.1:6000", "session": "next"}
    other.close()
    assert backend.remote_control.report()["holder"] is None


def test_a_retry_of_the_same_session_keeps_the_hold_its_own_open_took(backend):
    """The abandon of an unanswered open goes before the next open: it never releases a
    hold the retry took."""
    hybrid = backend.hybrid_runs
    hybrid.release.clear()
    box = BackendRemoteBox(backend.link.path, TOKEN, link_timeout_s=SHORT_S)
    with pytest.raises(NoAnswer):
        box.open("127.0.0.1:5000", "again")
    hybrid.release.set()
    box.open("127.0.0.1:5000", "again")
    wait_until(lambda: hybrid.returned == 2, 30, message="both opens decided")
    assert backend.remote_control.report()["holder"] == {"client": "127.0.0.1:5000", "session": "again"}


def test_an_open_whose_answer_cannot_be_delivered_is_undone_and_audited(backend):
    hybrid = backend.hybrid_runs
    hybrid.release.clear()
    with socket.socket(socket.AF_UNIX) as raw:
        raw.connect(str(backend.link.path))
        lines = raw.makefile("rb")
        raw.sendall(json.dumps({"token": TOKEN}).encode() + b"\n")
        assert json.loads(lines.readline()) == {"linked": True}
        request = {"call": "open", "args": {"client": "127.0.0.1:5000", "session": "gone", "timeout_s": 30.0}}
        raw.sendall(json.dumps(request).encode() + b"\n")
        assert hybrid.entered.wait(10)
        lines.close()
    hybrid.release.set()                             # decided in time, but nobody is there to hear it
    wait_until(lambda: _messages(backend, "remote-close"), 30, message="the open undone")
    assert backend.remote_control.report()["holder"] is None
    [undone] = _messages(backend, "remote-close")
    assert "session gone: open undone: its answer could not be delivered" in undone
    box = BackendRemoteBox(backend.link.path, TOKEN, link_timeout_s=SHORT_S)
    box.open("127.0.0.1:6000", "next")
    assert backend.remote_control.report()["holder"]["session"] == "next"


def test_a_close_releases_its_own_session_alone(backend):
    holder = BackendRemoteBox(backend.link.path, TOKEN)
    holder.open("127.0.0.1:5000", "holder")
    stranger = BackendRemoteBox(backend.link.path, TOKEN)
    assert stranger._call("close", {"client": "127.0.0.1:5000", "session": "other"}) == {"closed": False}
    assert stranger._call("close", {"client": "127.0.0.1:7000", "session": "holder"}) == {"closed": False}
    stranger.close()                                 # it opened nothing: nothing is sent
    assert backend.remote_control.report()["holder"]["session"] == "holder"
    with pytest.raises(RemoteRefused, match="another remote session"):
        stranger.open("127.0.0.1:7000", "second")
    holder.close()
    assert backend.remote_control.report()["holder"] is None
    assert len(_messages(backend, "remote-close")) == 1


@pytest.mark.parametrize("timeout_s", [0.0, 0.1, 61.0, "soon"])
def test_an_open_without_a_usable_wait_is_refused_before_anything_is_asked(backend, timeout_s):
    box = BackendRemoteBox(backend.link.path, TOKEN)
    with pytest.raises(RemoteRefused, match="bad arguments for open"):
        box._call("open", {"client": "127.0.0.1:5000", "session": "s", "timeout_s": timeout_s})
    with pytest.raises(RemoteRefused, match="bad arguments for open"):
        box._call("open", {"client": "127.0.0.1:5000", "session": "s"})
    assert not backend.hybrid_runs.entered.is_set() and backend.remote_control.holder is None


def test_a_holder_the_gateway_no_longer_reports_is_released(backend, monkeypatch):
    # A gateway killed (and restarted by its supervisor) while a session held control forgets
    # that session: its next report lists every connection it has, and the holder is not among
    # them. The hold is released then (audited), so the next coordinator can open; a report
    # sent while the open was still being answered (within the grace) leaves it alone.
    from backend.services import remote_control
    box = BackendRemoteBox(backend.link.path, TOKEN, link_timeout_s=5.0)
    box.open("127.0.0.1:5000", "gone")
    assert backend.remote_control.holder == ("127.0.0.1:5000", "gone")
    box.report_sessions([])                                           # just after the open: too soon to tell
    assert backend.remote_control.holder == ("127.0.0.1:5000", "gone")
    box.report_sessions([{"protocol": "text", "client": "127.0.0.1:5000", "session": "gone", "connected_s": 1.0}])
    assert backend.remote_control.holder == ("127.0.0.1:5000", "gone")
    monkeypatch.setattr(remote_control, "HOLDER_REPORT_GRACE_S", 0.0)
    box.report_sessions([{"protocol": "text", "client": "127.0.0.1:5000", "session": "gone", "connected_s": 2.0}])
    assert backend.remote_control.holder == ("127.0.0.1:5000", "gone")     # still listed: still held
    box.report_sessions([{"protocol": "text", "client": "127.0.0.1:5001", "session": None, "connected_s": 0.1}])
    assert backend.remote_control.holder is None
    assert any("no longer reported by the gateway" in m for m in _messages(backend, "remote-close"))
    BackendRemoteBox(backend.link.path, TOKEN, link_timeout_s=5.0).open("127.0.0.1:5001", "next")
    assert backend.remote_control.holder == ("127.0.0.1:5001", "next")
