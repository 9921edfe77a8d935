"""The LBCB text protocol (DESIGN §7A; report §5.4.3, Table 5.1: NTCP's commands).

What UI-SimCor, the LBCB plugin and OpenFresco's ECLabVIEW speak: one message
per line, tokens separated by tabs, ``\\r\\n`` or ``\\n`` at the end. Every reply
begins ``OK\\t0\\t<id>\\t<command>`` or ``NOK\\t0\\t<id>\\t<reason>`` and echoes the
request's id (the transaction id for propose, execute and cancel)::

    open-session\\t<id>[\\t<api key>]            -> OK\\t0\\t<id>\\topen-session
    set-parameter\\t<id>\\t<name>\\t<value>       -> OK\\t0\\t<id>\\tset-parameter
    get-parameter\\t<id>\\t<address>\\t<name>     -> OK\\t0\\t<id>\\t<address>\\t<name>\\t<value>
    propose\\t<trans>\\t<address>\\t<axis>\\t<quantity>\\t<value>[\\t<axis>\\t<quantity>\\t<value>...]
            [\\t<address>\\t...]                  -> OK\\t0\\t<trans>\\tpropose\\tAccepted
    execute\\t<trans>                           -> OK\\t0\\t<trans>\\texecute\\tDone  (after convergence)
    get-control-point\\t<id>\\t<address>          -> OK\\t0\\t<id>\\t<address>\\tx\\tdisplacement\\t<v> ... z\\tmoment\\t<v>
    cancel\\t<trans>                            -> OK\\t0\\t<trans>\\tcancel
    close-session\\t<id>                        -> OK\\t0\\t<id>\\tclose-session  (then the connection closes)

Addresses: the station is module ``MDL-00-01``; each of its boxes is a control point of it,
``MDL-00-01:LBCB1`` (box A), ``MDL-00-01:LBCB2`` (box B), ``MDL-00-01:LBCB3`` (box C), as
UI-SimCor names a module's control points; ``MDL-00-01`` alone is box A (a station of one).
An address of a box the station does not have is refused. One session holds the whole
station: a proposal may name several boxes (an address block each), and its execute steps
every box it names at once, each on a thread of its own (one box's time, not the sum),
answered once every box has ended its step; targets, modes, get-control-point and the
``force`` answer are per box. A box a proposal names for the first time in the session
starts from its measured pose then, in displacement control. An execute that one box
refuses, or does not converge on, is NOK naming that box (``box B: ...``); the boxes that
converged are where their step left them (their session target with them), the others hold.

Values are SI (m, rad, N, N·m), written ``%.10e`` and read as plain decimal
numbers only (``[+-]digits[.digits][e[+-]digits]``: not ``1_0e-4``, ``nan`` or
``inf``, which Python's ``float`` would take). An axis is x, y or z; the
quantity displacement or rotation puts that DOF in displacement control, force
or moment in load control (mixed mode, report §5.3). A DOF a proposal does not
name keeps the session's previous target and mode (at open-session: the measured
pose, in displacement control). A proposal that is malformed, not finite,
names an unknown address, axis or quantity, names a DOF twice, or is outside a
limit is answered NOK with the reason, moves nothing, and an execute of that
transaction is NOK too. A transaction id can be proposed again: while it is
pending, the same targets and modes (a coordinator's retry) are ``Accepted``
again and other content is refused, the pending proposal unchanged either way;
after a refusal, a new proposal under that id is judged afresh.

The session parameter ``force`` chooses what get-control-point answers:
``set-parameter\t<id>\tforce\tmeasured`` (the default: the measured pose and
loads, for a coordinator that uses the measurement or corrects it itself, as
the built-in coordinator's text site does) or ``corrected`` (the pose and loads
at the session's target: Eq. 2.11 with the box's Jacobian on the
displacement-controlled DOFs, the DOFs in load control as measured). ``corrected`` is refused while the box
has no stiffness; any other value is refused; either way nothing changes.
``get-parameter\t<id>\t<address>\tforce`` answers the choice.
"""

from __future__ import annotations

