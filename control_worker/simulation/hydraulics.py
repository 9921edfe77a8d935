"""The six actuators' hydraulics and the moving mass, on plain floats.

Per actuator j, with x the true piston stroke, v its speed, p the load
pressure p_A − p_B and s the valve spool (−1..1):

- the command DAC: c = round(command / q)·q within ± the stroke range;
- the analog P loop asks the valve for i = Kp·(c − (1 + g)·x) + null (±1;
  closed if not a number), g the LVDT's gain error; the spool lags it,
  s += α·(i − s), α = h/τ;
- the valve's load flow (orifice law, a critically lapped four-way valve):
  Q = K_q·s·√(1 − sgn(s)·p/Ps), the root taken with the sign of its argument
  (oil flows back to the supply when the load pressure exceeds it); Q = 0 with
  the pressure off (valves closed), the oil column still compressible;
- the oil column: ṗ = β·(1/V_A + 1/V_B)·(Q − A·v − C_l·p), V_A,B = V_dead + A·(h ± x);
- the mass: M·ẍ = A·p − f_ext − b·v, with M = m_p·I + J⁻ᵀ·M_c·J⁻¹ the
  piston masses plus the platform's rigid-body mass seen in actuator space
  (``reflected``), and f_ext the actuator forces that carry the specimen's
  loads. Within a tick f_ext = f₀ + K·(x − x₀), f₀ the exact statics at the
  tick's start and K = J⁻ᵀ·K_c·J⁻¹ the specimen's elastic stiffness in actuator
  space (it bounds the tangent, so the prediction is stable; the box recomputes
  f₀ from the specimen every tick);
- mechanical end stops at ± the stroke range.

The tick is cut into ``substeps`` of h = dt/substeps, each integrated by
semi-implicit Euler (velocity first, then position), enough substeps to keep
ω_max·h ≤ 0.2 for the stiffest mode (``substeps_for``). The load cell reads the
rod force A·p − b·v − m_p·ẍ.

:class:`HydraulicsReference` is the reference; ``_kernels.HydraulicsCore``
its compiled twin, operation for operation (the tests hold them bit for bit).
"""

from __future__ import annotations

import math

import numpy as np

PRESSURE_OFF, PRESSURE_LOW, PRESSURE_HIGH = 0, 1, 2
# ω_max·h per substep: semi-implicit Euler is stable to 2, accurate well below.
MAX_OMEGA_H = 0.2
# A stiffest mode above this means masses no real box has (and ~60 substeps per ms).
MAX_MODE_HZ = 2000.0


