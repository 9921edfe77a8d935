"""Which per-tick kernels run compiled.

``control_worker/_kernels.c`` (built by ``pip install``, see ``setup.py``)
holds compiled twins of a few plain-Python references: the kinematics core,
the simulated actuators and the ADC quantiser. Where the module is not built,
or ``LBCB_OM_PURE_PYTHON=1`` is set when an object is made, the references run
instead: same results, a few times slower (decision 002).
"""

from __future__ import annotations

import os

try:
    from control_worker import _kernels
except ImportError:           # not built (no C compiler at install time)
    _kernels = None


def kernel(name: str):
    """The compiled kernel ``name``, or ``None`` to use the reference."""
    if _kernels is None or os.environ.get("LBCB_OM_PURE_PYTHON") == "1":
        return None
    return getattr(_kernels, name)


def describe() -> str:
    """For the logs: which kernels objects made now would use, and why."""
    if _kernels is None:
        return "plain-Python references (control_worker._kernels is not built)"
    if kernel("KinematicsCore") is None:
        return "plain-Python references (LBCB_OM_PURE_PYTHON=1)"
    return "compiled (control_worker._kernels)"
