"""Radios of the synthetic scene: a log-distance RSSI model with wall and floor attenuation,
sampled along a walk into LaMAR's WiFi and Bluetooth rows."""
from __future__ import annotations

import numpy as np

from .layout import Building


def _walls_between(p: dict, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Approximate number of walls crossed between positions a (T, 1, 3) and b (1, S, 3)."""
    W, R = p["room_width"], p["rooms_per_floor"]
    ia = np.clip(np.floor(a[..., 0] / W), 0, R - 1)
    ib = np.clip(np.floor(b[..., 0] / W), 0, R - 1)
    ra, rb = a[..., 1] > 0, b[..., 1] > 0
    both = ra & rb
    one = ra ^ rb
    rooms_apart = np.abs(ia - ib)
    return np.where(both, rooms_apart, 0.0) + np.where(one, 1.0 + rooms_apart / 2, 0.0)


def _rssi(rng: np.random.Generator, building: Building, pos: np.ndarray,
          idx: np.ndarray | None = None) -> np.ndarray:
    """RSSI (T, S) in dBm of sources `idx` at positions (T, 3); NaN where not detected."""
    p = building.params
    idx = np.arange(len(building.radio_id)) if idx is None else idx
    src = building.radio_pos[idx][None]
    dev = pos[:, None]
    d = np.maximum(np.linalg.norm(dev - src, axis=-1), 0.5)
    floors_dev = np.clip(np.floor((pos[:, 2] + 0.5) / p["floor_height"]), 0, p["floors"] - 1)
    dfloor = np.abs(floors_dev[:, None] - building.radio_floor[idx][None])
    rssi = (building.radio_p0[idx][None] - 10 * p["path_loss_exponent"] * np.log10(d)
            - p["wall_attenuation_db"] * _walls_between(p, dev, src)
            - p["floor_attenuation_db"] * dfloor
            + rng.normal(0, p["shadowing_db"], d.shape))
    rssi = np.round(rssi)
    lost = (rssi < p["detection_floor_dbm"]) | (rng.random(d.shape) < p["miss_probability"])
    return np.where(lost, np.nan, rssi)


def _interp_path(times: np.ndarray, path: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, times, path[:, k]) for k in range(3)], -1)


def radio_rows(rng: np.random.Generator, building: Building, sub: str, clock0: int,
               times: np.ndarray, path: np.ndarray) -> tuple[list[tuple], list[tuple]]:
    """WiFi scans and BT measurements of a walk, as LaMAR rows on the device clock."""
    p = building.params
    kinds = np.array(building.radio_kind)
    wifi_idx, bt_idx = np.nonzero(kinds == "wifi")[0], np.nonzero(kinds == "bt")[0]
    wifi_rows, bt_rows = [], []
    t_end = times[-1]
    if len(wifi_idx):
        ts = np.arange(rng.uniform(0.5, 2.0), t_end, p["wifi_scan_interval_s"])
        ts = ts + rng.uniform(-0.3, 0.3, len(ts))
        rssi = _rssi(rng, building, _interp_path(times, path, ts), wifi_idx)
        for k, t in enumerate(ts):
            end = clock0 + int(round(t * 1e6))
            start = end - int(rng.integers(200_000, 600_000))
            for j in np.nonzero(~np.isnan(rssi[k]))[0]:
                s = wifi_idx[j]
                wifi_rows.append((end, f"{sub}/wifi_sensor", building.radio_id[s],
                                  int(building.radio_freq_khz[s]), float(rssi[k, j]),
                                  building.radio_name[s], start, end))
    if len(bt_idx):
        ts = np.arange(rng.uniform(0.1, 1.0), t_end, p["bt_interval_s"])
        ts = ts + rng.uniform(-0.1, 0.1, len(ts))
        rssi = _rssi(rng, building, _interp_path(times, path, ts), bt_idx)
        for k, t in enumerate(ts):
            us = clock0 + int(round(t * 1e6))
            for j in np.nonzero(~np.isnan(rssi[k]))[0]:
                bt_rows.append((us, f"{sub}/bt_sensor", building.radio_id[bt_idx[j]],
                                float(rssi[k, j]), building.radio_name[bt_idx[j]]))
    return wifi_rows, bt_rows


