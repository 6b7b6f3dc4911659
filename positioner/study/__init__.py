"""Studies over many runs on Dask distributed (DESIGN.md section 10): the spec, the task of
one run, the driver, the results table and its figures."""
