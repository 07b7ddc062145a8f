"""The dataset layer: real TSDC driving cycles, validated, catalogued and split into source/target sets.

Public API (imported by the env, the baselines and the agents)::

    from workbench.data import (
        load_cycle, load_cycles, load_pool, make_split, Split, Pool, dataset_hash, list_cycles,
    )

* :func:`load_cycle` / :func:`load_cycles` read cleaned 1 Hz cycles from ``data/processed/<dataset>/``;
  certification ids (``udds``, ``hwfet``, ``us06``, ``wltc3b``, ...) always come from the ``cert`` dataset.
* :func:`load_pool` reads the committed pool manifest ``data/pool.json`` (TDC1, TDC2 and the candidates);
  :func:`make_split` draws a deterministic source/target split from it.
* :func:`dataset_hash` is the content hash of a store, to log with every run.

The data come from ``workbench data fetch`` (NREL fastsim wheel: the TSDC CMAP subset and certification
cycles) and ``workbench data ingest`` (readers, cleaning rules and writer in
:mod:`workbench.data.readers`, :mod:`workbench.data.cleaning` and :mod:`workbench.data.writer`).
"""

from __future__ import annotations

from workbench.data.cert import CERT_IDS
from workbench.data.errors import DataError
from workbench.data.pool import Pool, Split, load_pool, make_split
from workbench.data.store import dataset_hash, list_cycles, load_cycle, load_cycles

__all__ = [
    "CERT_IDS",
    "DataError",
    "Pool",
    "Split",
    "dataset_hash",
    "list_cycles",
    "load_cycle",
    "load_cycles",
    "load_pool",
    "make_split",
]
