"""The one base class of everything a control tick raises.

:meth:`StepRunner.tick <control_worker.control.step_runner.StepRunner.tick>`
ends an activity by raising a :class:`StepFault` (a limit trip, a convergence
or auto-balance timeout, a mixed-mode step that did not converge), always
after the command has been set to hold position. A caller that runs ticks in
a loop catches this one class.
"""

from __future__ import annotations


class StepFault(RuntimeError):
    """An activity ended by a fault; the command holds position."""


class TrajectoryFault(StepFault):
    """A continuous trajectory could not go on (its source late, a load axis running away);
    the box holds at the measured strokes."""
