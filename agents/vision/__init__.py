"""Vision of a sensor unit: trackers, circle fit, motion detection, its frames and measurement."""
