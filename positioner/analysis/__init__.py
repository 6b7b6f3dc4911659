"""positioner.analysis"""