class HydraulicsReference:
    """Six actuators' DAC, loop, valve, oil column and piston (module docstring).

    Parameters (six values each unless said)
    ----------
    area_m2, half_stroke_m, dead_volume_m3, flow_gain_m3_s, leakage_m3_s_pa,
    null_offset, lvdt_scale, dac_step_m
        Piston area, stroke range ±h, dead volume per chamber, no-load flow at
        full opening and high pressure, cross-port leakage coefficient, valve
        null, 1 + LVDT gain error, DAC step.
    kp, supply_pa, bulk_pa, damping_n_s_m, piston_mass_kg, low_ratio, spool_tau_s
        Scalars: loop gain (1/m), high supply pressure, effective bulk modulus,
        seal damping, piston mass, low/high supply pressure, spool time constant.
    """

    def __init__(self, area_m2, half_stroke_m, dead_volume_m3, flow_gain_m3_s, leakage_m3_s_pa,
                 null_offset, lvdt_scale, dac_step_m, kp, supply_pa, bulk_pa, damping_n_s_m,
                 piston_mass_kg, low_ratio, spool_tau_s):
        six = [area_m2, half_stroke_m, dead_volume_m3, flow_gain_m3_s, leakage_m3_s_pa,
               null_offset, lvdt_scale, dac_step_m]
        if any(len(v) != 6 for v in six):
            raise ValueError("every per-actuator parameter needs 6 values")
        (self._area, self._half, self._dead, self._kq, self._leak, self._null, self._scale,
         self._dac) = ([float(x) for x in v] for v in six)
        self._kp, self._ps, self._bulk = float(kp), float(supply_pa), float(bulk_pa)
        self._damping, self._mp = float(damping_n_s_m), float(piston_mass_kg)
        self._low, self._tau = float(low_ratio), float(spool_tau_s)
        self.strokes = [0.0] * 6          # true piston strokes x (m)
        self.velocities = [0.0] * 6
        self.pressures = [0.0] * 6        # load pressures p_A − p_B (Pa)
        self.spools = [0.0] * 6
        self.valves = [0.0] * 6           # what each loop asks of its valve
        self.commands = [0.0] * 6         # the DAC's output (m)
        self.oil_delivered = [0.0] * 6    # ∫Q dt through each valve (m³)
        self._accel = [0.0] * 6
        self._minv = [[1.0 / self._mp if j == k else 0.0 for k in range(6)] for j in range(6)]
        self._kact = [[0.0] * 6 for _ in range(6)]

    # ---- set-up ---------------------------------------------------------------------------
    def set_dynamics(self, inverse_mass, stiffness) -> None:
        """M⁻¹ (1/kg) and the specimen's K (N/m) in actuator space, 36 values each, row-major."""
        minv, kact = [float(v) for v in inverse_mass], [float(v) for v in stiffness]
        if len(minv) != 36 or len(kact) != 36:
            raise ValueError("inverse mass and stiffness need 36 values each")
        self._minv = [minv[6 * j:6 * j + 6] for j in range(6)]
        self._kact = [kact[6 * j:6 * j + 6] for j in range(6)]

    def set_state(self, strokes, pressures) -> None:
        """Pistons at rest at true ``strokes`` (m) holding load ``pressures`` (Pa)."""
        self.strokes = [float(v) for v in strokes]
        self.pressures = [float(v) for v in pressures]
        self.velocities = [0.0] * 6
        self._accel = [0.0] * 6

    def write_commands(self, commands) -> None:
        """The DAC: each set-point clipped to ± the stroke range and rounded to
        its step; a NaN stays NaN (that loop's valve closes)."""
        out = []
        for c, q, h in zip(commands, self._dac, self._half):
            c = float(c)
            out.append(math.floor(max(-h, min(h, c)) / q + 0.5) * q if c == c else c)
        self.commands = out

    def rod_forces(self) -> list[float]:
        """What the in-line load cells carry: A·p − b·v − m_p·ẍ (N)."""
        return [a * p - self._damping * v - self._mp * acc
                for a, p, v, acc in zip(self._area, self.pressures, self.velocities, self._accel)]

    # ---- one tick --------------------------------------------------------------------------
    def advance(self, forces, pressure: int, dt: float, substeps: int, stalled: int) -> None:
        """Integrate one tick of ``dt`` s in ``substeps`` against reaction ``forces``
        (N, at the tick's start); ``pressure`` 0 off, 1 low, 2 high; actuator
        ``stalled`` (0-5, −1 none) is seized: its piston does not move."""
        sqrt = math.sqrt
        f0 = [float(f) for f in forces]
        x0 = list(self.strokes)
        x, vel, p, spool = self.strokes, self.velocities, self.pressures, self.spools
        area, half, dead, kq, leak = self._area, self._half, self._dead, self._kq, self._leak
        h = dt / substeps
        alpha = h / self._tau
        if alpha > 1.0:
            alpha = 1.0
        ps = self._ps if pressure == PRESSURE_HIGH else self._ps * self._low
        flow_scale = 1.0 if pressure == PRESSURE_HIGH else sqrt(self._low)
        flow, net, acc = [0.0] * 6, [0.0] * 6, self._accel
        for _ in range(substeps):
            for j in range(6):
                i = self._kp * (self.commands[j] - x[j] * self._scale[j]) + self._null[j]
                i = (1.0 if i > 1.0 else (-1.0 if i < -1.0 else i)) if i == i else 0.0
                self.valves[j] = i
                if pressure == PRESSURE_OFF:
                    spool[j] = i
                    flow[j] = 0.0
                    continue
                spool[j] += alpha * (i - spool[j])
                drop = 1.0 - p[j] / ps if spool[j] >= 0.0 else 1.0 + p[j] / ps
                root = sqrt(drop) if drop >= 0.0 else -sqrt(-drop)
                flow[j] = kq[j] * flow_scale * spool[j] * root
            for j in range(6):
                ext = f0[j]
                row = self._kact[j]
                for k in range(6):
                    ext += row[k] * (x[k] - x0[k])
                volume_a = dead[j] + area[j] * (half[j] + x[j])
                volume_b = dead[j] + area[j] * (half[j] - x[j])
                p[j] += h * self._bulk * (1.0 / volume_a + 1.0 / volume_b) * (
                    flow[j] - area[j] * vel[j] - leak[j] * p[j])
                net[j] = area[j] * p[j] - ext - self._damping * vel[j]
            for j in range(6):
                row = self._minv[j]
                a = 0.0
                for k in range(6):
                    a += row[k] * net[k]
                acc[j] = a
            for j in range(6):
                self.oil_delivered[j] += h * flow[j]
                if j == stalled:
                    vel[j], acc[j] = 0.0, 0.0
                    continue
                vel[j] += h * acc[j]
                x[j] += h * vel[j]
                if x[j] > half[j] or x[j] < -half[j]:      # the end stop: an inelastic impact
                    x[j] = half[j] if x[j] > 0.0 else -half[j]
                    vel[j], acc[j] = 0.0, 0.0


