"""Dashboards: the paper's figures regenerated from tracked runs (see :mod:`.builders`, :mod:`.tracked`)."""