import logging
import math
import re
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

from backend.gateway.access import AccessPolicy
from backend.gateway.mapping import FORCE_ANSWERS, MappingError, at_target
from backend.gateway.remote_box import BOX_IDS, DOF_COUNT, FIRST_BOX, RemoteRefused, StepResult, on_box

log = logging.getLogger(__name__)

#: The station's module.
MODULE = "MDL-00-01"
#: Address -> the station box it names: the module alone is box A, ``:LBCB<k>`` the k-th box.
ADDRESSES = {MODULE: FIRST_BOX, **{f"{MODULE}:LBCB{k}": box for k, box in enumerate(BOX_IDS, 1)}}
_ADDRESS_FORM = re.compile(r"MDL-\d{2}-\d{2}(:LBCB\d+)?")
AXES = {"x": 0, "y": 1, "z": 2}
#: quantity -> (offset of its DOF in [x, y, z, rx, ry, rz], control mode)
QUANTITIES = {"displacement": (0, "displacement"), "rotation": (3, "displacement"),
              "force": (0, "load"), "moment": (3, "load")}
#: The order of get-control-point's 12 triplets: measured pose, then loads.
CONTROL_POINT_ORDER = tuple((axis, quantity) for quantity in ("displacement", "rotation", "force", "moment")
                            for axis in ("x", "y", "z"))
MAX_TOKEN_CHARS = 128
MAX_PARAMETERS = 64
MAX_PARAMETER_VALUE_CHARS = 256
#: The session parameter that chooses what get-control-point answers (``FORCE_ANSWERS``).
FORCE_PARAMETER = "force"
#: What a session answers until it sets ``force``: the measurement (a coordinator corrects it).
DEFAULT_FORCE = "measured"
#: Refused transactions remembered, so that their execute is answered NOK for that reason.
REMEMBERED_REFUSALS = 32
_TOKEN = re.compile(r"[\x21-\x7e]+")
#: A plain decimal number: sign, digits with at most one point, an optional exponent. Not
#: Python's other spellings (``1_0e-4``, ``nan``, ``inf``, ``infinity``), which no coordinator writes.
_DECIMAL = re.compile(r"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?")


class ProtocolError(Exception):
    """A request answered NOK; ``reply_id`` is the id to echo ("-" when unreadable)."""

    def __init__(self, reason: str, reply_id: str = "-"):
        super().__init__(reason)
        self.reason, self.reply_id = reason, reply_id


def format_value(value: float) -> str:
    """A value as the protocol writes it: ``%.10e``."""
    return f"{value:.10e}"


def ok(reply_id: str, *tokens: str) -> str:
    """An OK reply line (without its end of line)."""
    return "\t".join(("OK", "0", reply_id) + tokens)


def nok(reply_id: str, reason: str) -> str:
    """A NOK reply line; tabs and line ends in ``reason`` become spaces."""
    return "\t".join(("NOK", "0", reply_id, re.sub(r"[\t\r\n]", " ", reason)))


def split_tokens(line: str) -> list[str]:
    """The tab-separated tokens of one line (its end of line removed).

    Raises
    ------
    ProtocolError
        Empty, or a token that is empty, too long or not printable ASCII.
    """
    line = line[:-1] if line.endswith("\n") else line
    line = line[:-1] if line.endswith("\r") else line
    tokens = line.split("\t")
    reply_id = tokens[1] if len(tokens) > 1 and _TOKEN.fullmatch(tokens[1]) and \
        len(tokens[1]) <= MAX_TOKEN_CHARS else "-"
    if not line:
        raise ProtocolError("empty message")
    for token in tokens:
        if not token or len(token) > MAX_TOKEN_CHARS or not _TOKEN.fullmatch(token):
            raise ProtocolError("malformed message: every token must be 1-128 printable characters, "
                                "separated by single tabs", reply_id)
    return tokens