def reflected(kinematics, pose, specimen_stiffness, piston_mass_kg: float, platform_mass_kg: float,
              platform_inertia_kg_m2) -> tuple[np.ndarray, np.ndarray]:
    """(M⁻¹, K): the moving mass and the specimen's stiffness in actuator space at ``pose``.

    With Δl = J·Δu (J = ∂l/∂u, Eq. A.4) and f = G·L the statics at that pose
    (``loads_to_actuators``, G = J⁻ᵀ at θ = 0), a Cartesian mass or stiffness
    X appears to the actuators as G·X·J⁻¹ (symmetrised).
    """
    jac = kinematics.jacobian(pose)
    g = np.column_stack([kinematics.loads_to_actuators(e, pose) for e in np.eye(6)])
    j_inv = np.linalg.inv(jac)
    mass_c = np.diag([platform_mass_kg] * 3 + [float(v) for v in platform_inertia_kg_m2])
    mass = g @ mass_c @ j_inv
    mass = 0.5 * (mass + mass.T) + piston_mass_kg * np.eye(6)
    stiffness = g @ np.asarray(specimen_stiffness, dtype=float) @ j_inv
    return np.linalg.inv(mass), 0.5 * (stiffness + stiffness.T)


def substeps_for(dt_s: float, inverse_mass: np.ndarray, stiffness: np.ndarray,
                 oil_stiffness_n_m) -> int:
    """Substeps per tick of ``dt_s`` so that ω_max·h ≤ ``MAX_OMEGA_H`` for the
    stiffest mode of M⁻¹·(K_oil + K), K_oil the oil columns at their stiffest
    (a piston at an end).

    Raises
    ------
    ValueError
        If that mode is above ``MAX_MODE_HZ`` (masses too light to be real).
    """
    k_total = np.diag(np.asarray(oil_stiffness_n_m, dtype=float)) + stiffness
    omega = math.sqrt(max(0.0, float(np.max(np.linalg.eigvals(inverse_mass @ k_total).real))))
    if omega > 2 * math.pi * MAX_MODE_HZ:
        raise ValueError(f"the stiffest hydraulic mode is {omega / (2 * math.pi):.0f} Hz, above "
                         f"{MAX_MODE_HZ:g} Hz: give the pistons or the platform a plausible mass")
    return max(1, math.ceil(omega * dt_s / MAX_OMEGA_H))
