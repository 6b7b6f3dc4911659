"""positioner.control"""
