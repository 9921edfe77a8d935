"""The gateway's one way to the box: the backend's internal interface.

Both protocols (text and binary) drive the box through a ``RemoteBox``: six
control-point DOFs in SI units (m, rad, N, N·m) in the order
``[x, y, z, rx, ry, rz]``, each in ``"displacement"`` or ``"load"`` control::

    open(client, session)    claim remote control, or RemoteRefused
    check(target, modes)     RemoteRefused if a step there would be refused (nothing moves)
    step(target, modes)      -> StepResult once converged; RemoteRefused (nothing moved)
    measured()               -> (pose 6, loads 6)
    stiffness()              -> 6x6 (the mixed-mode controller's Broyden Jacobian)
    hold(reason)             the box holds (idle timeout, a client gone mid-step)
    close()                  release remote control
"""

from __future__ import annotations

from dataclasses import dataclass

DOF_COUNT = 6
MODES = ("displacement", "load")


class RemoteRefused(Exception):
    """A remote command the box did not carry out; nothing moved.

    Parameters
    ----------
    reason : str
        Why, in a few words, as the protocols put it in their refusal.
    """

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class StepResult:
    """What a converged (or held) step left.

    Attributes
    ----------
    measured : list of float
        Control-point pose, 6 values (m, rad).
    loads : list of float
        Control-point loads, 6 values (N, N·m).
    converged : bool
        Whether the step converged within its tolerances.
    """

    measured: list[float]
    loads: list[float]
    converged: bool
