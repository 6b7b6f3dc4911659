"""The catalog of runs (DESIGN.md section 10): a DuckDB file beside a folder of recordings,
a row per run and its figures, made from the recordings' MCAP metadata alone, and SQL over
it with the channels as Parquet views.

``record`` (the figures as an MCAP metadata record), ``entry`` (one recording's row),
``store`` (the database and its lock), ``finish`` (the end of a run's recording),
``views`` (the channels' Parquet cache and the SQL session).

Only this package (and the CLI above it) imports duckdb; importing the package imports none.
"""