def check_address(address: str, reply_id: str, boxes=(FIRST_BOX,)) -> str:
    """The box ``address`` names, or ``ProtocolError`` unless it names one of ``boxes`` (the station's)."""
    box = ADDRESSES.get(address)
    if box is None or box not in boxes:
        known = sorted(a for a, b in ADDRESSES.items() if b in boxes)
        form = "a box this station does not have" if _ADDRESS_FORM.fullmatch(address) else "not an address"
        raise ProtocolError(f"unknown address {address}: {form} (known: {', '.join(known)})", reply_id)
    return box


def parse_value(text: str, reply_id: str) -> float:
    """A finite plain decimal number (``_DECIMAL``), or ``ProtocolError``."""
    if not _DECIMAL.fullmatch(text):
        raise ProtocolError(f"value {text} is not a plain decimal number", reply_id)
    value = float(text)
    if not math.isfinite(value):
        raise ProtocolError(f"value {text} is not finite", reply_id)
    return value


def parse_proposal(tokens: list[str], reply_id: str, boxes=(FIRST_BOX,)) -> dict[str, dict[int, tuple[str, float]]]:
    """The DOFs a proposal names, by box: {box: {DOF index: (mode, value)}}, from the tokens after
    the transaction id (one or several address blocks of axis/quantity/value triplets; ``boxes``
    the station's).

    Raises
    ------
    ProtocolError
        Malformed, an unknown address, axis or quantity, a value that is not a
        finite number, or a DOF of one box named twice.
    """
    if not tokens:
        raise ProtocolError("propose names no address", reply_id)
    named: dict[str, dict[int, tuple[str, float]]] = {}
    k = 0
    while k < len(tokens):
        box = named.setdefault(check_address(tokens[k], reply_id, boxes), {})
        k += 1
        triplets = 0
        while k < len(tokens) and tokens[k] not in ADDRESSES and not _ADDRESS_FORM.fullmatch(tokens[k]):
            if k + 3 > len(tokens):
                raise ProtocolError("propose: an axis, a quantity and a value expected", reply_id)
            axis, quantity, text = tokens[k:k + 3]
            if axis not in AXES:
                raise ProtocolError(f"unknown axis {axis} (x, y or z)", reply_id)
            if quantity not in QUANTITIES:
                raise ProtocolError(f"unknown quantity {quantity} "
                                    f"(displacement, rotation, force or moment)", reply_id)
            offset, mode = QUANTITIES[quantity]
            dof = offset + AXES[axis]
            if dof in box:
                raise ProtocolError(f"DOF {axis} {quantity} named twice in one proposal", reply_id)
            box[dof] = (mode, parse_value(text, reply_id))
            k += 3
            triplets += 1
        if triplets == 0:
            raise ProtocolError(f"address block {tokens[k - 1]} has no axis", reply_id)
    return named


@dataclass
class Proposal:
    """An accepted proposal awaiting its execute: six SI targets and modes per box it names."""

    transaction: str
    targets: dict[str, tuple[list[float], list[str]]]


@dataclass
class BoxSession:
    """What a session keeps of one box of the station.

    Attributes
    ----------
    target, modes : list
        The box's session target and modes (a DOF a proposal does not name keeps them).
    stepped : StepResult or None
        The end of the box's step just executed: the get-control-point right after the execute
        answers with its measurement (the step's response, one call to the box less); any
        other command clears it, and any other get-control-point reads the box.
    jacobian : list of list of float or None
        The box's 6×6 Jacobian after its last step, once known (the step's answer, or asked).
    """

    target: list[float]
    modes: list[str] = field(default_factory=lambda: ["displacement"] * DOF_COUNT)
    stepped: StepResult | None = None
    jacobian: list[list[float]] | None = None


