"""Capture conditions: what the bench sets for one frame (the columns of captures.csv, in SI)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any

from tofeval.errors import InputError

#: the captures.csv column (an extra one, kept by the reader) of ``time_since_power_on_s``
POWER_ON_COLUMN = "time_since_power_on_s"
#: extra captures.csv columns that catalog effects read as conditions (``warmup``, ``motion``):
#: frames that differ in one of them are not repeats of one condition
CATALOG_COLUMNS = (POWER_ON_COLUMN, "velocity_m_per_s")


@dataclass(frozen=True)
class Conditions:
    """One capture's conditions.

    ``scene`` is ``"plane"`` (then ``distance_m`` is the perpendicular distance and the tilts
    apply) or a mesh path. Units: m, degrees, degC, s, W/m^2.

    An impossible value is an :class:`InputError` (a ``ValueError``) with source
    ``"conditions"`` and the field: a temperature below absolute zero or above 200 degC
    (:func:`tofeval.config.temperature_problem`), a non-positive integration time, a
    reflectivity outside 0..1, a negative ambient irradiance, any of them not finite.
    """

    distance_m: float = 1.0
    tilt_x_deg: float = 0.0
    tilt_y_deg: float = 0.0
    temperature_c: float = 25.0
    integration_time_s: float = 1e-3
    reflectivity: float = 0.8
    ambient_w_m2: float = 0.0
    delay_s: float = 0.0
    scene: str = "plane"
    material: str = ""
    #: seconds since the module was powered on (the ``warmup`` effect); None: not known. Not a
    #: documented captures.csv column: written and read as the extra column of that name only
    #: when known (docs/measurement-format.md keeps extra columns)
    time_since_power_on_s: float | None = None

    def __post_init__(self) -> None:
        t_on = self.time_since_power_on_s
        if t_on is not None and not (math.isfinite(t_on) and t_on >= 0):
            raise InputError("conditions", "time_since_power_on_s",
                             f"time_since_power_on_s={t_on!r} is out of range")
        checks = {
            "integration_time_s": self.integration_time_s > 0,
            "reflectivity": 0 <= self.reflectivity <= 1,
            "ambient_w_m2": self.ambient_w_m2 >= 0,
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if not (math.isfinite(value) and ok):
                raise InputError("conditions", name, f"{name}={value!r} is out of range")
        from tofeval.config import temperature_problem  # (config imports pydantic: not at start-up)

        problem = temperature_problem(self.temperature_c)
        if problem is not None:
            raise InputError("conditions", "temperature_c", problem)

    def replace(self, **changes: Any) -> Conditions:
        return replace(self, **changes)

    def to_row(self) -> dict[str, Any]:
        """The measurement-format columns (integration time in us, delay in ns).

        Examples
        --------
        >>> row = Conditions(distance_m=2.0, integration_time_s=5e-4).to_row()
        >>> row["scene"], row["distance_m"], row["integration_time_us"], row["delay_ns"]
        ('plane', 2.0, 500.0, 0.0)
        >>> Conditions.from_row(row) == Conditions(distance_m=2.0, integration_time_s=5e-4)
        True
        """
        d = asdict(self)
        row = {
            "scene": d["scene"],
            "distance_m": d["distance_m"],
            "tilt_x_deg": d["tilt_x_deg"],
            "tilt_y_deg": d["tilt_y_deg"],
            "temperature_c": d["temperature_c"],
            "integration_time_us": d["integration_time_s"] * 1e6,
            "reflectivity": d["reflectivity"],
            "ambient_w_m2": d["ambient_w_m2"],
            "delay_ns": d["delay_s"] * 1e9,
            "material": d["material"],
        }
        if self.time_since_power_on_s is not None:
            row[POWER_ON_COLUMN] = d["time_since_power_on_s"]
        return row

    @classmethod
    def column_defaults(cls) -> dict[str, float]:
        """The default of every numeric ``captures.csv`` column but ``distance_m`` (the
        measurement format's defaults, in its units: us, ns)."""
        row = cls().to_row()
        return {k: float(v) for k, v in row.items() if k not in ("scene", "distance_m", "material")}

    @classmethod
    def from_row(cls, row: Any) -> Conditions:
        """From a captures.csv row (mapping with the documented columns, defaults filled).

        Examples
        --------
        >>> c = Conditions.from_row({"distance_m": 1.5, "temperature_c": 40, "delay_ns": 2.0})
        >>> c.distance_m, c.temperature_c, c.integration_time_s, c.delay_s
        (1.5, 40.0, 0.001, 2e-09)
        """
        default = cls.column_defaults()

        def number(key: str) -> float:
            return float(row.get(key, default[key]))

        dist = row.get("distance_m", float("nan"))
        t_on = row.get(POWER_ON_COLUMN)
        try:
            t_on = float(t_on) if t_on is not None and str(t_on).strip() != "" else None
        except ValueError:
            t_on = None
        if t_on is not None and not math.isfinite(t_on):
            t_on = None
        return cls(
            distance_m=float(dist) if dist is not None else float("nan"),
            tilt_x_deg=number("tilt_x_deg"),
            tilt_y_deg=number("tilt_y_deg"),
            temperature_c=number("temperature_c"),
            integration_time_s=number("integration_time_us") * 1e-6,
            reflectivity=number("reflectivity"),
            ambient_w_m2=number("ambient_w_m2"),
            delay_s=number("delay_ns") * 1e-9,
            scene=str(row.get("scene", cls.scene)),
            material=str(row.get("material", "") or ""),
            time_since_power_on_s=t_on,
        )
