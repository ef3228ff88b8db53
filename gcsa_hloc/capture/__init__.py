"""LaMAR "Capture" scenes read and written, one module per component (scantools' layout).

Readers and writers sit side by side, so the format is described once: `write_x(read_x(f))`
reproduces `f`. Malformed input raises `FormatError` naming file, line and what was expected;
nothing is skipped silently. Poses are 4x4 float64 arrays (T_w<-device, T_rig<-sensor).
"""
from .images import read_images, write_images
from .queries import read_queries, read_subsessions, write_queries, write_subsessions
from .radios import (
    DEFAULT_WIFI_FREQ_MHZ, RadioMeasurements, read_bt, read_wifi, write_bt, write_wifi,
)
from .rigs import Rigs, read_rigs, write_rigs
from .sensors import (
    CAMERA_MODEL_NUM_PARAMS, CAMERA_SENSOR_TYPES, Sensor, camera_from_params, new_camera,
    read_sensors, write_sensors,
)
from .session import Capture, ImageRecord, Session, check_sessions, cli, main
from .text import format_number, subsession_of, write_rows
from .trajectories import Trajectories, read_trajectories, write_trajectories

__all__ = [
    "CAMERA_MODEL_NUM_PARAMS", "CAMERA_SENSOR_TYPES", "DEFAULT_WIFI_FREQ_MHZ", "Capture",
    "ImageRecord", "RadioMeasurements", "Rigs", "Sensor", "Session", "Trajectories",
    "camera_from_params", "check_sessions", "cli", "format_number", "main", "new_camera",
    "read_bt", "read_images", "read_queries", "read_rigs", "read_sensors", "read_subsessions",
    "read_trajectories", "read_wifi", "subsession_of", "write_bt", "write_images",
    "write_queries", "write_rigs", "write_rows", "write_sensors", "write_subsessions",
    "write_trajectories", "write_wifi",
]