@dataclass
class TextSession:
    """One connection's conversation: parses each line, drives the station's boxes, answers.

    Parameters
    ----------
    box : RemoteBox
        The backend's interface to the station (or a fake); one box of it by
        ``remote_box.on_box``.
    client : str
        The client's address, ``host:port`` (for the audit).
    policy : AccessPolicy
        Its API key, when set, must be open-session's third token.
    boxes : tuple of str
        The station's box ids (``RemoteBox.boxes()``); one box A by default.

    Attributes
    ----------
    session : str or None
        The open session's id.
    closed : bool
        Set once close-session has been answered: the server closes the connection.
    on : dict of str to BoxSession
        Each box the session has addressed: its target, modes, last step's end, Jacobian.
    force : str
        What get-control-point answers (``set-parameter <id> force corrected|measured``):
        ``measured``, the measured pose and loads; ``corrected``, the pose and loads at
        the box's session target (Eq. 2.11 with the box's Jacobian, ``mapping.at_target``).
    """

    box: object
    client: str
    policy: AccessPolicy = field(default_factory=AccessPolicy)
    boxes: tuple[str, ...] = (FIRST_BOX,)
    session: str | None = None
    closed: bool = False
    parameters: dict[str, str] = field(default_factory=dict)
    on: dict[str, BoxSession] = field(default_factory=dict)
    pending: Proposal | None = None
    refused: OrderedDict = field(default_factory=OrderedDict)
    force: str = DEFAULT_FORCE

    def handle(self, line: str) -> str:
        """The reply (without end of line) to one received line."""
        reply_id = "-"
        try:
            tokens = split_tokens(line)
            reply_id = tokens[1] if len(tokens) > 1 else "-"
            handler = self._HANDLERS.get(tokens[0])
            if handler is None:
                raise ProtocolError(f"unknown command {tokens[0]}", tokens[1] if len(tokens) > 1 else "-")
            if len(tokens) < 2:
                raise ProtocolError(f"{tokens[0]} needs an id")
            if tokens[0] != "open-session" and self.session is None:
                raise ProtocolError("no session open: open-session first", tokens[1])
            if tokens[0] != "get-control-point":
                for known in self.on.values():
                    known.stepped = None
            return handler(self, tokens)
        except ProtocolError as exc:
            return nok(exc.reply_id, exc.reason)
        except RemoteRefused as exc:            # e.g. the backend not answering a query
            return nok(reply_id, exc.reason)

    def end(self, reason: str) -> None:
        """The connection is gone (or timed out): every box holds and remote control is released."""
        if self.session is None:
            return
        self.session = None
        self.pending = None
        try:
            self.box.hold(reason)
        except RemoteRefused as exc:
            log.error("the box could not be told to hold (%s): %s", reason, exc.reason)
        finally:
            self.box.close()

    # -- the station's boxes -------------------------------------------------------
    def _named(self, box: str, reason: str) -> str:
        """``reason`` naming its box when the station has several."""
        return reason if len(self.boxes) == 1 else f"box {box}: {reason}"

    def _on(self, box: str, reply_id: str) -> BoxSession:
        """What the session keeps of ``box``; a box first addressed starts at its measured pose."""
        if box not in self.on:
            try:
                pose, _ = on_box(self.box, box).measured()
            except RemoteRefused as exc:
                raise ProtocolError(self._named(box, exc.reason), reply_id) from None
            self.on[box] = BoxSession(list(pose))
        return self.on[box]

    # -- commands ------------------------------------------------------------------
    def _open(self, tokens: list[str]) -> str:
        reply_id = tokens[1]
        if len(tokens) > 3:
            raise ProtocolError("open-session takes an id and, optionally, an API key", reply_id)
        if self.session is not None:
            raise ProtocolError(f"session {self.session} is already open", reply_id)
        if not self.policy.api_key_matches(tokens[2] if len(tokens) == 3 else None):
            raise ProtocolError("API key missing or wrong", reply_id)
        try:
            self.box.open(self.client, reply_id)
        except RemoteRefused as exc:
            raise ProtocolError(exc.reason, reply_id) from None
        self.on = {}
        try:
            self._on(FIRST_BOX, reply_id)
        except ProtocolError:
            self.box.close()
            raise
        self.session = reply_id
        return ok(reply_id, "open-session")

    def _set_parameter(self, tokens: list[str]) -> str:
        reply_id = tokens[1]
        if len(tokens) != 4:
            raise ProtocolError("set-parameter takes an id, a name and a value", reply_id)
        name, value = tokens[2], tokens[3]
        if name == FORCE_PARAMETER:
            return self._set_force(reply_id, value)
        if name not in self.parameters and len(self.parameters) >= MAX_PARAMETERS:
            raise ProtocolError(f"at most {MAX_PARAMETERS} parameters", reply_id)
        self.parameters[name] = value[:MAX_PARAMETER_VALUE_CHARS]
        return ok(reply_id, "set-parameter")

    def _set_force(self, reply_id: str, value: str) -> str:
        """Choose what get-control-point answers; ``corrected`` needs every box's Jacobian now."""
        if value not in FORCE_ANSWERS:
            raise ProtocolError(f"force is {' or '.join(FORCE_ANSWERS)}, not {value}", reply_id)
        if value == "corrected":
            for box in self.boxes:
                self._jacobian(box, reply_id)
        self.force = value
        return ok(reply_id, "set-parameter")

    def _get_parameter(self, tokens: list[str]) -> str:
        reply_id = tokens[1]
        if len(tokens) != 4:
            raise ProtocolError("get-parameter takes an id, an address and a name", reply_id)
        address, name = tokens[2], tokens[3]
        check_address(address, reply_id, self.boxes)
        if name == FORCE_PARAMETER:
            return ok(reply_id, address, name, self.force)
        if name not in self.parameters:
            raise ProtocolError(f"unknown parameter {name}", reply_id)
        return ok(reply_id, address, name, self.parameters[name])

    def _propose(self, tokens: list[str]) -> str:
        transaction = tokens[1]
        if self.pending is not None and self.pending.transaction == transaction:
            return self._propose_again(tokens)
        try:
            if self.pending is not None:
                raise ProtocolError(f"transaction {self.pending.transaction} is pending: execute or cancel it",
                                    transaction)
            targets = self._proposed(tokens)
            for box, (target, modes) in targets.items():
                try:
                    on_box(self.box, box).check(target, modes)
                except RemoteRefused as exc:
                    raise ProtocolError(self._named(box, exc.reason), transaction) from None
        except ProtocolError as exc:
            self._remember_refusal(transaction, exc.reason)
            raise
        self.refused.pop(transaction, None)
        self.pending = Proposal(transaction, targets)
        return ok(transaction, "propose", "Accepted")

    def _propose_again(self, tokens: list[str]) -> str:
        """A propose under the pending transaction's id (a coordinator's retry): the same
        content (the same targets and modes) is accepted again, other content refused; the
        pending proposal stays as it was."""
        if self._proposed(tokens) != self.pending.targets:
            raise ProtocolError(f"transaction {self.pending.transaction} is pending with other content: "
                                "execute or cancel it", self.pending.transaction)
        return ok(self.pending.transaction, "propose", "Accepted")

    def _proposed(self, tokens: list[str]) -> dict[str, tuple[list[float], list[str]]]:
        """The six targets and modes a propose asks of each box it names (the DOFs it does not
        name unchanged)."""
        targets = {}
        for box, named in parse_proposal(tokens[2:], tokens[1], self.boxes).items():
            known = self._on(box, tokens[1])
            target, modes = list(known.target), list(known.modes)
            for dof, (mode, value) in named.items():
                target[dof], modes[dof] = value, mode
            targets[box] = (target, modes)
        return targets

    def _execute(self, tokens: list[str]) -> str:
        transaction = tokens[1]
        if len(tokens) != 2:
            raise ProtocolError("execute takes a transaction id", transaction)
        if transaction in self.refused:
            raise ProtocolError(f"transaction {transaction} was refused: {self.refused[transaction]}",
                                transaction)
        if self.pending is None or self.pending.transaction != transaction:
            raise ProtocolError(f"no proposal {transaction} to execute", transaction)
        proposal, self.pending = self.pending, None
        failures = []
        for box, outcome in self._step_each(proposal.targets).items():
            if isinstance(outcome, RemoteRefused):
                failures.append(self._named(box, outcome.reason))
            elif not outcome.converged:
                failures.append(self._named(box, "the step did not converge; the box holds"))
            else:
                known = self.on[box]
                known.target, known.modes = proposal.targets[box]
                known.stepped, known.jacobian = outcome, outcome.stiffness
        if failures:
            raise ProtocolError("; ".join(failures), transaction)
        return ok(transaction, "execute", "Done")

    def _step_each(self, targets: dict[str, tuple[list[float], list[str]]]) -> dict:
        """Step every box of ``targets``: one here, several at once (a thread each), every one
        waited for. Each box's StepResult or RemoteRefused, in box order; any other error (the
        client gone mid-step) is raised once all have ended."""
        outcomes: dict = {}

        def step(box: str) -> None:
            try:
                outcomes[box] = on_box(self.box, box).step(*targets[box])
            except BaseException as exc:  # noqa: BLE001 - a refusal is answered, anything else raised below
                outcomes[box] = exc

        if len(targets) == 1:
            step(next(iter(targets)))
        else:
            threads = [threading.Thread(target=step, args=(box,), name=f"text-gateway-step-{box}", daemon=True)
                       for box in targets]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
        for box in sorted(outcomes):
            if not isinstance(outcomes[box], (StepResult, RemoteRefused)):
                raise outcomes[box]
        return {box: outcomes[box] for box in sorted(outcomes)}

    def _get_control_point(self, tokens: list[str]) -> str:
        reply_id = tokens[1]
        if len(tokens) != 3:
            raise ProtocolError("get-control-point takes an id and an address", reply_id)
        address = tokens[2]
        box = check_address(address, reply_id, self.boxes)
        known = self._on(box, reply_id)
        if known.stepped is not None:
            pose, loads, known.stepped = known.stepped.measured, known.stepped.loads, None
        else:
            pose, loads = on_box(self.box, box).measured()
        if self.force == "corrected":
            pose, loads = self._at_target(box, pose, loads, reply_id)
        values = list(pose) + list(loads)
        triplets = []
        for k, (axis, quantity) in enumerate(CONTROL_POINT_ORDER):
            triplets += [axis, quantity, format_value(values[k])]
        return ok(reply_id, address, *triplets)

    def _at_target(self, box: str, pose, loads, reply_id: str):
        """The pose and loads at the box's session target (Eq. 2.11), for ``force corrected``."""
        known = self.on[box]
        try:
            return at_target(known.target, known.modes, pose, loads, self._jacobian(box, reply_id))
        except MappingError as exc:
            raise ProtocolError(f"the force at the target: {exc}", reply_id) from None

    def _jacobian(self, box: str, reply_id: str) -> list[list[float]]:
        """The box's Jacobian after its last step: the step's, else asked for (``RemoteRefused``
        when the box has none)."""
        known = self._on(box, reply_id)
        if known.jacobian is None:
            try:
                known.jacobian = on_box(self.box, box).stiffness()
            except RemoteRefused as exc:
                raise RemoteRefused(self._named(box, exc.reason)) from None
        return known.jacobian

    def _cancel(self, tokens: list[str]) -> str:
        transaction = tokens[1]
        if len(tokens) != 2:
            raise ProtocolError("cancel takes a transaction id", transaction)
        if self.pending is None or self.pending.transaction != transaction:
            raise ProtocolError(f"no proposal {transaction} to cancel", transaction)
        self.pending = None
        return ok(transaction, "cancel")

    def _close(self, tokens: list[str]) -> str:
        reply_id = tokens[1]
        self.session = None
        self.pending = None
        self.closed = True
        try:
            self.box.close()
        except RemoteRefused as exc:
            raise ProtocolError(exc.reason, reply_id) from None
        return ok(reply_id, "close-session")

    def _remember_refusal(self, transaction: str, reason: str) -> None:
        self.refused[transaction] = reason
        self.refused.move_to_end(transaction)
        while len(self.refused) > REMEMBERED_REFUSALS:
            self.refused.popitem(last=False)

    _HANDLERS = {"open-session": _open, "set-parameter": _set_parameter, "get-parameter": _get_parameter,
                 "propose": _propose, "execute": _execute, "get-control-point": _get_control_point,
                 "cancel": _cancel, "close-session": _close}
