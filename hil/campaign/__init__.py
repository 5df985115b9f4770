"""Test campaigns: scenario suites with verdicts and reports, run on a local pool or a Dask
cluster; the pytest plugin."""
