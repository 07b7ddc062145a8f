"""Split specs on the command line: ``n<N>-<incl|excl>-s<SEED>``, e.g. ``n20-incl-s0``.

``n20-incl-s0`` means ``make_split(load_pool(), 20, True, seed=0)``: 20 source cycles drawn from the
pool with seed 0, including both target cycles; ``n20-excl-s3`` the same with the targets excluded and
seed 3. The spec is not the split's id: the data layer gives every split a stable ``split_id``.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

from workbench.data import Split, load_pool, make_split

_SPEC = re.compile(r"^n(?P<n>\d+)-(?P<mode>incl|excl)-s(?P<seed>\d+)$")


@dataclasses.dataclass(frozen=True)
class SplitSpec:
    """The arguments of ``make_split`` that a spec string names."""

    n_source: int
    include_targets: bool
    seed: int


def parse_split_spec(text: str) -> SplitSpec:
    """Parse ``n<N>-<incl|excl>-s<SEED>``; a ``ValueError`` shows the expected form on anything else."""
    match = _SPEC.match(text.strip())
    if match is None:
        raise ValueError(
            f"split spec {text!r} is not of the form n<N>-<incl|excl>-s<SEED>, "
            "e.g. n20-incl-s0 (20 source cycles including the targets, seed 0) or n10-excl-s1"
        )
    return SplitSpec(int(match["n"]), match["mode"] == "incl", int(match["seed"]))


def split_from_spec(text: str, pool_manifest: str | Path | None = None) -> Split:
    """The data layer's split for a spec string, drawn from the pool manifest (default ``data/pool.json``)."""
    spec = parse_split_spec(text)
    return make_split(load_pool(pool_manifest), spec.n_source, spec.include_targets, seed=spec.seed)
