"""Client-side differential privacy: SP-DP clipping and noise, calibration and accounting."""
