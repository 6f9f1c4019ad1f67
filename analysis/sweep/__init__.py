"""The statistics, tables and figures of a sweep (``formation sweep``, docs/experiments.md).

* ``stats``: Student's t quantile (no scipy) and a sample's mean, std, min, max, 95 % CI;
* ``table``: the results table (one row per job), the summary by grid point, the expectations,
  CSV and Parquet;
* ``plots``: each metric against each numeric swept key, one line per level of the others,
  with confidence bands;
* ``report``: ``formation report`` on a sweep directory, and the comparison of two sweeps.
"""
