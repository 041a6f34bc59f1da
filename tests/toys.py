"""Stand-ins shared by the controller tests (imported by name: tests/ is on sys.path)."""

from core.limits import DEFAULT_LIMITS

# A camera calibration of the 64 x 64 view, enough for the marker pose estimator.
CALIB = {
    "width": 64,
    "height": 64,
    "homography": [[-12.5, 82.0, 31.5], [61.75, 0.0, 27.5], [-0.4, 0.0, 1.0]],
    "marker_rgb": {"a": [255, 0, 255], "b": [0, 255, 255]},
    "marker_offset": 0.04,
}


class CamEnv:
    """What predictors and controllers read from an env: its limits and camera calibration."""

    unwrapped = type(
        "Unwrapped", (), {"limits": DEFAULT_LIMITS, "camera_calibration": lambda self: CALIB}
    )()
