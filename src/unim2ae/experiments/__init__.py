"""``unim2ae reproduce``: the paper's tables as one resumable command (issue #14).

- :mod:`.variants`: the pre-training variants (scratch, LiDAR-only, camera-only, C+L BEV, C+L volume
  with/without MMIM, masking ratios, z layers) as dotted overrides of the existing switches.
- :mod:`.budgets`: ``smoke`` / ``cpu`` / ``full`` (presets, run lengths, the synthetic world, seeds) and the
  ``small`` preset (overrides of ``tiny``).
- :mod:`.tables`: the paper's tables (rows, paper numbers, claims) and the table of downstream tasks.
- :mod:`.runner`: plans the run directories and makes each one complete (skip / resume / start).
- :mod:`.claims`: whether a claim's direction holds, from the rows of ``results.csv``.
- :mod:`.report`: ``results.csv``, ``report.md`` and its PNGs.
"""
