"""The simulated box's true calibration parameters, for the result's ``true`` column.

Only the simulation knows them: a real box's table has ``identified`` and
``identifiable`` only. In the order of :func:`full.parameter_names`, relative
to the model the calibration starts from (the geometry and LVDT gains in
use), SI; the instrument frame includes the readings' constant bias, which it
absorbs (exactly in position, to first order in rotation).
"""

from __future__ import annotations

import numpy as np

from control_worker.geometry import Geometry


def simulated_parameters(daq, geometry_in_use: Geometry, gains_in_use) -> np.ndarray | None:
    """θ of the simulated box behind ``daq`` relative to ``geometry_in_use`` and
    ``gains_in_use``, shape (54,); None when ``daq`` is no simulated box."""
    box = getattr(daq, "box", None)
    errors, true = getattr(box, "errors", None), getattr(box, "true_geometry", None)
    if errors is None or true is None:
        return None
    return np.concatenate(((true.base_pins_m - geometry_in_use.base_pins_m).reshape(-1),
                           (true.platform_pins_m - geometry_in_use.platform_pins_m).reshape(-1),
                           true.initial_lengths_m - geometry_in_use.initial_lengths_m,
                           (1.0 + errors.lvdt_gains) / (1.0 + np.asarray(gains_in_use)) - 1.0,
                           errors.frame + errors.bias))
