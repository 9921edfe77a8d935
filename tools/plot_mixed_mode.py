"""Plot the three mixed-mode experiments like the report's Figs. 5.11, 5.13, 5.14.

Runs each scenario on the simulated box and writes ``docs/mixed-mode-<name>.png``:
step histories of the driven displacement and the axial force, the driven load
and the axial displacement, the hysteresis, and the axial displacement against
the driven displacement. Usage: ``python tools/plot_mixed_mode.py [NAME ...]``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from control_worker.scenarios import SCENARIOS, run_scenario  # noqa: E402

FIGURES = {  # scenario: (report figure, driven axis)
    "aluminum-lateral-axial": ("Fig. 5.11", 0),
    "rc-pier-lateral-axial": ("Fig. 5.13", 0),
    "rc-pier-torsion-axial": ("Fig. 5.14", 5),
}
DOCS = Path(__file__).resolve().parents[1] / "docs"


def plot(name: str) -> Path:
    figure, axis = FIGURES[name]
    steps = run_scenario(name)
    n = np.arange(1, len(steps) + 1)
    rotation = axis >= 3
    scale_u, unit_u = (180 / math.pi, "deg") if rotation else (1e3, "mm")
    scale_f, unit_f = (1.0, "N·m") if rotation else (1e-3, "kN")
    label_u = "θz" if rotation else "x"
    label_f = "Mz" if rotation else "Fx"
    target = np.array([s.target[axis] for s in steps]) * scale_u
    u = np.array([s.measured[axis] for s in steps]) * scale_u
    f = np.array([s.loads[axis] for s in steps]) * scale_f
    z = np.array([s.measured[2] for s in steps]) * 1e3
    fz = np.array([s.loads[2] for s in steps])
    fz_target = np.array([s.target[2] for s in steps])

    fig, ax = plt.subplots(3, 2, figsize=(10, 10), constrained_layout=True)
    ax[0, 0].plot(n, target, "k--", label="target")
    ax[0, 0].plot(n, u, "o-", ms=3, label="measured")
    ax[0, 0].set(xlabel="step", ylabel=f"{label_u} ({unit_u})", title="(a) driven displacement")
    ax[0, 0].legend()
    ax[0, 1].plot(n, fz_target, "k--", label="target")
    ax[0, 1].plot(n, fz, "o-", ms=3, label="measured")
    ax[0, 1].set(xlabel="step", ylabel="Fz (N)", title="(b) axial force, load control")
    ax[0, 1].legend()
    ax[1, 0].plot(n, f, "o-", ms=3)
    ax[1, 0].set(xlabel="step", ylabel=f"{label_f} ({unit_f})", title="(c) driven load")
    ax[1, 1].plot(n, z, "o-", ms=3)
    ax[1, 1].set(xlabel="step", ylabel="z (mm, + down)", title="(d) axial displacement")
    ax[2, 0].plot(u, f, "o-", ms=3)
    ax[2, 0].set(xlabel=f"{label_u} ({unit_u})", ylabel=f"{label_f} ({unit_f})", title="(e) hysteresis")
    ax[2, 1].plot(u, z, "o-", ms=3)
    ax[2, 1].set(xlabel=f"{label_u} ({unit_u})", ylabel="z (mm)", title="(f) axial vs driven displacement")
    for a in ax.flat:
        a.grid(alpha=0.3)
    fig.suptitle(f"{SCENARIOS[name].description}\n(simulated; compare the report's {figure})")
    out = DOCS / f"mixed-mode-{name}.png"
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


if __name__ == "__main__":
    for chosen in sys.argv[1:] or FIGURES:
        print(plot(chosen))
