"""positioner.cli"""
