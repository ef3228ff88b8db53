"""wifi.txt and bt.txt: radio measurements, one row per (scan, transmitter)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..errors import FormatError
from .text import as_numbers, data_lines, fields, subsession_of, write_rows

DEFAULT_WIFI_FREQ_MHZ = 2400.0  # used for unknown (-1) WiFi frequencies and for all BT beacons
WIFI_HEADER = ("timestamp, sensor_id, mac_addr, frequency_khz, rssi_dbm, name, "
               "scan_time_start_us, scan_time_end_us")
BT_HEADER = "timestamp, sensor_id, id, rssi_dbm, name"


@dataclass
class RadioMeasurements:
    """Radio measurements, one row per (scan, transmitter), as equal-length numpy arrays.

    The optional columns (name, scan times) default to "" and -1 when not given; the raw
    columns (sensor id, frequency in kHz) to "" and the frequency of `freq_mhz`.
    """

    subsession: np.ndarray  # str
    timestamp: np.ndarray  # int64 us, on the subsession's clock
    kind: np.ndarray  # str: "wifi" | "bt"
    source: np.ndarray  # str: MAC or "uuid:major:minor"
    rssi: np.ndarray  # float64 dBm
    freq_mhz: np.ndarray  # float64 (wifi kHz / 1000, -1 -> 2400; bt 2400)
    name: np.ndarray | None = None  # str: SSID or beacon name, may be empty
    scan_start_us: np.ndarray | None = None  # int64, -1 = unknown (always -1 for bt)
    scan_end_us: np.ndarray | None = None  # int64, -1 = unknown (always -1 for bt)
    sensor_id: np.ndarray | None = None  # str: the radio sensor as written (`<subsession>/id`)
    freq_khz: np.ndarray | None = None  # int64 as written (wifi; -1 = unknown, always for bt)

    def __post_init__(self):
        n = len(self.timestamp)
        if self.name is None:
            self.name = np.full(n, "", dtype=str)
        if self.scan_start_us is None:
            self.scan_start_us = np.full(n, -1, np.int64)
        if self.scan_end_us is None:
            self.scan_end_us = np.full(n, -1, np.int64)
        if self.sensor_id is None:
            self.sensor_id = np.full(n, "", dtype=str)
        if self.freq_khz is None:
            self.freq_khz = np.rint(np.asarray(self.freq_mhz) * 1000).astype(np.int64)
        lengths = {f.name: len(getattr(self, f.name)) for f in dataclasses.fields(self)}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"RadioMeasurements columns differ in length: {lengths}")

    def __len__(self) -> int:
        return len(self.timestamp)

    def subset(self, index: np.ndarray) -> RadioMeasurements:
        """The rows selected by a boolean mask or an index array."""
        columns = (f.name for f in dataclasses.fields(self))
        return RadioMeasurements(**{c: getattr(self, c)[index] for c in columns})

    @staticmethod
    def concatenate(parts: Sequence[RadioMeasurements]) -> RadioMeasurements:
        """Rows of all `parts`, in order."""
        if not parts:
            return _empty_radios()
        return RadioMeasurements(**{
            f.name: np.concatenate([getattr(p, f.name) for p in parts])
            for f in dataclasses.fields(RadioMeasurements)
        })

    @staticmethod
    def from_wifi_rows(rows: Iterable[Sequence]) -> RadioMeasurements:
        """WiFi measurements of rows (timestamp, sensor_id, mac, freq_khz, rssi_dbm, name,
        scan_start_us, scan_end_us), in the given order: what read_wifi gives for them."""
        rows = list(rows)
        if not rows:
            return _empty_radios()
        ts, sids, macs, khz, rssi, names, start, end = zip(*rows)
        return _measurements("wifi", ts, sids, macs, rssi, names, khz, start, end)

    @staticmethod
    def from_bt_rows(rows: Iterable[Sequence]) -> RadioMeasurements:
        """BT measurements of rows (timestamp, sensor_id, beacon_id, rssi_dbm, name), in the
        given order: what read_bt gives for them."""
        rows = list(rows)
        if not rows:
            return _empty_radios()
        ts, sids, ids, rssi, names = zip(*rows)
        return _measurements("bt", ts, sids, ids, rssi, names)


def _empty_radios() -> RadioMeasurements:
    s = np.zeros(0, dtype=str)
    return RadioMeasurements(s, np.zeros(0, np.int64), s, s, np.zeros(0), np.zeros(0))


def _measurements(kind: str, timestamp, sensor_id, source, rssi, name, freq_khz=None,
                  scan_start_us=None, scan_end_us=None) -> RadioMeasurements:
    """RadioMeasurements of one kind from its columns; the frequency in MHz from the kHz
    column (-1 and BT beacons: DEFAULT_WIFI_FREQ_MHZ)."""
    n = len(timestamp)
    khz = np.full(n, -1, np.int64) if freq_khz is None else np.asarray(freq_khz, np.int64)
    freq = np.full(n, DEFAULT_WIFI_FREQ_MHZ)
    if freq_khz is not None:
        freq = np.where(khz == -1, DEFAULT_WIFI_FREQ_MHZ, khz / 1000.0)
    scans = {}
    if scan_start_us is not None:
        scans["scan_start_us"] = np.asarray(scan_start_us, np.int64)
        scans["scan_end_us"] = np.asarray(scan_end_us, np.int64)
    return RadioMeasurements(
        subsession=np.asarray([subsession_of(s) for s in sensor_id], dtype=str),
        timestamp=np.asarray(timestamp, np.int64),
        kind=np.full(n, kind),
        source=np.asarray(source, dtype=str),
        rssi=np.asarray(rssi, np.float64),
        freq_mhz=freq,
        name=np.asarray(name, dtype=str),
        sensor_id=np.asarray(sensor_id, dtype=str),
        freq_khz=khz,
        **scans,
    )


def _radios(
    path: Path,
    kind: str,
    rows: list[list[str]],
    linenos: list[int],
    rssi_col: int,
    freq_col: int | None = None,
    scan_cols: tuple[int, int] | None = None,
) -> RadioMeasurements:
    """RadioMeasurements from rows `ts, sensor_id, source, ...` split into fields; the name is
    the field after the RSSI."""
    if not rows:
        return _empty_radios()

    def column(col: int, dtype: type, what: str) -> np.ndarray:
        return as_numbers([r[col] for r in rows], linenos, path, dtype, what)

    khz = start = end = None
    if freq_col is not None:
        khz = column(freq_col, np.int64, "an integer frequency in kHz or -1")
    if scan_cols is not None:
        start = column(scan_cols[0], np.int64, "an integer scan start time")
        end = column(scan_cols[1], np.int64, "an integer scan end time")
    ts = column(0, np.int64, "an integer timestamp (microseconds)")
    rssi = column(rssi_col, np.float64, "RSSI in dBm")
    return _measurements(kind, ts, [r[1] for r in rows], [r[2] for r in rows], rssi,
                         [r[rssi_col + 1] for r in rows], khz, start, end)


def _check_radio_sensor(path: Path, lineno: int, sensor_id: str,
                        subsessions: set[str] | None) -> None:
    """FormatError if a radio sensor id names no subsession of the session: its measurements
    would match no image. LaMAR allows radio sensors missing from sensors.txt, so the id is
    checked by its `<subsession>/` prefix only."""
    if subsessions is not None and subsession_of(sensor_id) not in subsessions:
        known = sorted(subsessions)
        raise FormatError(
            f"{path}:{lineno}: radio sensor {sensor_id!r} belongs to no subsession of the "
            f"session (expected '<subsession>/<id>' with a subsession of proc/subsessions.txt "
            f"or sensors.txt: {known[:3]}{' ...' if len(known) > 3 else ''})"
        )


def read_wifi(path: Path, subsessions: set[str] | None = None) -> RadioMeasurements:
    """wifi.txt: `ts, sensor_id, mac, freq_khz, rssi, name, scan_start_us, scan_end_us`.

    SSIDs may contain commas: a line with more than 8 fields has the 5 first and 2 last as
    columns and the rest as name. Lines may stop after the RSSI (name and scan times default).
    With `subsessions`, every sensor id must belong to one of them.
    """
    rows, linenos = [], []
    for lineno, line in data_lines(path):
        row = fields(line)
        if len(row) < 5 or not all(row[:5]):
            raise FormatError(
                f"{path}:{lineno}: expected 'timestamp, sensor_id, mac_addr, frequency_khz, "
                f"rssi_dbm[, name, scan_time_start_us, scan_time_end_us]', got {line!r}"
            )
        _check_radio_sensor(path, lineno, row[1], subsessions)
        if len(row) > 8:
            name = ",".join(line.split(",")[5:-2]).strip()
            row = row[:5] + [name] + row[-2:]
        row += ["", "-1", "-1"][len(row) - 5:]
        rows.append(row)
        linenos.append(lineno)
    return _radios(path, "wifi", rows, linenos, rssi_col=4, freq_col=3, scan_cols=(6, 7))


def write_wifi(path: Path, radios: RadioMeasurements) -> None:
    """wifi.txt of WiFi measurements (ValueError for other kinds), in their order."""
    _check_kind(radios, "wifi")
    r = radios
    write_rows(path, WIFI_HEADER, zip(r.timestamp, r.sensor_id, r.source, r.freq_khz, r.rssi,
                                      r.name, r.scan_start_us, r.scan_end_us))


def read_bt(path: Path, subsessions: set[str] | None = None) -> RadioMeasurements:
    """bt.txt: `timestamp, sensor_id, id, rssi_dbm[, name]` (the name may contain commas).
    With `subsessions`, every sensor id must belong to one of them."""
    rows, linenos = [], []
    for lineno, line in data_lines(path):
        row = fields(line)
        if len(row) < 4 or not all(row[:4]):
            raise FormatError(
                f"{path}:{lineno}: expected 'timestamp, sensor_id, id, rssi_dbm[, name]', "
                f"got {line!r}"
            )
        _check_radio_sensor(path, lineno, row[1], subsessions)
        name = line.split(",", 4)[4].strip() if len(row) > 4 else ""
        rows.append(row[:4] + [name])
        linenos.append(lineno)
    return _radios(path, "bt", rows, linenos, rssi_col=3)


def write_bt(path: Path, radios: RadioMeasurements) -> None:
    """bt.txt of BT measurements (ValueError for other kinds), in their order."""
    _check_kind(radios, "bt")
    r = radios
    write_rows(path, BT_HEADER, zip(r.timestamp, r.sensor_id, r.source, r.rssi, r.name))


def _check_kind(radios: RadioMeasurements, kind: str) -> None:
    other = sorted(set(radios.kind.tolist()) - {kind})
    if other:
        raise ValueError(f"cannot write {other} measurements to a {kind} file")
