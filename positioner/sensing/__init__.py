"""positioner.sensing"""
