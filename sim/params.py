"""Vehicle profiles: one data file per vehicle type, the unit in every field name.

A profile is a TOML file in ``sim/profiles/`` (or any path). Adding a vehicle type means adding a
file; nothing in the code lists them. Loading is strict: a missing, unknown, non-finite or
out-of-range field is a :class:`~trajcast.errors.ProfileError` naming the field.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomli_w

from trajcast.errors import ProfileError

PROFILE_DIR = Path(__file__).with_name("profiles")


class VelocityFeedback(enum.Enum):
    """Which velocity the position PD differentiates against.

    ``AIR``: the plant's velocity state v of eq. (1) (velocity relative to the air mass). A constant
    wind then leaves a steady offset (k_d/k_p)·w, which is the behaviour of the paper's Figure 4.
    ``GROUND``: the inertial velocity dx/dt = v + w, what GNSS or optical flow measures.
    """

    AIR = "air"
    GROUND = "ground"


Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class VehicleParams:
    """Physical and controller parameters of one vehicle type (SI units)."""

    name: str
    description: str
    gravity_m_s2: float
    mass_kg: float
    arm_length_m: float
    inertia_kg_m2: Vec3  # principal moments (I_bx, I_by, I_bz)
    kp_pos_1_s2: Vec3  # position PD, per axis x, y, z
    kd_pos_1_s: Vec3
    kp_att_1_s2: Vec3  # attitude PD, per axis roll, pitch, yaw
    kd_att_1_s: Vec3
    velocity_feedback: VelocityFeedback
    accel_feedforward: bool  # add the desired acceleration to the position PD output
    velocity_feedforward_gain: float  # the position PD's velocity reference is this times the setpoint's velocity
    max_tilt_rad: float  # bound on the desired roll and pitch
    max_thrust_to_weight: float  # bound on U1 / (m g): the motors saturate
    drag_coeff_n_s_m: Vec3  # linear drag on the air-relative velocity
    thrust_time_constant_s: float  # first-order lag of the collective thrust; 0 = none
    torque_time_constant_s: float  # first-order lag of the three torques; 0 = none
    position_noise_std_m: float  # white noise on the measured position (feedback and logs)
    setpoint_latency_s: float  # delay between a setpoint being issued and the controller using it

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["velocity_feedback"] = self.velocity_feedback.value
        for key, value in out.items():
            if isinstance(value, tuple):
                out[key] = list(value)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, name: str) -> VehicleParams:
        return _validate(dict(data), name=name)

    def to_toml(self, header: str = "") -> str:
        """The profile as a TOML file that :func:`load_profile` reads back to an equal profile;
        ``header`` lines become comments at the top."""
        body = {k: v for k, v in self.to_dict().items() if k != "name"}
        comments = "".join(f"# {line}\n".replace("# \n", "#\n") for line in header.splitlines())
        return comments + tomli_w.dumps(body)


_VEC_FIELDS = {"inertia_kg_m2", "kp_pos_1_s2", "kd_pos_1_s", "kp_att_1_s2", "kd_att_1_s", "drag_coeff_n_s_m"}
_POSITIVE = {"gravity_m_s2", "mass_kg", "arm_length_m", "inertia_kg_m2", "max_tilt_rad", "max_thrust_to_weight"}
_NON_NEGATIVE = {
    "kp_pos_1_s2",
    "kd_pos_1_s",
    "kp_att_1_s2",
    "kd_att_1_s",
    "drag_coeff_n_s_m",
    "thrust_time_constant_s",
    "torque_time_constant_s",
    "position_noise_std_m",
    "setpoint_latency_s",
    "velocity_feedforward_gain",
}
#: Fields added after the first profiles were written, with the value that keeps their behaviour:
#: a profile file without them loads as before.
_OPTIONAL_DEFAULTS: dict[str, Any] = {"velocity_feedforward_gain": 1.0}


def _number(value: Any, field: str, profile: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProfileError(f"profile {profile!r}: field {field!r} must be a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise ProfileError(f"profile {profile!r}: field {field!r} must be finite, got {value!r}")
    return x


def _validate(data: dict[str, Any], *, name: str) -> VehicleParams:
    fields = {f.name for f in dataclasses.fields(VehicleParams)} - {"name"}
    data.pop("name", None)
    for key, value in _OPTIONAL_DEFAULTS.items():
        data.setdefault(key, value)
    missing = sorted(fields - data.keys())
    if missing:
        raise ProfileError(f"profile {name!r}: missing field {missing[0]!r}")
    unknown = sorted(data.keys() - fields)
    if unknown:
        raise ProfileError(f"profile {name!r}: unknown field {unknown[0]!r}")

    values: dict[str, Any] = {"name": name}
    for field in sorted(fields):
        raw = data[field]
        if field == "description":
            values[field] = str(raw)
        elif field == "velocity_feedback":
            try:
                values[field] = VelocityFeedback(raw)
            except ValueError as err:
                allowed = ", ".join(v.value for v in VelocityFeedback)
                raise ProfileError(f"profile {name!r}: field {field!r} must be one of {allowed}, got {raw!r}") from err
        elif field == "accel_feedforward":
            if not isinstance(raw, bool):
                raise ProfileError(f"profile {name!r}: field {field!r} must be true or false, got {raw!r}")
            values[field] = raw
        elif field in _VEC_FIELDS:
            if not isinstance(raw, (list, tuple)) or len(raw) != 3:
                raise ProfileError(f"profile {name!r}: field {field!r} must be a list of 3 numbers, got {raw!r}")
            values[field] = tuple(_number(v, field, name) for v in raw)
        else:
            values[field] = _number(raw, field, name)

        items = values[field] if isinstance(values[field], tuple) else (values[field],)
        if field in _POSITIVE and any(v <= 0.0 for v in items):
            raise ProfileError(f"profile {name!r}: field {field!r} must be > 0, got {raw!r}")
        if field in _NON_NEGATIVE and any(v < 0.0 for v in items):
            raise ProfileError(f"profile {name!r}: field {field!r} must be >= 0, got {raw!r}")
    if values["max_tilt_rad"] >= math.pi / 2:
        raise ProfileError(f"profile {name!r}: field 'max_tilt_rad' must be < pi/2, got {values['max_tilt_rad']!r}")
    if values["velocity_feedforward_gain"] > 2.0:
        raise ProfileError(f"profile {name!r}: field 'velocity_feedforward_gain' must be <= 2, got {values['velocity_feedforward_gain']!r}")
    if values["max_thrust_to_weight"] <= 1.0:
        raise ProfileError(f"profile {name!r}: field 'max_thrust_to_weight' must be > 1 to hover, got {values['max_thrust_to_weight']!r}")
    return VehicleParams(**values)


def list_profiles() -> list[str]:
    """Names of the profiles shipped with trajcast."""
    return sorted(p.stem for p in PROFILE_DIR.glob("*.toml"))


def load_profile(name_or_path: str | Path) -> VehicleParams:
    """Load a shipped profile by name (``paper-quadrotor``) or any profile file by path."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = PROFILE_DIR / f"{name_or_path}.toml"
        if not path.is_file():
            raise ProfileError(f"unknown profile {str(name_or_path)!r}; known: {', '.join(list_profiles())}")
    elif not path.is_file():
        raise ProfileError(f"profile file not found: {path}")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ProfileError(f"profile {path.name}: not valid TOML ({err})") from err
    return _validate(data, name=path.stem)
