"""positioner.calibration"""
