"""The closed loop over the certifier: witnesses driven in the world and confirmed, the
feedback fit and the error model, the CTE criterion, the strength sweep and calibration."""
