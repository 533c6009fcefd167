"""Camera calibration: Tsai's mono-view method."""
