"""positioner.pipelines"""
