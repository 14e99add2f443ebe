"""Monte Carlo campaigns: indexed dispersed cases of a scenario, run on Dask, archived in Parquet, re-run exactly."""
