"""LBCB geometry: actuator pins, initial lengths, strokes and capacities.

Pins are the base (reaction box) and platform ends of the six actuators in the
order ``[X1, X2, Y1, Z1, Z2, Z3]``, relative to the platform centre at zero
stroke (DESIGN §4, from the original's conversion DLL). The initial length of
actuator j is l0j = |p0j - q0j| (Eq. 4.3) unless a calibration supplies better
values (Eq. 4.19).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

INCH_M = 0.0254
ACTUATOR_NAMES = ("X1", "X2", "Y1", "Z1", "Z2", "Z3")
DOF_NAMES = ("x", "y", "z", "rx", "ry", "rz")

# Pins in inches: rows X1..Z3, columns base x, y, z, platform x, y, z.
_FIFTH_SCALE_LEFT_IN = (
    (19.225, 4.8, -7.13, 5.4, 4.8, -2.5),
    (19.225, -4.8, -7.13, 5.4, -4.8, -2.5),
    (-0.1, -7.7, -7.05, -0.1, 3.3, -4.0),
    (5.6025, 0.0, -13.8, 5.6025, 0.0, -2.625),
    (-5.9775, 4.8, -13.8, -5.9775, 4.8, -2.625),
    (-5.9775, -4.8, -13.8, -5.9775, -4.8, -2.625),
)
_FULL_SCALE_RIGHT_IN = (
    (-96.375, 24.0, -35.5, -27.0, 24.0, -12.875),
    (-96.375, -24.0, -35.5, -27.0, -24.0, -12.875),
    (0.5, -37.375, -34.75, 0.5, 16.625, -20.25),
    (-28.0, 0.0, -68.875, -28.0, 0.0, -12.875),
    (30.0, 24.0, -68.875, 30.0, 24.0, -12.875),
    (30.0, -24.0, -68.875, 30.0, -24.0, -12.875),
)

# Strokes (half range) and force capacity per actuator: report Table 3.1, §3.3.2.
_FIFTH_STROKE_M = (0.0508, 0.0508, 0.0254, 0.0254, 0.0254, 0.0254)
_FULL_STROKE_M = (0.254, 0.254, 0.127, 0.127, 0.127, 0.127)
_FIFTH_FORCE_N = (4448.0,) * 6
_FULL_FORCE_N = (1_201_000.0,) * 6


class GeometryError(ValueError):
    """A geometry description that cannot describe a real box."""


@dataclass(frozen=True)
class Geometry:
    """Pins, initial lengths and actuator ratings of one LBCB.

    Parameters
    ----------
    name : str
        Preset or user name.
    base_pins_m, platform_pins_m : ndarray, shape (6, 3)
        q0j and p0j in m, relative to the platform centre at zero stroke.
    stroke_limit_m : ndarray, shape (6,)
        Half range of each actuator's stroke, m (stroke in [-limit, +limit]).
    force_capacity_n : ndarray, shape (6,)
        Rated force of each actuator, N.
    initial_lengths_m : ndarray, shape (6,), optional
        l0 in m; defaults to |p0j - q0j| (Eq. 4.3).
    """

    name: str
    base_pins_m: np.ndarray
    platform_pins_m: np.ndarray
    stroke_limit_m: np.ndarray
    force_capacity_n: np.ndarray
    initial_lengths_m: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        base = _array(self.base_pins_m, (6, 3), "base_pins_m")
        platform = _array(self.platform_pins_m, (6, 3), "platform_pins_m")
        nominal = np.linalg.norm(platform - base, axis=1)
        if np.any(nominal < 1e-3):
            raise GeometryError("an actuator's base and platform pins coincide")
        lengths = nominal if self.initial_lengths_m is None else _array(
            self.initial_lengths_m, (6,), "initial_lengths_m")
        if np.any(lengths <= 0):
            raise GeometryError("initial lengths must be positive")
        strokes = _array(self.stroke_limit_m, (6,), "stroke_limit_m")
        forces = _array(self.force_capacity_n, (6,), "force_capacity_n")
        if np.any(strokes <= 0) or np.any(forces <= 0):
            raise GeometryError("stroke limits and force capacities must be positive")
        for name, value in (("base_pins_m", base), ("platform_pins_m", platform),
                            ("initial_lengths_m", lengths), ("stroke_limit_m", strokes),
                            ("force_capacity_n", forces)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def nominal_lengths_m(self) -> np.ndarray:
        """|p0j - q0j| (Eq. 4.3), m."""
        return np.linalg.norm(self.platform_pins_m - self.base_pins_m, axis=1)

    def with_initial_lengths(self, lengths_m) -> Geometry:
        """The same box with other initial lengths (a calibration, Eq. 4.19)."""
        return replace(self, initial_lengths_m=np.array(lengths_m, dtype=float))

    def with_length_errors(self, errors_m) -> Geometry:
        """The same box whose true initial lengths differ by ``errors_m`` (m)."""
        errors = _array(errors_m, (6,), "errors_m")
        return self.with_initial_lengths(self.initial_lengths_m + errors)

    def mirrored(self, name: str) -> Geometry:
        """The other hand of the same box: every x negated (DESIGN §4)."""
        flip = np.array([-1.0, 1.0, 1.0])
        return replace(self, name=name, base_pins_m=self.base_pins_m * flip,
                       platform_pins_m=self.platform_pins_m * flip, initial_lengths_m=None)

    def to_dict(self) -> dict:
        """JSON-friendly description (SI units) that :func:`custom` accepts back."""
        return {
            "name": self.name,
            "base_pins_m": self.base_pins_m.tolist(),
            "platform_pins_m": self.platform_pins_m.tolist(),
            "stroke_limit_m": self.stroke_limit_m.tolist(),
            "force_capacity_n": self.force_capacity_n.tolist(),
            "initial_lengths_m": self.initial_lengths_m.tolist(),
        }


def _array(value, shape: tuple[int, ...], name: str) -> np.ndarray:
    try:
        out = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise GeometryError(f"{name} must be numeric: {exc}") from None
    if out.shape != shape:
        raise GeometryError(f"{name} must have shape {shape}, got {out.shape}")
    if not np.all(np.isfinite(out)):
        raise GeometryError(f"{name} contains NaN or Inf")
    return out


def _from_inches(name: str, pins_in, stroke_m, force_n) -> Geometry:
    pins = np.array(pins_in, dtype=float) * INCH_M
    return Geometry(name, pins[:, :3], pins[:, 3:], np.array(stroke_m), np.array(force_n))


def _build_presets() -> dict[str, Geometry]:
    fifth_left = _from_inches("fifth-scale-left", _FIFTH_SCALE_LEFT_IN,
                              _FIFTH_STROKE_M, _FIFTH_FORCE_N)
    full_right = _from_inches("full-scale-right", _FULL_SCALE_RIGHT_IN,
                              _FULL_STROKE_M, _FULL_FORCE_N)
    return {
        "fifth-scale-left": fifth_left,
        "fifth-scale-right": fifth_left.mirrored("fifth-scale-right"),
        "full-scale-left": full_right.mirrored("full-scale-left"),
        "full-scale-right": full_right,
    }


PRESETS: dict[str, Geometry] = _build_presets()


def preset(name: str) -> Geometry:
    """Geometry of a named box (``fifth-scale-left``, ``fifth-scale-right``, ...)."""
    try:
        return PRESETS[name]
    except KeyError:
        raise GeometryError(
            f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None


def custom(description: dict) -> Geometry:
    """Geometry from a dict as written by :meth:`Geometry.to_dict` (SI units)."""
    allowed = {"name", "base_pins_m", "platform_pins_m", "stroke_limit_m",
               "force_capacity_n", "initial_lengths_m"}
    unknown = set(description) - allowed
    if unknown:
        raise GeometryError(f"unknown geometry keys: {', '.join(sorted(unknown))}")
    missing = {"base_pins_m", "platform_pins_m", "stroke_limit_m", "force_capacity_n"} - set(description)
    if missing:
        raise GeometryError(f"missing geometry keys: {', '.join(sorted(missing))}")
    return Geometry(name=str(description.get("name", "custom")),
                    base_pins_m=description["base_pins_m"],
                    platform_pins_m=description["platform_pins_m"],
                    stroke_limit_m=description["stroke_limit_m"],
                    force_capacity_n=description["force_capacity_n"],
                    initial_lengths_m=description.get("initial_lengths_m"))
