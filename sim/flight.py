"""The one in-memory flight type, and the standard flight CSV.

``sim`` produces :class:`Flight`; ``models`` and ``service`` consume it. The CSV is a contract read
by other tools too (``../shared/flights/README.md``)::

    t,x_d,y_d,z_d,psi_d,x,y,z,w_x,w_y,w_z

seconds; ENU metres, z up; psi_d in rad; wind in m/s. ``psi_d`` and ``w_*`` are optional on reading
(default 0); other columns are ignored. ``t`` is written with 6 decimals (exact to the microsecond
at epoch times too), the other columns with 9 significant digits.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trajcast.errors import DatasetError

CSV_COLUMNS = ("t", "x_d", "y_d", "z_d", "psi_d", "x", "y", "z", "w_x", "w_y", "w_z")
REQUIRED_COLUMNS = ("t", "x_d", "y_d", "z_d", "x", "y", "z")
# Time is written to the microsecond at any magnitude: 9 significant digits (CSV_VALUE_FORMAT) are
# whole seconds at epoch times (1.7e9 s), where a 100 Hz flight's rows would collapse onto one time.
CSV_TIME_FORMAT = "%.6f"
CSV_VALUE_FORMAT = "%.9g"


def csv_formats(n_columns: int) -> list[str]:
    """np.savetxt formats of a CSV whose first column is the time: CSV_TIME_FORMAT, then values."""
    return [CSV_TIME_FORMAT] + [CSV_VALUE_FORMAT] * (n_columns - 1)


@dataclass
class Flight:
    """One flight: setpoints, actual (measured) positions and wind on a common time base."""

    t_s: NDArray[np.float64]  # (N,)
    pos_d_m: NDArray[np.float64]  # (N, 3) desired position, ENU
    psi_d_rad: NDArray[np.float64]  # (N,) desired yaw
    pos_m: NDArray[np.float64]  # (N, 3) actual position, ENU
    wind_m_s: NDArray[np.float64]  # (N, 3) wind, ENU
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = self.t_s.shape[0]
        shapes = {"pos_d_m": (n, 3), "psi_d_rad": (n,), "pos_m": (n, 3), "wind_m_s": (n, 3)}
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise DatasetError(f"flight field {name!r} has shape {getattr(self, name).shape}, expected {shape}")

    @property
    def n_samples(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if self.n_samples else 0.0

    def tracking_error_m(self) -> NDArray[np.float64]:
        """||Y - Y_d|| of the paper's eq. (3), (N,)."""
        return np.linalg.norm(self.pos_m - self.pos_d_m, axis=1)

    # --- standard flight CSV ----------------------------------------------------------------------

    def to_csv(self, path: str | Path) -> None:
        table = np.column_stack([self.t_s, self.pos_d_m, self.psi_d_rad, self.pos_m, self.wind_m_s])
        header = ",".join(CSV_COLUMNS)
        np.savetxt(path, table, delimiter=",", header=header, comments="", fmt=csv_formats(table.shape[1]))

    @classmethod
    def from_csv(cls, path: str | Path) -> Flight:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError as err:
            raise DatasetError(f"flight file not found: {path}") from err
        except (OSError, UnicodeDecodeError) as err:
            raise DatasetError(f"cannot read flight file {path}: {err}") from err
        reader = csv.reader(io.StringIO(text))
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration as err:
            raise DatasetError(f"{path}: empty file") from err
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        if missing:
            raise DatasetError(f"{path}: missing column {missing[0]!r} (need {','.join(REQUIRED_COLUMNS)})")
        col = {name: i for i, name in enumerate(header)}
        rows: list[list[float]] = []
        for line_no, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != len(header):
                raise DatasetError(f"{path}:{line_no}: {len(row)} fields, header has {len(header)}")
            try:
                values = [float(row[col[c]]) if c in col else 0.0 for c in CSV_COLUMNS]
            except ValueError as err:
                raise DatasetError(f"{path}:{line_no}: not a number ({err})") from err
            if not all(math.isfinite(v) for v in values):
                raise DatasetError(f"{path}:{line_no}: non-finite value")
            rows.append(values)
        if len(rows) < 2:
            raise DatasetError(f"{path}: needs at least 2 samples, has {len(rows)}")
        a = np.asarray(rows)
        if np.any(np.diff(a[:, 0]) <= 0):
            bad = int(np.argmax(np.diff(a[:, 0]) <= 0)) + 3
            raise DatasetError(f"{path}:{bad}: column 't' must increase strictly")
        return cls(a[:, 0], a[:, 1:4], a[:, 4], a[:, 5:8], a[:, 8:11], {"source": str(path)})
