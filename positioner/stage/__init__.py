"""positioner.stage"""
