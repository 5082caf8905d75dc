"""Belt calibration: robust plane, belt region, belt frame, surface model, report."""
