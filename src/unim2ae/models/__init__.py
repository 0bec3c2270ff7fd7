"""Models: ``lidar/`` and ``camera/`` branches, ``fusion/`` (unified volume, MMIM), ``unim2ae.py`` (composition)."""
